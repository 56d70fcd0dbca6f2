//! `matchgs match` end to end: outputs on the bundled example, and bad input (unreadable or
//! truncated image, image under 32 px, weights of another architecture, zero matches) giving a
//! clear one-line message, the right exit code and never a panic.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use matchgs_splat::npy;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_matchgs"))
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/data").join(name)
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("match_cli").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

fn run(args: &[&std::ffi::OsStr]) -> Output {
    bin().arg("match").args(args).output().expect("run matchgs")
}

fn text(o: &Output) -> (String, String) {
    (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn assert_clean_failure(o: &Output, needle: &str) {
    let (out, err) = text(o);
    assert!(!o.status.success(), "expected failure; stdout {out} stderr {err}");
    assert_eq!(o.status.code(), Some(1), "exit code; stderr {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    assert!(err.starts_with("error: ") && err.trim_end().lines().count() == 1, "one-line message expected: {err:?}");
    assert!(err.contains(needle), "message {err:?} should mention {needle:?}");
}

#[test]
fn example_pair_writes_json_viz_and_dumps() {
    let dir = tmp("example");
    let (json, viz, dump) = (dir.join("m.json"), dir.join("new_dir/viz.png"), dir.join("dump"));
    // Image 1 as a colour JPEG: exercises the JPEG decoder and the RGB -> gray conversion.
    let jpg = dir.join("pair_b.jpg");
    image::open(data("pair_b.png")).unwrap().to_rgb8().save(&jpg).unwrap();
    let o = run(&[
        data("pair_a.png").as_os_str(),
        jpg.as_os_str(),
        "--weights".as_ref(),
        data("small_random.mgw").as_os_str(),
        "--json".as_ref(),
        json.as_os_str(),
        "--viz".as_ref(),
        viz.as_os_str(),
        "--dump".as_ref(),
        dump.as_os_str(),
        "--dump-conf".as_ref(),
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "stdout {out} stderr {err}");
    assert!(out.contains("matches") && out.contains("370x250 -> 352x224"), "{out}");

    // Dumps: exact names, shapes and dtypes.
    let (l0, l1) = (28 * 44, 28 * 44);
    let (f0, s) = npy::read::<f32>(&dump.join("feat_c0.npy")).unwrap();
    assert_eq!(s, vec![l0, 48]);
    assert!(f0.iter().all(|v| v.is_finite()));
    assert_eq!(npy::read::<f32>(&dump.join("feat_c1.npy")).unwrap().1, vec![l1, 48]);
    let (conf, s) = npy::read::<f32>(&dump.join("conf_matrix.npy")).unwrap();
    assert_eq!(s, vec![l0, l1]);
    let (mconf, s) = npy::read::<f32>(&dump.join("mconf.npy")).unwrap();
    let m = s[0];
    assert!(m > 0);
    let (ii, _) = npy::read::<i64>(&dump.join("i_ids.npy")).unwrap();
    let (jj, _) = npy::read::<i64>(&dump.join("j_ids.npy")).unwrap();
    assert_eq!((ii.len(), jj.len()), (m, m));
    for k in 0..m {
        assert_eq!(conf[ii[k] as usize * l1 + jj[k] as usize], mconf[k], "mconf is the conf matrix entry");
    }
    for name in ["mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f"] {
        assert_eq!(npy::read::<f32>(&dump.join(format!("{name}.npy"))).unwrap().1, vec![m, 2], "{name}");
    }
    let (c0, _) = npy::read::<f32>(&dump.join("mkpts0_c.npy")).unwrap();
    let (p0, _) = npy::read::<f32>(&dump.join("mkpts0_f.npy")).unwrap();
    assert_eq!(c0[0], (ii[0] % 44) as f32 * 8.0);
    assert!((p0[0] - c0[0]).abs() <= 3.5 && (p0[1] - c0[1]).abs() <= 3.5);

    // JSON: the same matches as pixel positions of the original images: the raw frame plus the
    // model's output offset (0 for this upstream-style random model), then the resize undone
    // with half-pixel centres, (x + 0.5) * 370 / 352 - 0.5.
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let matches = doc["matches"].as_array().unwrap();
    assert_eq!(matches.len(), m);
    assert_eq!(doc["num_matches"], m);
    assert_eq!(doc["output_offset"], 0.0);
    assert!(doc["coordinates"].as_str().unwrap().contains("OpenCV"));
    let x0 = matches[0]["x0"].as_f64().unwrap() as f32;
    let y0 = matches[0]["y0"].as_f64().unwrap() as f32;
    let (wx, wy) = ((p0[0] + 0.5) * 370.0 / 352.0 - 0.5, (p0[1] + 0.5) * 250.0 / 224.0 - 0.5);
    assert!((x0 - wx).abs() < 1e-3 && (y0 - wy).abs() < 1e-3, "({x0}, {y0}) against ({wx}, {wy})");
    assert!(out.contains("first 3 matches") || m < 3, "{out}");
    assert!(!err.contains("does not record its output frame"), "{err}");
    assert!(doc["timings_ms"]["backbone"].as_f64().is_some() && doc["timings_ms"]["total"].as_f64().is_some());
    assert_eq!(doc["image1"]["network_width"], 352);

    // Visualisation: side by side at the original sizes, with the 24-px legend strip below.
    let img = image::open(&viz).unwrap();
    assert_eq!((img.width(), img.height()), (740, 250 + 24));
}

#[test]
fn unreadable_and_truncated_images() {
    let dir = tmp("bad_images");
    let weights = data("small_random.mgw");
    let missing = dir.join("does_not_exist.png");
    let o = run(&[missing.as_os_str(), data("pair_b.png").as_os_str(), "--weights".as_ref(), weights.as_os_str()]);
    assert_clean_failure(&o, "cannot open image");

    let bytes = std::fs::read(data("pair_a.png")).unwrap();
    let truncated = dir.join("truncated.png");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let o = run(&[truncated.as_os_str(), data("pair_b.png").as_os_str(), "--weights".as_ref(), weights.as_os_str()]);
    assert_clean_failure(&o, "truncated.png");

    let jpg_path = dir.join("whole.jpg");
    image::open(data("pair_b.png")).unwrap().to_rgb8().save(&jpg_path).unwrap();
    let jpg = std::fs::read(&jpg_path).unwrap();
    let cut = dir.join("cut.jpg");
    std::fs::write(&cut, &jpg[..200]).unwrap();
    let o = run(&[data("pair_a.png").as_os_str(), cut.as_os_str(), "--weights".as_ref(), weights.as_os_str()]);
    assert_clean_failure(&o, "cut.jpg");

    let garbage = dir.join("garbage.png");
    std::fs::write(&garbage, b"this is not an image at all").unwrap();
    let o = run(&[garbage.as_os_str(), data("pair_b.png").as_os_str(), "--weights".as_ref(), weights.as_os_str()]);
    assert_clean_failure(&o, "garbage.png");
}

#[test]
fn images_under_32_pixels_and_resize_none() {
    let dir = tmp("small_images");
    let weights = data("small_random.mgw");
    let tiny = dir.join("tiny.png");
    image::GrayImage::from_fn(40, 31, |x, y| image::Luma([((x * 7 + y * 3) % 256) as u8])).save(&tiny).unwrap();
    let o = run(&[tiny.as_os_str(), data("pair_b.png").as_os_str(), "--weights".as_ref(), weights.as_os_str()]);
    assert_clean_failure(&o, "at least 32 pixels");

    let o = run(&[
        data("pair_a.png").as_os_str(),
        data("pair_b.png").as_os_str(),
        "--weights".as_ref(),
        weights.as_os_str(),
        "--resize".as_ref(),
        "none".as_ref(),
    ]);
    assert_clean_failure(&o, "multiples of 32");

    let o = run(&[
        data("pair_a.png").as_os_str(),
        data("pair_b.png").as_os_str(),
        "--weights".as_ref(),
        weights.as_os_str(),
        "--resize".as_ref(),
        "100x64".as_ref(),
    ]);
    assert_clean_failure(&o, "multiples of 32");
}

#[test]
fn bad_weights() {
    let dir = tmp("bad_weights");
    let (a, b) = (data("pair_a.png"), data("pair_b.png"));
    let missing = dir.join("none.mgw");
    let o = run(&[a.as_os_str(), b.as_os_str(), "--weights".as_ref(), missing.as_os_str()]);
    assert_clean_failure(&o, "cannot read weights");

    let junk = dir.join("junk.mgw");
    std::fs::write(&junk, vec![7u8; 1000]).unwrap();
    let o = run(&[a.as_os_str(), b.as_os_str(), "--weights".as_ref(), junk.as_os_str()]);
    assert_clean_failure(&o, "not a valid weights file");

    // The bundled tensors under a config of another architecture (wider 1/4 maps).
    let bytes = matchgs_weights::AlignedVec::read_file(&data("small_random.mgw")).unwrap();
    let file = matchgs_weights::WeightsFile::parse(&bytes).unwrap();
    let mut cfg = *file.config();
    cfg.backbone_widths[2] = 40;
    let mut w = matchgs_weights::writer::Writer::new(cfg).unwrap();
    for t in file.tensors() {
        let t = t.unwrap();
        w.add(t.name, t.shape.dims(), matchgs_weights::writer::OwnedData::F32(t.f32().unwrap().to_vec())).unwrap();
    }
    let other = dir.join("other_arch.mgw");
    std::fs::write(&other, w.to_bytes()).unwrap();
    let o = run(&[a.as_os_str(), b.as_os_str(), "--weights".as_ref(), other.as_os_str()]);
    assert_clean_failure(&o, "weights for another architecture");
}

#[test]
fn zero_matches_is_reported_not_an_error() {
    let dir = tmp("zero");
    let json = dir.join("m.json");
    // Full-mode confidences are probabilities: nothing is above 1.
    let o = run(&[
        data("pair_a.png").as_os_str(),
        data("pair_b.png").as_os_str(),
        "--weights".as_ref(),
        data("small_random.mgw").as_os_str(),
        "--threshold".as_ref(),
        "1.0".as_ref(),
        "--json".as_ref(),
        json.as_os_str(),
        "--viz".as_ref(),
        dir.join("v.png").as_os_str(),
        "--dump".as_ref(),
        dir.join("dump").as_os_str(),
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out} {err}");
    assert!(out.contains(": 0 matches"), "{out}");
    assert!(err.contains("no matches"), "{err}");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(doc["num_matches"], 0);
    assert_eq!(npy::read::<f32>(&dir.join("dump/mkpts0_f.npy")).unwrap().1, vec![0, 2]);
    assert!(dir.join("v.png").exists());
}

#[test]
fn opt_mode_and_options() {
    let dir = tmp("opt");
    let json = dir.join("m.json");
    let o = run(&[
        data("pair_a.png").as_os_str(),
        data("pair_b.png").as_os_str(),
        "--weights".as_ref(),
        data("small_random.mgw").as_os_str(),
        "--mode".as_ref(),
        "opt".as_ref(),
        "--threshold".as_ref(),
        "140".as_ref(),
        "--border".as_ref(),
        "0".as_ref(),
        "--resize".as_ref(),
        "long=256".as_ref(),
        "--json".as_ref(),
        json.as_os_str(),
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out} {err}");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(doc["mode"], "opt");
    assert_eq!(doc["border"], 0);
    assert_eq!(
        (doc["image0"]["network_width"].as_u64(), doc["image0"]["network_height"].as_u64()),
        (Some(256), Some(160))
    );
    for m in doc["matches"].as_array().unwrap() {
        assert!(m["confidence"].as_f64().unwrap() > 140.0);
    }
    let o = run(&[
        data("pair_a.png").as_os_str(),
        data("pair_b.png").as_os_str(),
        "--weights".as_ref(),
        data("small_random.mgw").as_os_str(),
        "--dump-conf".as_ref(),
    ]);
    assert_clean_failure(&o, "--dump-conf needs --dump");
}

#[test]
fn decompression_bombs_are_refused_before_allocating() {
    // A 74-byte PNG whose header claims 100000 x 100000 pixels (10 GB decoded).
    let bomb = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/bomb_100000x100000.png");
    let err = matchgs::image_io::load_gray(&bomb).unwrap_err();
    assert!(err.contains("bomb_100000x100000.png") && err.contains("cannot decode image"), "{err}");
    let weights = data("small_random.mgw");
    let o = run(&[bomb.as_os_str(), data("pair_b.png").as_os_str(), "--weights".as_ref(), weights.as_os_str()]);
    assert_clean_failure(&o, "bomb_100000x100000.png");
}

#[test]
fn a_closed_stdout_ends_quietly() {
    // `matchgs match ... | head -0`: the reader is gone before the summary line is written.
    let mut child = bin()
        .arg("match")
        .args([data("pair_a.png"), data("pair_b.png")])
        .arg("--weights")
        .arg(data("small_random.mgw"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run matchgs");
    drop(child.stdout.take());
    let out = child.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "panic on a closed pipe: {err}");
    assert_eq!(out.status.code(), Some(0), "stderr {err}");
}

#[test]
fn warm_up_matches_leave_the_result_unchanged() {
    // `--warmup` reruns the match on the same (now dirty) workspace: every byte of the result must
    // be the same as from a fresh one, for f32 and int8 weights.
    let dir = tmp("warmup");
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    for weights in [data("small_random.mgw"), models.join("matchgs_default_int8.mgw")] {
        let matches = |warmup: &str| {
            let json = dir.join(format!("w{warmup}.json"));
            let o = run(&[
                data("pair_a.png").as_os_str(),
                data("pair_b.png").as_os_str(),
                "--weights".as_ref(),
                weights.as_os_str(),
                "--threads".as_ref(),
                "2".as_ref(),
                "--warmup".as_ref(),
                warmup.as_ref(),
                "--json".as_ref(),
                json.as_os_str(),
            ]);
            assert!(o.status.success(), "{:?}", text(&o));
            let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
            doc["matches"].clone()
        };
        let cold = matches("0");
        assert!(cold.as_array().is_some_and(|m| !m.is_empty()), "{}: no matches", weights.display());
        assert_eq!(matches("2"), cold, "{}", weights.display());
    }
}
