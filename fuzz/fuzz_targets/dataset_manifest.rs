//! The dataset's own files as `run`, `eval` and `verify` read them back, on arbitrary bytes:
//! `manifest.json`, a view's `meta/NNNNNN.json` records, `config.json` (parsed and validated) and
//! the manifest's relative paths. An error or a value that passes its own checks; never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use matchgs_splat::dataset::manifest::{check_rel_path, Manifest};
use matchgs_splat::dataset::{DatasetConfig, ViewMeta};

fuzz_target!(|data: &[u8]| {
    // The first byte picks the reader, so one corpus covers them all.
    let Some((&sel, rest)) = data.split_first() else { return };
    match sel % 4 {
        0 => {
            if let Ok(m) = Manifest::parse(rest) {
                // Accepted manifests are well-formed and survive a round trip.
                for r in &m.files {
                    assert!(r.validate().is_ok());
                    assert!(!r.path.contains("..") || r.path.split('/').all(|c| c != ".."));
                }
                assert!(m.files.windows(2).all(|w| w[0].path < w[1].path));
                let again = Manifest::parse(&m.to_bytes().unwrap()).unwrap();
                assert_eq!(again, m);
            }
        }
        1 => {
            if let Ok(meta) = serde_json::from_slice::<ViewMeta>(rest) {
                for r in &meta.files {
                    let _ = r.validate();
                }
            }
        }
        2 => {
            if let Ok(cfg) = serde_json::from_slice::<DatasetConfig>(rest) {
                if cfg.validate().is_ok() {
                    assert!(cfg.image_scale.is_finite() && cfg.image_scale > 0.0);
                    assert!(cfg.sampling.max_rotation_deg.is_finite());
                    assert!(cfg.pairs.overlap_min <= cfg.pairs.overlap_max);
                    assert!(cfg.voxel_size.is_none_or(|v| v.is_finite() && v > 0.0));
                }
            }
        }
        _ => {
            if let Ok(p) = std::str::from_utf8(rest) {
                if check_rel_path(p).is_ok() {
                    let path = std::path::Path::new(p);
                    assert!(path.is_relative());
                    assert!(path.components().all(|c| matches!(c, std::path::Component::Normal(_))));
                }
            }
        }
    }
});
