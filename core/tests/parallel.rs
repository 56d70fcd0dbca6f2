//! The parallelism seam: matches are bit-identical for any executor, task count and task order,
//! on every backend this CPU runs, for f32 and int8 weights, EfficientLoFTR and LoFTR, and the
//! workspace for `tasks` tasks is exact.

use matchgs_convert::random::{loftr_options_for, loftr_training_form, options_for, training_form};
use matchgs_convert::{convert_eloftr, convert_loftr, to_mgw, TargetDtype};
use matchgs_core::{
    workspace_len_tasks, Backend, Error, GrayImage, Inspector, Match, MatchMode, MatchOptions, Model, NoInspector,
    Parallel, Sequential,
};
use matchgs_weights::{AlignedVec, HeadConfig, ModelConfig, WeightsFile};

mod common;
use common::{Reversed, Threads};

fn config(head: bool) -> ModelConfig {
    let mut c = ModelConfig::released_eloftr();
    c.backbone_blocks = [1, 2, 2, 3];
    c.backbone_widths = [16, 24, 32, 48];
    c.d_model = 48;
    c.nhead = 4;
    c.layer_count = 4;
    c.layer_kinds = 0b1010;
    c.mlp_hidden = 96;
    c.head = head.then_some(HeadConfig { transformed_dim: 24, hidden_dim: 20, embed_dim: 12, d2: 16 });
    c
}

fn image(w: usize, h: usize, shift: usize) -> Vec<u8> {
    (0..w * h)
        .map(|p| {
            let (x, y) = ((p % w + shift) as f32, (p / w) as f32);
            let t = (x * 0.21).sin() * (y * 0.17).cos() + ((x + 2.0 * y) * 0.05).sin() + ((x * y) * 0.002).cos();
            ((t + 3.0) * 42.0).clamp(0.0, 255.0) as u8
        })
        .collect()
}

/// Records the bits of the coarse features (after the transformer) and the patch embeddings.
#[derive(Default)]
struct Features(Vec<u32>);
impl Inspector for Features {
    fn coarse_features(&mut self, _image: usize, feat: &[f32], _l: usize, _c: usize) {
        self.0.extend(feat.iter().map(|v| v.to_bits()));
    }
    fn patch_embeddings(&mut self, _image: usize, q: &[f32], _l: usize, _c: usize) {
        self.0.extend(q.iter().map(|v| v.to_bits()));
    }
}

fn run(model: &Model, cfg: &ModelConfig, par: &dyn Parallel, sizes: [(usize, usize); 2]) -> (Vec<Match>, Vec<u32>) {
    let [(w0, h0), (w1, h1)] = sizes;
    let (a, b) = (image(w0, h0, 0), image(w1, h1, 4));
    let (g0, g1) = (GrayImage::new(&a, w0, h0), GrayImage::new(&b, w1, h1));
    let opts = MatchOptions {
        mode: MatchMode::Full,
        threshold: 0.0,
        border_rm: 1,
        refine: Some(matchgs_core::Refinement::DEFAULT),
        fine: matchgs_core::FineStage::Sparse,
    };
    let len = workspace_len_tasks(cfg, (h0, w0), (h1, w1), par.tasks()).unwrap();
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 4096];
    let mut short = vec![0u8; len - 1];
    let err = model.match_pair_with(&g0, &g1, &opts, &mut short, &mut out, &mut NoInspector, par).unwrap_err();
    assert!(matches!(err, Error::WorkspaceTooSmall { .. }), "{err:?}");
    let mut ws = vec![0u8; len];
    let mut feats = Features::default();
    let st = model.match_pair_with(&g0, &g1, &opts, &mut ws, &mut out, &mut feats, par).unwrap();
    out.truncate(st.written);
    (out, feats.0)
}

fn bits(m: &[Match]) -> Vec<[u32; 7]> {
    m.iter()
        .map(|m| [m.x0.to_bits(), m.y0.to_bits(), m.x1.to_bits(), m.y1.to_bits(), m.confidence.to_bits(), m.i, m.j])
        .collect()
}

#[test]
fn any_executor_gives_the_same_bits() {
    for (head, dtype) in [(false, TargetDtype::F32), (true, TargetDtype::F32), (true, TargetDtype::Int8)] {
        let cfg = config(head);
        let dict = training_form(&cfg, 11, "");
        let bytes =
            AlignedVec::from_bytes(&to_mgw(&convert_eloftr(&dict, &options_for(&cfg)).unwrap(), dtype).unwrap());
        let file = WeightsFile::parse(&bytes).unwrap();
        for be in Backend::ALL.into_iter().filter(|b| b.is_supported()) {
            let mut model = Model::from_weights(&file).unwrap();
            model.set_backend(be);
            // Unequal sizes: row and column splits differ between the images.
            let sizes = [(160, 96), (128, 128)];
            let (matches, feats) = run(&model, &cfg, &Sequential, sizes);
            let reference = bits(&matches);
            assert!(!reference.is_empty() && !feats.is_empty(), "{be:?}: nothing to compare");
            for par in [&Threads(2) as &dyn Parallel, &Threads(3), &Reversed(5), &Reversed(64), &Reversed(200)] {
                let (m, f) = run(&model, &cfg, par, sizes);
                assert!(f == feats, "{be:?} {dtype:?} head {head}: features differ with {} tasks", par.tasks());
                assert!(
                    bits(&m) == reference,
                    "{be:?} {dtype:?} head {head}: matches differ with {} tasks",
                    par.tasks()
                );
            }
        }
    }
}

/// A small LoFTR (both position encodings, with and without the coarse concatenation).
fn loftr_config(pe_fix: bool, concat: bool) -> ModelConfig {
    let mut c = ModelConfig::released_loftr();
    c.backbone_widths = [16, 16, 24, 32];
    c.d_model = 32;
    c.mlp_hidden = 64;
    c.nhead = 4;
    c.layer_count = 2;
    c.layer_kinds = 0b10;
    c.loftr.fine_nhead = 2;
    c.loftr.pe_temp_bug_fix = pe_fix;
    c.loftr.concat_coarse = concat;
    c
}

#[test]
fn loftr_any_executor_gives_the_same_bits() {
    for (pe_fix, concat, dtype) in
        [(false, true, TargetDtype::F32), (true, false, TargetDtype::F32), (false, true, TargetDtype::Int8)]
    {
        let cfg = loftr_config(pe_fix, concat);
        let conv = convert_loftr(&loftr_training_form(&cfg, 11, "matcher."), &loftr_options_for(&cfg)).unwrap();
        let bytes = AlignedVec::from_bytes(&to_mgw(&conv, dtype).unwrap());
        let file = WeightsFile::parse(&bytes).unwrap();
        for be in Backend::ALL.into_iter().filter(|b| b.is_supported()) {
            let mut model = Model::from_weights(&file).unwrap();
            model.set_backend(be);
            // 640 and 672 coarse tokens: many row tiles; more than one fine batch of 32.
            let sizes = [(256, 160), (224, 192)];
            let (matches, feats) = run(&model, &cfg, &Sequential, sizes);
            let reference = bits(&matches);
            assert!(reference.len() > 32 && !feats.is_empty(), "{be:?}: {} matches", reference.len());
            for par in [&Threads(2) as &dyn Parallel, &Threads(3), &Reversed(5), &Reversed(64), &Reversed(200)] {
                let (m, f) = run(&model, &cfg, par, sizes);
                let what = format!("LoFTR {be:?} {dtype:?} pe_fix {pe_fix} concat {concat}, {} tasks", par.tasks());
                assert!(f == feats, "{what}: features differ");
                assert!(bits(&m) == reference, "{what}: matches differ");
            }
        }
    }
}
