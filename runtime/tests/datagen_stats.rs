//! `matchgs datagen stats`: plots and `stats.json` of two tiny datasets (one with a hand-written
//! `sources.json`), its numbers checked against values computed here from the dataset files, and
//! its refusals of bad inputs.

use std::path::{Path, PathBuf};

use clap::Parser;
use matchgs::cli::datagen::{self, DatagenCommand};
use matchgs_splat::npy;
use serde_json::Value;

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: DatagenCommand,
}

fn cli(args: &[&str]) -> Result<(), String> {
    let mut v = vec!["datagen"];
    v.extend_from_slice(args);
    let c = Cli::try_parse_from(v).map_err(|e| e.to_string())?;
    datagen::check(&c.cmd).map_err(|e| e.0)?;
    datagen::run(c.cmd).map_err(|e| e.0)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("matchgs_stats_{}_{name}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn run(scene_dir: &Path, out: &Path, seed: &str) {
    cli(&[
        "run",
        "--quiet",
        "--threads",
        "2",
        "--scene",
        s(&scene_dir.join("scene.ply")),
        "--cameras",
        s(&scene_dir.join("cameras.json")),
        "--out",
        s(out),
        "--seed",
        seed,
        "--pairs-per-view",
        "3",
    ])
    .unwrap();
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

type M3 = [[f64; 3]; 3];

fn rot(poses: &[f64], i: usize) -> M3 {
    let p = &poses[i * 16..];
    [[p[0], p[1], p[2]], [p[4], p[5], p[6]], [p[8], p[9], p[10]]]
}

/// The angle of R_j R_iᵀ, written out.
fn angle(a: &M3, b: &M3) -> f64 {
    let mut tr = 0.0;
    for k in 0..3 {
        for m in 0..3 {
            tr += b[k][m] * a[k][m];
        }
    }
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

/// The median log2 footprint ratio of pair (i, j) at `stride`, by back-projection written here.
fn scale_ratio(ds: &Path, i: usize, j: usize, stride: usize, eps: f64) -> Option<f64> {
    let (k, _) = npy::read::<f64>(&ds.join("intrinsics.npy")).unwrap();
    let (poses, _) = npy::read::<f64>(&ds.join("poses.npy")).unwrap();
    let (di, sh) = npy::read::<f32>(&ds.join(format!("depths/{i:06}.npy"))).unwrap();
    let (dj, shj) = npy::read::<f32>(&ds.join(format!("depths/{j:06}.npy"))).unwrap();
    let (h, w, hj, wj) = (sh[0], sh[1], shj[0], shj[1]);
    let (ki, kj) = (&k[i * 9..i * 9 + 9], &k[j * 9..j * 9 + 9]);
    let (pi, pj) = (&poses[i * 16..i * 16 + 16], &poses[j * 16..j * 16 + 16]);
    let mut r = Vec::new();
    for y in (0..h).step_by(stride) {
        for x in (0..w).step_by(stride) {
            let z = di[y * w + x] as f64;
            if z <= 0.0 || z.is_nan() {
                continue;
            }
            let c = [(x as f64 - ki[2]) / ki[0] * z, (y as f64 - ki[5]) / ki[4] * z, z];
            // World point: R_iᵀ (c − t_i).
            let d = [c[0] - pi[3], c[1] - pi[7], c[2] - pi[11]];
            let wp: Vec<f64> = (0..3).map(|m| pi[m] * d[0] + pi[4 + m] * d[1] + pi[8 + m] * d[2]).collect();
            let cj: Vec<f64> = (0..3)
                .map(|m| pj[4 * m] * wp[0] + pj[4 * m + 1] * wp[1] + pj[4 * m + 2] * wp[2] + pj[4 * m + 3])
                .collect();
            if cj[2] <= 0.0 {
                continue;
            }
            let (u, v) = ((kj[0] * cj[0] / cj[2] + kj[2]).round(), (kj[4] * cj[1] / cj[2] + kj[5]).round());
            if !(u >= 0.0 && v >= 0.0 && (u as usize) < wj && (v as usize) < hj) {
                continue;
            }
            let t = dj[v as usize * wj + u as usize] as f64;
            if t > 0.0 && (t - cj[2]).abs() < eps * t {
                let (fi, fj) = ((ki[0] * ki[4]).sqrt(), (kj[0] * kj[4]).sqrt());
                r.push(((z / fi) / (cj[2] / fj)).log2());
            }
        }
    }
    r.sort_by(f64::total_cmp);
    r.get(r.len() / 2).copied()
}

#[test]
fn stats_plots_numbers_and_refusals() {
    let root = tmp("main");
    let synth = root.join("scenes/plain");
    cli(&[
        "synth",
        "--out",
        s(&synth),
        "--gaussians",
        "8000",
        "--views",
        "5",
        "--width",
        "64",
        "--height",
        "48",
        "--sh-degree",
        "0",
    ])
    .unwrap();
    // A "composed" scene: the same files with a sources.json beside them.
    let composed = root.join("scenes/composed");
    std::fs::create_dir_all(&composed).unwrap();
    for f in ["scene.ply", "cameras.json"] {
        std::fs::copy(synth.join(f), composed.join(f)).unwrap();
    }
    let sources = r#"{"kind": "indoor", "seed": 7, "gaussians": 8000, "sources": [
        {"file": "chair.glb", "kind": "furniture", "category": "chair", "package": "pkg-a", "version": "1", "licence": "CC0", "gaussians": 3000},
        {"file": "wood.png", "kind": "texture", "category": "wood", "package": "pkg-b", "version": "2", "licence": "CC0", "gaussians": 4000},
        {"file": "noise", "kind": "procedural", "category": "noise", "package": "pkg-a", "version": "1", "licence": "MIT", "gaussians": 1000}]}"#;
    std::fs::write(composed.join("sources.json"), sources).unwrap();
    let data = root.join("data");
    let (d1, d2) = (data.join("indoor/one"), data.join("two"));
    run(&synth, &d1, "1");
    run(&composed, &d2, "2");

    // A root folder: both datasets found below it.
    let out = root.join("stats");
    cli(&["stats", "--out", s(&out), "--pairs", "4", s(&data)]).unwrap();
    let mut pngs = vec!["overlap", "rotation", "scale", "depth", "sources", "contact_sheet"]
        .into_iter()
        .map(|f| format!("{f}.png"))
        .collect::<Vec<_>>();
    for d in ["indoor_one", "two"] {
        for f in ["overlap", "rotation", "scale", "depth"] {
            pngs.push(format!("per_dataset/{d}/{f}.png"));
        }
    }
    for f in &pngs {
        let img = image::open(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(img.width() >= 320 && img.height() >= 40, "{f}");
    }
    let st = json(&out.join("stats.json"));
    let sets = st["datasets"].as_array().unwrap();
    assert_eq!(sets.iter().map(|d| d["name"].as_str().unwrap()).collect::<Vec<_>>(), ["indoor/one", "two"]);
    let mut total_pairs = 0;
    for (d, dir) in sets.iter().zip([&d1, &d2]) {
        let (pairs, ps) = npy::read::<i64>(&dir.join("pairs.npy")).unwrap();
        let (ov, _) = npy::read::<f32>(&dir.join("overlaps.npy")).unwrap();
        let (poses, _) = npy::read::<f64>(&dir.join("poses.npy")).unwrap();
        let p = ps[0];
        assert!(p > 0, "the tiny dataset has pairs");
        total_pairs += p as u64;
        let h = &d["histograms"];
        let sum = |k: &str| h[k]["counts"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).sum::<u64>();
        assert_eq!(sum("overlap"), p as u64, "overlap histogram counts sum to the pair count");
        assert_eq!(sum("rotation_deg"), p as u64);
        assert_eq!(sum("depth"), d["depth_samples"].as_u64().unwrap());
        // Each overlap in its bin.
        let counts: Vec<u64> = h["overlap"]["counts"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).collect();
        let mut mine = vec![0u64; 20];
        for &o in &ov {
            mine[((o as f64 * 20.0).floor() as usize).min(19)] += 1;
        }
        assert_eq!(counts, mine);
        // The rotation of every pair from the poses.
        let rots = d["rotation_deg"].as_array().unwrap();
        for (k, q) in pairs.chunks(2).enumerate() {
            let a = angle(&rot(&poses, q[0] as usize), &rot(&poses, q[1] as usize));
            assert!((rots[k].as_f64().unwrap() - a).abs() < 1e-9, "pair {k}: {} vs {a}", rots[k]);
        }
        // The scale ratio of every pair, by back-projection written in this test.
        let mut compared = 0;
        for (k, q) in pairs.chunks(2).enumerate() {
            let mine = scale_ratio(dir, q[0] as usize, q[1] as usize, 8, 0.05);
            let theirs = d["scale_log2"][k].as_f64();
            assert_eq!(mine.is_some(), theirs.is_some(), "pair {k}");
            if let (Some(a), Some(b)) = (mine, theirs) {
                assert!((a - b).abs() < 1e-9, "pair {k}: scale ratio {a} vs {b}");
                compared += 1;
            }
        }
        assert!(compared > 0);
    }
    let tsum = st["total"]["overlap"]["counts"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).sum::<u64>();
    assert_eq!(tsum, total_pairs, "the total histogram sums the datasets");
    // Texture-source mix: unknown for the synth scene, from sources.json for the composed one.
    let g1 = json(&d1.join("report.json"))["gaussians"].as_u64().unwrap();
    assert_eq!(sets[0]["sources"]["by_kind"], serde_json::json!({ "unknown": g1 }));
    assert_eq!(
        sets[1]["sources"]["by_kind"],
        serde_json::json!({"furniture": 3000, "texture": 4000, "procedural": 1000})
    );
    assert_eq!(sets[1]["sources"]["by_package"], serde_json::json!({"pkg-a": 4000, "pkg-b": 4000}));
    assert_eq!(st["total_sources"]["by_kind"]["unknown"].as_u64().unwrap(), g1);
    let rows = st["contact_sheet"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    assert!(rows.iter().any(|r| r["dataset"] == "two") && rows.iter().any(|r| r["dataset"] == "indoor/one"));

    // One dataset given directly: no per-dataset folder.
    let out1 = root.join("stats1");
    cli(&["stats", "--out", s(&out1), s(&d2)]).unwrap();
    assert!(out1.join("overlap.png").exists() && !out1.join("per_dataset").exists());

    // Bad inputs.
    let missing = root.join("nope");
    let e = cli(&["stats", "--out", s(&out), s(&missing)]).unwrap_err();
    assert!(e.contains("nope") && e.contains("no such folder"), "{e}");
    let e = cli(&["stats", "--out", s(&out), s(&root.join("scenes"))]).unwrap_err();
    assert!(e.contains("not a dataset") && e.contains("scenes"), "{e}");
    let e = cli(&["stats", "--out", s(&out), s(&synth.join("scene.ply"))]).unwrap_err();
    assert!(e.contains("not a folder"), "{e}");
    std::fs::remove_file(d1.join("manifest.json")).unwrap();
    let e = cli(&["stats", "--out", s(&out), s(&d1)]).unwrap_err();
    assert!(e.contains("not finished") && e.contains("one"), "{e}");
    std::fs::write(composed.join("sources.json"), b"{\"sources\": 3}").unwrap();
    let e = cli(&["stats", "--out", s(&out), s(&d2)]).unwrap_err();
    assert!(e.contains("sources.json"), "{e}");
    let e = cli(&["stats", "--out", s(&out), "--pairs", "0", s(&d2)]).unwrap_err();
    assert!(e.contains("--pairs 0"), "{e}");
    std::fs::remove_dir_all(&root).ok();
}
