//! The shipped default model (`models/matchgs_default.mgw`, trained by `python/matchgs_train`)
//! against the PyTorch model it was converted from, on the pairs of `fixtures/default_model/`
//! (written by `python -m matchgs_train.export`, which also records the model's fingerprint):
//! coarse match sets (i, j) Jaccard >= 0.99 and fine points within 1e-3 px on >= 99 % of the
//! common matches; and the int8 file against the f32 one: coarse match sets Jaccard >= 0.90,
//! median fine displacement <= 0.25 px (issue 4's reduced-precision thresholds, on trained
//! weights), and the refined sets, which the mutual stage-1 pick thins, Jaccard >= 0.80.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use matchgs_core::{CoarseMatch, GrayImage, Inspector, Match, MatchMode, MatchOptions, Model};
use matchgs_splat::npy;
use matchgs_weights::{AlignedVec, WeightsFile};
use serde_json::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fnv1a64(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

fn load_gray(path: &Path) -> (Vec<u8>, usize, usize) {
    let img = image::open(path).expect("image").to_luma8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w as usize, h as usize)
}

/// Records the coarse matches (i, j) before fine refinement.
#[derive(Default)]
struct CoarseSet(Vec<Match>);

impl Inspector for CoarseSet {
    fn coarse_matches(&mut self, matches: &[CoarseMatch], _w0c: usize, _w1c: usize) {
        self.0 = matches
            .iter()
            .map(|m| Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: m.conf, i: m.i, j: m.j })
            .collect();
    }
}

/// The refined matches and the coarse ones (which differ where `fine.mutual_pick` drops some).
fn run(model_bytes: &AlignedVec, dir: &Path, opts: &MatchOptions) -> (Vec<Match>, Vec<Match>) {
    let file = WeightsFile::parse(model_bytes).expect("parse mgw");
    let model = Model::from_weights(&file).expect("model");
    let (p0, w0, h0) = load_gray(&dir.join("image0.png"));
    let (p1, w1, h1) = load_gray(&dir.join("image1.png"));
    let (img0, img1) = (GrayImage::new(&p0, w0, h0), GrayImage::new(&p1, w1, h1));
    let mut ws = vec![0u8; matchgs_core::workspace_len_pair(model.config(), (h0, w0), (h1, w1)).expect("ws")];
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; (h0 / 8) * (w0 / 8)];
    let mut coarse = CoarseSet::default();
    let st = model.match_pair_inspect(&img0, &img1, opts, &mut ws, &mut out, &mut coarse).expect("match");
    out.truncate(st.written);
    (out, coarse.0)
}

/// (Jaccard of the (i, j) sets, share of common matches within 1e-3 px, median displacement).
fn compare(reference: &[Match], ours: &[Match]) -> (f64, f64, f32) {
    let by_ij: BTreeMap<(u32, u32), &Match> = reference.iter().map(|m| ((m.i, m.j), m)).collect();
    let mut disp = Vec::new();
    let mut close = 0usize;
    for m in ours {
        if let Some(r) = by_ij.get(&(m.i, m.j)) {
            let e = [(m.x0 - r.x0).abs(), (m.y0 - r.y0).abs(), (m.x1 - r.x1).abs(), (m.y1 - r.y1).abs()];
            if e.iter().all(|&v| v <= 1e-3) {
                close += 1;
            }
            disp.push((m.x0 - r.x0).hypot(m.y0 - r.y0).max((m.x1 - r.x1).hypot(m.y1 - r.y1)));
        }
    }
    let union = reference.len() + ours.len() - disp.len();
    let jaccard = if union == 0 { 1.0 } else { disp.len() as f64 / union as f64 };
    let within = if disp.is_empty() { 1.0 } else { close as f64 / disp.len() as f64 };
    disp.sort_by(f32::total_cmp);
    (jaccard, within, disp.get(disp.len() / 2).copied().unwrap_or(0.0))
}

#[test]
fn default_model_matches_its_pytorch_reference() {
    let f32_bytes = std::fs::read(repo().join("models/matchgs_default.mgw")).expect("models/matchgs_default.mgw");
    let int8_bytes =
        std::fs::read(repo().join("models/matchgs_default_int8.mgw")).expect("models/matchgs_default_int8.mgw");
    let fingerprint = fnv1a64(&f32_bytes);
    let (f32_model, int8_model) = (AlignedVec::from_bytes(&f32_bytes), AlignedVec::from_bytes(&int8_bytes));
    let mut cases: Vec<PathBuf> = std::fs::read_dir(repo().join("fixtures/default_model"))
        .expect("fixtures/default_model")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("meta.json").exists())
        .collect();
    cases.sort();
    assert!(!cases.is_empty(), "no cases under fixtures/default_model");
    let mut failures = Vec::new();
    for dir in &cases {
        let name = dir.file_name().and_then(|s| s.to_str()).unwrap_or("?").to_string();
        let meta: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).expect("meta")).expect("json");
        assert_eq!(
            meta["fnv1a64"].as_str(),
            Some(fingerprint.as_str()),
            "{name}: the fixture was made for another models/matchgs_default.mgw; regenerate both with \
             `python -m matchgs_train.export` (python/README.md)"
        );
        let opts = MatchOptions {
            mode: MatchMode::Full,
            threshold: meta["threshold"].as_f64().expect("threshold") as f32,
            border_rm: meta["border_rm"].as_u64().expect("border_rm") as u32,
            refine: None,
            fine: matchgs_core::FineStage::Sparse,
        };
        let (ri, _) = npy::read::<i64>(&dir.join("full/i_ids.npy")).expect("i_ids");
        let (rj, _) = npy::read::<i64>(&dir.join("full/j_ids.npy")).expect("j_ids");
        let (k0, _) = npy::read::<f32>(&dir.join("full/mkpts0_f.npy")).expect("mkpts0_f");
        let (k1, _) = npy::read::<f32>(&dir.join("full/mkpts1_f.npy")).expect("mkpts1_f");
        let (conf, _) = npy::read::<f32>(&dir.join("full/mconf.npy")).expect("mconf");
        // The fixture is in PyTorch's raw frame; the matcher returns pixel positions, the raw
        // frame plus the file's output offset (the same f32 addition: parity stays exact).
        let off = WeightsFile::parse(&f32_model).expect("parse mgw").config().output_offset();
        assert_eq!(off, 3.5, "models trained by matchgs_train record output.offset 3.5");
        let reference: Vec<Match> = (0..ri.len())
            .map(|k| Match {
                x0: k0[2 * k] + off,
                y0: k0[2 * k + 1] + off,
                x1: k1[2 * k] + off,
                y1: k1[2 * k + 1] + off,
                confidence: conf[k],
                i: ri[k] as u32,
                j: rj[k] as u32,
            })
            .collect();
        assert!(reference.len() >= 50, "{name}: only {} reference matches: not a trained model?", reference.len());
        let (ours, ours_coarse) = run(&f32_model, dir, &opts);
        let (jaccard, within, _) = compare(&reference, &ours);
        let (int8, int8_coarse) = run(&int8_model, dir, &opts);
        let (j8, _, median8) = compare(&ours, &int8);
        let (j8_coarse, _, _) = compare(&ours_coarse, &int8_coarse);
        println!(
            "{name:30} PyTorch {} ours f32 {} Jaccard {jaccard:.4} within 1e-3 px {within:.4} | int8 {} Jaccard vs f32 \
             {j8:.4} (coarse {j8_coarse:.4}) median displacement {median8:.4} px",
            reference.len(),
            ours.len(),
            int8.len()
        );
        if !(jaccard >= 0.99 && within >= 0.99) {
            failures.push(format!("{name}: f32 Jaccard {jaccard:.4}, within 1e-3 px {within:.4}"));
        }
        // int8 against f32: the coarse sets as issue 4 bounds them; the refined sets also differ
        // where the mutual pick (fine.mutual_pick) keeps a match in one and drops it in the other.
        if !(j8_coarse >= 0.90 && j8 >= 0.80 && median8 <= 0.25) {
            failures.push(format!(
                "{name}: int8 Jaccard coarse {j8_coarse:.4}, refined {j8:.4}, median displacement {median8:.4} px"
            ));
        }
    }
    assert!(failures.is_empty(), "default model parity failures:\n{}", failures.join("\n"));
}

#[test]
fn mutual_pick_counts_and_fills_like_any_other_call() {
    let bytes = AlignedVec::from_bytes(&std::fs::read(repo().join("models/matchgs_default.mgw")).expect("model"));
    let file = WeightsFile::parse(&bytes).expect("parse mgw");
    assert!(file.config().fine_mutual_pick, "the default model uses the mutual stage-1 pick");
    let model = Model::from_weights(&file).expect("model");
    let dir = repo().join("fixtures/default_model/motorcycle_352x256");
    let (p0, w0, h0) = load_gray(&dir.join("image0.png"));
    let (p1, w1, h1) = load_gray(&dir.join("image1.png"));
    let (img0, img1) = (GrayImage::new(&p0, w0, h0), GrayImage::new(&p1, w1, h1));
    let opts = MatchOptions::from_config(model.config(), MatchMode::Full);
    let mut ws = vec![0u8; matchgs_core::workspace_len_pair(model.config(), (h0, w0), (h1, w1)).expect("ws")];
    let mut run = |cap: usize| {
        let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; cap];
        let mut coarse = CoarseSet::default();
        let st = model.match_pair_inspect(&img0, &img1, &opts, &mut ws, &mut out, &mut coarse).expect("match");
        assert_eq!(st.written, st.total.min(cap));
        out.truncate(st.written);
        (st.total, out, coarse.0.len())
    };
    let (total, all, coarse) = run(4096);
    assert!(total > 100 && total < coarse, "the pick keeps most and drops some: {total} of {coarse}");
    // fewer slots: the same total, and the first kept matches; no slots: the same total
    for cap in [total / 3, total - 1] {
        let (t, some, _) = run(cap);
        assert_eq!((t, &some[..]), (total, &all[..cap]), "capacity {cap}");
    }
    assert_eq!(run(0).0, total);
}

mod fine_stage;

/// Issue 22, must show 3, on the shipped model: the sparse fine stage gives the dense stage's
/// matches bit for bit, f32 and int8, on a fixture pair (CI runs this under every forced kernel);
/// with the top 3 % of the matches it skips some of the dense work.
#[test]
fn sparse_fine_stage_is_bit_identical_to_dense() {
    let mut failures = Vec::new();
    let mut cases: Vec<PathBuf> = std::fs::read_dir(repo().join("fixtures/default_model"))
        .expect("fixtures/default_model")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("meta.json").exists())
        .collect();
    cases.sort();
    // One pair: the scalar kernels take seconds per call.
    cases.truncate(1);
    for file in ["matchgs_default.mgw", "matchgs_default_int8.mgw"] {
        let bytes = AlignedVec::from_bytes(&std::fs::read(repo().join("models").join(file)).expect("model"));
        let model = Model::from_weights(&WeightsFile::parse(&bytes).expect("parse")).expect("model");
        for dir in &cases {
            let (p0, w0, h0) = load_gray(&dir.join("image0.png"));
            let (p1, w1, h1) = load_gray(&dir.join("image1.png"));
            let img = [&GrayImage::new(&p0, w0, h0), &GrayImage::new(&p1, w1, h1)];
            let base = MatchOptions::from_config(model.config(), MatchMode::Full);
            let report = fine_stage::compare(&model, img, base, false);
            let name = format!("{file} {}", dir.file_name().and_then(|s| s.to_str()).unwrap_or("?"));
            println!("{name}: sparse share of the dense FPN work {:?}", report.shares);
            failures.extend(report.failures.iter().map(|f| format!("{name}: {f}")));
            let top = report.shares.iter().find(|(n, _)| n == "two tasks, top 3 %").map_or(1.0, |s| s.1);
            if top >= 1.0 {
                failures.push(format!("{name}: with the top 3 % of the matches the sparse pass skipped nothing"));
            }
        }
    }
    assert!(failures.is_empty(), "sparse fine stage failures:\n{}", failures.join("\n"));
}

/// Issue 26, must show 1, on the shipped model: a 10-frame sequence (192x160 crops of a fixture
/// photograph, 8 px right and 4 px down a frame) through a stream on two tasks gives the pairwise
/// matches bit for bit, each frame against the previous one and the last against the first, f32
/// and int8 (CI runs this under every forced kernel).
#[test]
fn streamed_sequence_is_bit_identical_to_pairwise_calls() {
    let (p, w, h) = load_gray(&repo().join("fixtures/default_model/motorcycle_352x256/image0.png"));
    let (cw, ch) = (192, 160);
    let crops: Vec<Vec<u8>> =
        (0..10).map(|k| (0..ch).flat_map(|y| p[(y + 4 * k) * w + 8 * k..][..cw].to_vec()).collect()).collect();
    assert!(8 * 9 + cw <= w && 4 * 9 + ch <= h);
    let frames: Vec<GrayImage> = crops.iter().map(|c| GrayImage::new(c, cw, ch)).collect();
    let mut failures = Vec::new();
    for file in ["matchgs_default.mgw", "matchgs_default_int8.mgw"] {
        let bytes = AlignedVec::from_bytes(&std::fs::read(repo().join("models").join(file)).expect("model"));
        let model = Model::from_weights(&WeightsFile::parse(&bytes).expect("parse")).expect("model");
        let (f, compared) = fine_stage::compare_stream(
            &model,
            &frames,
            MatchOptions::from_config(model.config(), MatchMode::Full),
            false,
        );
        println!("{file}: {compared} matches compared");
        assert!(compared > 500, "{file}: too few matches to compare ({compared})");
        failures.extend(f.into_iter().map(|f| format!("{file}: {f}")));
    }
    assert!(failures.is_empty(), "stream failures:\n{}", failures.join("\n"));
}
