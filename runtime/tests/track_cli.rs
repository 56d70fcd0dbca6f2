//! `matchgs track` end to end (issue 26): a 4-frame sequence of the bundled example's images, each
//! frame against the previous one and the keyframe, gives `matchgs match`'s matches for every
//! pair; a directory argument is read in name order; bad sequences give one-line errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_matchgs"))
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/data").join(name)
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("track_cli").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

fn ok(o: &Output) -> String {
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "stdout {out} stderr {err}");
    out.into_owned()
}

fn points(v: &serde_json::Value) -> Vec<[f64; 4]> {
    v["matches"]
        .as_array()
        .expect("matches")
        .iter()
        .map(|m| ["x0", "y0", "x1", "y1"].map(|k| m[k].as_f64().expect("coordinate")))
        .collect()
}

#[test]
fn track_matches_every_pair_as_match_does() {
    let dir = tmp("seq");
    // Frames a, b, a, b: the keyframe (frame 0) is matched against frames 2 and 3, the previous
    // frame against every frame.
    let (a, b) = (data("pair_a.png"), data("pair_b.png"));
    let frames: Vec<PathBuf> = (0..4)
        .map(|k| {
            let p = dir.join(format!("f{k}.png"));
            std::fs::copy(if k % 2 == 0 { &a } else { &b }, &p).expect("copy");
            p
        })
        .collect();
    let weights = data("small_random.mgw");
    let jsonl = dir.join("pairs.jsonl");
    let out = ok(&bin()
        .arg("track")
        .arg(&dir)
        .args(["--weights".as_ref(), weights.as_os_str(), "--threshold".as_ref(), "0".as_ref()])
        .args(["--threads", "2", "--keyframes", "1", "--keyframe-every", "10", "--jsonl"])
        .arg(&jsonl)
        .output()
        .expect("run"));
    assert!(out.contains("4 frames") && out.contains("frames/s"), "{out}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&jsonl)
        .expect("jsonl")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect();
    let pairs: Vec<(u64, u64)> =
        lines.iter().map(|l| (l["frame0"].as_u64().expect("f0"), l["frame1"].as_u64().expect("f1"))).collect();
    assert_eq!(pairs, vec![(0, 1), (1, 2), (0, 2), (2, 3), (0, 3)]);
    for l in &lines {
        let (f0, f1) = (l["frame0"].as_u64().unwrap() as usize, l["frame1"].as_u64().unwrap() as usize);
        let json = dir.join(format!("m{f0}_{f1}.json"));
        ok(&bin()
            .arg("match")
            .args([&frames[f0], &frames[f1]])
            .args(["--weights".as_ref(), weights.as_os_str(), "--threshold".as_ref(), "0".as_ref()])
            .args(["--threads", "2", "--json"])
            .arg(&json)
            .output()
            .expect("run"));
        let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("json");
        let (ours, want) = (points(l), points(&m));
        assert!(!want.is_empty(), "pair {f0}-{f1}: the example gives matches");
        assert_eq!(ours, want, "pair {f0}-{f1}");
    }
}

#[test]
fn bad_sequences_give_one_line_errors() {
    let dir = tmp("bad");
    let weights = data("small_random.mgw");
    let one_line = |o: Output, needle: &str| {
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(!o.status.success() && !err.contains("panicked"), "{err}");
        assert!(err.starts_with("error: ") && err.trim_end().lines().count() == 1 && err.contains(needle), "{err:?}");
    };
    let track = |extra: &[&std::ffi::OsStr]| {
        bin().arg("track").args(extra).args(["--weights".as_ref(), weights.as_os_str()]).output().expect("run")
    };
    one_line(track(&[data("pair_a.png").as_os_str()]), "at least two frames");
    one_line(track(&[dir.as_os_str()]), "at least two images");
    let big = dir.join("big.png");
    image::GrayImage::new(128, 96).save(&big).expect("png");
    one_line(track(&[data("pair_a.png").as_os_str(), big.as_os_str()]), "same size");
    one_line(
        track(&[data("pair_a.png").as_os_str(), data("pair_b.png").as_os_str(), "--keyframes".as_ref(), "15".as_ref()]),
        "--keyframes 15",
    );
}
