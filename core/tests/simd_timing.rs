//! Release-mode timings per kernel path (ignored by default), all as thread CPU time because this
//! host is shared:
//!
//! * `released_640x480_per_path`: the released architecture (seeded random weights) on a 640x480
//!   pair, per phase; `MATCHGS_TIMING_ROUNDS=N` repeats and prints medians and ratios to scalar;
//! * `conv3x3_gflops_per_path`, `linear_gflops_per_path`: kernel GFLOP/s on the hot shapes, as a
//!   fraction of the nominal FMA peak (2 FMA ports x lanes x 2 flops x the /proc/cpuinfo clock)
//!   and of the peak measured right after by `fma_peak`'s dependency-free FMA loop (turbo clock);
//!
//! `cargo test --release -p matchgs-core --test simd_timing -- --ignored --nocapture --test-threads=1`
//! (`MATCHGS_TIMING_PATHS=scalar,avx2,avx512` picks the paths; default: every supported one).

use std::time::Instant;

use matchgs_convert::random::{options_for, training_form};
use matchgs_convert::{convert_eloftr, to_mgw, TargetDtype};
use matchgs_core::Sequential;
use matchgs_core::{
    workspace_len, Backend, GrayImage, Inspector, Kernels, Match, MatchMode, MatchOptions, Model, Phase,
};
use matchgs_weights::{AlignedVec, ModelConfig, WeightsFile};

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

/// CPU time of the calling thread in seconds (`/proc/thread-self/schedstat`, nanoseconds on CPU):
/// on this shared 2-core host, wall time also counts the time other processes hold the core.
/// Falls back to wall time where the file is missing.
fn cpu_time() -> f64 {
    static START: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    match std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<u64>().ok())
    {
        Some(ns) => ns as f64 * 1e-9,
        None => START.get_or_init(Instant::now).elapsed().as_secs_f64(),
    }
}

struct Timer {
    last: f64,
    phases: Vec<(Phase, f64)>,
}

impl Inspector for Timer {
    fn phase_done(&mut self, phase: Phase) {
        let now = cpu_time();
        self.phases.push((phase, now - self.last));
        self.last = now;
    }
}

#[test]
#[ignore]
fn released_640x480_per_path() {
    let cfg = ModelConfig::released_eloftr();
    let dict = training_form(&cfg, 7, "");
    let conv = convert_eloftr(&dict, &options_for(&cfg)).expect("convert");
    let bytes = AlignedVec::from_bytes(&to_mgw(&conv, TargetDtype::F32).expect("to_mgw"));
    let file = WeightsFile::parse(&bytes).unwrap();
    let mut model = Model::from_weights(&file).unwrap();
    let (w, h) = (640, 480);
    let (a, b) = (image(w, h, 0), image(w, h, 7));
    let (g0, g1) = (GrayImage::new(&a, w, h), GrayImage::new(&b, w, h));
    let opts = MatchOptions::from_config(&cfg, MatchMode::Full).unrefined();
    let mut ws = vec![0u8; workspace_len(&cfg, h, w).unwrap()];
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; 5000];
    let paths = std::env::var("MATCHGS_TIMING_PATHS").unwrap_or_else(|_| "scalar,avx2,avx512,neon".into());
    let rounds: usize = std::env::var("MATCHGS_TIMING_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
    let mut cpu_by_path: Vec<(String, Vec<f64>)> = Vec::new();
    for round in 0..rounds {
        for name in paths.split(',') {
            let Some(be) = Backend::from_name(name) else { panic!("unknown path {name}") };
            if !be.is_supported() {
                if round == 0 {
                    println!("{name}: not supported here, skipped");
                }
                continue;
            }
            model.set_backend(be);
            let mut t = Timer { last: cpu_time(), phases: Vec::new() };
            let (t0, c0) = (Instant::now(), cpu_time());
            let st = model.match_pair_inspect(&g0, &g1, &opts, &mut ws, &mut out, &mut t).unwrap();
            let (wall, cpu) = (t0.elapsed().as_secs_f64(), cpu_time() - c0);
            let phases: Vec<String> = t.phases.iter().map(|(p, s)| format!("{p:?} {s:.2}")).collect();
            println!(
                "round {round} {name}: cpu {cpu:.2} s (wall {wall:.2} s), matches {} | {}",
                st.total,
                phases.join(", ")
            );
            match cpu_by_path.iter_mut().find(|(n, _)| n == name) {
                Some((_, v)) => v.push(cpu),
                None => cpu_by_path.push((name.to_string(), vec![cpu])),
            }
        }
    }
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let scalar = cpu_by_path.iter().find(|(n, _)| n == "scalar").map(|(_, v)| median(v));
    for (name, v) in &cpu_by_path {
        let m = median(v);
        let ratio = scalar.map(|s| format!(", {:.1}x the scalar path", s / m)).unwrap_or_default();
        println!("median {name}: {m:.2} s CPU over {} rounds{ratio}", v.len());
    }
}

/// GFLOP/s of the 3x3 convolution kernel on the released architecture's hot shapes, per path.
/// Peak for the fraction: 2 FMA ports x lanes x 2 flops x the clock of /proc/cpuinfo.
#[test]
#[ignore]
fn conv3x3_gflops_per_path() {
    use matchgs_core::kernels::activation::Act;
    use matchgs_core::kernels::conv3x3::{conv3x3_rows_with, scratch_len, Conv3x3};
    use matchgs_core::tensor::{Slab, SlabMut};
    let mhz: f64 = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("cpu MHz")).and_then(|l| l.split(':').nth(1)?.trim().parse().ok())
        })
        .unwrap_or(0.0);
    println!("clock from /proc/cpuinfo: {mhz} MHz");
    let paths = std::env::var("MATCHGS_TIMING_PATHS").unwrap_or_else(|_| "scalar,avx2,avx512,neon".into());
    // (cin, cout, h, w, stride): backbone layer3 block, FPN 1/4 and 1/2 convs, layer1 block, stride-2 entry.
    for &(cin, cout, h, w, s) in &[
        (16, 256, 60, 80, 1),
        (256, 256, 60, 80, 1),
        (256, 128, 120, 160, 1),
        (128, 128, 240, 320, 1),
        (64, 64, 240, 320, 1),
        (128, 256, 120, 160, 2),
    ] {
        let mut seed = 1u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        let x: Vec<f32> = (0..cin * h * w).map(|_| rnd()).collect();
        let wt: Vec<f32> = (0..cout * cin * 9).map(|_| rnd() * 0.1).collect();
        let conv = Conv3x3 { weight: &wt, bias: None, cin, cout, stride: s };
        let (oh, ow) = (conv.out_size(h), conv.out_size(w));
        let mut y = vec![0.0f32; cout * oh * ow];
        let mut scratch = vec![0.0f32; scratch_len(cin, cout, w, s, 1)];
        let flop = 2.0 * (cout * cin * 9 * oh * ow) as f64;
        for name in paths.split(',') {
            let Some(be) = Backend::from_name(name) else { continue };
            if !be.is_supported() {
                continue;
            }
            // Scalar: a quarter of the rows is enough for a rate.
            let rows = if be == Backend::Scalar { oh / 4 } else { oh };
            let input = Slab::full(&x, cin, h, w).unwrap();
            // Mean over repetitions of at least 0.5 s of thread CPU time (schedstat ticks are coarse).
            let (mut reps, t0) = (0usize, cpu_time());
            while reps == 0 || cpu_time() - t0 < 0.5 {
                let mut out = SlabMut::full(&mut y, cout, oh, ow).unwrap();
                conv3x3_rows_with(
                    Kernels::new(be),
                    &Sequential,
                    &conv,
                    &input,
                    &mut out,
                    Act::Relu,
                    0,
                    rows,
                    &mut scratch,
                )
                .unwrap();
                reps += 1;
            }
            let best = (cpu_time() - t0) / reps as f64;
            let gf = flop * rows as f64 / oh as f64 / best / 1e9;
            // The FMA peak measured right after, in the same conditions (this host is shared).
            #[cfg(target_arch = "x86_64")]
            let now_peak = if be == Backend::Scalar { 0.0 } else { measured_fma_peak(be) };
            #[cfg(not(target_arch = "x86_64"))]
            let now_peak = 0.0;
            let lanes = match be {
                Backend::Avx512 => 16.0,
                Backend::Avx2Fma => 8.0,
                Backend::Neon => 4.0,
                Backend::Scalar => 16.0,
            };
            let peak = 2.0 * lanes * 2.0 * mhz / 1e3;
            let measured = if be == Backend::Scalar {
                String::new()
            } else {
                format!("  {:5.1} % of {now_peak:.1} (measured peak)", 100.0 * gf / now_peak)
            };
            println!(
                "conv3x3 {cin}->{cout} {h}x{w} s{s} {name:>6}: {:8.2} ms/map  {gf:6.1} GFLOP/s  {:5.1} % of {peak:.1} (nominal {} peak){measured}",
                best * 1e3 * oh as f64 / rows as f64,
                100.0 * gf / peak,
                if be == Backend::Scalar { "AVX-512" } else { name },
            );
        }
    }
}

/// Measured FMA peak of one core: dependency-free FMA chains (24 accumulators), GFLOP/s.
#[cfg(target_arch = "x86_64")]
fn measured_fma_peak(be: Backend) -> f64 {
    use std::arch::x86_64::*;
    #[target_feature(enable = "avx512f")]
    unsafe fn z(iters: usize) -> f32 {
        let mut a = [_mm512_set1_ps(1.0); 24];
        let (m, c) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
        for _ in 0..iters {
            for v in a.iter_mut() {
                *v = _mm512_fmadd_ps(*v, m, c);
            }
        }
        let mut s = _mm512_setzero_ps();
        for v in a {
            s = _mm512_add_ps(s, v);
        }
        _mm512_reduce_add_ps(s)
    }
    #[target_feature(enable = "avx2,fma")]
    unsafe fn y(iters: usize) -> f32 {
        let mut a = [_mm256_set1_ps(1.0); 12];
        let (m, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        for _ in 0..iters {
            for v in a.iter_mut() {
                *v = _mm256_fmadd_ps(*v, m, c);
            }
        }
        let mut s = _mm256_setzero_ps();
        for v in a {
            s = _mm256_add_ps(s, v);
        }
        let mut o = [0.0f32; 8];
        _mm256_storeu_ps(o.as_mut_ptr(), s);
        o.iter().sum()
    }
    let iters = 2_000_000;
    let (mut reps, mut sink, t0) = (0usize, 0.0f32, cpu_time());
    while reps == 0 || cpu_time() - t0 < 0.3 {
        // SAFETY: only called for a backend whose features is_supported() confirmed.
        sink += unsafe {
            match be {
                Backend::Avx512 => z(iters),
                _ => y(iters),
            }
        };
        reps += 1;
    }
    let best = (cpu_time() - t0) / reps as f64;
    std::hint::black_box(sink);
    let (lanes, chains) = if be == Backend::Avx512 { (16.0, 24.0) } else { (8.0, 12.0) };
    2.0 * lanes * chains * iters as f64 / best / 1e9
}

#[test]
#[ignore]
#[cfg(target_arch = "x86_64")]
fn fma_peak() {
    for be in [Backend::Avx2Fma, Backend::Avx512] {
        if be.is_supported() {
            println!("{}: measured FMA peak {:.1} GFLOP/s", be.name(), measured_fma_peak(be));
        }
    }
}

/// GFLOP/s of `linear` on the transformer and matching shapes, per path.
#[test]
#[ignore]
fn linear_gflops_per_path() {
    use matchgs_core::kernels::activation::Act;
    use matchgs_core::kernels::gemm::{linear, linear_with, scratch_len};
    let paths = std::env::var("MATCHGS_TIMING_PATHS").unwrap_or_else(|_| "scalar,avx2,avx512,neon".into());
    // (m, k, n): MLP first and second layers (64-token tiles), projections, coarse similarity
    // block, FPN lateral 1x1 on tokens.
    for &(m, k, n) in
        &[(64, 512, 512), (64, 2048, 512), (64, 512, 256), (300, 256, 256), (32, 256, 4800), (256, 256, 4800)]
    {
        let x: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 104729) % 1000) as f32 * 1e-3 - 0.5).collect();
        let mut y = vec![0.0f32; m * n];
        let flop = 2.0 * (m * k * n) as f64;
        for name in paths.split(',') {
            let Some(be) = Backend::from_name(name) else { continue };
            if !be.is_supported() {
                continue;
            }
            let mut scratch = vec![0.0f32; scratch_len(m, k)];
            let packed = std::env::var_os("MATCHGS_TIMING_DOT").is_none();
            let (mut reps, t0) = (0usize, cpu_time());
            while reps == 0 || cpu_time() - t0 < 0.3 {
                if packed {
                    linear_with(Kernels::new(be), &x, m, k, &w, n, None, Act::LeakyRelu(0.01), &mut y, n, &mut scratch)
                        .unwrap();
                } else {
                    linear(Kernels::new(be), &x, m, k, &w, n, None, Act::LeakyRelu(0.01), &mut y, n).unwrap();
                }
                reps += 1;
            }
            let t = (cpu_time() - t0) / reps as f64;
            #[cfg(target_arch = "x86_64")]
            let peak = if be == Backend::Scalar { f64::NAN } else { measured_fma_peak(be) };
            #[cfg(not(target_arch = "x86_64"))]
            let peak = f64::NAN;
            let of_peak = if peak.is_nan() {
                String::new()
            } else {
                format!("  {:5.1} % of {peak:.1} (measured peak)", 100.0 * flop / t / 1e9 / peak)
            };
            println!("linear {m}x{k}x{n} {name:>6}: {:8.3} ms  {:6.1} GFLOP/s{of_peak}", t * 1e3, flop / t / 1e9);
        }
    }
}
