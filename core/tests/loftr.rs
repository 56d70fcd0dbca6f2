//! LoFTR end to end on a seeded random model: runs within the exact workspace, the same on every
//! kernel path, and reports the fine expectation through the inspector.

use matchgs_convert::random::{loftr_options_for, loftr_training_form};
use matchgs_convert::{convert_loftr, to_mgw, TargetDtype};
use matchgs_core::{workspace_len_pair, Backend, GrayImage, Inspector, Match, MatchMode, MatchOptions, Model};
use matchgs_weights::{AlignedVec, ModelConfig, WeightsFile};

fn small() -> ModelConfig {
    let mut c = ModelConfig::released_loftr();
    c.backbone_widths = [16, 16, 24, 32];
    c.d_model = 32;
    c.mlp_hidden = 64;
    c.nhead = 4;
    c.layer_count = 2;
    c.layer_kinds = 0b10;
    c.loftr.fine_nhead = 2;
    c.threshold = 0.0;
    c
}

fn image(w: usize, h: usize, shift: usize) -> Vec<u8> {
    (0..w * h)
        .map(|p| {
            let (x, y) = ((p % w + shift) as f32, (p / w) as f32);
            (128.0 + 60.0 * (x * 0.21).sin() * (y * 0.13).cos() + 50.0 * ((x * y) * 0.003).sin()) as u8
        })
        .collect()
}

#[derive(Default)]
struct Std(Vec<f32>);
impl Inspector for Std {
    fn fine_expectation(&mut self, _k: usize, _c: [f32; 2], std: f32) {
        self.0.push(std);
    }
}

#[test]
fn random_loftr_matches_in_its_exact_workspace_on_every_path() {
    let cfg = small();
    let conv = convert_loftr(&loftr_training_form(&cfg, 11, "matcher."), &loftr_options_for(&cfg)).unwrap();
    let buf = AlignedVec::from_bytes(&to_mgw(&conv, TargetDtype::F32).unwrap());
    let file = WeightsFile::parse(&buf).unwrap();
    let (w0, h0, w1, h1) = (128, 96, 160, 96);
    let (a, b) = (image(w0, h0, 0), image(w1, h1, 3));
    let (i0, i1) = (GrayImage::new(&a, w0, h0), GrayImage::new(&b, w1, h1));
    let n = workspace_len_pair(&cfg, (h0, w0), (h1, w1)).unwrap();
    let opts = MatchOptions::from_config(&cfg, MatchMode::Full).unrefined();
    let mut reference: Option<Vec<Match>> = None;
    for be in [Backend::Scalar, Backend::Avx2Fma, Backend::Avx512, Backend::Neon] {
        let mut model = Model::from_weights(&file).unwrap();
        model.set_backend(be);
        let mut ws = vec![0u8; n];
        let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 512];
        let mut std = Std::default();
        let stats = model.match_pair_inspect(&i0, &i1, &opts, &mut ws, &mut out, &mut std).unwrap();
        assert!(stats.written > 0);
        assert_eq!(std.0.len(), stats.written);
        assert!(std.0.iter().all(|s| s.is_finite() && *s > 0.0));
        let got = out[..stats.written].to_vec();
        for m in &got {
            assert!((m.x1 - 8.0 * (m.j % 20) as f32).abs() <= 4.0 + 1e-4);
        }
        match &reference {
            None => reference = Some(got),
            Some(r) => {
                assert_eq!(r.len(), got.len(), "{be:?}");
                for (x, y) in r.iter().zip(&got) {
                    assert_eq!((x.i, x.j), (y.i, y.j));
                    assert!((x.x1 - y.x1).abs() < 1e-3 && (x.y1 - y.y1).abs() < 1e-3, "{be:?}");
                }
            }
        }
        let mut short = vec![0u8; n - 1];
        assert!(model.match_pair(&i0, &i1, &opts, &mut short, &mut out).is_err());
    }
}

/// int8 and f16 files run on every path within the same exact workspace (int8: on the integer
/// kernels where they have dot products, the scalar twin included, else widened to f32), and
/// stay close to the f32 file's matches.
#[test]
fn reduced_precision_loftr_runs_in_the_same_workspace_on_every_path() {
    let cfg = small();
    let conv = convert_loftr(&loftr_training_form(&cfg, 11, "matcher."), &loftr_options_for(&cfg)).unwrap();
    let (w0, h0, w1, h1) = (128, 96, 160, 96);
    let (a, b) = (image(w0, h0, 0), image(w1, h1, 3));
    let (i0, i1) = (GrayImage::new(&a, w0, h0), GrayImage::new(&b, w1, h1));
    let n = workspace_len_pair(&cfg, (h0, w0), (h1, w1)).unwrap();
    let opts = MatchOptions::from_config(&cfg, MatchMode::Full).unrefined();
    let run = |dtype: TargetDtype, be: Backend| {
        let buf = AlignedVec::from_bytes(&to_mgw(&conv, dtype).unwrap());
        let file = WeightsFile::parse(&buf).unwrap();
        let mut model = Model::from_weights(&file).unwrap();
        model.set_backend(be);
        let mut ws = vec![0u8; n];
        let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 512];
        let stats = model.match_pair(&i0, &i1, &opts, &mut ws, &mut out).unwrap();
        out.truncate(stats.written);
        out
    };
    let reference = run(TargetDtype::F32, Backend::Scalar);
    let want: std::collections::HashSet<(u32, u32)> = reference.iter().map(|m| (m.i, m.j)).collect();
    assert!(want.len() >= 10, "too few reference matches: {}", want.len());
    for dtype in [TargetDtype::F16, TargetDtype::Int8] {
        for be in [Backend::Scalar, Backend::Avx2Fma, Backend::Avx512, Backend::Neon] {
            let got = run(dtype, be);
            let set: std::collections::HashSet<(u32, u32)> = got.iter().map(|m| (m.i, m.j)).collect();
            let jaccard = set.intersection(&want).count() as f64 / set.union(&want).count() as f64;
            eprintln!("{dtype:?} {be:?}: {} matches, Jaccard {jaccard:.3} against f32", got.len());
            assert!(got.iter().all(|m| m.x1.is_finite() && m.y1.is_finite() && m.confidence > 0.0));
            assert!(jaccard >= 0.5, "{dtype:?} {be:?}: Jaccard {jaccard}");
        }
    }
}

/// With the default options, a LoFTR model's matches are its unrefined matches passed through
/// `refine::refine_matches`: the same set, the same image-0 points, image-1 points moved by less
/// than `max_shift`. Image 1 shows image 0's texture at the same positions (and more of it), so
/// every point the refinement moves must land on the truth, `(x0, y0)`.
#[test]
fn loftr_refined_matches_are_the_network_matches_refined() {
    use matchgs_core::refine::refine_matches;
    use matchgs_core::{Refinement, Sequential};
    let cfg = small();
    let conv = convert_loftr(&loftr_training_form(&cfg, 11, "matcher."), &loftr_options_for(&cfg)).unwrap();
    let buf = AlignedVec::from_bytes(&to_mgw(&conv, TargetDtype::F32).unwrap());
    let model = Model::from_weights(&WeightsFile::parse(&buf).unwrap()).unwrap();
    let (w0, h0, w1, h1) = (128, 96, 160, 96);
    let (a, b) = (image(w0, h0, 0), image(w1, h1, 0));
    let (i0, i1) = (GrayImage::new(&a, w0, h0), GrayImage::new(&b, w1, h1));
    let mut ws = vec![0u8; workspace_len_pair(&cfg, (h0, w0), (h1, w1)).unwrap()];
    let run = |opts: &MatchOptions, ws: &mut Vec<u8>| {
        let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 512];
        let n = model.match_pair(&i0, &i1, opts, ws, &mut out).unwrap().written;
        out.truncate(n);
        out
    };
    let opts = MatchOptions::from_config(&cfg, MatchMode::Full);
    assert_eq!(opts.refine, Some(Refinement::DEFAULT), "refined by default");
    let refined = run(&opts, &mut ws);
    let mut raw = run(&opts.unrefined(), &mut ws);
    assert!(!raw.is_empty());
    let mut moved = 0;
    for (r, f) in raw.iter().zip(&refined) {
        assert_eq!((r.i, r.j, r.x0, r.y0, r.confidence), (f.i, f.j, f.x0, f.y0, f.confidence));
        assert!((f.x1 - r.x1).hypot(f.y1 - r.y1) < Refinement::DEFAULT.max_shift);
        if (r.x1, r.y1) != (f.x1, f.y1) {
            moved += 1;
            let err = (f.x1 - f.x0).hypot(f.y1 - f.y0);
            assert!(err < 0.05, "a refined point {err} px from the truth: {f:?} (network: {r:?})");
        }
    }
    assert!(moved * 2 > raw.len(), "{moved} of {} moved", raw.len());
    refine_matches(&Sequential, &i0, &i1, &mut raw, &Refinement::DEFAULT).unwrap();
    assert_eq!(raw, refined);
}
