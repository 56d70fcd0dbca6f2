//! Issue 23, row 1 and the concurrency property: a dataset folder has one writer at a time.
//! Two `datagen run` on one folder, whatever their seeds, shards and start times, never leave a
//! dataset that `datagen verify` accepts unless it equals a single run's; a SIGKILL at any moment
//! resumes to the single run's bytes.

mod common;

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{bounded, command, dataset_files, finish, Run};

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("reliability_concurrency").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

fn synth(dir: &Path, gaussians: &str, views: &str, w: &str, h: &str) -> PathBuf {
    let s = dir.join("scene");
    let r = bounded(
        &common::os(&[
            "datagen",
            "synth",
            "--out",
            s.to_str().unwrap(),
            "--gaussians",
            gaussians,
            "--views",
            views,
            "--width",
            w,
            "--height",
            h,
            "--sh-degree",
            "0",
        ]),
        60,
    );
    assert!(r.ok, "synth: {}", r.stderr);
    s
}

/// The arguments of `datagen run` of scene `s` into `out`.
fn run_args(s: &Path, out: &Path, extra: &[&str]) -> Vec<std::ffi::OsString> {
    let mut v: Vec<std::ffi::OsString> =
        ["datagen", "run", "--quiet", "--threads", "1", "--pairs-per-view", "2"].iter().map(|x| x.into()).collect();
    v.extend(["--scene".into(), s.join("scene.ply").into()]);
    v.extend(["--cameras".into(), s.join("cameras.json").into()]);
    v.extend(["--out".into(), out.as_os_str().to_owned()]);
    v.extend(extra.iter().map(|x| x.into()));
    v
}

fn spawn(args: &[std::ffi::OsString]) -> (std::process::Child, Instant) {
    let a: Vec<&OsStr> = args.iter().map(|x| x.as_os_str()).collect();
    (command(&a, None).spawn().expect("spawn"), Instant::now())
}

fn run(s: &Path, out: &Path, extra: &[&str]) -> Run {
    let (c, t0) = spawn(&run_args(s, out, extra));
    finish(c, t0, 120)
}

fn verify(out: &Path) -> Run {
    bounded(&["datagen".as_ref(), "verify".as_ref(), "--dataset".as_ref(), out.as_os_str()], 60)
}

fn differing(a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)]) -> Vec<String> {
    let mut d: Vec<String> = Vec::new();
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|f| f.0.clone()).collect::<std::collections::BTreeSet<_>>();
    let (na, nb) = (names(a), names(b));
    d.extend(na.symmetric_difference(&nb).map(|n| format!("{n} (in one only)")));
    for (x, y) in a.iter().zip(b) {
        if x.0 == y.0 && x.1 != y.1 {
            d.push(x.0.clone());
        }
    }
    d
}

fn seed_of(out: &Path) -> Option<u64> {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("config.json")).ok()?).ok()?;
    v["seed"].as_u64()
}

/// Row 1: a second writer started while the first holds the folder is refused, naming the first
/// process; the first's dataset is exactly a single run's.
#[test]
fn row01_second_writer_is_refused_naming_the_first() {
    let root = tmp("row01");
    let s = synth(&root, "20000", "8", "160", "128");
    let out = root.join("ds");
    let (a, t0) = spawn(&run_args(&s, &out, &["--novel-per-view", "2"]));
    // `sh -c 'exec matchgs ...'`: the child's pid is the matchgs process's.
    let a_pid = a.id();
    // Wait until the first run holds the folder (its pid in the lock file; on a build without the
    // lock: until it has written its config).
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        let locked = std::fs::read_to_string(out.join(".lock")).is_ok_and(|t| t.contains("pid"));
        if locked || out.join("config.json").exists() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let b = run(&s, &out, &["--novel-per-view", "2", "--seed", "5"]);
    let a = finish(a, t0, 120);
    assert!(a.ok, "the first run finishes: {}", a.stderr);
    assert!(!b.ok, "the second writer must be refused");
    assert!(
        b.stderr.contains("is using it") && b.stderr.contains(&format!("pid {a_pid}")),
        "names the holder, pid {a_pid}: {}",
        b.stderr
    );
    assert!(verify(&out).ok, "the first run's dataset verifies");
    assert_eq!(seed_of(&out), Some(0));
    let single = root.join("single");
    assert!(run(&s, &single, &["--novel-per-view", "2"]).ok);
    assert!(differing(&dataset_files(&out), &dataset_files(&single)).is_empty(), "equals a single run");
    std::fs::remove_dir_all(&root).ok();
}

/// The property: two runs on one folder, any seeds and shards, started together or staggered;
/// whatever `verify` accepts equals a single run of the configuration it records. A final full
/// run with that configuration always completes the dataset to those bytes.
#[test]
fn two_writers_never_leave_an_accepted_mixed_dataset() {
    let root = tmp("property");
    let s = synth(&root, "6000", "4", "64", "48");
    let mut reference = std::collections::BTreeMap::new();
    for seed in ["0", "5"] {
        let d = root.join(format!("ref{seed}"));
        let r = run(&s, &d, &["--seed", seed]);
        assert!(r.ok, "{}", r.stderr);
        reference.insert(seed.parse::<u64>().unwrap(), dataset_files(&d));
    }
    let scenarios: &[(&[&str], &[&str], u64)] = &[
        (&["--seed", "0"], &["--seed", "5"], 0),
        (&["--seed", "0"], &["--seed", "5"], 30),
        (&["--seed", "5"], &["--seed", "0"], 80),
        (&["--seed", "0"], &["--seed", "0"], 0),
        (&["--seed", "0", "--shard", "0/2"], &["--seed", "5", "--shard", "1/2"], 0),
        (&["--seed", "5", "--shard", "0/2"], &["--seed", "5", "--shard", "1/2"], 0),
        (&["--seed", "0", "--shard", "1/2"], &["--seed", "5"], 10),
        (&["--seed", "5"], &["--seed", "0", "--views", "2..6"], 20),
    ];
    let mut refused = 0;
    for (k, (a_args, b_args, delay)) in scenarios.iter().enumerate() {
        let out = root.join(format!("ds{k}"));
        let (a, ta) = spawn(&run_args(&s, &out, a_args));
        std::thread::sleep(Duration::from_millis(*delay));
        let (b, tb) = spawn(&run_args(&s, &out, b_args));
        let (ra, rb) = (finish(a, ta, 120), finish(b, tb, 120));
        for r in [&ra, &rb] {
            assert!(!r.timed_out && !r.stderr.contains("panicked"), "scenario {k}: {}", r.stderr);
            if !r.ok {
                refused += 1;
                assert!(
                    r.stderr.contains("is using it") || r.stderr.contains("different configuration"),
                    "scenario {k}: a refusal says why: {}",
                    r.stderr
                );
            }
        }
        let seed_a = a_args[1].parse::<u64>().unwrap();
        let seed_b = b_args[1].parse::<u64>().unwrap();
        assert!(!(ra.ok && rb.ok && seed_a != seed_b), "scenario {k}: two configurations both succeeded");
        let seed = seed_of(&out);
        if verify(&out).ok {
            let seed = seed.expect("a verified dataset has a config");
            let d = differing(&dataset_files(&out), &reference[&seed]);
            assert!(d.is_empty(), "scenario {k}: verify accepted a dataset that is no single run's: {d:?}");
        }
        // Completing it with the configuration it records gives the single run's bytes.
        if let Some(seed) = seed {
            let r = run(&s, &out, &["--seed", &seed.to_string()]);
            assert!(r.ok, "scenario {k}: completing: {}", r.stderr);
            assert!(verify(&out).ok, "scenario {k}");
            let d = differing(&dataset_files(&out), &reference[&seed]);
            assert!(d.is_empty(), "scenario {k}: completed dataset differs from a single run: {d:?}");
        }
    }
    assert!(refused > 0, "some writer was refused");
    std::fs::remove_dir_all(&root).ok();
}

/// A SIGKILL at any moment of a run (plan, views, pairs stage, feature export, manifest) resumes
/// to a dataset that verifies and equals a single run, without temporary files left over.
#[test]
fn sigkill_at_any_moment_resumes_to_the_single_run() {
    let root = tmp("kill");
    let s = synth(&root, "6000", "4", "64", "48");
    let single = root.join("single");
    assert!(run(&s, &single, &[]).ok);
    let reference = dataset_files(&single);
    for (k, ms) in [5u64, 20, 60, 120, 200, 320].iter().enumerate() {
        let out = root.join(format!("ds{k}"));
        let (mut c, _) = spawn(&run_args(&s, &out, &[]));
        std::thread::sleep(Duration::from_millis(*ms));
        c.kill().ok();
        c.wait().ok();
        let r = run(&s, &out, &[]);
        assert!(r.ok, "resume after a kill at {ms} ms: {}", r.stderr);
        assert!(verify(&out).ok, "kill at {ms} ms");
        let d = differing(&dataset_files(&out), &reference);
        assert!(d.is_empty(), "kill at {ms} ms: {d:?}");
    }
    std::fs::remove_dir_all(&root).ok();
}
