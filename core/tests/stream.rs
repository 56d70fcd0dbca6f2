//! Streaming (issue 26, must show 1): a 3-frame 96x64 sequence (small: CI also runs it under
//! qemu) pushed through a [`Stream`] gives, for every frame against the previous one and against
//! a kept keyframe, the pairwise call's matches bit for bit, in f32 and int8, on every backend
//! this host runs, on one task and on two; and the stream refuses what it cannot hold.

mod common;

use common::Threads;
use matchgs_convert::random::{options_for, training_form};
use matchgs_convert::{convert_eloftr, to_mgw, TargetDtype};
use matchgs_core::stream::MAX_SLOTS;
use matchgs_core::{
    stream_workspace_len, workspace_len_tasks, Backend, Error, GrayImage, Kernels, Match, MatchMode, MatchOptions,
    MatchStats, Model, NoInspector, Parallel, Sequential, Stream,
};
use matchgs_weights::{AlignedVec, ModelConfig, WeightsFile};

fn small_config() -> ModelConfig {
    let mut c = ModelConfig::released_eloftr();
    c.backbone_blocks = [1, 1, 2, 2];
    c.backbone_widths = [16, 16, 32, 48];
    c.d_model = 48;
    c.nhead = 4;
    c.layer_count = 4;
    c.layer_kinds = 0b1010;
    c.mlp_hidden = 96;
    c.threshold = 0.05;
    c
}

fn model_bytes(config: &ModelConfig, dtype: TargetDtype) -> AlignedVec {
    let dict = training_form(config, 11, "");
    let conv = convert_eloftr(&dict, &options_for(config)).expect("convert");
    AlignedVec::from_bytes(&to_mgw(&conv, dtype).expect("to_mgw"))
}

/// Frame `k` of a camera panning over a texture, 3 px a frame, with a slow zoom.
fn frame(w: usize, h: usize, k: usize) -> Vec<u8> {
    let mut v = vec![0u8; w * h];
    let zoom = 1.0 + 0.01 * k as f32;
    for y in 0..h {
        for x in 0..w {
            let fx = (x as f32 - w as f32 / 2.0) / zoom + 3.0 * k as f32;
            let fy = (y as f32 - h as f32 / 2.0) / zoom;
            let t = (fx * 0.21).sin() * (fy * 0.17).cos() + ((fx + 2.0 * fy) * 0.05).sin() + ((fx * fy) * 0.002).cos();
            v[y * w + x] = ((t + 3.0) * 42.0).clamp(0.0, 255.0) as u8;
        }
    }
    v
}

fn pairwise(
    model: &Model,
    a: &GrayImage,
    b: &GrayImage,
    opts: &MatchOptions,
    par: &dyn Parallel,
) -> (MatchStats, Vec<Match>) {
    let len = workspace_len_tasks(model.config(), (a.height, a.width), (b.height, b.width), par.tasks()).unwrap();
    let mut ws = vec![0u8; len];
    let mut out = vec![Match::default(); 4096];
    let st = model.match_pair_with(a, b, opts, &mut ws, &mut out, &mut NoInspector, par).unwrap();
    out.truncate(st.written);
    (st, out)
}

fn bits(m: &[Match]) -> Vec<[u32; 7]> {
    m.iter()
        .map(|m| [m.x0.to_bits(), m.y0.to_bits(), m.x1.to_bits(), m.y1.to_bits(), m.confidence.to_bits(), m.i, m.j])
        .collect()
}

#[test]
fn streamed_pairs_are_bit_identical_to_pairwise_calls() {
    let cfg = small_config();
    let (w, h) = (96, 64);
    let frames: Vec<Vec<u8>> = (0..3).map(|k| frame(w, h, k)).collect();
    let images: Vec<GrayImage> = frames.iter().map(|f| GrayImage::new(f, w, h)).collect();
    // Threshold 0: every mutual nearest neighbour, so that the random model gives many matches.
    let opts = MatchOptions { threshold: 0.0, border_rm: 0, ..MatchOptions::from_config(&cfg, MatchMode::Full) };
    let mut kernels: Vec<Kernels> = Backend::ALL.into_iter().filter(|b| b.is_supported()).map(Kernels::new).collect();
    let plain: Vec<Kernels> =
        kernels.iter().map(|k| k.with_plain_avx2_int8()).filter(|k| !kernels.contains(k)).collect();
    kernels.extend(plain);
    let mut compared = 0;
    for dtype in [TargetDtype::F32, TargetDtype::Int8] {
        let bytes = model_bytes(&cfg, dtype);
        let file = WeightsFile::parse(&bytes).unwrap();
        for &be in &kernels {
            let mut model = Model::from_weights(&file).unwrap();
            model.set_kernels(be);
            for (par, tasks) in [(&Sequential as &dyn Parallel, 1usize), (&Threads(2), 2)] {
                // Slot 0: the keyframe (frame 0); slots 1 and 2 alternate as previous and current.
                let mut ws = vec![0u8; stream_workspace_len(&cfg, (h, w), 3, tasks).unwrap()];
                let mut stream = Stream::new(&model, (h, w), 3, tasks, &mut ws).unwrap();
                stream.put(0, &images[0], par).unwrap();
                stream.put(1, &images[0], par).unwrap();
                for k in 1..images.len() {
                    let (prev, cur) = (1 + (k - 1) % 2, 1 + k % 2);
                    stream.put(cur, &images[k], par).unwrap();
                    let mut out = vec![Match::default(); 4096];
                    for (slot0, img0) in [(prev, &images[k - 1]), (0, &images[0])] {
                        let st = stream.match_frames(slot0, cur, &opts, &mut out, &mut NoInspector, par).unwrap();
                        let (want_st, want) = pairwise(&model, img0, &images[k], &opts, par);
                        let label = format!("{dtype:?} {be:?} tasks {tasks} frame {k} against slot {slot0}");
                        assert_eq!(st, want_st, "{label}");
                        assert_eq!(bits(&out[..st.written]), bits(&want), "{label}");
                        compared += st.written;
                    }
                }
            }
        }
    }
    println!("{compared} matches compared");
    assert!(compared > 100, "the sequence must give matches to compare ({compared})");
}

#[test]
fn the_stream_refuses_what_it_cannot_hold() {
    let cfg = small_config();
    let bytes = model_bytes(&cfg, TargetDtype::F32);
    let file = WeightsFile::parse(&bytes).unwrap();
    let model = Model::from_weights(&file).unwrap();
    let (w, h) = (96, 64);
    assert!(matches!(stream_workspace_len(&cfg, (h, w), 0, 1), Err(Error::Stream { .. })));
    assert!(matches!(stream_workspace_len(&cfg, (h, w), MAX_SLOTS + 1, 1), Err(Error::Stream { .. })));
    assert!(stream_workspace_len(&cfg, (h, 90), 2, 1).is_err(), "sides must be multiples of 32");
    let len = stream_workspace_len(&cfg, (h, w), 2, 1).unwrap();
    assert!(len > stream_workspace_len(&cfg, (h, w), 1, 1).unwrap());
    let mut short = vec![0u8; len - 1];
    assert!(matches!(Stream::new(&model, (h, w), 2, 1, &mut short), Err(Error::WorkspaceTooSmall { .. })));
    let mut ws = vec![0u8; len];
    let mut stream = Stream::new(&model, (h, w), 2, 1, &mut ws).unwrap();
    let f = frame(w, h, 0);
    let g = GrayImage::new(&f, w, h);
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 64];
    let opts = MatchOptions::from_config(&cfg, MatchMode::Full);
    // Empty slots, a slot outside the stream, another size, a larger executor.
    assert!(stream.match_frames(0, 1, &opts, &mut out, &mut NoInspector, &Sequential).is_err());
    assert!(stream.put(2, &g, &Sequential).is_err());
    let other = frame(128, h, 0);
    assert!(stream.put(0, &GrayImage::new(&other, 128, h), &Sequential).is_err());
    assert!(stream.put(0, &g, &Threads(3)).is_err());
    assert!(!stream.holds(0));
    stream.put(0, &g, &Sequential).unwrap();
    assert!(stream.holds(0) && !stream.holds(1));
    assert!(stream.match_frames(0, 1, &opts, &mut out, &mut NoInspector, &Sequential).is_err());
    // A frame matched against itself is fine.
    let st = stream.match_frames(0, 0, &opts, &mut out, &mut NoInspector, &Sequential).unwrap();
    assert_eq!(st.total, pairwise(&model, &g, &g, &opts, &Sequential).0.total);
    // Taken up again from the workspace, the frame is still there; another shape is refused.
    assert!(matches!(Stream::open(&model, (h, w), 1, 1, &mut ws), Err(Error::Stream { .. })));
    let mut again = Stream::open(&model, (h, w), 2, 1, &mut ws).unwrap();
    assert!(again.holds(0) && !again.holds(1));
    let st2 = again.match_frames(0, 0, &opts, &mut out, &mut NoInspector, &Sequential).unwrap();
    assert_eq!(st2, st);
    let mut fresh = vec![0u8; len];
    assert!(matches!(Stream::open(&model, (h, w), 2, 1, &mut fresh), Err(Error::Stream { .. })));
    // A stream made anew forgets its frames.
    let renewed = Stream::new(&model, (h, w), 2, 1, &mut ws).unwrap();
    assert!(!renewed.holds(0));
    // Sized for three tasks, it runs executors of one, two (the side-by-side plan) and three.
    let mut ws3 = vec![0u8; stream_workspace_len(&cfg, (h, w), 2, 3).unwrap()];
    let mut s3 = Stream::new(&model, (h, w), 2, 3, &mut ws3).unwrap();
    for par in [&Sequential as &dyn Parallel, &Threads(2), &Threads(3)] {
        s3.put(0, &g, par).unwrap();
        s3.put(1, &g, par).unwrap();
        assert_eq!(s3.match_frames(0, 1, &opts, &mut out, &mut NoInspector, par).unwrap(), st);
    }
}
