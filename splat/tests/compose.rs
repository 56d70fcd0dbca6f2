//! Scene composition from an asset library: the index reads catalogues, textures and licences;
//! composed scenes meet their Gaussian budget, account for every Gaussian by source, are
//! deterministic in their seed, and their cameras look at the scene from inside it.

use std::path::{Path, PathBuf};

use matchgs_splat::compose::{self, AssetKind, ComposeConfig, Library, SceneKind};
use matchgs_splat::render::{RenderOptions, Renderer};
use matchgs_splat::scene::Scene;

/// A fresh folder under the system temp dir (removed when dropped).
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        let d = std::env::temp_dir().join(format!("matchgs_compose_{}_{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }

    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The example library (`library::write_example`), indexed.
fn library(name: &str) -> (TempDir, Library) {
    let tmp = TempDir::new(name);
    compose::library::write_example(tmp.path()).unwrap();
    let lib = Library::index(tmp.path()).unwrap();
    (tmp, lib)
}

fn cfg(kind: SceneKind, seed: u64) -> ComposeConfig {
    ComposeConfig { kind, seed, gaussians: 30_000, views: 8, width: 64, height: 48, focal: 52.0, ..Default::default() }
}

#[test]
fn the_index_reads_catalogues_textures_and_licences() {
    let (_tmp, lib) = library("index");
    let furniture = lib.select(AssetKind::Furniture, &[]);
    assert_eq!(furniture.len(), 3, "the entry whose model is missing is left out");
    let cabinet = furniture.iter().find(|a| a.name == "Cabinet").unwrap();
    assert_eq!(cabinet.category, "living room");
    assert_eq!(cabinet.size, Some([0.8, 0.9, 0.4]));
    assert!((cabinet.top.unwrap() - 0.85).abs() < 1e-12, "dropOnTopElevation is in cm");
    assert_eq!(cabinet.licence, "CC-BY-3.0", "the prefixed path matches the more specific stanza");
    let textures = lib.select(AssetKind::Texture, &[]);
    assert_eq!(textures.len(), 5, "the normal map is not a colour texture");
    let grass = textures.iter().find(|a| a.name == "grass01").unwrap();
    assert_eq!((grass.category.as_str(), grass.licence.as_str()), ("grass", "public-domain"));
    assert_eq!(textures.iter().find(|a| a.name == "wall01").unwrap().licence, "GPL-2+");
    assert_eq!(lib.select(AssetKind::Photo, &[]).len(), 1);
    // library.json round-trips
    let again = Library::open(&lib.root).unwrap();
    assert_eq!(again.assets, lib.assets);
}

#[test]
fn an_empty_or_missing_library_is_an_error_that_says_what_to_do() {
    let tmp = TempDir::new("empty");
    let e = Library::index(tmp.path()).unwrap_err().0;
    assert!(e.contains("collections"), "{e}");
    std::fs::create_dir_all(tmp.path().join("collections")).unwrap();
    let e = Library::index(tmp.path()).unwrap_err().0;
    assert!(e.contains("install.sh"), "{e}");
    let e = Library::open(tmp.path()).unwrap_err().0;
    assert!(e.contains("datagen library"), "{e}");
}

#[test]
fn composed_scenes_meet_the_budget_and_account_for_every_gaussian() {
    let (_tmp, lib) = library("budget");
    for kind in [SceneKind::Indoor, SceneKind::Outdoor] {
        let c = cfg(kind, 3);
        let s = compose::compose(&lib, &c).unwrap();
        let n = s.gaussians.len();
        assert!(
            n <= c.gaussians && n > c.gaussians * 7 / 10,
            "{kind:?}: {n} Gaussians for a budget of {}",
            c.gaussians
        );
        assert_eq!(s.sources.gaussians as usize, n);
        assert_eq!(
            s.sources.sources.iter().map(|u| u.gaussians).sum::<u64>() as usize,
            n,
            "every Gaussian has a source"
        );
        assert!(s.sources.sources.iter().all(|u| !u.licence.is_empty() && !u.package.is_empty()));
        assert!(s.cameras.len() >= c.views / 2 && s.cameras.len() <= c.views);
        s.gaussians.check_consistent().unwrap();
    }
}

#[test]
fn composition_is_deterministic_in_its_seed() {
    let (_tmp, lib) = library("det");
    let out = TempDir::new("det_out");
    let bytes = |seed: u64, name: &str| {
        let dir = out.path().join(name);
        let c = cfg(SceneKind::Indoor, seed);
        compose::write(&dir, &compose::compose(&lib, &c).unwrap(), &c).unwrap();
        ["scene.ply", "cameras.json", "sources.json"].map(|f| std::fs::read(dir.join(f)).unwrap())
    };
    let (a, b, c) = (bytes(5, "a"), bytes(5, "b"), bytes(6, "c"));
    assert_eq!(a, b);
    assert_ne!(a[0], c[0], "another seed, another scene");
}

#[test]
fn indoor_cameras_see_the_room_from_inside() {
    let (_tmp, lib) = library("inside");
    for seed in 0..3 {
        let c = cfg(SceneKind::Indoor, seed);
        let s = compose::compose(&lib, &c).unwrap();
        let scene = Scene::from_gaussians(s.gaussians);
        let (lo, hi) = scene.bounds();
        let mut r = Renderer::new();
        for cam in &s.cameras {
            let p = cam.center();
            assert!(
                (0..3).all(|k| p[k] > lo[k] && p[k] < hi[k]),
                "seed {seed}: camera {} at {p:?} outside {lo:?}..{hi:?}",
                cam.name
            );
            let f = r.render(&scene, cam, &RenderOptions::default(), None);
            let covered = f.alpha.iter().filter(|&&a| a > 0.9).count() as f64 / f.alpha.len() as f64;
            assert!(
                covered > 0.97,
                "seed {seed}: camera {} sees {covered:.3} of its pixels covered (walls enclose the room)",
                cam.name
            );
        }
    }
}
