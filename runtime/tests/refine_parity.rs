//! The photometric refinement (`matchgs_core::refine`) against its numpy twin
//! (`python/matchgs_train/refine.py`, float64), on the fixtures of
//! `python -m matchgs_train.tools.make_refine_fixtures`: the default model's matches on the
//! Motorcycle fixture pair, refined at two radii, and from image-1 points shaken by 1.5 px.

use std::path::{Path, PathBuf};

use matchgs_core::refine::{refine_matches, Refinement};
use matchgs_core::{GrayImage, Match, Sequential};
use matchgs_splat::npy;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn load_gray(path: &Path) -> (Vec<u8>, usize, usize) {
    let img = image::open(path).expect("image").to_luma8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w as usize, h as usize)
}

#[test]
fn matches_the_numpy_twin() {
    let dir = repo().join("fixtures/refine");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).expect("meta")).expect("json");
    let pair = repo().join(meta["pair"].as_str().expect("pair"));
    let (p0, w0, h0) = load_gray(&pair.join("image0.png"));
    let (p1, w1, h1) = load_gray(&pair.join("image1.png"));
    let (g0, g1) = (GrayImage::new(&p0, w0, h0), GrayImage::new(&p1, w1, h1));
    let (k0, _) = npy::read::<f32>(&dir.join("k0.npy")).expect("k0");
    for (name, case) in meta["cases"].as_object().expect("cases") {
        let radius = case["radius"].as_u64().expect("radius") as u8;
        let (start, _) = npy::read::<f32>(&dir.join(format!("{name}_start.npy"))).expect("start");
        let (want, _) = npy::read::<f32>(&dir.join(format!("{name}_refined.npy"))).expect("refined");
        let (moved, _) = npy::read::<u8>(&dir.join(format!("{name}_moved.npy"))).expect("moved");
        let mut ms: Vec<Match> = k0
            .chunks_exact(2)
            .zip(start.chunks_exact(2))
            .map(|(a, b)| Match { x0: a[0], y0: a[1], x1: b[0], y1: b[1], confidence: 1.0, i: 0, j: 0 })
            .collect();
        let how = Refinement { radius, iterations: meta["iterations"].as_u64().unwrap() as u8, max_shift: 2.0 };
        let n = refine_matches(&Sequential, &g0, &g1, &mut ms, &how).expect("refine");
        let twin_moved = moved.iter().filter(|&&m| m != 0).count();
        // f32 against float64: an acceptance test that the twin passes by a hair may flip.
        let mut same_decision = 0;
        let mut errs = Vec::new();
        for (k, m) in ms.iter().enumerate() {
            let rust_moved = (m.x1, m.y1) != (start[2 * k], start[2 * k + 1]);
            same_decision += usize::from(rust_moved == (moved[k] != 0));
            if rust_moved && moved[k] != 0 {
                errs.push((m.x1 - want[2 * k]).abs().max((m.y1 - want[2 * k + 1]).abs()));
            }
        }
        errs.sort_by(f32::total_cmp);
        let total = ms.len();
        assert!(total > 500 && twin_moved * 2 > total, "{name}: {twin_moved} of {total} moved in the twin");
        assert!(same_decision * 1000 >= total * 995, "{name}: {same_decision} of {total} same decisions");
        assert!(n.abs_diff(twin_moved) * 200 <= total, "{name}: {n} moved, the twin {twin_moved}");
        let p99 = errs[errs.len() * 99 / 100];
        assert!(p99 < 1e-3, "{name}: 99th percentile difference {p99} px (median {})", errs[errs.len() / 2]);
        eprintln!(
            "{name}: {n} of {total} moved (twin {twin_moved}), same decision {same_decision}, \
                   median diff {:.1e} px, 99th {p99:.1e}, max {:.1e}",
            errs[errs.len() / 2],
            errs[errs.len() - 1]
        );
    }
}
