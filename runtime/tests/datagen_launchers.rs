//! The many-scene dataset tools (`tools/datagen/`): one `shard.sh` run, the same dataset as two
//! Slurm array tasks (`slurm_array.sh` with the variables Slurm sets), and a run killed in the
//! middle of a scene then resumed all give the same files.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

mod common;

use common::{assert_same_files, dataset_files};

/// Both folders' files agree (timings aside: [`dataset_files`]).
fn assert_same(a: &Path, b: &Path, what: &str) {
    assert_same_files(&dataset_files(a), &dataset_files(b), what);
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("matchgs_launch_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `shard.sh`'s settings for a tiny dataset of three scenes (two indoor, one outdoor).
fn settings(assets: &Path) -> Vec<(&'static str, String)> {
    vec![
        ("MATCHGS_BIN", env!("CARGO_BIN_EXE_matchgs").to_string()),
        ("ASSETS", assets.display().to_string()),
        ("SCENES", "3".into()),
        ("WIDTH", "64".into()),
        ("HEIGHT", "48".into()),
        ("GAUSSIANS_INDOOR", "12000".into()),
        ("GAUSSIANS_OUTDOOR", "12000".into()),
        ("VIEWS", "6".into()),
        ("THREADS", "1".into()),
    ]
}

fn script(name: &str, args: &[&str], env: &[(&str, String)]) -> Command {
    let mut c = Command::new("bash");
    c.arg(repo().join("tools/datagen").join(name)).args(args).envs(env.iter().map(|(k, v)| (*k, v.as_str())));
    c
}

fn ok(mut c: Command) {
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "{:?} failed:\n{}{}",
        c,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn one_run_two_slurm_tasks_and_a_killed_and_resumed_run_agree() {
    let root = tmp("main");
    let assets = root.join("assets");
    let out = Command::new(env!("CARGO_BIN_EXE_matchgs"))
        .args(["datagen", "library", "--example", "--assets"])
        .arg(&assets)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let env = settings(&assets);

    let single = root.join("single");
    ok(script("shard.sh", &[single.to_str().unwrap(), "0", "1"], &env));
    for s in 0..3 {
        assert!(single.join(format!("scene_{s:04}/manifest.json")).is_file(), "scene {s} finished");
        assert!(single.join(format!("compose/scene_{s:04}/sources.json")).is_file());
    }
    let kinds: Vec<String> = (0..3)
        .map(|s| {
            let c = std::fs::read_to_string(single.join(format!("compose/scene_{s:04}/compose.json"))).unwrap();
            c.split("\"kind\": \"").nth(1).unwrap().split('"').next().unwrap().to_string()
        })
        .collect();
    assert_eq!(kinds, ["indoor", "indoor", "outdoor"]);

    // Two array tasks, as Slurm would start them (from the repository, by its spool copy).
    let slurm = root.join("slurm");
    for id in ["4", "5"] {
        let mut e = env.clone();
        e.extend([
            ("SLURM_ARRAY_TASK_ID", id.to_string()),
            ("SLURM_ARRAY_TASK_MIN", "4".into()),
            ("SLURM_ARRAY_TASK_COUNT", "2".into()),
            ("SLURM_SUBMIT_DIR", repo().display().to_string()),
        ]);
        ok(script("slurm_array.sh", &[slurm.to_str().unwrap()], &e));
    }
    assert_same(&single, &slurm, "two Slurm tasks against one run");

    // Killed while rendering the second scene, then run again.
    let killed = root.join("killed");
    let mut c = Command::new("setsid");
    c.arg("bash").arg(repo().join("tools/datagen/shard.sh")).args([killed.to_str().unwrap(), "0", "1"]);
    c.envs(env.iter().map(|(k, v)| (*k, v.as_str())));
    let mut child = c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let meta = killed.join("scene_0001/meta");
    let t0 = Instant::now();
    while std::fs::read_dir(&meta).map_or(0, |d| d.count()) < 2 && t0.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = Command::new("kill").args(["-9", "--", &format!("-{}", child.id())]).status();
    let _ = child.wait();
    assert!(!killed.join("scene_0001/manifest.json").exists(), "the kill came before the second scene finished");
    ok(script("shard.sh", &[killed.to_str().unwrap(), "0", "1"], &env));
    assert_same(&single, &killed, "a killed and resumed run against one run");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn shard_sh_refuses_bad_arguments() {
    let env = settings(Path::new("/nonexistent"));
    for args in [["r", "2", "2"], ["r", "x", "2"], ["r", "0", "0"]] {
        let out = script("shard.sh", &args, &env).output().unwrap();
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stdout).contains("0 <= INDEX < COUNT"), "{args:?}");
    }
    let out = script("slurm_array.sh", &["r"], &env).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("sbatch --array"));
}
