//! Model-level behaviour: building from weights, input and workspace checks, capacity, and
//! independence from workspace alignment. Models are seeded random ones of small architectures.

use matchgs_convert::quantize::dequantize_i8;
use matchgs_convert::random::{options_for, training_form};
use matchgs_convert::{convert_eloftr, to_mgw, TargetDtype};
use matchgs_core::kernels::conv3x3_int8::supported as int8_supported;
use matchgs_core::{
    workspace_len, workspace_len_pair, Backend, Error, GrayImage, Kernels, Match, MatchMode, MatchOptions, Model, Plan,
};
use matchgs_weights::writer::{OwnedData, Writer};
use matchgs_weights::{AlignedVec, HeadConfig, ModelConfig, TensorData, WeightsFile};

fn small_config(head: bool) -> ModelConfig {
    let mut c = ModelConfig::released_eloftr();
    c.backbone_blocks = [1, 1, 2, 2];
    c.backbone_widths = [16, 16, 32, 48];
    c.d_model = 48;
    c.nhead = 4;
    c.layer_count = 4;
    c.layer_kinds = 0b1010;
    c.mlp_hidden = 96;
    c.threshold = 0.05;
    c.head = head.then_some(HeadConfig { transformed_dim: 24, hidden_dim: 20, embed_dim: 12, d2: 16 });
    c
}

fn model_bytes(config: &ModelConfig, dtype: TargetDtype) -> AlignedVec {
    let dict = training_form(config, 7, "");
    let conv = convert_eloftr(&dict, &options_for(config)).expect("convert");
    AlignedVec::from_bytes(&to_mgw(&conv, dtype).expect("to_mgw"))
}

/// A textured test image (smooth blobs plus a shifted copy for image 1).
fn image(w: usize, h: usize, shift: usize) -> Vec<u8> {
    let mut v = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = ((x + shift) as f32, y as f32);
            let t = (fx * 0.21).sin() * (fy * 0.17).cos() + ((fx + 2.0 * fy) * 0.05).sin() + ((fx * fy) * 0.002).cos();
            v[y * w + x] = ((t + 3.0) * 42.0).clamp(0.0, 255.0) as u8;
        }
    }
    v
}

fn empty_matches(n: usize) -> Vec<Match> {
    vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; n]
}

#[test]
fn workspace_is_exact_and_alignment_free() {
    let cfg = small_config(true);
    let bytes = model_bytes(&cfg, TargetDtype::F32);
    let file = WeightsFile::parse(&bytes).unwrap();
    let model = Model::from_weights(&file).unwrap();
    let (w, h) = (96, 64);
    let (a, b) = (image(w, h, 0), image(w, h, 5));
    let (g0, g1) = (GrayImage::new(&a, w, h), GrayImage::new(&b, w, h));
    let opts = MatchOptions::from_config(&cfg, MatchMode::Full);
    let len = workspace_len(&cfg, h, w).unwrap();

    let mut ws = vec![0u8; len - 1];
    let mut out = empty_matches(96);
    match model.match_pair(&g0, &g1, &opts, &mut ws, &mut out) {
        Err(Error::WorkspaceTooSmall { needed, found }) => assert_eq!((needed, found), (len, len - 1)),
        other => panic!("expected WorkspaceTooSmall, got {other:?}"),
    }
    // Exactly `len` bytes work at every start alignment, with identical results.
    let mut big = vec![0u8; len + 64];
    let mut first: Option<(Vec<Match>, usize)> = None;
    for offset in [0usize, 1, 3, 17, 63] {
        let ws = &mut big[offset..offset + len];
        ws.iter_mut().for_each(|b| *b = 0xA5);
        let mut out = empty_matches(96);
        let st = model.match_pair(&g0, &g1, &opts, ws, &mut out).unwrap();
        out.truncate(st.written);
        match &first {
            None => first = Some((out, st.total)),
            Some((m, t)) => {
                assert_eq!(&out, m, "offset {offset}");
                assert_eq!(st.total, *t);
            }
        }
    }
    let (m, total) = first.unwrap();
    assert!(total > 0, "the test pair should produce matches");
    assert_eq!(m.len(), total);
}

#[test]
fn capacity_reports_total_and_fills_the_first() {
    let cfg = small_config(false);
    let bytes = model_bytes(&cfg, TargetDtype::F32);
    let file = WeightsFile::parse(&bytes).unwrap();
    let model = Model::from_weights(&file).unwrap();
    let (w0, h0, w1, h1) = (128, 64, 96, 96);
    let (a, b) = (image(w0, h0, 0), image(w1, h1, 3));
    let (g0, g1) = (GrayImage::new(&a, w0, h0), GrayImage::new(&b, w1, h1));
    let opts = MatchOptions {
        mode: MatchMode::Full,
        threshold: 0.0,
        border_rm: 1,
        refine: None,
        fine: matchgs_core::FineStage::Sparse,
    };
    let mut ws = vec![0u8; workspace_len_pair(&cfg, (h0, w0), (h1, w1)).unwrap()];
    let mut all = empty_matches(200);
    let st = model.match_pair(&g0, &g1, &opts, &mut ws, &mut all).unwrap();
    assert!(st.total >= 3 && st.written == st.total, "{st:?}");
    assert_eq!((st.grid0, st.grid1), ((8, 16), (12, 12)));
    let mut few = empty_matches(2);
    let st2 = model.match_pair(&g0, &g1, &opts, &mut ws, &mut few).unwrap();
    assert_eq!((st2.total, st2.written), (st.total, 2));
    assert_eq!(&few[..], &all[..2]);
    let mut none: [Match; 0] = [];
    let st3 = model.match_pair(&g0, &g1, &opts, &mut ws, &mut none).unwrap();
    assert_eq!((st3.total, st3.written), (st.total, 0));
    // Matches are in ascending i; coordinates are inside the images' -3.5 frame.
    assert!(all[..st.written].windows(2).all(|p| p[0].i < p[1].i));
    for m in &all[..st.written] {
        assert!(m.x0 >= -3.5 && m.x0 <= w0 as f32 && m.y1 >= -4.5 && m.y1 <= h1 as f32 + 1.0);
    }
}

#[test]
fn bad_images_are_errors() {
    let cfg = small_config(false);
    let bytes = model_bytes(&cfg, TargetDtype::F32);
    let file = WeightsFile::parse(&bytes).unwrap();
    let model = Model::from_weights(&file).unwrap();
    let px = vec![128u8; 200 * 200];
    let good = GrayImage::new(&px, 64, 64);
    let opts = MatchOptions::from_config(&cfg, MatchMode::Opt);
    let mut ws = vec![0u8; workspace_len(&cfg, 64, 64).unwrap()];
    let mut out = empty_matches(8);
    let small = GrayImage::new(&px, 31, 64);
    assert!(matches!(
        model.match_pair(&small, &good, &opts, &mut ws, &mut out),
        Err(Error::ImageTooSmall { image: 0, .. })
    ));
    let odd = GrayImage::new(&px, 64, 48);
    assert!(matches!(
        model.match_pair(&good, &odd, &opts, &mut ws, &mut out),
        Err(Error::SizeNotMultipleOf32 { image: 1, .. })
    ));
    let short = GrayImage { pixels: &px[..64 * 63], width: 64, height: 64, stride: 64 };
    assert!(matches!(
        model.match_pair(&good, &short, &opts, &mut ws, &mut out),
        Err(Error::BadImageBuffer { image: 1, .. })
    ));
    let stride = GrayImage { pixels: &px, width: 64, height: 64, stride: 32 };
    assert!(matches!(model.match_pair(&stride, &good, &opts, &mut ws, &mut out), Err(Error::BadImageBuffer { .. })));
    assert!(matches!(workspace_len(&cfg, 20, 64), Err(Error::ImageTooSmall { .. })));
    // A flat image has no texture but is valid input: no panic, whatever the count.
    assert!(model.match_pair(&good, &good, &opts, &mut ws, &mut out).is_ok());
    // A strided view equals the packed image.
    let a = image(64, 64, 0);
    let mut padded = vec![0u8; 80 * 64];
    for y in 0..64 {
        padded[y * 80..y * 80 + 64].copy_from_slice(&a[y * 64..(y + 1) * 64]);
    }
    let packed = GrayImage::new(&a, 64, 64);
    let strided = GrayImage { pixels: &padded, width: 64, height: 64, stride: 80 };
    let mut o1 = empty_matches(64);
    let mut o2 = empty_matches(64);
    let s1 = model.match_pair(&packed, &good, &opts, &mut ws, &mut o1).unwrap();
    let s2 = model.match_pair(&strided, &good, &opts, &mut ws, &mut o2).unwrap();
    assert_eq!((s1, &o1[..s1.written]), (s2, &o2[..s2.written]));
}

#[test]
fn weights_of_another_architecture_are_rejected() {
    let cfg = small_config(false);
    let bytes = model_bytes(&cfg, TargetDtype::F32);
    let file = WeightsFile::parse(&bytes).unwrap();
    // Same tensors, a config that claims wider 1/2 maps: a shape mismatch naming the tensor.
    let mut other = cfg;
    other.backbone_widths = [16, 24, 32, 48];
    let mut w = Writer::new(other).unwrap();
    for t in file.tensors() {
        let t = t.unwrap();
        w.add(t.name, t.shape.dims(), OwnedData::F32(t.f32().unwrap().to_vec())).unwrap();
    }
    let wrong = AlignedVec::from_bytes(&w.to_bytes());
    let wf = WeightsFile::parse(&wrong).unwrap();
    let err = Model::from_weights(&wf).unwrap_err();
    assert!(matches!(err, Error::WrongShape { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains("another architecture") && msg.contains("backbone.layer1.0.rbr_reparam"), "{msg}");
    // A config with more layers than the file has: a missing tensor.
    let mut more = cfg;
    more.layer_count = 6;
    more.layer_kinds = 0b101010;
    let mut w = Writer::new(more).unwrap();
    for t in file.tensors() {
        let t = t.unwrap();
        w.add(t.name, t.shape.dims(), OwnedData::F32(t.f32().unwrap().to_vec())).unwrap();
    }
    let missing = AlignedVec::from_bytes(&w.to_bytes());
    let err = Model::from_weights(&WeightsFile::parse(&missing).unwrap()).unwrap_err();
    assert!(matches!(err, Error::MissingTensor { .. }), "{err:?}");
    assert!(err.to_string().contains("loftr_coarse.layers.4"), "{err}");
}

/// The f32 file holding exactly the values a reduced-precision file stands for.
fn widened(file: &WeightsFile) -> AlignedVec {
    let mut w = Writer::new(*file.config()).unwrap();
    for t in file.tensors() {
        let t = t.unwrap();
        let values = match t.data {
            TensorData::F32(v) => v.to_vec(),
            TensorData::F16(v) => v.iter().map(|h| h.to_f32()).collect(),
            TensorData::I8 { values, scales } => dequantize_i8(values, scales),
        };
        w.add(t.name, t.shape.dims(), OwnedData::F32(values)).unwrap();
    }
    AlignedVec::from_bytes(&w.to_bytes())
}

#[test]
fn reduced_precision_runs_the_values_it_stores() {
    // f16 files, and int8 files on backends without an integer kernel, match exactly like the f32
    // file of their widened values: the weights are widened in the workspace and the f32 kernels
    // run on them.
    let cfg = small_config(true);
    let (w, h) = (96, 64);
    let (a, b) = (image(w, h, 0), image(w, h, 5));
    let (g0, g1) = (GrayImage::new(&a, w, h), GrayImage::new(&b, w, h));
    let opts = MatchOptions {
        mode: MatchMode::Full,
        threshold: 0.0,
        border_rm: 1,
        refine: None,
        fine: matchgs_core::FineStage::Sparse,
    };
    let mut ws = vec![0u8; workspace_len(&cfg, h, w).unwrap()];
    for dtype in [TargetDtype::F16, TargetDtype::Int8] {
        let bytes = model_bytes(&cfg, dtype);
        let file = WeightsFile::parse(&bytes).unwrap();
        let wide = widened(&file);
        let wide_file = WeightsFile::parse(&wide).unwrap();
        for be in Backend::ALL.into_iter().filter(|b| b.is_supported()) {
            let mut run = |f: &WeightsFile| {
                let mut m = Model::from_weights(f).unwrap();
                m.set_backend(be);
                let mut out = empty_matches(96);
                let st = m.match_pair(&g0, &g1, &opts, &mut ws, &mut out).unwrap();
                out.truncate(st.written);
                out.iter().map(|m| [m.x0, m.y0, m.x1, m.y1, m.confidence].map(f32::to_bits)).collect::<Vec<_>>()
            };
            let (got, want) = (run(&file), run(&wide_file));
            if dtype == TargetDtype::Int8 && int8_supported(Kernels::new(be)) {
                // The integer kernels quantize the activations too: no longer the f32 result.
                assert!(!got.is_empty() && got != want, "{dtype:?} on {be:?}: the integer path did not run");
            } else {
                assert!(
                    !want.is_empty() && got == want,
                    "{dtype:?} on {be:?}: {} vs {} matches",
                    got.len(),
                    want.len()
                );
            }
        }
    }
}

#[test]
fn workspace_for_the_released_architecture_at_640x480() {
    let cfg = ModelConfig::released_eloftr();
    let len = workspace_len(&cfg, 480, 640).unwrap();
    let plan = Plan::new(&cfg, [(480, 640), (480, 640)], 1).unwrap();
    println!("workspace for 640x480, released ELoFTR: {len} bytes ({:.1} MB)", len as f64 / 1e6);
    for (name, b) in plan.persistent_split().unwrap() {
        println!("  persistent {name}: {:.1} MB", b as f64 / 1e6);
    }
    for (name, b) in plan.scratch_bytes().unwrap() {
        println!("  scratch phase {name}: {:.1} MB", b as f64 / 1e6);
    }
    assert!(len <= 150_000_000, "{len}");
}
