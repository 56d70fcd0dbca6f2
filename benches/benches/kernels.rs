//! Kernel throughput at the released model's real shapes (640x480 pair), single-threaded, every
//! kernel family of `core/src/kernels/` (plus the tiled coarse matching), every backend that
//! `matchgs_benches::backends()` offers on this host side by side.
//!
//! ```text
//! cargo bench -p matchgs-benches --bench kernels                 # everything (a few minutes, scalar)
//! cargo bench -p matchgs-benches --bench kernels -- conv3x3      # one family (criterion filter)
//! MATCHGS_BENCH_BACKENDS=scalar cargo bench -p matchgs-benches --bench kernels
//! ```
//!
//! Throughput is reported as criterion `Throughput::Elements` whose element is **one flop**: the
//! `thrpt` line reads `Gelem/s` = GFLOP/s. After the run a table gives, for each case and
//! backend, the median time per call, GFLOP/s and the **fraction of the core's f32 FMA peak**:
//!
//! ```text
//! peak [GFLOP/s] = lanes x 2 (flops per FMA) x FMA ports x clock [GHz]
//! ```
//!
//! with `lanes` the f32 width of the widest FMA the core has (detected: AVX-512F 16, AVX2+FMA 8,
//! NEON 4), `ports` = `MATCHGS_FMA_PORTS` (default 2: two FMA units per core on Intel server
//! cores since Skylake-SP Gold), clock = `MATCHGS_CPU_MHZ` or the `cpu MHz` of `/proc/cpuinfo`.
//! On this CI host (Xeon, AVX-512, 2600 MHz): 16 x 2 x 2 x 2.6 = 166.4 GFLOP/s. See
//! `matchgs_benches::Peak`. Every backend is compared with the same peak (the core's, not the
//! ISA the backend uses), so the fraction says how much of the silicon a kernel uses.
//!
//! FLOP conventions (documented per case): convolutions and products count `2 x MAC`; the
//! memory- or exp-bound kernels (LayerNorm, softmax, pooling, aggregation, upsampling, BN) count
//! their arithmetic with `exp` as one flop and also print GB/s of their nominal traffic (each
//! input and output element read or written once); their fraction of the FMA peak is reported for
//! completeness but the GB/s is what bounds them. The coarse matching counts the one
//! `4800 x 4800 x 256` similarity product upstream computes (`2 x L0 x L1 x C`), although the tiled
//! implementation recomputes it per pass (when this was written: 3 passes in full mode, 1 in opt
//! mode), so an implementation that needs fewer passes gets the credit.
//!
//! Large convolutions compute a band of output rows in the middle of the map (full width, all
//! channels: the shape the model streams in bands of `workspace::BAND` rows), sized to about
//! `MATCHGS_BENCH_CONV_GFLOP` (default 1) GFLOP per call; `MATCHGS_BENCH_FULL_MAPS=1` computes
//! whole maps. `MATCHGS_BENCH_TIME` (seconds, default 3) is criterion's measurement time per case.
//!
//! ADAPTING to kernel API changes: each case is one `b.case(family, label, flops, bytes, bound,
//! |be| kernel_call(be, ..))` below; only the closure bodies (and the buffers they own) touch
//! `matchgs_core::kernels`. The 3x3 convolution goes through `conv3x3_rows_with` with its
//! `scratch_len` buffer (the SIMD paths need it; `conv3x3_rows` always runs the portable kernel).

use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, SamplingMode, Throughput};
use matchgs_benches::{backend_name, backends, core_peak, env_or, env_secs, load_average, median, Peak};
use matchgs_convert::quantize::to_i8_per_channel;
use matchgs_core::coarse_matching::{self, find_matches, MatchSetup, Scratch, SimInputs};
use matchgs_core::kernels::activation::{self, Act, LEAKY_SLOPE};
use matchgs_core::kernels::batchnorm::{batchnorm_rows, BatchNorm};
use matchgs_core::kernels::conv1x1::conv1x1_rows;
use matchgs_core::kernels::conv3x3::{
    conv3x3_rows_algo, conv3x3_rows_with, scratch_len, scratch_len_algo, Algo, Conv3x3,
};
use matchgs_core::kernels::conv3x3_int8::{
    conv3x3_int8_rows, scratch_len as int8_scratch_len, supported as int8_supported, QuantConv3x3,
};
use matchgs_core::kernels::depthwise::aggregate;
use matchgs_core::kernels::gemm::{
    linear, linear_prepacked, linear_with, pack_weights, packed_weights_len, scratch_len as gemm_scratch_len,
};
use matchgs_core::kernels::layernorm::layernorm;
use matchgs_core::kernels::linear_int8::{self, QuantLinear, Tokens};
use matchgs_core::kernels::maxpool::maxpool;
use matchgs_core::kernels::softmax::softmax_inplace;
use matchgs_core::kernels::upsample::{row_nested, taps, token_channels_last};
use matchgs_core::kernels::{Backend, Kernels};
use matchgs_core::tensor::{Slab, SlabMut};
use matchgs_core::workspace::{MLP_TILE, SIM_ROWS};
use matchgs_core::Sequential;
use matchgs_core::{CoarseMatch, MatchMode, NoInspector};

// The released architecture at 640x480: 1/2 = 240x320, 1/4 = 120x160, 1/8 = 60x80 (L = 4800),
// d_model 256, MLP hidden 512, aggregation 4 (300 aggregated tokens), 8 heads of 32.
const H: usize = 480;
const W: usize = 640;
const D: usize = 256;
const HID: usize = 512;
const L: usize = (H / 8) * (W / 8);
const AGG: usize = 4;
const HEADS: usize = 8;

// ---------------------------------------------------------------------------------------------
// Recording: criterion measures and reports; a copy of the per-call times feeds the peak table.
// ---------------------------------------------------------------------------------------------

#[derive(Clone, Copy, PartialEq)]
enum Bound {
    /// FMA-bound: the fraction of peak is the figure of merit.
    Compute,
    /// Memory- or exp-bound: GB/s is the figure of merit.
    Memory,
}

struct Row {
    family: &'static str,
    label: String,
    backend: String,
    flops: f64,
    bytes: f64,
    bound: Bound,
    per_call: Vec<f64>,
}

struct Bench<'c> {
    c: &'c mut Criterion,
    rows: Vec<Row>,
    backends: Vec<Kernels>,
    time: Duration,
}

/// Deterministic values in `[-scale, scale)`.
fn rand_vec(seed: u64, n: usize, scale: f32) -> Vec<f32> {
    let mut s = seed ^ 0x9E37_79B9_7F4A_7C15;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0) * scale
        })
        .collect()
}

impl Bench<'_> {
    /// Benches `f(backend)` for every backend under `family/label/backend`, `flops` and `bytes`
    /// per call.
    fn case(
        &mut self,
        family: &'static str,
        label: &str,
        flops: f64,
        bytes: f64,
        bound: Bound,
        f: impl FnMut(Kernels),
    ) {
        self.case_on(family, label, flops, bytes, bound, |_| true, f)
    }

    /// [`Bench::case`] on the backends `on` accepts.
    #[allow(clippy::too_many_arguments)]
    fn case_on(
        &mut self,
        family: &'static str,
        label: &str,
        flops: f64,
        bytes: f64,
        bound: Bound,
        on: impl Fn(Kernels) -> bool,
        mut f: impl FnMut(Kernels),
    ) {
        let mut g = self.c.benchmark_group(family);
        g.sample_size(10)
            .warm_up_time(Duration::from_millis(500))
            .measurement_time(self.time)
            .sampling_mode(SamplingMode::Auto)
            .throughput(Throughput::Elements(flops as u64));
        for &be in self.backends.iter().filter(|&&be| on(be)) {
            let mut per_call = Vec::new();
            g.bench_function(BenchmarkId::new(label, backend_name(be)), |b| {
                b.iter_custom(|iters| {
                    let t = Instant::now();
                    for _ in 0..iters {
                        f(be);
                    }
                    let e = t.elapsed();
                    per_call.push(e.as_secs_f64() / iters.max(1) as f64);
                    e
                })
            });
            if !per_call.is_empty() {
                self.rows.push(Row {
                    family,
                    label: label.to_string(),
                    backend: backend_name(be),
                    flops,
                    bytes,
                    bound,
                    per_call,
                });
            }
        }
        g.finish();
    }
}

fn ok(r: Result<(), matchgs_core::Error>) {
    if let Err(e) = r {
        panic!("kernel failed: {e}");
    }
}

// ---------------------------------------------------------------------------------------------
// Cases
// ---------------------------------------------------------------------------------------------

/// Output rows `[a, b)` of a band of about `MATCHGS_BENCH_CONV_GFLOP` in the middle of an
/// `oh`-row map whose rows cost `row_flops` each.
fn band(oh: usize, row_flops: f64) -> (usize, usize) {
    if env_or("MATCHGS_BENCH_FULL_MAPS", 0u32) != 0 {
        return (0, oh);
    }
    let target = env_or("MATCHGS_BENCH_CONV_GFLOP", 1.0f64) * 1e9;
    let rows = ((target / row_flops).ceil() as usize).clamp(1, oh);
    let a = (oh - rows) / 2;
    (a, a + rows)
}

fn conv3x3_cases(b: &mut Bench) {
    // (name, cin, cout, input h, input w, stride, backbone block (bias + ReLU) or FPN conv (neither))
    let cases: &[(&str, usize, usize, usize, usize, usize, bool)] = &[
        ("bb.layer0", 1, 64, H, W, 2, true),
        ("bb.layer1", 64, 64, H / 2, W / 2, 1, true),
        ("bb.layer2.0", 64, 128, H / 2, W / 2, 2, true),
        ("bb.layer2", 128, 128, H / 4, W / 4, 1, true),
        ("bb.layer3.0", 128, 256, H / 4, W / 4, 2, true),
        ("bb.layer3", 256, 256, H / 8, W / 8, 1, true),
        ("fpn.l2.conv_a", 256, 256, H / 4, W / 4, 1, false),
        ("fpn.l2.conv_b", 256, 128, H / 4, W / 4, 1, false),
        ("fpn.l1.conv_a", 128, 128, H / 2, W / 2, 1, false),
        ("fpn.l1.conv_b", 128, 64, H / 2, W / 2, 1, false),
    ];
    for (k, &(name, cin, cout, ih, iw, stride, backbone)) in cases.iter().enumerate() {
        let x = rand_vec(10 + k as u64, cin * ih * iw, 1.0);
        let wt = rand_vec(100 + k as u64, cout * cin * 9, (3.0 / (cin * 9) as f32).sqrt());
        let bias = rand_vec(200 + k as u64, cout, 0.1);
        let conv = Conv3x3 { weight: &wt, bias: backbone.then_some(&bias[..]), cin, cout, stride };
        let (oh, ow) = (conv.out_size(ih), conv.out_size(iw));
        let row_flops = 2.0 * (cin * cout * 9 * ow) as f64;
        let (a, e) = band(oh, row_flops);
        let rows = e - a;
        let mut y = vec![0.0f32; cout * rows * ow];
        let act = if backbone { Act::Relu } else { Act::None };
        let label = format!("{name} s{stride} {cin}->{cout} {ih}x{iw} rows{rows}/{oh}");
        let flops = row_flops * rows as f64;
        let (lo, hi) = conv.input_rows(a, e, ih);
        let bytes = 4.0 * ((hi - lo) * iw * cin + rows * ow * cout + wt.len()) as f64;
        let input = Slab::full(&x, cin, ih, iw).expect("input slab");
        // Packed weights and staged rows of the SIMD kernels (sized once, like the model's workspace).
        let mut scratch = vec![0.0f32; scratch_len(cin, cout, iw, stride, 1)];
        b.case("conv3x3", &label, flops, bytes, Bound::Compute, |be| {
            let mut out = SlabMut::rows(&mut y, cout, oh, ow, a, rows).expect("output slab");
            ok(conv3x3_rows_with(be, &Sequential, &conv, &input, &mut out, act, a, e, &mut scratch));
        });
        // `conv3x3` runs `Algo::Auto`: Winograd F(2x2, 3x3) for the stride-1 layers where it pays
        // off (`auto_algo`; GFLOP/s counted as the direct convolution's 2 * cin * cout * 9 per
        // pixel, so an effective rate), and here the direct kernel for every stride-1 layer.
        if stride == 1 {
            b.case("conv3x3_direct", &label, flops, bytes, Bound::Compute, |be| {
                let mut out = SlabMut::rows(&mut y, cout, oh, ow, a, rows).expect("output slab");
                let r =
                    conv3x3_rows_algo(be, Algo::Direct, &Sequential, &conv, &input, &mut out, act, a, e, &mut scratch);
                ok(r);
            });
        }
        // The same convolution with int8 weights and dynamically quantized activations (only on
        // backends with an integer kernel; the others run int8 files through the f32 kernel). The
        // time includes quantizing the activations and packing the weights, as in the model.
        let (values, scales) = to_i8_per_channel(&wt, cout, 127).expect("quantize");
        let q = QuantConv3x3 { conv, values: &values, scales: &scales, diag: None };
        let mut qscratch = vec![0.0f32; int8_scratch_len(cin, cout, iw, stride, 1)];
        b.case_on("conv3x3_int8", &label, flops, bytes / 4.0, Bound::Compute, int8_supported, |be| {
            let mut out = SlabMut::rows(&mut y, cout, oh, ow, a, rows).expect("output slab");
            ok(conv3x3_int8_rows(be, &Sequential, &q, &input, &mut out, act, a, e, &mut qscratch));
        });
        // On AVX2, the `vpmaddubsw` kernel of CPUs without AVX-VNNI, forced (the same bits).
        b.case_on("conv3x3_int8_plain_avx2", &label, flops, bytes / 4.0, Bound::Compute, int8_supported, |be| {
            let mut out = SlabMut::rows(&mut y, cout, oh, ow, a, rows).expect("output slab");
            let r = conv3x3_int8_rows(
                be.with_plain_avx2_int8(),
                &Sequential,
                &q,
                &input,
                &mut out,
                act,
                a,
                e,
                &mut qscratch,
            );
            ok(r);
        });
    }
}

/// The wide stride-1 layers of the LoFTR backbone and of EfficientLoFTR's fine FPN (the default
/// model's 32/64/128 and the released 64/128/256 widths; whole maps in the model, here a band of
/// whole tile rows, `MATCHGS_BENCH_FULL_MAPS=1` for the map) by the direct kernel, Winograd
/// F(2x2, 3x3) and F(4x4, 3x3), SIMD backends only (the scalar one runs the same reference for
/// every algorithm). GFLOP/s counted as the direct convolution's, so an effective rate for
/// Winograd.
fn conv3x3_loftr_cases(b: &mut Bench) {
    let cases: &[(&str, usize, usize, usize, usize)] = &[
        ("loftr.layer3", 196, 196, 240, 320),
        ("loftr.layer2", 128, 128, 240, 320),
        ("eloftr.backbone_1/2", 32, 32, 240, 320),
        ("eloftr.backbone_1/4", 64, 64, 120, 160),
        ("eloftr.backbone_1/8", 128, 128, 60, 80),
        ("eloftr.backbone_1/8", 256, 256, 60, 80),
        ("eloftr.fpn_1/4", 128, 128, 120, 160),
        ("eloftr.fpn_1/4", 128, 64, 120, 160),
        ("eloftr.fpn_1/2", 64, 64, 240, 320),
        ("eloftr.fpn_1/2", 64, 32, 240, 320),
        ("eloftr.fpn_1/4", 256, 256, 120, 160),
        ("eloftr.fpn_1/4", 256, 128, 120, 160),
        ("eloftr.fpn_1/2", 128, 128, 240, 320),
        ("eloftr.fpn_1/2", 128, 64, 240, 320),
    ];
    for (k, &(name, cin, cout, ih, iw)) in cases.iter().enumerate() {
        let x = rand_vec(500 + k as u64, cin * ih * iw, 1.0);
        let wt = rand_vec(600 + k as u64, cout * cin * 9, (3.0 / (cin * 9) as f32).sqrt());
        let bias = rand_vec(700 + k as u64, cout, 0.1);
        let conv = Conv3x3 { weight: &wt, bias: Some(&bias), cin, cout, stride: 1 };
        let row_flops = 2.0 * (cin * cout * 9 * iw) as f64;
        // Whole tile rows of both Winograd variants (multiples of 4).
        let (a, e) = band(ih, row_flops);
        let (a, e) = (a / 4 * 4, (e.div_ceil(4) * 4).min(ih));
        let rows = e - a;
        let mut y = vec![0.0f32; cout * rows * iw];
        let flops = row_flops * rows as f64;
        let (lo, hi) = conv.input_rows(a, e, ih);
        let bytes = 4.0 * ((hi - lo) * iw * cin + rows * iw * cout + wt.len()) as f64;
        let input = Slab::full(&x, cin, ih, iw).expect("input slab");
        let mut scratch = vec![0.0f32; scratch_len_algo(Algo::Winograd4, cin, cout, iw, 1, 1)];
        for (tag, algo) in [("direct", Algo::Direct), ("F(2x2)", Algo::Winograd), ("F(4x4)", Algo::Winograd4)] {
            let label = format!("{name} {tag} {cin}->{cout} {ih}x{iw} rows{rows}/{ih}");
            let simd = |be: Kernels| be.backend() != Backend::Scalar;
            b.case_on("conv3x3_loftr", &label, flops, bytes, Bound::Compute, simd, |be| {
                let mut out = SlabMut::rows(&mut y, cout, ih, iw, a, rows).expect("output slab");
                let r =
                    conv3x3_rows_algo(be, algo, &Sequential, &conv, &input, &mut out, Act::Relu, a, e, &mut scratch);
                ok(r);
            });
        }
    }
}

fn gemm_cases(b: &mut Bench) {
    // (name, M, K, N, activation): the transformer MLP (the issue's 4800x512x512 with its ReLU,
    // then 4800x512x256), the q/k/v projections (and merge) on the 300 aggregated tokens, and the
    // FPN's 1/8 lateral conv (tokens x 256 x 256, run through `linear`). All bias-free, as upstream.
    let la = L / (AGG * AGG);
    let cases: &[(&str, usize, usize, usize, Act)] = &[
        ("mlp.0", L, 2 * D, HID, Act::Relu),
        ("mlp.2", L, HID, D, Act::None),
        ("qkv_proj", la, D, D, Act::None),
        ("fpn.layer3_outconv", L, D, D, Act::None),
    ];
    for (k, &(name, m, kk, n, act)) in cases.iter().enumerate() {
        let x = rand_vec(300 + k as u64, m * kk, 1.0);
        let w = rand_vec(400 + k as u64, n * kk, (3.0 / kk as f32).sqrt());
        let mut y = vec![0.0f32; m * n];
        let flops = 2.0 * (m * n * kk) as f64;
        let bytes = 4.0 * (m * kk + n * kk + m * n) as f64;
        let label = format!("{name} {m}x{kk}x{n}");
        b.case("gemm", &label, flops, bytes, Bound::Compute, |be| {
            ok(linear(be, &x, m, kk, &w, n, None, act, &mut y, n));
        });
        // The packed product as the transformer runs it: tiles of MLP_TILE rows, each packed.
        let mut scratch = vec![0.0f32; gemm_scratch_len(MLP_TILE, kk)];
        b.case("gemm_packed", &label, flops, bytes, Bound::Compute, |be| {
            for (xt, yt) in x.chunks(MLP_TILE * kk).zip(y.chunks_mut(MLP_TILE * n)) {
                ok(linear_with(be, xt, xt.len() / kk, kk, &w, n, None, act, yt, n, &mut scratch));
            }
        });
        // The same with `w` packed once into column panels (the transformer MLP since 2026-12-15).
        let mut wp = vec![0.0f32; packed_weights_len(n, kk)];
        b.case("gemm_prepacked", &label, flops, bytes, Bound::Compute, |be| {
            ok(pack_weights(be, &w, n, kk, &mut wp));
            for (xt, yt) in x.chunks(MLP_TILE * kk).zip(y.chunks_mut(MLP_TILE * n)) {
                ok(linear_prepacked(be, xt, xt.len() / kk, kk, &wp, n, None, act, yt, n, &mut scratch));
            }
        });
        // int8 weights and per-token 8-bit activations (the transformer MLP of int8 files): tiles
        // of MLP_TILE tokens, output channel-major; the weights packed once per call, as per layer.
        let (values, scales) = to_i8_per_channel(&w, n, 127).expect("int8 weights");
        let q = QuantLinear { values: &values, scales: &scales, n, k: kk };
        let mut qp = vec![0.0f32; linear_int8::packed_len(n, kk)];
        let mut qs = vec![0.0f32; linear_int8::tile_len(n, kk, MLP_TILE)];
        b.case_on("gemm_int8", &label, flops, bytes / 4.0, Bound::Compute, int8_supported, |be| {
            ok(linear_int8::pack(&q, &mut qp));
            let p = linear_int8::PackedLinear::view(&qp, n, kk).expect("packing");
            for xt in x.chunks(MLP_TILE * kk) {
                ok(linear_int8::tile(be, &p, Tokens::Rows(xt), xt.len() / kk, None, act, &mut qs).map(|_| ()));
            }
        });
    }
}

fn conv1x1_cases(b: &mut Bench) {
    // FPN laterals on channel-major maps: (name, cin, cout, h, w); full maps.
    let cases: &[(&str, usize, usize, usize, usize)] =
        &[("fpn.layer2_outconv", 128, 256, H / 4, W / 4), ("fpn.layer1_outconv", 64, 128, H / 2, W / 2)];
    for (k, &(name, cin, cout, h, w)) in cases.iter().enumerate() {
        let x = rand_vec(600 + k as u64, cin * h * w, 1.0);
        let wt = rand_vec(700 + k as u64, cout * cin, (3.0 / cin as f32).sqrt());
        let row_flops = 2.0 * (cin * cout * w) as f64;
        let (a, e) = band(h, row_flops);
        let rows = e - a;
        let mut y = vec![0.0f32; cout * rows * w];
        let flops = row_flops * rows as f64;
        let bytes = 4.0 * (rows * w * (cin + cout) + wt.len()) as f64;
        let label = format!("{name} {cin}->{cout} {h}x{w} rows{rows}/{h}");
        let input = Slab::full(&x, cin, h, w).expect("input slab");
        b.case("conv1x1", &label, flops, bytes, Bound::Compute, |be| {
            let mut out = SlabMut::rows(&mut y, cout, h, w, a, rows).expect("output slab");
            ok(conv1x1_rows(be, &wt, &input, &mut out, a, e, false));
        });
    }
}

fn coarse_matching_cases(b: &mut Bench) {
    // 4800 x 4800 x 256: image-1 tokens are noisy copies of image-0 tokens (shuffled), with norm 4
    // after the 1/sqrt(C) scaling (logits ~ 160 x cosine, like the conditioned reference models),
    // so that there are many mutual nearest neighbours above the threshold.
    let (g, c) = ((H / 8, W / 8), D);
    let unit = |v: &mut [f32]| {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
        v.iter_mut().for_each(|x| *x *= 4.0 / n);
    };
    let mut f0 = rand_vec(800, L * c, 1.0);
    f0.chunks_exact_mut(c).for_each(unit);
    let noise = rand_vec(801, L * c, 0.35);
    let mut f1 = vec![0.0f32; L * c];
    for j in 0..L {
        let src = (j * 7919) % L;
        for k in 0..c {
            f1[j * c + k] = f0[src * c + k] / 4.0 + noise[j * c + k];
        }
    }
    f1.chunks_exact_mut(c).for_each(unit);
    let s = SimInputs { f0: &f0, f1: &f1, c, l0: L, l1: L, q: None, temperature: 0.1 };
    let pack = matchgs_core::kernels::gemm::scratch_len(SIM_ROWS, c);
    let mut tile = vec![0.0f32; coarse_matching::task_len(L, L, 1, pack)];
    let mut rows = vec![0.0f32; coarse_matching::rows_len(L)];
    let mut ids = vec![0u32; coarse_matching::row_ids_len(L)];
    let mut cols = vec![0.0f32; coarse_matching::cols_len(L)];
    let mut groups = vec![0.0f32; coarse_matching::groups_len(L, L)];
    let mut out = vec![CoarseMatch { i: 0, j: 0, conf: 0.0 }; L];
    let flops = 2.0 * (L * L * c) as f64;
    let bytes = 4.0 * (2 * L * c) as f64;
    for (mode, thr, name) in [(MatchMode::Full, 0.2f32, "full"), (MatchMode::Opt, 25.0, "opt")] {
        let setup = MatchSetup { grid0: g, grid1: g, mode, threshold: thr, border: 2 };
        let label = format!("{name} {L}x{L}x{c}");
        let mut found = 0usize;
        b.case("coarse_matching", &label, flops, bytes, Bound::Compute, |be| {
            let sc = Scratch {
                tasks: &mut tile,
                pack,
                rows: &mut rows,
                row_ids: &mut ids,
                cols: &mut cols,
                groups: &mut groups,
            };
            found = find_matches(be, &Sequential, &s, &setup, sc, &mut out, &mut NoInspector).expect("find_matches");
        });
        eprintln!("coarse_matching {name}: {found} matches");
    }
}

fn token_grid_cases(b: &mut Bench) {
    // The transformer's aggregation on the 60x80x256 token grid (channels last), stride 4.
    let (h, w, c, a) = (H / 8, W / 8, D, AGG);
    let x = rand_vec(900, h * w * c, 1.0);
    let wt = rand_vec(901, c * a * a, 0.25);
    let mut y = vec![0.0f32; (h / a) * (w / a) * c];
    let label = format!("{h}x{w}x{c} a{a}");
    let n_out = (h / a) * (w / a) * c;
    let bytes = 4.0 * (x.len() + y.len()) as f64;
    b.case("depthwise_aggregate", &label, 2.0 * (n_out * a * a) as f64, bytes, Bound::Memory, |be| {
        ok(aggregate(be, &x, h, w, c, &wt, a, &mut y));
    });
    // 1 flop per compare.
    b.case("maxpool", &label, (n_out * a * a) as f64, bytes, Bound::Memory, |be| {
        ok(maxpool(be, &x, h, w, c, a, &mut y));
    });
}

fn norm_softmax_cases(b: &mut Bench) {
    // LayerNorm over d_model on every token (norm1 and norm2 of a layer call): 4800 x 256.
    // 8 flops per element: 1 (sum) + 3 (centred square, accumulated) + 4 (two FMAs).
    let mut x = rand_vec(1000, L * D, 2.0);
    let gamma = rand_vec(1001, D, 0.1).iter().map(|v| v + 1.0).collect::<Vec<_>>();
    let beta = rand_vec(1002, D, 0.1);
    let bytes = 4.0 * (2 * x.len()) as f64;
    b.case("layernorm", &format!("{L}x{D}"), 8.0 * x.len() as f64, bytes, Bound::Memory, |be| {
        ok(layernorm(be, &mut x, D, &gamma, &beta));
    });
    // Attention softmax over the 300 aggregated keys, one row per (head, query): 8 x 300 rows of
    // 300, 720 k exp per layer call. 5 flops per element: max, subtract, exp (as 1), add, scale.
    let la = L / (AGG * AGG);
    let mut s = rand_vec(1003, HEADS * la * la, 4.0);
    let bytes = 4.0 * (2 * s.len()) as f64;
    b.case("softmax", &format!("{}x{la}", HEADS * la), 5.0 * s.len() as f64, bytes, Bound::Memory, |be| {
        for row in s.chunks_exact_mut(la) {
            softmax_inplace(be, row);
        }
    });
}

fn upsample_cases(b: &mut Bench) {
    // Fine FPN: x2 bilinear of the 1/4 map (128 channels, 120x160 -> 240x320), nested order,
    // one output row at a time. 9 flops per output (6 mul + 3 add).
    let (c, ih, iw, f) = (128usize, H / 4, W / 4, 2usize);
    let (oh, ow) = (ih * f, iw * f);
    let x = rand_vec(1100, c * ih * iw, 1.0);
    let mut y = vec![0.0f32; c * oh * ow];
    let bytes = 4.0 * (x.len() + y.len()) as f64;
    b.case("upsample", &format!("nested x{f} {c}x{ih}x{iw}"), 9.0 * y.len() as f64, bytes, Bound::Memory, |be| {
        for ch in 0..c {
            let plane = &x[ch * ih * iw..(ch + 1) * ih * iw];
            let outp = &mut y[ch * oh * ow..(ch + 1) * oh * ow];
            for (oy, orow) in outp.chunks_exact_mut(ow).enumerate() {
                let t = taps(oy, ih, f);
                let (r0, r1) = (&plane[t.i0 * iw..(t.i0 + 1) * iw], &plane[t.i1 * iw..(t.i1 + 1) * iw]);
                ok(row_nested(be, r0, r1, t.l0, t.l1, f, orow));
            }
        }
    });
    // Transformer: x4 bilinear of the merged message on the 15x20 aggregated grid to 60x80,
    // channels last, one output token at a time. 7 flops per output (4 mul + 3 add).
    let (gh, gw, c, f) = (H / 32, W / 32, D, AGG);
    let grid = rand_vec(1101, gh * gw * c, 1.0);
    let mut y = vec![0.0f32; gh * f * gw * f * c];
    let bytes = 4.0 * (grid.len() + y.len()) as f64;
    b.case("upsample", &format!("tokens x{f} {gh}x{gw}x{c}"), 7.0 * y.len() as f64, bytes, Bound::Memory, |be| {
        for (p, out) in y.chunks_exact_mut(c).enumerate() {
            let (oy, ox) = (p / (gw * f), p % (gw * f));
            ok(token_channels_last(be, &grid, gw, c, taps(oy, gh, f), taps(ox, gw, f), out));
        }
    });
}

fn pointwise_cases(b: &mut Bench) {
    // The FPN's eval BatchNorm + LeakyReLU on the 1/4 level (256 x 120 x 160), in place; 2 flops
    // (one FMA) + 1 (activation) per element. Parameters keep repeated application away from
    // denormals.
    let (c, h, w) = (D, H / 4, W / 4);
    let mut x = rand_vec(1200, c * h * w, 1.0);
    let (ones, zeros, bias) = (vec![1.0f32; c], vec![0.0f32; c], vec![0.1f32; c]);
    let bn = BatchNorm { weight: &ones, bias: &bias, mean: &zeros, var: &ones };
    let bytes = 4.0 * (2 * x.len()) as f64;
    b.case("batchnorm", &format!("{c}x{h}x{w} leaky"), 3.0 * x.len() as f64, bytes, Bound::Memory, |be| {
        let mut m = SlabMut::full(&mut x, c, h, w).expect("slab");
        ok(batchnorm_rows(be, &bn, Act::LeakyRelu(LEAKY_SLOPE), &mut m, 0, h));
    });
    // A standalone ReLU (activations are normally fused into the producing kernel).
    let mut x = rand_vec(1201, c * h * w, 1.0);
    let bytes = 4.0 * (2 * x.len()) as f64;
    b.case("activation", &format!("relu {c}x{h}x{w}"), x.len() as f64, bytes, Bound::Memory, |be| {
        activation::apply(be, Act::Relu, &mut x);
    });
}

// ---------------------------------------------------------------------------------------------

fn summary(rows: &[Row], peak: &Peak) {
    if rows.is_empty() {
        return;
    }
    println!();
    println!("== kernel summary, 1 thread, {} ==", peak.describe());
    if let Some(l) = load_average() {
        println!(
            "   (1-min load average {l:.2} on {} CPUs: a loaded machine lowers every figure)",
            matchgs_benches::cores()
        );
    }
    println!(
        "{:<20} {:<46} {:<8} {:>11} {:>9} {:>8} {:>8}",
        "family", "case", "backend", "median ms", "GFLOP/s", "% peak", "GB/s"
    );
    for r in rows {
        let t = median(&r.per_call);
        let gf = r.flops / t / 1e9;
        let gbs = r.bytes / t / 1e9;
        let pct = 100.0 * gf / peak.gflops();
        let (pct_s, gbs_s) = match r.bound {
            Bound::Compute => (format!("{pct:.1}"), format!("{gbs:.1}")),
            Bound::Memory => (format!("({pct:.1})"), format!("{gbs:.1}*")),
        };
        println!(
            "{:<20} {:<46} {:<8} {:>11.3} {:>9.2} {:>8} {:>8}",
            r.family,
            r.label,
            r.backend,
            t * 1e3,
            gf,
            pct_s,
            gbs_s
        );
    }
    println!("(% peak in parentheses and GB/s*: memory/exp-bound kernels, judged by GB/s; GB/s = nominal traffic)");
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    let peak = core_peak();
    eprintln!("{}", peak.describe());
    let bes = backends();
    eprintln!("backends: {}", bes.iter().map(|&b| backend_name(b)).collect::<Vec<_>>().join(", "));
    let mut b = Bench { c: &mut c, rows: Vec::new(), backends: bes, time: env_secs("MATCHGS_BENCH_TIME", 3.0) };
    conv3x3_cases(&mut b);
    conv3x3_loftr_cases(&mut b);
    gemm_cases(&mut b);
    conv1x1_cases(&mut b);
    coarse_matching_cases(&mut b);
    token_grid_cases(&mut b);
    norm_softmax_cases(&mut b);
    upsample_cases(&mut b);
    pointwise_cases(&mut b);
    let rows = std::mem::take(&mut b.rows);
    summary(&rows, &peak);
    c.final_summary();
}
