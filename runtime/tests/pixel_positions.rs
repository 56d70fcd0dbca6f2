//! Coordinates a user can take at face value: the default model on a photograph and a synthetic
//! similarity warp of it (scale and rotation, not a translation, under which a frame offset
//! would cancel), through the Rust API, the C ABI and `matchgs match --json`, with no user-side
//! offset. The ground truth is the warp itself, in the OpenCV convention (pixel centres at
//! integer coordinates): a match is right when `H p0 = p1`.
//!
//! Bars: the median error under 0.15 px with the default photometric refinement (0.06 px when
//! written; the network's own positions, `--refine none`, are a median 0.36 px off), and no
//! bias: the mean error vector of the matches within 3 px (outliers would swamp a mean) under
//! 0.15 px in x and in y. Dropping the model's
//! output offset (3.5 px) biases every match by `3.5 (I - A) (1, 1)` for the warp's linear part
//! `A`, about 0.8 px here.

use std::path::{Path, PathBuf};
use std::process::Command;

use matchgs::capi::*;
use matchgs_core::{GrayImage, Match, MatchMode, MatchOptions, Model};
use matchgs_weights::{AlignedVec, WeightsFile};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The Middlebury Motorcycle left view (370x250), grayscale, as f32.
fn photo() -> (Vec<f32>, usize, usize) {
    let img = image::open(repo().join("examples/data/pair_a.png")).expect("pair_a.png").to_luma8();
    let (w, h) = img.dimensions();
    (img.into_raw().into_iter().map(f32::from).collect(), w as usize, h as usize)
}

/// Bilinear sample at `(x, y)`, pixel centres at integers, clamped to the border.
fn sample(src: &[f32], w: usize, h: usize, x: f64, y: f64) -> f32 {
    let x = x.clamp(0.0, (w - 1) as f64);
    let y = y.clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let at = |xx: usize, yy: usize| src[yy * w + xx];
    let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
    let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// The test pair: image 0 is a `w x h` crop of the photo (top-left at `origin`); image 1 is
/// image 0 under `H` (image 0 -> image 1): scale 1.12 and rotation 6 degrees about the centre.
struct Pair {
    w: usize,
    h: usize,
    img0: Vec<u8>,
    img1: Vec<u8>,
    /// Row-major 2x3 affine part of H (the last row is 0 0 1).
    warp: [f64; 6],
}

fn pair(w: usize, h: usize) -> Pair {
    let (src, sw, sh) = photo();
    let origin = ((sw - w) as f64 / 2.0, (sh - h) as f64 / 2.0);
    let (scale, angle) = (1.12f64, 6f64.to_radians());
    let (c, s) = (scale * angle.cos(), scale * angle.sin());
    let (cx, cy) = ((w - 1) as f64 / 2.0, (h - 1) as f64 / 2.0);
    // p1 = A (p0 - centre) + centre
    let hm = [c, -s, cx - c * cx + s * cy, s, c, cy - s * cx - c * cy];
    let det = c * c + s * s;
    let inv = |u: f64, v: f64| {
        let (du, dv) = (u - hm[2], v - hm[5]);
        ((c * du + s * dv) / det, (-s * du + c * dv) / det)
    };
    let to_u8 = |v: f32| v.round().clamp(0.0, 255.0) as u8;
    let img0 =
        (0..w * h).map(|k| to_u8(sample(&src, sw, sh, (k % w) as f64 + origin.0, (k / w) as f64 + origin.1))).collect();
    let img1 = (0..w * h)
        .map(|k| {
            let (x, y) = inv((k % w) as f64, (k / w) as f64);
            to_u8(sample(&src, sw, sh, x + origin.0, y + origin.1))
        })
        .collect();
    Pair { w, h, img0, img1, warp: hm }
}

/// (matches, median error, mean error vector over the matches within 3 px) against `h`.
fn errors(h: &[f64; 6], points: &[[f32; 4]]) -> (usize, f64, [f64; 2]) {
    let mut norms = Vec::new();
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for p in points {
        let (x0, y0) = (p[0] as f64, p[1] as f64);
        let (ex, ey) = (p[2] as f64 - (h[0] * x0 + h[1] * y0 + h[2]), p[3] as f64 - (h[3] * x0 + h[4] * y0 + h[5]));
        let e = ex.hypot(ey);
        norms.push(e);
        if e < 3.0 {
            (sx, sy, n) = (sx + ex, sy + ey, n + 1);
        }
    }
    norms.sort_by(f64::total_cmp);
    let median = norms.get(norms.len() / 2).copied().unwrap_or(f64::INFINITY);
    (points.len(), median, [sx / n.max(1) as f64, sy / n.max(1) as f64])
}

fn assert_pixel_positions(what: &str, h: &[f64; 6], points: &[[f32; 4]]) {
    let (n, median, bias) = errors(h, points);
    println!(
        "{what}: {n} matches, median error {median:.3} px, mean error of the inliers ({:.3}, {:.3}) px",
        bias[0], bias[1]
    );
    assert!(n >= 100, "{what}: only {n} matches");
    assert!(median < 0.15, "{what}: median error {median:.3} px (bar: 0.15, with the default refinement)");
    assert!(
        bias[0].abs() < 0.15 && bias[1].abs() < 0.15,
        "{what}: biased by ({:.3}, {:.3}) px (bar: 0.15)",
        bias[0],
        bias[1]
    );
}

fn default_model() -> AlignedVec {
    AlignedVec::read_file(&repo().join("models/matchgs_default.mgw")).expect("models/matchgs_default.mgw")
}

fn points(m: &[Match]) -> Vec<[f32; 4]> {
    m.iter().map(|m| [m.x0, m.y0, m.x1, m.y1]).collect()
}

#[test]
fn rust_api_returns_pixel_positions() {
    let p = pair(320, 224);
    let bytes = default_model();
    let file = WeightsFile::parse(&bytes).expect("parse");
    let model = Model::from_weights(&file).expect("model");
    let (g0, g1) = (GrayImage::new(&p.img0, p.w, p.h), GrayImage::new(&p.img1, p.w, p.h));
    let opts = MatchOptions::from_config(model.config(), MatchMode::Full);
    let mut ws = vec![0u8; matchgs_core::workspace_len_pair(model.config(), (p.h, p.w), (p.h, p.w)).expect("ws")];
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 4096];
    let st = model.match_pair(&g0, &g1, &opts, &mut ws, &mut out).expect("match");
    assert_pixel_positions("Rust API", &p.warp, &points(&out[..st.written]));
}

#[test]
fn c_abi_returns_pixel_positions() {
    let p = pair(320, 224);
    let bytes = default_model();
    let mut model = MatchgsModel::default();
    assert_eq!(unsafe { matchgs_open(bytes.as_ptr(), bytes.len(), 1, &mut model) }, MatchgsStatus::Ok);
    let img = |px: &[u8]| MatchgsImage { data: px.as_ptr(), width: p.w as u32, height: p.h as u32, stride: p.w as u32 };
    let (a, b) = (img(&p.img0), img(&p.img1));
    let mut len = 0;
    let (w, h) = (p.w as u32, p.h as u32);
    assert_eq!(unsafe { matchgs_workspace_size(&model, w, h, w, h, &mut len) }, MatchgsStatus::Ok);
    let mut ws = vec![0u8; len];
    let mut out = vec![MatchgsMatch::default(); 4096];
    let mut total = 0;
    let status = unsafe {
        matchgs_match(
            &model,
            &a,
            &b,
            std::ptr::null(),
            ws.as_mut_ptr(),
            ws.len(),
            out.as_mut_ptr(),
            out.len(),
            &mut total,
        )
    };
    assert_eq!(status, MatchgsStatus::Ok);
    let pts: Vec<[f32; 4]> = out[..total.min(out.len())].iter().map(|m| [m.x0, m.y0, m.x1, m.y1]).collect();
    assert_pixel_positions("C ABI", &p.warp, &pts);
}

/// Through the CLI, on images it resizes (360x240 -> 320x224, by 1.125 and 1.07): the JSON's
/// positions are those of the original images, the resize undone with half-pixel centres.
#[test]
fn cli_json_returns_pixel_positions_of_the_original_images() {
    let p = pair(360, 240);
    let dir = std::env::temp_dir().join(format!("matchgs_pixel_positions_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let save = |name: &str, px: &[u8]| {
        let path = dir.join(name);
        image::GrayImage::from_raw(p.w as u32, p.h as u32, px.to_vec()).unwrap().save(&path).unwrap();
        path
    };
    let (a, b, json) = (save("a.png", &p.img0), save("b.png", &p.img1), dir.join("m.json"));
    let out = Command::new(env!("CARGO_BIN_EXE_matchgs"))
        .arg("match")
        .args([&a, &b])
        .arg("--weights")
        .arg(repo().join("models/matchgs_default.mgw"))
        .args(["--resize", "320x224", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(doc["image0"]["network_width"], 320);
    assert_eq!(doc["image0"]["network_height"], 224);
    let f = |m: &serde_json::Value, k: &str| m[k].as_f64().unwrap() as f32;
    let pts: Vec<[f32; 4]> =
        doc["matches"].as_array().unwrap().iter().map(|m| [f(m, "x0"), f(m, "y0"), f(m, "x1"), f(m, "y1")]).collect();
    assert_pixel_positions("CLI --json", &p.warp, &pts);
    std::fs::remove_dir_all(&dir).ok();
}

/// A file written before `output.offset` existed is read with offset 0 and a warning naming the fix.
#[test]
fn files_without_an_output_frame_get_a_warning() {
    let bytes = default_model();
    let file = WeightsFile::parse(&bytes).expect("parse");
    let mut config = *file.config();
    config.output_offset = None;
    let old = matchgs_weights::writer::with_config(&file, config).expect("rewrite");
    let reparsed = AlignedVec::from_bytes(&old);
    assert_eq!(WeightsFile::parse(&reparsed).unwrap().config().output_offset, None);
    let dir = std::env::temp_dir().join(format!("matchgs_old_frame_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("old.mgw");
    std::fs::write(&path, &old).unwrap();
    let img = repo().join("examples/data/pair_a.png");
    let out = Command::new(env!("CARGO_BIN_EXE_matchgs"))
        .arg("match")
        .args([&img, &img])
        .arg("--weights")
        .arg(&path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("does not record its output frame") && err.contains("--output-offset 3.5"), "{err}");
    // re-stamping records it, and changes nothing else
    let fixed = dir.join("fixed.mgw");
    let st = Command::new(env!("CARGO_BIN_EXE_matchgs"))
        .args(["convert".as_ref(), path.as_os_str(), fixed.as_os_str(), "--output-offset".as_ref(), "3.5".as_ref()])
        .status()
        .unwrap();
    assert!(st.success());
    assert_eq!(std::fs::read(&fixed).unwrap(), std::fs::read(repo().join("models/matchgs_default.mgw")).unwrap());
    std::fs::remove_dir_all(&dir).ok();
}
