//! `matchgs convert` never guesses silently: the hyperparameters tensor shapes cannot show come
//! from flags, else the checkpoint's safetensors metadata (`matchgs.config`, written by
//! matchgs_train.tools.export_state_dict and the trainer's export), else they are assumed, one stderr line
//! each, marked by `inspect`, and refused by `--strict`.
//!
//! The checkpoint: the parity fixture `small_a_motorcycle` (upstream modules with seeded random
//! weights, d_model 48 with **4 heads**, where upstream's d_model / 32 rule would give 1).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use matchgs_convert::safetensors_import::{export_with_metadata, import};
use matchgs_core::{GrayImage, Match, MatchMode, MatchOptions, Model};
use matchgs_splat::npy;
use matchgs_weights::{AlignedVec, WeightsFile};
use serde_json::{json, Value};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/parity/small_a_motorcycle")
}

fn meta() -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture().join("meta.json")).unwrap()).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("matchgs_convert_meta_{}_{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn convert(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_matchgs")).arg("convert").args(args).output().unwrap()
}

/// The fixture's weights re-saved with `config` as their `matchgs.config` metadata.
fn with_metadata(dir: &Path, config: &Value) -> PathBuf {
    let dict = import(&std::fs::read(fixture().join("weights.safetensors")).unwrap()).unwrap();
    let meta = BTreeMap::from([("matchgs.config".to_string(), config.to_string())]);
    let p = dir.join("with_config.safetensors");
    std::fs::write(&p, export_with_metadata(&dict, &meta).unwrap()).unwrap();
    p
}

/// What matchgs_train.tools.export_state_dict writes for this checkpoint: upstream's lower-case LoFTR
/// config and the `matchgs` section.
fn exported_config() -> Value {
    let mut c = meta()["upstream_config"].clone();
    c["matchgs"] =
        json!({"output_offset": 0.0, "fine_centred_window": false, "fine_mutual_pick": false, "opt_threshold": 25.0});
    c
}

/// (coarse Jaccard, share of common matches within 1e-3 px) of `mgw` against the fixture's
/// PyTorch matches (full mode).
fn parity(mgw: &Path) -> (f64, f64) {
    let bytes = AlignedVec::read_file(mgw).unwrap();
    let file = WeightsFile::parse(&bytes).unwrap();
    let model = Model::from_weights(&file).unwrap();
    let load = |n: &str| {
        let img = image::open(fixture().join(n)).unwrap().to_luma8();
        let (w, h) = img.dimensions();
        (img.into_raw(), w as usize, h as usize)
    };
    let ((p0, w0, h0), (p1, w1, h1)) = (load("image0.png"), load("image1.png"));
    let full = &meta()["modes"]["full"];
    let opts = MatchOptions {
        mode: MatchMode::Full,
        threshold: full["thr"].as_f64().unwrap() as f32,
        border_rm: full["border_rm"].as_u64().unwrap() as u32,
        refine: None,
        fine: matchgs_core::FineStage::Sparse,
    };
    let mut ws = vec![0u8; matchgs_core::workspace_len_pair(model.config(), (h0, w0), (h1, w1)).unwrap()];
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 4096];
    let (g0, g1) = (GrayImage::new(&p0, w0, h0), GrayImage::new(&p1, w1, h1));
    let st = model.match_pair(&g0, &g1, &opts, &mut ws, &mut out).unwrap();
    let ours: BTreeMap<(u32, u32), [f32; 4]> =
        out[..st.written].iter().map(|m| ((m.i, m.j), [m.x0, m.y0, m.x1, m.y1])).collect();
    let f = fixture().join("full");
    let (ii, _) = npy::read::<i64>(&f.join("i_ids.npy")).unwrap();
    let (jj, _) = npy::read::<i64>(&f.join("j_ids.npy")).unwrap();
    let (k0, _) = npy::read::<f32>(&f.join("mkpts0_f.npy")).unwrap();
    let (k1, _) = npy::read::<f32>(&f.join("mkpts1_f.npy")).unwrap();
    let reference: BTreeMap<(u32, u32), [f32; 4]> = (0..ii.len())
        .map(|k| ((ii[k] as u32, jj[k] as u32), [k0[2 * k], k0[2 * k + 1], k1[2 * k], k1[2 * k + 1]]))
        .collect();
    let a: BTreeSet<_> = ours.keys().collect();
    let b: BTreeSet<_> = reference.keys().collect();
    let common: Vec<_> = a.intersection(&b).collect();
    let close = common.iter().filter(|k| ours[k].iter().zip(&reference[k]).all(|(x, y)| (x - y).abs() <= 1e-3)).count();
    let union = a.union(&b).count();
    (common.len() as f64 / union.max(1) as f64, close as f64 / common.len().max(1) as f64)
}

#[test]
fn a_checkpoint_exported_with_its_config_converts_exactly_with_no_flag() {
    let dir = tmp("with");
    let st = with_metadata(&dir, &exported_config());
    let mgw = dir.join("m.mgw");
    let o = convert(&[st.as_os_str(), mgw.as_os_str(), "--strict".as_ref()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("assumed"), "nothing should be assumed: {err}");
    let bytes = AlignedVec::read_file(&mgw).unwrap();
    let c = *WeightsFile::parse(&bytes).unwrap().config();
    assert_eq!((c.nhead, c.assumed), (4, 0));
    let (jaccard, within) = parity(&mgw);
    println!("with the config: Jaccard {jaccard:.4}, within 1e-3 px {within:.4}");
    assert!(jaccard >= 0.99 && within >= 0.99, "Jaccard {jaccard}, within {within}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn without_its_config_every_assumption_is_said_marked_and_refused_by_strict() {
    let dir = tmp("without");
    let st = fixture().join("weights.safetensors");
    let mgw = dir.join("m.mgw");
    let o = convert(&[st.as_os_str(), mgw.as_os_str()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("assumed coarse.nhead = 1 (d_model / 32") && err.contains("pass --nhead"), "{err}");
    for name in ["coarse.layer_kinds", "coarse.agg_size1", "coarse.rope", "coarse.npe", "output.offset"] {
        assert!(err.lines().any(|l| l.starts_with(&format!("convert: assumed {name} = "))), "{name}: {err}");
    }
    let bytes = AlignedVec::read_file(&mgw).unwrap();
    let c = *WeightsFile::parse(&bytes).unwrap().config();
    assert_eq!(c.nhead, 1);
    assert!(c.is_assumed(matchgs_weights::config::Key::NHead));
    // what the assumption costs: the wrong head count does not reproduce PyTorch
    let (jaccard, _) = parity(&mgw);
    assert!(jaccard < 0.99, "Jaccard {jaccard} with 1 head instead of 4");
    // inspect marks it
    let o = Command::new(env!("CARGO_BIN_EXE_matchgs")).arg("inspect").arg(&mgw).output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let line = out.lines().find(|l| l.trim_start().starts_with("coarse.nhead")).unwrap();
    assert!(line.contains("(assumed by convert)"), "{line}");
    let line = out.lines().find(|l| l.trim_start().starts_with("coarse.d_model")).unwrap();
    assert!(!line.contains("assumed"), "{line}");
    // --strict refuses, naming every missing value and its flag, and writes nothing
    let strict = dir.join("strict.mgw");
    let o = convert(&[st.as_os_str(), strict.as_os_str(), "--strict".as_ref()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && !strict.exists());
    assert!(err.contains("coarse.nhead (--nhead)") && err.contains("output.offset (--output-offset)"), "{err}");
    // a flag is not an assumption
    let flagged = dir.join("flagged.mgw");
    let o = convert(&[st.as_os_str(), flagged.as_os_str(), "--nhead".as_ref(), "4".as_ref()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && !err.contains("coarse.nhead"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn flags_override_the_metadata_and_bad_metadata_is_named() {
    let dir = tmp("bad");
    let mut cfg = exported_config();
    let st = with_metadata(&dir, &cfg);
    let mgw = dir.join("m.mgw");
    let o = convert(&[st.as_os_str(), mgw.as_os_str(), "--nhead".as_ref(), "2".as_ref()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bytes = AlignedVec::read_file(&mgw).unwrap();
    assert_eq!(WeightsFile::parse(&bytes).unwrap().config().nhead, 2);
    cfg["coarse"]["nhead"] = json!("four");
    let st = with_metadata(&dir, &cfg);
    let o = convert(&[st.as_os_str(), mgw.as_os_str()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("coarse.nhead = \"four\" is not a valid coarse.nhead"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
