//! `matchgs convert` on a LoFTR checkpoint in the upstream key layout (zju3dv's Lightning
//! `matcher.` prefix, and kornia's bare keys), then `matchgs inspect` and `matchgs match`, with no
//! flag naming the architecture (issue 21, must-show 2). The checkpoint: a seeded random LoFTR
//! state dict with BatchNorms unfolded (`matchgs_convert::random::loftr_training_form`) saved as
//! safetensors, as `matchgs_train.tools.export_state_dict` saves a `.ckpt`'s state dict.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use matchgs_convert::convert_loftr;
use matchgs_convert::random::{loftr_options_for, loftr_training_form};
use matchgs_convert::safetensors_import::{export, export_with_metadata};
use matchgs_weights::config::Key;
use matchgs_weights::{AlignedVec, Arch, ModelConfig, WeightsFile};
use serde_json::{json, Value};

/// A small LoFTR whose head counts and orders differ from upstream's defaults (so that the
/// metadata visibly matters) and with the `temp_bug_fix` encoding.
fn config() -> ModelConfig {
    let mut c = ModelConfig::released_loftr();
    c.backbone_widths = [16, 16, 24, 32];
    c.d_model = 32;
    c.mlp_hidden = 64;
    c.nhead = 4;
    c.layer_count = 3;
    c.layer_kinds = 0b010;
    c.loftr.fine_nhead = 2;
    c.loftr.fine_layer_kinds = 0b01;
    c.loftr.pe_temp_bug_fix = true;
    c.fine_window = 3;
    c
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("loftr_cli").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn matchgs(args: &[&std::ffi::OsStr]) -> (Output, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_matchgs")).args(args).output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(!err.contains("panicked"), "{err}");
    (o, out, err)
}

fn example(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/data").join(name)
}

fn file_config(mgw: &Path) -> ModelConfig {
    *WeightsFile::parse(&AlignedVec::read_file(mgw).unwrap()).unwrap().config()
}

/// The config value of row `key` in `inspect`'s output.
fn row<'a>(inspect: &'a str, key: &str) -> Option<&'a str> {
    inspect.lines().find(|l| l.split_whitespace().next() == Some(key))
}

#[test]
fn a_zju3dv_checkpoint_converts_inspects_and_matches_without_an_architecture_flag() {
    let dir = tmp("zju3dv");
    let st = dir.join("outdoor_random.safetensors");
    std::fs::write(&st, export(&loftr_training_form(&config(), 5, "matcher.")).unwrap()).unwrap();
    let mgw = dir.join("loftr.mgw");
    let (o, out, err) = matchgs(&["convert".as_ref(), st.as_os_str(), mgw.as_os_str()]);
    assert!(o.status.success(), "{out}{err}");
    assert!(out.contains("LoFTR") && out.contains("architecture: LoFTR, widths [16, 16, 24, 32]"), "{out}");
    // What the shapes cannot show and no metadata gave: assumed (upstream's values), said.
    for (name, value) in [
        ("coarse.nhead", "8"),
        ("coarse.layer_kinds", "self,cross,self"),
        ("loftr.pe_temp_bug_fix", "false"),
        ("loftr.fine.nhead", "8"),
        ("loftr.fine.layer_kinds", "self,cross"),
        ("fine.window", "5"),
        ("output.offset", "0"),
    ] {
        let line = format!("convert: assumed {name} = {value} (");
        assert!(err.lines().any(|l| l.starts_with(&line)), "{line}: {err}");
    }
    let c = file_config(&mgw);
    assert_eq!(c.arch, Arch::Loftr);
    assert_eq!((c.d_model, c.layer_count, c.loftr.fine_layer_count, c.loftr.concat_coarse), (32, 3, 2, true));
    assert!(c.is_assumed(Key::LoftrFineNHead) && c.is_assumed(Key::FineWindow) && !c.is_assumed(Key::DModel));

    // inspect: the architecture and LoFTR's keys, assumptions marked, no EfficientLoFTR-only rows
    let (o, out, err) = matchgs(&["inspect".as_ref(), mgw.as_os_str()]);
    assert!(o.status.success(), "{err}");
    assert!(row(&out, "arch").unwrap().contains("Loftr"), "{out}");
    assert!(row(&out, "loftr.fine.nhead").unwrap().contains("(assumed by convert)"), "{out}");
    assert!(row(&out, "loftr.fine.layers").unwrap().contains("self,cross  (assumed by convert)"), "{out}");
    assert!(row(&out, "loftr.fine.concat_coarse").unwrap().contains("true"), "{out}");
    assert!(!row(&out, "coarse.d_model").unwrap().contains("assumed"), "{out}");
    for eloftr_only in ["coarse.rope", "coarse.agg_size0", "coarse.npe", "fine.regress_slice_dim", "head"] {
        assert!(row(&out, eloftr_only).is_none(), "{eloftr_only} shown for a LoFTR file:\n{out}");
    }

    // match: both example images (resized to multiples of 32), matches in JSON
    let json_path = dir.join("m.json");
    let (o, out, err) = matchgs(&[
        "match".as_ref(),
        example("pair_a.png").as_os_str(),
        example("pair_b.png").as_os_str(),
        "--weights".as_ref(),
        mgw.as_os_str(),
        "--threshold".as_ref(),
        "0".as_ref(),
        "--json".as_ref(),
        json_path.as_os_str(),
    ]);
    assert!(o.status.success(), "{out}{err}");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    let n = doc["num_matches"].as_u64().unwrap();
    assert!(n > 0, "{doc}");
    assert_eq!(doc["matches"].as_array().unwrap().len() as u64, n);
    let m = &doc["matches"][0];
    assert!(["x0", "y0", "x1", "y1", "confidence"].iter().all(|k| m[k].as_f64().is_some_and(f64::is_finite)), "{m}");

    // --strict refuses, naming the LoFTR values and their flags, and writes nothing
    let strict = dir.join("strict.mgw");
    let (o, _, err) = matchgs(&["convert".as_ref(), st.as_os_str(), strict.as_os_str(), "--strict".as_ref()]);
    assert!(!o.status.success() && !strict.exists(), "{err}");
    for flag in ["--pe-temp-bug-fix", "--fine-nhead", "--fine-layers", "--fine-window", "--nhead"] {
        assert!(err.contains(flag), "{flag}: {err}");
    }
    // an EfficientLoFTR-only flag is refused by name
    let (o, _, err) =
        matchgs(&["convert".as_ref(), st.as_os_str(), strict.as_os_str(), "--rope".as_ref(), "true".as_ref()]);
    assert!(!o.status.success() && err.contains("--rope") && err.contains("EfficientLoFTR-only"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_kornia_state_dict_with_upstreams_config_converts_exactly_under_strict() {
    let cfg = config();
    let dir = tmp("kornia");
    let dict = loftr_training_form(&cfg, 9, "");
    // Upstream's lower-case LoFTR config (`lower_config(cfg.LOFTR)`), as the export records it.
    let upstream = json!({
        "fine_window_size": 3,
        "fine_concat_coarse_feat": true,
        "coarse": {"d_model": 32, "nhead": 4, "layer_names": ["self", "cross", "self"], "temp_bug_fix": true},
        "fine": {"d_model": 16, "nhead": 2, "layer_names": ["cross", "self"]},
        "match_coarse": {"match_type": "dual_softmax", "thr": 0.2, "border_rm": 2, "dsmax_temperature": 0.1},
        "matchgs": {"output_offset": 0.0},
    });
    let meta = BTreeMap::from([("matchgs.config".to_string(), upstream.to_string())]);
    let st = dir.join("kornia.safetensors");
    std::fs::write(&st, export_with_metadata(&dict, &meta).unwrap()).unwrap();
    let mgw = dir.join("loftr.mgw");
    let (o, out, err) = matchgs(&["convert".as_ref(), st.as_os_str(), mgw.as_os_str(), "--strict".as_ref()]);
    assert!(o.status.success(), "{out}{err}");
    assert!(!err.contains("assumed"), "{err}");
    let mut want = convert_loftr(&dict, &loftr_options_for(&cfg)).unwrap().config;
    want.output_offset = Some(0.0);
    assert_eq!(file_config(&mgw), want);

    // a metadata match type this engine does not run is refused, not ignored
    let mut sinkhorn = upstream.clone();
    sinkhorn["match_coarse"]["match_type"] = "sinkhorn".into();
    let meta = BTreeMap::from([("matchgs.config".to_string(), sinkhorn.to_string())]);
    std::fs::write(&st, export_with_metadata(&dict, &meta).unwrap()).unwrap();
    let (o, _, err) = matchgs(&["convert".as_ref(), st.as_os_str(), dir.join("ot.mgw").as_os_str()]);
    assert!(!o.status.success() && err.contains("match_type") && err.contains("sinkhorn"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
