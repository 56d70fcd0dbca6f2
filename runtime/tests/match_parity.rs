//! Parity of `matchgs-core` against the PyTorch reference fixtures in `fixtures/parity/<case>/`
//! (made by `python -m matchgs_train.tools.make_parity_fixtures`: upstream EfficientLoFTR, CPU fp32, seeded random
//! small architectures, real image pairs).
//!
//! Metrics (issue 3): coarse transformer outputs max-abs-err / max-abs-ref <= 1e-4; coarse match
//! sets (i, j) Jaccard >= 0.99; fine coordinates within 1e-3 px on >= 99 % of the common matches;
//! for the head case also q0/q1 within 1e-4 (same relative metric). Every mode directory of a
//! case (`full`, `opt`, `full_thr0`) is checked with the thresholds recorded in `meta.json`.
//!
//! Full-size parity (outside CI): make a case with the released architecture, then point the test
//! at it, e.g.
//! `python -m matchgs_train.tools.make_parity_fixtures --variant released --pair motorcycle --size 640x480 --out /tmp/parity_full`
//! and `MATCHGS_PARITY_DIR=/tmp/parity_full cargo test --release -p matchgs --test match_parity -- --nocapture`.

#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x <= tol)` also fails on NaN, on purpose
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use matchgs_convert::safetensors_import::import;
use matchgs_convert::{convert_eloftr, to_mgw, ConvertOptions, TargetDtype};
use matchgs_core::{CoarseMatch, GrayImage, Inspector, Match, MatchMode, MatchOptions, Model};
use matchgs_splat::npy;
use matchgs_weights::{AlignedVec, LayerKind, WeightsFile};
use serde_json::Value;

/// `fixtures/parity`, or the directory named by `MATCHGS_PARITY_DIR` (full-size cases made
/// outside CI, e.g. `python -m matchgs_train.tools.make_parity_fixtures --variant released --out /tmp/parity_full`).
fn fixtures_dir() -> PathBuf {
    match std::env::var_os("MATCHGS_PARITY_DIR") {
        Some(d) => PathBuf::from(d),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/parity"),
    }
}

#[derive(Default)]
struct Capture {
    feat: [Vec<f32>; 2],
    q: [Vec<f32>; 2],
    coarse: Vec<CoarseMatch>,
    w0c: usize,
    w1c: usize,
    stage1: Vec<(usize, usize)>,
    /// The materialised confidence matrix, when the case stores one to compare with.
    conf: Option<Vec<f32>>,
}

impl Inspector for Capture {
    fn coarse_features(&mut self, image: usize, feat: &[f32], _l: usize, _c: usize) {
        self.feat[image] = feat.to_vec();
    }
    fn patch_embeddings(&mut self, image: usize, q: &[f32], _l: usize, _dim: usize) {
        self.q[image] = q.to_vec();
    }
    fn coarse_matches(&mut self, m: &[CoarseMatch], w0c: usize, w1c: usize) {
        self.coarse = m.to_vec();
        self.w0c = w0c;
        self.w1c = w1c;
    }
    fn fine_stage1(&mut self, _k: usize, l: usize, q: usize) {
        self.stage1.push((l, q));
    }
    fn wants_conf_matrix(&self) -> bool {
        self.conf.is_some()
    }
    fn conf_rows(&mut self, _first_row: usize, rows: &[f32], _l1: usize) {
        if let Some(c) = &mut self.conf {
            c.extend_from_slice(rows);
        }
    }
}

fn rel_err(ours: &[f32], reference: &[f32]) -> f64 {
    assert_eq!(ours.len(), reference.len(), "length mismatch");
    let max_ref = reference.iter().fold(0.0f64, |m, &v| m.max(v.abs() as f64));
    let max_err = ours.iter().zip(reference).fold(0.0f64, |m, (&a, &b)| m.max((a as f64 - b as f64).abs()));
    max_err / max_ref.max(1e-30)
}

fn load_gray(path: &Path) -> (Vec<u8>, usize, usize) {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_luma8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    (img.into_raw(), w, h)
}

/// Converts the case's training-form safetensors with the architecture recorded in meta.json.
fn load_model_bytes(dir: &Path, meta: &Value, dtype: TargetDtype) -> AlignedVec {
    let bytes = std::fs::read(dir.join("weights.safetensors")).expect("weights.safetensors");
    let dict = import(&bytes).expect("import");
    let arch = &meta["architecture"];
    let kinds: Vec<LayerKind> = arch["layer_names"]
        .as_array()
        .expect("layer_names")
        .iter()
        .map(|n| if n == "self" { LayerKind::SelfAttention } else { LayerKind::CrossAttention })
        .collect();
    let npe: Vec<u32> = arch["npe"].as_array().expect("npe").iter().map(|v| v.as_u64().expect("npe") as u32).collect();
    let full = &meta["modes"]["full"];
    let opt = &meta["modes"]["opt"];
    let opts = ConvertOptions {
        nhead: Some(arch["nhead"].as_u64().expect("nhead") as u32),
        layer_kinds: Some(kinds),
        agg_size1: Some(arch["agg_size1"].as_u64().expect("agg1") as u32),
        rope: arch["rope"].as_bool().expect("rope"),
        npe: [npe[0], npe[1], npe[2], npe[3]],
        threshold: full["thr"].as_f64().expect("thr") as f32,
        opt_threshold: opt["thr"].as_f64().expect("thr") as f32,
        border_rm: full["border_rm"].as_u64().expect("border") as u32,
        dsmax_temperature: full["dsmax_temperature"].as_f64().expect("temp") as f32,
        regress_temperature: arch["local_regress_temperature"].as_f64().expect("rt") as f32,
        regress_slice_dim: arch["local_regress_slicedim"].as_u64().expect("slice") as u32,
        head_d2: meta["head"].get("d2").and_then(|v| v.as_u64()).map(|v| v as u32),
        fine_centred_window: arch.get("fine_centred").and_then(|v| v.as_bool()).unwrap_or(false),
        fine_mutual_pick: arch.get("fine_mutual_pick").and_then(|v| v.as_bool()).unwrap_or(false),
        // upstream modules: the reference's raw frame is the reported one, so the fixtures'
        // points compare as they are
        output_offset: 0.0,
    };
    let conv = convert_eloftr(&dict, &opts).expect("convert");
    AlignedVec::from_bytes(&to_mgw(&conv, dtype).expect("to_mgw"))
}

/// Reads a little-endian float16 `.npy` (version 1) widened to f32; `None` if absent or not f16.
fn read_npy_f16(path: &Path) -> Option<(Vec<f32>, Vec<usize>)> {
    let bytes = std::fs::read(path).ok()?;
    let hlen = u16::from_le_bytes([*bytes.get(8)?, *bytes.get(9)?]) as usize;
    let header = std::str::from_utf8(bytes.get(10..10 + hlen)?).ok()?;
    if !header.contains("'<f2'") {
        return None;
    }
    let shape_src = header.split("'shape':").nth(1)?.split('(').nth(1)?.split(')').next()?;
    let shape: Vec<usize> = shape_src.split(',').filter_map(|s| s.trim().parse().ok()).collect();
    let data = bytes.get(10 + hlen..)?;
    let values = data.chunks_exact(2).map(|c| matchgs_weights::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect();
    Some((values, shape))
}

struct ModeReport {
    case: String,
    mode: String,
    n_ref: usize,
    n_ours: usize,
    jaccard: f64,
    fine_ok_frac: f64,
    fine_max_err: f64,
    mconf_rel: f64,
    stage1_agree: f64,
}

fn check_case(dir: &Path, reports: &mut Vec<ModeReport>, feat_reports: &mut Vec<(String, String, f64)>) {
    let case = dir.file_name().and_then(|s| s.to_str()).unwrap_or("?").to_string();
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).expect("meta")).expect("json");
    let weights = load_model_bytes(dir, &meta, TargetDtype::F32);
    let file = WeightsFile::parse(&weights).expect("parse mgw");
    let model = Model::from_weights(&file).expect("model");
    let (p0, w0, h0) = load_gray(&dir.join("image0.png"));
    let (p1, w1, h1) = load_gray(&dir.join("image1.png"));
    let img0 = GrayImage::new(&p0, w0, h0);
    let img1 = GrayImage::new(&p1, w1, h1);
    let len = matchgs_core::workspace_len_pair(model.config(), (h0, w0), (h1, w1)).expect("workspace_len");
    let mut ws = vec![0u8; len];

    let modes: BTreeMap<String, Value> =
        meta["modes"].as_object().expect("modes").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    let mut features_checked = false;
    for (mode_name, m) in &modes {
        let mdir = dir.join(mode_name);
        if !mdir.is_dir() {
            continue;
        }
        let mode = if m["skip_softmax"].as_bool().unwrap_or(false) { MatchMode::Opt } else { MatchMode::Full };
        let opts = MatchOptions {
            mode,
            threshold: m["thr"].as_f64().expect("thr") as f32,
            border_rm: m["border_rm"].as_u64().expect("border") as u32,
            refine: None,
            fine: matchgs_core::FineStage::Sparse,
        };
        let conf_path = mdir.join("conf_matrix.npy");
        let mut cap = Capture { conf: conf_path.exists().then(Vec::new), ..Capture::default() };
        let l0 = (h0 / 8) * (w0 / 8);
        let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; l0];
        let stats = model.match_pair_inspect(&img0, &img1, &opts, &mut ws, &mut out, &mut cap).expect("match");
        out.truncate(stats.written);
        assert_eq!(stats.total, stats.written);

        if !features_checked {
            features_checked = true;
            for k in 0..2 {
                let (r, _) = npy::read::<f32>(&dir.join(format!("feat_c{k}.npy"))).expect("feat npy");
                feat_reports.push((case.clone(), format!("feat_c{k}"), rel_err(&cap.feat[k], &r)));
                let qp = dir.join(format!("q{k}.npy"));
                if qp.exists() {
                    let (r, _) = npy::read::<f32>(&qp).expect("q npy");
                    feat_reports.push((case.clone(), format!("q{k}"), rel_err(&cap.q[k], &r)));
                }
            }
        }

        if let Some(c) = &cap.conf {
            let (r, _) = npy::read::<f32>(&conf_path).expect("conf_matrix npy");
            feat_reports.push((case.clone(), format!("{mode_name}/conf"), rel_err(c, &r)));
        }
        let (ri, _) = npy::read::<i64>(&mdir.join("i_ids.npy")).expect("i_ids");
        let (rj, _) = npy::read::<i64>(&mdir.join("j_ids.npy")).expect("j_ids");
        let (rf0, _) = npy::read::<f32>(&mdir.join("mkpts0_f.npy")).expect("mkpts0_f");
        let (rf1, _) = npy::read::<f32>(&mdir.join("mkpts1_f.npy")).expect("mkpts1_f");
        let (rc, _) = npy::read::<f32>(&mdir.join("mconf.npy")).expect("mconf");
        let (rl, _) = npy::read::<i64>(&mdir.join("idx_l.npy")).unwrap_or_default();
        let (rr, _) = npy::read::<i64>(&mdir.join("idx_r.npy")).unwrap_or_default();
        let reference: BTreeMap<(u32, u32), usize> =
            ri.iter().zip(&rj).enumerate().map(|(k, (&i, &j))| ((i as u32, j as u32), k)).collect();
        let ours: BTreeMap<(u32, u32), usize> = out.iter().enumerate().map(|(k, m)| ((m.i, m.j), k)).collect();
        let a: BTreeSet<_> = reference.keys().collect();
        let b: BTreeSet<_> = ours.keys().collect();
        let inter = a.intersection(&b).count();
        let union = a.union(&b).count();
        let jaccard = if union == 0 { 1.0 } else { inter as f64 / union as f64 };
        let (mut ok, mut max_err, mut conf_rel, mut s1) = (0usize, 0.0f64, 0.0f64, 0usize);
        for (key, &kr) in &reference {
            let Some(&ko) = ours.get(key) else { continue };
            let m = &out[ko];
            let e = [
                (m.x0 - rf0[2 * kr]).abs(),
                (m.y0 - rf0[2 * kr + 1]).abs(),
                (m.x1 - rf1[2 * kr]).abs(),
                (m.y1 - rf1[2 * kr + 1]).abs(),
            ]
            .into_iter()
            .fold(0.0f32, f32::max) as f64;
            max_err = max_err.max(e);
            if e <= 1e-3 {
                ok += 1;
            }
            conf_rel = conf_rel.max(((m.confidence - rc[kr]).abs() / rc[kr].abs().max(1e-30)) as f64);
            if !rl.is_empty() && cap.stage1.get(ko) == Some(&(rl[kr] as usize, rr[kr] as usize)) {
                s1 += 1;
            }
        }
        reports.push(ModeReport {
            case: case.clone(),
            mode: mode_name.clone(),
            n_ref: a.len(),
            n_ours: b.len(),
            jaccard,
            fine_ok_frac: if inter == 0 { 1.0 } else { ok as f64 / inter as f64 },
            fine_max_err: max_err,
            mconf_rel: conf_rel,
            stage1_agree: if inter == 0 { 1.0 } else { s1 as f64 / inter as f64 },
        });
    }
}

fn case_dirs() -> Vec<PathBuf> {
    let root = fixtures_dir();
    let mut cases: Vec<PathBuf> = match std::fs::read_dir(&root) {
        Ok(rd) => rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.join("meta.json").exists()).collect(),
        Err(_) => Vec::new(),
    };
    cases.sort();
    assert!(!cases.is_empty(), "no parity fixtures under {}", root.display());
    cases
}

/// The RoPE tables of the first self layer on image 0's aggregated grid, bit for bit.
#[test]
fn rope_tables_match_reference() {
    let mut checked = 0;
    for dir in case_dirs() {
        let (Some((rc, shape)), Some((rs, _))) =
            (read_npy_f16(&dir.join("rope_cos_0.npy")), read_npy_f16(&dir.join("rope_sin_0.npy")))
        else {
            continue;
        };
        let meta: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
        let npe: Vec<u32> =
            meta["architecture"]["npe"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        let (gh, gw, c) = (shape[0], shape[1], shape[2]);
        let mut mismatches = 0usize;
        for i in 0..gh {
            for j in 0..gw {
                let py = matchgs_core::rope::position(i, npe[0], npe[2]);
                let px = matchgs_core::rope::position(j, npe[1], npe[3]);
                for ch in 0..c {
                    let (co, si) = matchgs_core::rope::table_entry(py, px, ch / 2, c);
                    let at = (i * gw + j) * c + ch;
                    if co.to_bits() != rc[at].to_bits() || si.to_bits() != rs[at].to_bits() {
                        mismatches += 1;
                    }
                }
            }
        }
        println!("{}: {mismatches} of {} RoPE table entries differ", dir.display(), 2 * gh * gw * c);
        assert_eq!(mismatches, 0, "{}", dir.display());
        checked += 1;
    }
    assert!(checked > 0, "no case has RoPE tables");
}

#[test]
fn parity_with_pytorch_reference() {
    let cases = case_dirs();
    let (mut reports, mut feats) = (Vec::new(), Vec::new());
    for c in &cases {
        check_case(c, &mut reports, &mut feats);
    }
    let mut failures = Vec::new();
    for (case, what, e) in &feats {
        println!("{case:45} {what:8} max-abs-err/max-abs-ref = {e:.3e}");
        if !(*e <= 1e-4) {
            failures.push(format!("{case} {what}: relative error {e:.3e} > 1e-4"));
        }
    }
    for r in &reports {
        println!(
            "{:45} {:9} ref {:4} ours {:4} jaccard {:.4} fine<=1e-3px {:.4} (max {:.2e} px) mconf rel {:.1e} stage1 {:.4}",
            r.case, r.mode, r.n_ref, r.n_ours, r.jaccard, r.fine_ok_frac, r.fine_max_err, r.mconf_rel, r.stage1_agree
        );
        if !(r.jaccard >= 0.99) {
            failures.push(format!("{} {}: Jaccard {:.4} < 0.99", r.case, r.mode, r.jaccard));
        }
        if !(r.fine_ok_frac >= 0.99) {
            failures
                .push(format!("{} {}: only {:.4} of common matches within 1e-3 px", r.case, r.mode, r.fine_ok_frac));
        }
    }
    assert!(failures.is_empty(), "parity failures:\n{}", failures.join("\n"));
}

/// Reduced precision against f32 (issue 4, must show 3): for every case, the f16 and int8
/// conversions of its weights, on the default backend, in full mode: coarse match Jaccard against
/// the f32 model's matches and the displacement of the fine coordinates of the common matches.
///
/// The fixture models have seeded random weights, which amplify any perturbation about 30x (on
/// the released architecture f16 weights, 5e-4 relative error, move the coarse features by 1.7 %;
/// int8, ~1.2 %, by 32 %), so their match sets are fragile and the Jaccard is printed, not
/// asserted for int8. Asserted: f16 Jaccard >= 0.90 and median displacement <= 0.01 px; int8
/// median displacement of the common matches <= 0.25 px.
#[test]
fn reduced_precision_against_f32() {
    let mut failures = Vec::new();
    for dir in case_dirs() {
        let case = dir.file_name().and_then(|s| s.to_str()).unwrap_or("?").to_string();
        let meta: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).expect("meta")).expect("json");
        let full = &meta["modes"]["full"];
        let opts = MatchOptions {
            mode: MatchMode::Full,
            threshold: full["thr"].as_f64().expect("thr") as f32,
            border_rm: full["border_rm"].as_u64().expect("border") as u32,
            refine: None,
            fine: matchgs_core::FineStage::Sparse,
        };
        let (p0, w0, h0) = load_gray(&dir.join("image0.png"));
        let (p1, w1, h1) = load_gray(&dir.join("image1.png"));
        let (img0, img1) = (GrayImage::new(&p0, w0, h0), GrayImage::new(&p1, w1, h1));
        let run = |dtype: TargetDtype| -> Vec<Match> {
            let bytes = load_model_bytes(&dir, &meta, dtype);
            let file = WeightsFile::parse(&bytes).expect("parse mgw");
            let model = Model::from_weights(&file).expect("model");
            let mut ws = vec![0u8; matchgs_core::workspace_len_pair(model.config(), (h0, w0), (h1, w1)).expect("ws")];
            let mut out =
                vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; (h0 / 8) * (w0 / 8)];
            let st = model.match_pair(&img0, &img1, &opts, &mut ws, &mut out).expect("match");
            out.truncate(st.written);
            out
        };
        let reference = run(TargetDtype::F32);
        let by_ij: BTreeMap<(u32, u32), &Match> = reference.iter().map(|m| ((m.i, m.j), m)).collect();
        for (dtype, min_jaccard, max_median) in [(TargetDtype::F16, 0.90, 0.01), (TargetDtype::Int8, 0.0, 0.25)] {
            let ours = run(dtype);
            let mut disp: Vec<f32> = Vec::new();
            for m in &ours {
                if let Some(r) = by_ij.get(&(m.i, m.j)) {
                    disp.push((m.x0 - r.x0).hypot(m.y0 - r.y0).max((m.x1 - r.x1).hypot(m.y1 - r.y1)));
                }
            }
            let union = reference.len() + ours.len() - disp.len();
            let jaccard = if union == 0 { 1.0 } else { disp.len() as f64 / union as f64 };
            disp.sort_by(f32::total_cmp);
            let median = disp.get(disp.len() / 2).copied().unwrap_or(0.0);
            let p90 = disp.get(disp.len() * 9 / 10).copied().unwrap_or(0.0);
            println!(
                "{case:45} {dtype:?}: f32 {} ours {} jaccard {jaccard:.4} fine displacement median {median:.4} px p90 {p90:.4} px",
                reference.len(),
                ours.len()
            );
            if !(jaccard >= min_jaccard) {
                failures.push(format!("{case} {dtype:?}: Jaccard {jaccard:.4} < {min_jaccard}"));
            }
            if !(median <= max_median) {
                failures.push(format!("{case} {dtype:?}: median fine displacement {median:.3} px > {max_median}"));
            }
        }
    }
    assert!(failures.is_empty(), "reduced precision failures:\n{}", failures.join("\n"));
}

mod fine_stage;

/// Issue 22, must show 3: the sparse fine stage gives the dense stage's matches bit for bit, for
/// every case in f32 and int8 (f16 runs the f32 kernels on widened weights), with the refinement
/// on (CI runs this under every forced kernel); and with room for one match it skips some of the
/// dense work.
#[test]
fn sparse_fine_stage_is_bit_identical_to_dense() {
    let mut failures = Vec::new();
    for dir in case_dirs() {
        let case = dir.file_name().and_then(|s| s.to_str()).unwrap_or("?").to_string();
        let meta: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).expect("meta")).expect("json");
        let (p0, w0, h0) = load_gray(&dir.join("image0.png"));
        let (p1, w1, h1) = load_gray(&dir.join("image1.png"));
        let (img0, img1) = (GrayImage::new(&p0, w0, h0), GrayImage::new(&p1, w1, h1));
        for dtype in [TargetDtype::F32, TargetDtype::Int8] {
            let bytes = load_model_bytes(&dir, &meta, dtype);
            let file = WeightsFile::parse(&bytes).expect("parse mgw");
            let model = Model::from_weights(&file).expect("model");
            let base = MatchOptions {
                threshold: meta["modes"]["full"]["thr"].as_f64().expect("thr") as f32,
                ..MatchOptions::from_config(model.config(), MatchMode::Full)
            };
            let report = fine_stage::compare(&model, [&img0, &img1], base, true);
            println!("{case:45} {dtype:?}: sparse share of the dense FPN work {:?}", report.shares);
            failures.extend(report.failures.iter().map(|f| format!("{case} {dtype:?}: {f}")));
            let single = report.shares.iter().find(|(n, _)| n == "room for 1").map_or(1.0, |s| s.1);
            if !(single < 1.0) {
                failures.push(format!("{case} {dtype:?}: with room for 1 match the sparse pass skipped nothing"));
            }
        }
    }
    assert!(failures.is_empty(), "sparse fine stage failures:\n{}", failures.join("\n"));
}

/// Issue 26, must show 1: every same-size case matched through a stream (image 0 put into one
/// slot, image 1 into another) gives the pairwise matches bit for bit, f32 and int8 (CI runs this
/// under every forced kernel).
#[test]
fn streamed_pairs_are_bit_identical_to_pairwise_calls() {
    let mut failures = Vec::new();
    let mut cases = 0;
    for dir in case_dirs() {
        let case = dir.file_name().and_then(|s| s.to_str()).unwrap_or("?").to_string();
        let meta: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).expect("meta")).expect("json");
        let (p0, w0, h0) = load_gray(&dir.join("image0.png"));
        let (p1, w1, h1) = load_gray(&dir.join("image1.png"));
        if (w0, h0) != (w1, h1) {
            continue; // a stream's frames share one size
        }
        cases += 1;
        let frames = [GrayImage::new(&p0, w0, h0), GrayImage::new(&p1, w1, h1)];
        for dtype in [TargetDtype::F32, TargetDtype::Int8] {
            let bytes = load_model_bytes(&dir, &meta, dtype);
            let model = Model::from_weights(&WeightsFile::parse(&bytes).expect("parse mgw")).expect("model");
            let base = MatchOptions {
                threshold: meta["modes"]["full"]["thr"].as_f64().expect("thr") as f32,
                ..MatchOptions::from_config(model.config(), MatchMode::Full)
            };
            let (f, _) = fine_stage::compare_stream(&model, &frames, base, true);
            failures.extend(f.into_iter().map(|f| format!("{case} {dtype:?}: {f}")));
        }
    }
    assert!(cases >= 4, "too few same-size cases ({cases})");
    assert!(failures.is_empty(), "stream failures:\n{}", failures.join("\n"));
}
