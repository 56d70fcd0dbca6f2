//! Issue 23, the data-generator rows: arguments checked before any work or file write, inputs
//! read before `config.json`, paths compared as files, temporary files of a killed run removed,
//! damaged files detected and repaired, and the messages of `eval` on a folder that is no dataset.
//! Every run is bounded in time and address space (see `common`), on a small procedural scene.

mod common;

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use common::{assert_refused, assert_same_files, bounded, bounded_in, dataset_files, Run};

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("reliability_datagen").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

fn dg(args: &[&OsStr]) -> Run {
    let mut v: Vec<&OsStr> = vec!["datagen".as_ref()];
    v.extend_from_slice(args);
    bounded(&v, 60)
}

fn dg_in(cwd: &Path, args: &[&str]) -> Run {
    let mut v: Vec<&OsStr> = vec!["datagen".as_ref()];
    v.extend(args.iter().map(|a| OsStr::new(*a)));
    bounded_in(&v, Some(cwd), 60)
}

/// A small procedural scene in `dir/scene`.
fn scene(dir: &Path) -> PathBuf {
    let s = dir.join("scene");
    let r = dg(&common::os(&[
        "synth",
        "--out",
        s.to_str().unwrap(),
        "--gaussians",
        "6000",
        "--views",
        "4",
        "--width",
        "64",
        "--height",
        "48",
        "--sh-degree",
        "0",
    ]));
    assert!(r.ok, "synth: {}", r.stderr);
    s
}

/// `datagen run` of the small scene into `out` with `extra` options.
fn run(s: &Path, out: &Path, extra: &[&str]) -> Run {
    let (scene, cams, geo) = (s.join("scene.ply"), s.join("cameras.json"), s.join("geometry.json"));
    let mut v: Vec<&OsStr> = common::os(&["run", "--quiet"]);
    for (flag, value) in [("--threads", "2"), ("--pairs-per-view", "2")] {
        if !extra.contains(&flag) {
            v.extend(common::os(&[flag, value]));
        }
    }
    v.extend([
        "--scene".as_ref(),
        scene.as_os_str(),
        "--cameras".as_ref(),
        cams.as_os_str(),
        "--geometry".as_ref(),
        geo.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    v.extend(extra.iter().map(|x| OsStr::new(*x)));
    dg(&v)
}

fn verify(out: &Path) -> Run {
    dg(&["verify".as_ref(), "--dataset".as_ref(), out.as_os_str()])
}

/// Refuses each case (the scene's own run options plus `extra`) with a message naming `needle`,
/// quickly, and before anything is written.
fn assert_cases_refused(name: &str, cases: &[(&[&str], &str)]) {
    let root = tmp(name);
    let s = scene(&root);
    let out = root.join("ds");
    for (extra, needle) in cases {
        let r = run(&s, &out, extra);
        assert_refused(&r, &[needle]);
        assert!(r.secs < 10.0, "{extra:?} took {:.1} s", r.secs);
        assert!(!out.exists(), "{extra:?}: nothing may be written before the arguments are checked");
    }
}

/// Row 2: `--scale` is checked (with the scaled sizes) and the run's memory estimated against
/// `--memory-limit` before any work (`--scale 1000` was killed by the OOM killer at 24 GB).
#[test]
fn row02_scale_and_memory_are_checked_first() {
    assert_cases_refused(
        "row02",
        &[
            (&["--scale", "1000"], "--scale"),
            (&["--scale", "NaN"], "--scale"),
            (&["--scale", "30", "--memory-limit", "50M"], "--memory-limit"),
        ],
    );
    let root = tmp("row02b");
    let s = scene(&root);
    let r = run(&s, &root.join("ds"), &["--scale", "30", "--memory-limit", "50M"]);
    assert!(r.stderr.contains("needs about") && r.stderr.contains("MB"), "the numbers: {}", r.stderr);
}

/// Row 3: `--voxel-size 0` or `1e-9` (which saturated the voxel indices) is refused, the latter
/// against the scene's size, before anything is written.
#[test]
fn row03_voxel_size_is_checked_first() {
    assert_cases_refused(
        "row03",
        &[
            (&["--voxel-size", "0"], "--voxel-size"),
            (&["--voxel-size", "1e-9"], "--voxel-size"),
            (&["--voxel-size=-1"], "--voxel-size"),
        ],
    );
}

/// Row 4: `--max-rotation NaN` (and every other number of `run`) is checked first.
#[test]
fn row04_every_run_number_is_checked_first() {
    assert_cases_refused(
        "row04",
        &[
            (&["--max-rotation", "NaN"], "--max-rotation"),
            (&["--max-rotation", "inf"], "--max-rotation"),
            (&["--max-rotation", "400"], "--max-rotation"),
            (&["--translation-factor", "NaN"], "--translation-factor"),
            (&["--gt-eps", "0"], "--gt-eps"),
            (&["--overlap-min", "0.8", "--overlap-max", "0.2"], "--overlap-min"),
            (&["--alpha-min", "2"], "--alpha-min"),
            (&["--background", "0", "NaN", "0"], "--background"),
            (&["--tau", "NaN"], "--tau"),
            (&["--check-sigma", "0"], "--check-sigma"),
            (&["--pairs-per-view", "0"], "--pairs-per-view"),
            (&["--threads", "100000"], "--threads"),
            (&["--novel-per-view", "1000000"], "--novel-per-view"),
            (&["--appearance", "--exposure-range", "0,2"], "--exposure-range"),
            (&["--appearance", "--exposure-range", "2,1"], "--exposure-range"),
            (&["--appearance", "--noise-max", "NaN"], "--noise-max"),
            (&["--appearance", "--blur-max", "50"], "--blur-max"),
            (&["--appearance", "--light-states", "0"], "--light-states"),
            (&["--appearance", "--ambient-range", "0.2,1.5"], "--ambient-range"),
            (&["--noise-max", "0.01"], "--appearance"),
        ],
    );
}

/// Row 12: `synth` checks its arguments (0 width, 0 views, 10^10 Gaussians) before writing.
#[test]
fn row12_synth_arguments_are_checked_first() {
    let root = tmp("row12");
    let out = root.join("s");
    let o = out.to_str().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (&["--width", "0"], "--width"),
        (&["--height", "100000"], "--height"),
        (&["--views", "0"], "--views"),
        (&["--gaussians", "10000000000"], "--gaussians"),
        (&["--gaussians", "100000000", "--memory-limit", "1G"], "--memory-limit"),
        (&["--focal", "NaN"], "--focal"),
        (&["--opacity", "1"], "--opacity"),
        (&["--sh-degree", "4"], "--sh-degree"),
        (&["--flatness", "inf"], "--flatness"),
    ];
    for (extra, needle) in cases {
        let mut v = vec!["synth", "--out", o];
        if !extra.contains(&"--gaussians") {
            v.extend(["--gaussians", "5000"]);
        }
        v.extend_from_slice(extra);
        let r = dg(&common::os(&v));
        assert_refused(&r, &[needle]);
        assert!(!out.exists(), "{extra:?}: nothing written");
    }
}

/// Row 10: a typo in an input path writes nothing; the same files by another relative path are
/// the same configuration; the dataset works from any working directory (`eval` included).
#[test]
fn row10_inputs_before_config_and_paths_as_files() {
    let root = tmp("row10");
    let s = scene(&root);
    let out = root.join("ds");
    let r = dg_in(
        &root,
        &["run", "--quiet", "--scene", "scene/scene.ply", "--cameras", "scene/camras.json", "--out", "ds"],
    );
    assert_refused(&r, &["--cameras", "camras.json"]);
    assert!(!out.exists(), "nothing written for a typo");
    let base = ["run", "--quiet", "--threads", "2", "--novel-per-view", "0", "--pairs-per-view", "2"];
    let mut a = base.to_vec();
    a.extend(["--scene", "scene/scene.ply", "--cameras", "scene/cameras.json", "--geometry", "scene/geometry.json"]);
    a.extend(["--out", "ds"]);
    let r = dg_in(&root, &a);
    assert!(r.ok, "{}", r.stderr);
    // The same files from the scene folder, by other relative paths: a resume, not a conflict.
    let mut b = base.to_vec();
    b.extend(["--scene", "./scene.ply", "--cameras", "../scene/cameras.json", "--geometry", "geometry.json"]);
    b.extend(["--out", "../ds"]);
    let r = dg_in(&s, &b);
    assert!(r.ok, "same files, other relative paths: {}", r.stderr);
    assert!(r.stdout.contains("0 rendered"), "{}", r.stdout);
    // eval from another working directory, with the recorded geometry.
    let elsewhere = root.join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let r = dg_in(&elsewhere, &["eval", "--dataset", out.to_str().unwrap(), "--pairs", "2"]);
    assert!(r.ok, "eval from elsewhere: {}", r.stderr);
    assert!(r.stdout.contains("within 0.1 px") && !r.stdout.contains("| - |"), "with the geometry: {}", r.stdout);
    let r = verify(&out);
    assert!(r.ok, "eval.json is recorded: {}", r.stdout);
}

/// Row 11: `eval` (and `verify`) on a folder that is no dataset names the missing config.json.
#[test]
fn row11_eval_on_an_empty_folder() {
    let root = tmp("row11");
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let r = dg(&["eval".as_ref(), "--dataset".as_ref(), empty.as_os_str()]);
    assert_refused(&r, &["config.json", "not a dataset"]);
    let r = verify(&empty);
    assert_refused(&r, &["config.json"]);
}

/// A finished dataset of the small scene: (scene, dataset, its files).
fn finished(name: &str) -> (PathBuf, PathBuf, PathBuf, Vec<(String, Vec<u8>)>) {
    let root = tmp(name);
    let s = scene(&root);
    let out = root.join("ds");
    let r = run(&s, &out, &[]);
    assert!(r.ok, "{}", r.stderr);
    assert!(verify(&out).ok, "a finished dataset verifies");
    let original = dataset_files(&out);
    (root, s, out, original)
}

/// Row 8: a temporary file of a killed run (here: in the feature export) is removed by the next
/// run.
#[test]
fn row08_temporaries_of_a_killed_run_are_removed() {
    let (root, s, out, _) = finished("row08");

    // Row 8: what a SIGKILL during the feature export leaves (its run had removed the manifest).
    let orphan = out.join("gaussians.npy.4242.7.tmp");
    std::fs::write(&orphan, b"\x93NUMPY partial").unwrap();
    assert_refused(&verify(&out), &["gaussians.npy.4242.7.tmp"]);
    std::fs::remove_file(out.join("manifest.json")).unwrap();
    let r = run(&s, &out, &[]);
    assert!(r.ok, "{}", r.stderr);
    assert!(!orphan.exists(), "the orphan temporary file is removed");
    assert!(r.stderr.contains("gaussians.npy.4242.7.tmp"), "and reported: {}", r.stderr);
    assert!(verify(&out).ok);
    std::fs::remove_dir_all(&root).ok();
}

/// Row 9: a truncated image or depth (or a flipped bit) in a finished dataset is found by
/// `verify` and `eval`, and the resume renders it again, giving the original bytes.
#[test]
fn row09_damaged_files_are_found_and_repaired() {
    let (root, s, out, original) = finished("row09");

    // Row 9: a truncated image.
    let img = out.join("images/000005.png");
    let bytes = std::fs::read(&img).unwrap();
    std::fs::write(&img, &bytes[..bytes.len() / 2]).unwrap();
    let r = verify(&out);
    assert_refused(&r, &["images/000005.png"]);
    assert!(r.stdout.contains("truncated"), "{}", r.stdout);
    let r = run(&s, &out, &[]);
    assert!(r.ok, "{}", r.stderr);
    assert!(r.stderr.contains("view 000005") && r.stderr.contains("rendered again"), "{}", r.stderr);
    assert!(r.stdout.contains("1 rendered"), "{}", r.stdout);
    assert!(verify(&out).ok);
    assert_same_files(&dataset_files(&out), &original, "repaired image");

    // A truncated depth, and a bit flip (same size) in another: eval names them, the resume
    // repairs both.
    let d = out.join("depths/000000.npy");
    let bytes = std::fs::read(&d).unwrap();
    std::fs::write(&d, &bytes[..bytes.len() - 7]).unwrap();
    let d2 = out.join("depths/000001.npy");
    let mut b2 = std::fs::read(&d2).unwrap();
    let k = b2.len() - 5;
    b2[k] ^= 1;
    std::fs::write(&d2, &b2).unwrap();
    let pairs = matchgs_splat::npy::read::<i64>(&out.join("pairs.npy")).unwrap().0;
    let r = dg(&["eval".as_ref(), "--dataset".as_ref(), out.as_os_str(), "--pairs".as_ref(), "1000".as_ref()]);
    if pairs.contains(&0) || pairs.contains(&1) {
        assert_refused(&r, &["damaged", "depths/00000"]);
    }
    let r = verify(&out);
    assert!(!r.ok && r.stdout.contains("depths/000000.npy") && r.stdout.contains("depths/000001.npy"), "{}", r.stdout);
    let r = run(&s, &out, &[]);
    assert!(r.ok, "{}", r.stderr);
    assert!(r.stdout.contains("2 rendered"), "{}", r.stdout);
    assert_same_files(&dataset_files(&out), &original, "repaired depths");
    assert!(verify(&out).ok);

    // A damaged feature export and plan array are repaired by the next full run too.
    for f in ["gaussian_voxels.npy", "poses.npy"] {
        let p = out.join(f);
        let mut b = std::fs::read(&p).unwrap();
        let k = b.len() - 3;
        b[k] ^= 0x40;
        std::fs::write(&p, &b).unwrap();
    }
    assert_refused(&verify(&out), &["problems"]);
    assert!(run(&s, &out, &[]).ok);
    assert_same_files(&dataset_files(&out), &original, "repaired export");
    assert!(verify(&out).ok);
    std::fs::remove_dir_all(&root).ok();
}
