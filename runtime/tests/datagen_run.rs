//! `matchgs datagen`: the dataset layout, resumability, atomic writes, sharding, and `eval` on a
//! procedural scene.

mod common;

use std::path::{Path, PathBuf};

use clap::Parser;
use matchgs::cli::datagen::{self, DatagenCommand};
use matchgs_splat::dataset::{self, DatasetConfig, RunOptions};
use matchgs_splat::npy;

use common::{assert_same_files, dataset_files};

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: DatagenCommand,
}

fn cli(args: &[&str]) -> Result<(), String> {
    let mut v = vec!["datagen"];
    v.extend_from_slice(args);
    let c = Cli::try_parse_from(v).map_err(|e| e.to_string())?;
    datagen::run(c.cmd).map_err(|e| e.0)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("matchgs_datagen_{}_{name}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn synth(dir: &Path) -> PathBuf {
    let out = dir.join("synth");
    cli(&[
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--gaussians",
        "60000",
        "--views",
        "6",
        "--width",
        "128",
        "--height",
        "96",
        "--sh-degree",
        "1",
    ])
    .unwrap();
    out
}

fn config(s: &Path) -> DatasetConfig {
    let mut c = DatasetConfig::new(s.join("scene.ply"), s.join("cameras.json"));
    c.all_depths = true;
    c.extras = true;
    c.geometry = Some(s.join("geometry.json"));
    c.seed = 3;
    c.pairs.per_view = 3;
    c
}

#[test]
fn dataset_layout_resume_shards_and_eval() {
    let root = tmp("main");
    let s = synth(&root);
    let cfg = config(&s);
    let a = root.join("a");
    let ro = RunOptions { threads: 2, ..Default::default() };
    let sum = dataset::run(&cfg, &a, &ro).unwrap();
    let n = sum.views_total;
    assert_eq!(sum.views_rendered, n);
    assert!(n > 6, "novel views were added: {n}");
    assert!(sum.pairs.unwrap() > 0);

    // Layout.
    let (k, ks) = npy::read::<f64>(&a.join("intrinsics.npy")).unwrap();
    assert_eq!(ks, vec![n, 3, 3]);
    assert_eq!((k[2], k[5], k[8]), (63.5, 47.5, 1.0), "principal point in pixel-index convention");
    let (poses, ps) = npy::read::<f64>(&a.join("poses.npy")).unwrap();
    assert_eq!(ps, vec![n, 4, 4]);
    assert_eq!(&poses[12..16], &[0.0, 0.0, 0.0, 1.0]);
    let (_, cs) = npy::read::<f64>(&a.join("check_stats.npy")).unwrap();
    assert_eq!(cs, vec![n, 4]);
    let (pairs, pshape) = npy::read::<i64>(&a.join("pairs.npy")).unwrap();
    let p = pshape[0];
    assert_eq!(pshape, vec![p, 2]);
    assert!(pairs.chunks(2).all(|q| q[0] < q[1] && (q[1] as usize) < n));
    let (ov, os) = npy::read::<f32>(&a.join("overlaps.npy")).unwrap();
    assert_eq!(os, vec![p]);
    assert!(ov.iter().all(|&o| (0.1..=0.9).contains(&o)));
    let img = image::open(a.join("images/000000.png")).unwrap();
    assert_eq!((img.width(), img.height()), (128, 96));
    let (d, ds) = npy::read::<f32>(&a.join("depths/000000.npy")).unwrap();
    assert_eq!(ds, vec![96, 128]);
    let (alpha, _) = npy::read::<f32>(&a.join("alpha/000000.npy")).unwrap();
    assert!(d.iter().zip(&alpha).all(|(&z, &al)| z == 0.0 || (z > 0.0 && al >= 0.9)), "depth exactly 0 where invalid");
    assert!(d.iter().filter(|&&z| z > 0.0).count() > d.len() / 2);
    assert_eq!(npy::read::<f32>(&a.join("depths_plane/000000.npy")).unwrap().0, d, "depths/ holds plane depth");
    let (_, ns) = npy::read::<f32>(&a.join("normals/000000.npy")).unwrap();
    assert_eq!(ns, vec![96, 128, 3]);
    let (feat, fs) = npy::read::<f32>(&a.join("gaussians.npy")).unwrap();
    let g = fs[0];
    assert_eq!(fs, vec![g, 59]);
    assert!(feat.chunks(59).all(|r| r[3] > 0.0 && r[3] < 1.0));
    let (_, vs) = npy::read::<i32>(&a.join("gaussian_voxels.npy")).unwrap();
    assert_eq!(vs, vec![g, 4, 3]);
    let (ids, _) = npy::read::<i32>(&a.join("pair_gaussians/000000.npy")).unwrap();
    assert!(!ids.is_empty() && ids.windows(2).all(|w| w[0] < w[1]) && (*ids.last().unwrap() as usize) < g);
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(a.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["pairs"].as_u64().unwrap() as usize, p);
    assert!(report["table_i"]["matches"].as_u64().unwrap() > 0);
    let sheet = image::open(a.join("contact_sheet.png")).unwrap();
    assert!(sheet.width() >= 960);
    let original = dataset_files(&a);

    // Re-running renders nothing and changes nothing.
    let again = dataset::run(&cfg, &a, &ro).unwrap();
    assert_eq!((again.views_rendered, again.views_skipped), (0, n));
    assert_same_files(&dataset_files(&a), &original, "a re-run");

    // An interrupted run: view 3 lost its marker and has a truncated depth, a stray temporary file.
    std::fs::remove_file(a.join("meta/000003.json")).unwrap();
    std::fs::write(a.join("depths/000003.npy"), b"\x93NUMPY").unwrap();
    std::fs::write(a.join("images/000004.png.tmp"), b"partial").unwrap();
    let resumed = dataset::run(&cfg, &a, &ro).unwrap();
    assert_eq!(resumed.views_rendered, 1);
    assert!(!a.join("images/000004.png.tmp").exists(), "the stray temporary file is removed");
    assert_same_files(&dataset_files(&a), &original, "the resumed dataset is identical");

    // A different configuration into the same folder is refused.
    let mut other = cfg.clone();
    other.seed = 4;
    assert!(dataset::run(&other, &a, &ro).unwrap_err().0.contains("different configuration"));

    // Two shards (with different thread counts) and a final pass give the same dataset.
    let b = root.join("b");
    for (i, threads) in [(1usize, 1usize), (0, 3)] {
        let r = dataset::run(&cfg, &b, &RunOptions { shard: Some((i, 2)), threads, ..Default::default() }).unwrap();
        assert!(r.pairs.is_none() && r.views_rendered > 0 && r.views_rendered < n);
    }
    let fin = dataset::run(&cfg, &b, &ro).unwrap();
    assert_eq!(fin.views_rendered, 0);
    assert_same_files(&dataset_files(&b), &original, "sharded == single run, byte for byte");

    // eval: Table I and the comparison with exact geometry.
    let rep =
        dataset::evaluate(&a, Some(&dataset::read_geometry(&s.join("geometry.json")).unwrap()), 16, 1, 2.5).unwrap();
    assert_eq!(rep.rows.len(), 3);
    let row = |name: &str| rep.rows.iter().find(|r| r.depth == name).unwrap().clone();
    let (al, pl) = (row("alpha"), row("plane"));
    let (ax, px) = (al.analytic.unwrap(), pl.analytic.unwrap());
    eprintln!("alpha {:?}\nplane {:?}", al.table_i, pl.table_i);
    eprintln!("alpha {ax:?}\nplane {px:?}");
    assert!(px.depth_rel_median <= 0.005);
    assert!(px.planar_matches > 5000 && px.planar_within_0_1px >= 0.99, "{px:?}");
    assert!(px.match_px_median < ax.match_px_median && px.depth_rel_median < ax.depth_rel_median);
    assert!(pl.table_i.epipolar < 1e-12 && al.table_i.epipolar < 1e-12);
    assert!(pl.table_i.relative < al.table_i.relative);
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn cli_render_and_eval_commands() {
    let root = tmp("cli");
    let s = synth(&root);
    let out = root.join("one");
    let scene = s.join("scene.ply");
    let cams = s.join("cameras.json");
    for depth in ["alpha", "dominant", "plane"] {
        cli(&[
            "render",
            "--scene",
            scene.to_str().unwrap(),
            "--cameras",
            cams.to_str().unwrap(),
            "--view",
            "2",
            "--out",
            out.to_str().unwrap(),
            "--depth",
            depth,
            "--threads",
            "2",
        ])
        .unwrap();
        let (d, shape) = npy::read::<f32>(&out.join("depth.npy")).unwrap();
        assert_eq!(shape, vec![96, 128]);
        assert!(d.iter().any(|&z| z > 0.0));
    }
    assert_eq!(npy::read::<f32>(&out.join("normal.npy")).unwrap().1, vec![96, 128, 3]);
    assert_eq!(npy::read::<f32>(&out.join("alpha.npy")).unwrap().1, vec![96, 128]);
    assert!(out.join("color.png").exists());
    let e = cli(&[
        "render",
        "--scene",
        scene.to_str().unwrap(),
        "--cameras",
        cams.to_str().unwrap(),
        "--view",
        "99",
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap_err();
    assert!(e.contains("out of range"), "{e}");
    let e = cli(&[
        "render",
        "--scene",
        "/nonexistent.ply",
        "--cameras",
        cams.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap_err();
    assert!(e.contains("/nonexistent.ply"), "{e}");
    // run through the CLI with a shard, then the rest, then eval.
    let ds = root.join("ds");
    let common = [
        "run",
        "--scene",
        scene.to_str().unwrap(),
        "--cameras",
        cams.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
        "--quiet",
        "--novel-per-view",
        "0",
    ];
    let mut a = common.to_vec();
    a.extend(["--shard", "1/2"]);
    cli(&a).unwrap();
    assert!(!ds.join("pairs.npy").exists());
    cli(&common).unwrap();
    assert!(ds.join("pairs.npy").exists());
    let mut bad = common.to_vec();
    bad.extend(["--shard", "2/2"]);
    assert!(cli(&bad).unwrap_err().contains("shard"));
    cli(&[
        "eval",
        "--dataset",
        ds.to_str().unwrap(),
        "--geometry",
        s.join("geometry.json").to_str().unwrap(),
        "--pairs",
        "4",
    ])
    .unwrap();
    assert!(ds.join("eval.json").exists());
    std::fs::remove_dir_all(&root).ok();
}

/// `--appearance`: only the images change (depth, visibility, pairs, features are the unlit run's),
/// every view records its draws, and the dataset is byte-identical across thread counts, shards
/// and a resume, as without it. Off, the images are exactly the unlit renders and `config.json`
/// has no `appearance` key.
#[test]
fn appearance_changes_only_the_images_deterministically() {
    use matchgs_splat::appearance::AppearanceConfig;
    use matchgs_splat::image_io::Rgb8;
    use matchgs_splat::render::Renderer;

    let root = tmp("relit");
    let s = root.join("synth");
    cli(&[
        "synth",
        "--out",
        s.to_str().unwrap(),
        "--gaussians",
        "20000",
        "--views",
        "4",
        "--width",
        "96",
        "--height",
        "72",
        "--sh-degree",
        "1",
    ])
    .unwrap();
    let mut off = config(&s);
    off.all_depths = false;
    let on = DatasetConfig {
        appearance: AppearanceConfig { shadow_map_size: 256, ..AppearanceConfig::on() },
        ..off.clone()
    };
    let (a, b, c) = (root.join("off"), root.join("on"), root.join("on_shards"));
    dataset::run(&off, &a, &RunOptions { threads: 2, ..Default::default() }).unwrap();
    let n = dataset::run(&on, &b, &RunOptions { threads: 1, ..Default::default() }).unwrap().views_total;

    // Off: config.json as before, images exactly the renderer's colours quantised.
    let cfg_text = std::fs::read_to_string(a.join("config.json")).unwrap();
    assert!(!cfg_text.contains("\"appearance\""), "an unlit run's config.json is unchanged");
    assert!(std::fs::read_to_string(b.join("config.json")).unwrap().contains("\"appearance\""));
    let plan: dataset::Plan = serde_json::from_slice(&std::fs::read(a.join("views.json")).unwrap()).unwrap();
    let (scene, _) = dataset::load_inputs(&off.resolved().unwrap()).unwrap();
    let mut r = Renderer::new();
    for v in [0, n - 1] {
        let f = r.render(&scene, &plan.views[v].camera, &off.render, None);
        let png = Rgb8::from_f32(f.width, f.height, &f.color).png_bytes().unwrap();
        assert_eq!(std::fs::read(a.join(format!("images/{v:06}.png"))).unwrap(), png, "view {v}");
    }

    // On: the geometry outputs are identical, the images differ, the draws are recorded.
    let (fa, fb) = (dataset_files(&a), dataset_files(&b));
    let geometric = |f: &[(String, Vec<u8>)]| -> Vec<(String, Vec<u8>)> {
        f.iter()
            .filter(|(p, _)| !p.starts_with("images") && !p.ends_with(".json") && !p.ends_with(".png"))
            .cloned()
            .collect()
    };
    assert_same_files(&geometric(&fa), &geometric(&fb), "appearance on vs off: depths, visible, pairs, features");
    let images = |f: &[(String, Vec<u8>)]| -> Vec<Vec<u8>> {
        f.iter().filter(|(p, _)| p.starts_with("images")).map(|x| x.1.clone()).collect()
    };
    assert!(images(&fa).iter().zip(images(&fb)).all(|(x, y)| *x != y), "every image is relit");
    let lights: serde_json::Value = serde_json::from_slice(&std::fs::read(b.join("lights.json")).unwrap()).unwrap();
    assert_eq!(lights["states"].as_array().unwrap().len(), 4);
    let mut states = std::collections::BTreeSet::new();
    for v in 0..n {
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(b.join(format!("meta/{v:06}.json"))).unwrap()).unwrap();
        let ap = &m["appearance"];
        states.insert(ap["light_state"].as_u64().unwrap());
        let e = ap["exposure"].as_f64().unwrap();
        assert!((0.7..=1.8).contains(&e) && ap["blur_sigma"].as_f64().unwrap() <= 1.0, "{ap}");
        let kind = &lights["states"][ap["light_state"].as_u64().unwrap() as usize]["light"]["kind"];
        assert_eq!(ap["light_kind"], *kind);
    }
    assert!(states.len() > 1, "views are lit by different states: {states:?}");
    let meta_a = std::fs::read_to_string(a.join("meta/000000.json")).unwrap();
    assert!(!meta_a.contains("\"appearance\""));
    assert!(dataset::verify(&b).unwrap().problems.is_empty());

    // Two shards with other thread counts and a final pass: byte-identical.
    for (i, threads) in [(1usize, 2usize), (0, 1)] {
        dataset::run(&on, &c, &RunOptions { shard: Some((i, 2)), threads, ..Default::default() }).unwrap();
    }
    dataset::run(&on, &c, &RunOptions { threads: 2, ..Default::default() }).unwrap();
    assert_same_files(&dataset_files(&c), &fb, "appearance: sharded == single run, threads 1 vs 2");

    // A resume after a lost view renders it again to the same bytes.
    std::fs::remove_file(b.join("meta/000002.json")).unwrap();
    std::fs::write(b.join("images/000002.png"), b"broken").unwrap();
    let resumed = dataset::run(&on, &b, &RunOptions { threads: 2, ..Default::default() }).unwrap();
    assert_eq!(resumed.views_rendered, 1);
    assert_same_files(&dataset_files(&b), &fb, "appearance: the resumed dataset is identical");
    let m2 = std::fs::read_to_string(b.join("meta/000002.json")).unwrap();
    let m2c = std::fs::read_to_string(c.join("meta/000002.json")).unwrap();
    let draws = |m: &str| serde_json::from_str::<serde_json::Value>(m).unwrap()["appearance"].clone();
    assert_eq!(draws(&m2), draws(&m2c), "the recorded draws agree");
    std::fs::remove_dir_all(&root).ok();
}
