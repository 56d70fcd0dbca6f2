//! End-to-end matching of one image pair with the released EfficientLoFTR architecture (seeded
//! random weights, fused by the converter exactly as `matchgs convert` fuses a checkpoint), per
//! phase, for every weight precision x thread count x backend that exists.
//!
//! ```text
//! cargo bench -p matchgs-benches --bench end_to_end                        # 640x480, criterion
//! MATCHGS_BENCH_SIZE=320x240 cargo bench -p matchgs-benches --bench end_to_end
//! MATCHGS_BENCH_QUICK=2 cargo bench -p matchgs-benches --bench end_to_end  # 2 timed runs, no criterion
//! ```
//!
//! * `MATCHGS_BENCH_SIZE=WxH` (default 640x480; sides multiples of 32). The scalar kernels take
//!   ~90 s per 640x480 pair, and criterion always takes at least 10 samples after a warm-up run,
//!   so a criterion run at 640x480 lasts ~11 pairs (~17 min scalar); 320x240 is ~4x less.
//! * `MATCHGS_BENCH_QUICK=N`: skip criterion, run the pair N times after one warm-up run and
//!   print the same tables (`N=1` at 640x480 is the cheapest full-size measurement).
//! * `MATCHGS_BENCH_IMAGES=a.png,b.png`: match these (resized to the bench size) instead of the
//!   synthetic textured pair. The fine-matching cost depends on the match count, printed below.
//! * `MATCHGS_BENCH_SAFETENSORS=weights.safetensors`: bench these weights (converted in process
//!   to each precision) instead of the Rust seeded random ones. The Rust random weights are not
//!   conditioned like the Python reference models, so their coarse features are poorly separated
//!   and the coarse matching takes its slow tie path: for representative phase times use the
//!   reference model and the Motorcycle pair that `benches/compare/compare.py --prepare-only
//!   --workdir DIR` writes (`DIR/weights.safetensors`, `DIR/image0.png,DIR/image1.png`). The
//!   default model: `runs/default/model.safetensors` of the training recipe (python/README.md;
//!   give absolute paths: cargo runs benches in `benches/`).
//! * `MATCHGS_BENCH_THRESHOLD`: coarse threshold (default: the weights' 0.2). The seeded random
//!   weights are not trained, so few coarse matches pass 0.2 and the fine matching (~1 GFLOP at
//!   M = 3000 of ~436) is nearly free; `0` keeps every mutual nearest neighbour for a heavier
//!   fine stage.
//! * `MATCHGS_BENCH_FINE=sparse|dense` (default sparse, the library's default): the fine FPN
//!   computes only the row bands the matches' windows read, or every row. The fine_fpn row
//!   counts the work the pass reported doing (`Inspector::fine_fpn_work`), and the header line
//!   gives its share of the dense work.
//! * `MATCHGS_BENCH_TIME` (seconds, default 1): criterion measurement time (kept short: with
//!   flat sampling every sample is one pair anyway). `MATCHGS_BENCH_BACKENDS=scalar,...` filters
//!   the backends.
//!
//! Criterion's throughput is the analytic FLOP count of the dense part of the pair (everything
//! but the fine matching, whose cost depends on the match count; `matchgs_benches::pair_flops`,
//! ~435 GFLOP at 640x480), so `thrpt` reads GFLOP/s. Per-phase times come from
//! `Inspector::phase_done` callbacks of the same runs; the table gives each phase's median, its
//! GFLOP/s and the fraction of the cores' FMA peak (peak x threads; see `matchgs_benches::Peak`).
//!
//! VARIANTS: f32, f16 and int8 weights (converted from the same seeded weights), each at 1 and 2
//! threads (`matchgs::threads::ScopedThreads`, the executor of `matchgs match --threads`). int8
//! runs its 3x3 convolutions on the integer kernel where the backend has one (AVX-512 VNNI, and
//! the scalar twin), else through the f32 kernels with widened weights. A precision the model
//! refuses is skipped with the reason `Model::from_weights` gives.

use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, SamplingMode, Throughput};
use matchgs::threads::ScopedThreads;
use matchgs_benches::{
    backend_name, backends, bench_model, bench_pair, bench_size, core_peak, cores, dtype_name, env_or, env_secs,
    load_average, median, pair_flops, PairFlops, Peak, PhaseClock,
};
use matchgs_convert::TargetDtype;
use matchgs_core::{
    workspace_len_tasks, FineStage, GrayImage, Match, MatchMode, MatchOptions, MatchStats, Model, Phase,
};
use matchgs_weights::WeightsFile;

/// One configuration to bench.
#[derive(Clone, Copy, Debug)]
struct Variant {
    dtype: TargetDtype,
    threads: usize,
}

/// Every variant the issue asks for: three precisions at 1 and 2 threads.
const VARIANTS: &[Variant] = &[
    Variant { dtype: TargetDtype::F32, threads: 1 },
    Variant { dtype: TargetDtype::F32, threads: 2 },
    Variant { dtype: TargetDtype::F16, threads: 1 },
    Variant { dtype: TargetDtype::F16, threads: 2 },
    Variant { dtype: TargetDtype::Int8, threads: 1 },
    Variant { dtype: TargetDtype::Int8, threads: 2 },
];

/// Seed of the random weights (the same for every variant, so precisions compare like for like).
const SEED: u64 = 7;

/// The phases timed; the last, the photometric refinement after the network, runs because the
/// bench uses the library's default options (`MatchOptions::from_config`), as users do.
const PHASES: [(Phase, &str); 7] = [
    (Phase::Backbone, "backbone"),
    (Phase::Transformer, "transformer"),
    (Phase::Head, "head"),
    (Phase::CoarseMatching, "coarse_matching"),
    (Phase::FineFpn, "fine_fpn"),
    (Phase::FineMatching, "fine_matching"),
    (Phase::Refinement, "refinement"),
];

/// Everything one variant needs, allocated once.
struct Setup<'m> {
    model: Model<'m>,
    img: [(Vec<u8>, usize, usize); 2],
    opts: MatchOptions,
    workspace: Vec<u8>,
    out: Vec<Match>,
}

/// One timed pair on `v.threads` threads: `(wall seconds, per-phase seconds, stats, share of the
/// dense fine FPN work computed)`.
fn run_pair(s: &mut Setup, v: &Variant) -> (f64, [f64; 7], MatchStats, f64) {
    let par = ScopedThreads::new(v.threads);
    let g0 = GrayImage::new(&s.img[0].0, s.img[0].1, s.img[0].2);
    let g1 = GrayImage::new(&s.img[1].0, s.img[1].1, s.img[1].2);
    let t = Instant::now();
    let mut clock = PhaseClock::start(PHASES.map(|(p, _)| p));
    let stats = s
        .model
        .match_pair_with(&g0, &g1, &s.opts, &mut s.workspace, &mut s.out, &mut clock, &par)
        .unwrap_or_else(|e| panic!("match_pair failed: {e}"));
    let share = if clock.fpn.1 == 0 { 1.0 } else { clock.fpn.0 as f64 / clock.fpn.1 as f64 };
    (t.elapsed().as_secs_f64(), clock.secs, stats, share)
}

struct Record {
    flops: PairFlops,
    name: String,
    backend: String,
    threads: usize,
    walls: Vec<f64>,
    phases: Vec<[f64; 7]>,
    matches: usize,
    /// Share of the dense fine FPN work the pass computed.
    fpn_share: f64,
    workspace: usize,
    model_bytes: usize,
}

fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let l = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = l.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn report(r: &Record, flops: &PairFlops, peak: &Peak, size: (usize, usize)) {
    let cores_peak = peak.gflops() * r.threads as f64;
    let wall = median(&r.walls);
    println!();
    println!(
        "== end to end {}x{} {} [{}], {} thread(s): median {:.3} s over {} runs; {} matches; fine FPN {:.1} % of dense; workspace {:.1} MB; weights {:.1} MB ==",
        size.0,
        size.1,
        r.name,
        r.backend,
        r.threads,
        wall,
        r.walls.len(),
        r.matches,
        100.0 * r.fpn_share,
        r.workspace as f64 / 1e6,
        r.model_bytes as f64 / 1e6
    );
    // The refinement's work is not counted (its GFLOP column reads 0).
    let per_phase = [
        flops.backbone,
        flops.transformer,
        flops.head,
        flops.coarse_matching,
        flops.fine_fpn * r.fpn_share,
        flops.fine_matching,
        0.0,
    ];
    println!("{:<16} {:>11} {:>7} {:>9} {:>9} {:>8}", "phase", "median ms", "share", "GFLOP", "GFLOP/s", "% peak");
    for (k, (_, name)) in PHASES.iter().enumerate() {
        let t = median(&r.phases.iter().map(|p| p[k]).collect::<Vec<_>>());
        if per_phase[k] == 0.0 && t < 1e-4 {
            continue;
        }
        let gf = per_phase[k] / t / 1e9;
        println!(
            "{:<16} {:>11.1} {:>6.1}% {:>9.2} {:>9.2} {:>7.1}%",
            name,
            t * 1e3,
            100.0 * t / wall,
            per_phase[k] / 1e9,
            gf,
            100.0 * gf / cores_peak
        );
    }
    let computed: f64 = per_phase.iter().sum();
    let gf = computed / wall / 1e9;
    println!(
        "{:<16} {:>11.1} {:>6.1}% {:>9.2} {:>9.2} {:>7.1}%",
        "total",
        wall * 1e3,
        100.0,
        computed / 1e9,
        gf,
        100.0 * gf / cores_peak
    );
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    let (w, h) = bench_size();
    let peak = core_peak();
    let quick: usize = env_or("MATCHGS_BENCH_QUICK", 0usize);
    let (p0, p1, what) = bench_pair(w, h).unwrap_or_else(|e| panic!("{e}"));
    let arch = if std::env::var_os("MATCHGS_BENCH_SAFETENSORS").is_some() {
        "MATCHGS_BENCH_SAFETENSORS weights"
    } else {
        "released architecture"
    };
    eprintln!("end to end {w}x{h}, {arch}, images: {what}");
    eprintln!("{}", peak.describe());
    if let Some(l) = load_average() {
        eprintln!("1-min load average {l:.2} on {} CPUs", cores());
    }
    eprintln!("backends: {}", backends().iter().map(|&b| backend_name(b)).collect::<Vec<_>>().join(", "));
    let mut records = Vec::new();
    for v in VARIANTS {
        let name = format!("{}x{}_{}_t{}", w, h, dtype_name(v.dtype), v.threads);
        let bytes = match bench_model(SEED, v.dtype) {
            Ok((b, what)) => {
                eprintln!("{name}: weights {what}");
                b
            }
            Err(e) => {
                eprintln!("skipped {name}: {e}");
                continue;
            }
        };
        let file = match WeightsFile::parse(bytes.as_slice()) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("skipped {name}: weights file: {e}");
                continue;
            }
        };
        let model = match Model::from_weights(&file) {
            Ok(m) => m,
            Err(e) => {
                eprintln!("skipped {name}: the model refuses these weights: {e}");
                continue;
            }
        };
        let cfg = *model.config();
        let threshold = env_or("MATCHGS_BENCH_THRESHOLD", cfg.threshold);
        eprintln!("{name}: coarse threshold {threshold} (MATCHGS_BENCH_THRESHOLD)");
        let ws_len = workspace_len_tasks(&cfg, (h, w), (h, w), v.threads).unwrap_or_else(|e| panic!("workspace: {e}"));
        let dense = pair_flops(&cfg, w, h, 0);
        let fine = match std::env::var("MATCHGS_BENCH_FINE").as_deref() {
            Ok("dense") => FineStage::Dense,
            _ => FineStage::Sparse,
        };
        for be in backends() {
            let mut m = model;
            m.set_kernels(be);
            let mut s = Setup {
                model: m,
                img: [(p0.clone(), w, h), (p1.clone(), w, h)],
                opts: MatchOptions { threshold, fine, ..MatchOptions::from_config(&cfg, MatchMode::Full) },
                workspace: vec![0u8; ws_len],
                out: vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; (h / 8) * (w / 8)],
            };
            let mut walls = Vec::new();
            let mut phases = Vec::new();
            let (mut matches, mut fpn_share) = (0usize, 1.0);
            if quick > 0 {
                let _ = run_pair(&mut s, v); // warm-up
                for _ in 0..quick {
                    let (t, p, st, share) = run_pair(&mut s, v);
                    walls.push(t);
                    phases.push(p);
                    (matches, fpn_share) = (st.written, share);
                }
            } else {
                let mut g = c.benchmark_group("end_to_end");
                g.sample_size(10)
                    .warm_up_time(Duration::from_millis(1))
                    .measurement_time(env_secs("MATCHGS_BENCH_TIME", 1.0))
                    .sampling_mode(SamplingMode::Flat)
                    .throughput(Throughput::Elements(dense.dense() as u64));
                g.bench_function(BenchmarkId::new(&name, backend_name(be)), |b| {
                    b.iter_custom(|iters| {
                        let mut total = Duration::ZERO;
                        for _ in 0..iters {
                            let (t, p, st, share) = run_pair(&mut s, v);
                            walls.push(t);
                            phases.push(p);
                            (matches, fpn_share) = (st.written, share);
                            total += Duration::from_secs_f64(t);
                        }
                        total
                    })
                });
                g.finish();
                // The first call is criterion's warm-up: keep it out of the medians.
                if walls.len() > 1 {
                    walls.remove(0);
                    phases.remove(0);
                }
            }
            if !walls.is_empty() {
                records.push(Record {
                    flops: pair_flops(&cfg, w, h, matches),
                    name: name.clone(),
                    backend: backend_name(be),
                    threads: v.threads,
                    walls,
                    phases,
                    matches,
                    fpn_share,
                    workspace: ws_len,
                    model_bytes: bytes.as_slice().len(),
                });
            }
        }
    }
    for r in &records {
        report(r, &r.flops, &peak, (w, h));
    }
    if let Some(mb) = peak_rss_mb() {
        println!("\nbench process peak RSS {mb:.0} MB (every variant's weights and workspace, plus criterion)");
    }
    c.final_summary();
}
