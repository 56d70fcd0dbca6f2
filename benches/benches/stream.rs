//! Frames per second of a stream, as a robot runs visual odometry: every frame's backbone once
//! (`Stream::put`), then its matches against the previous frame (`Stream::match_frames`), with the
//! default model (`models/matchgs_default.mgw` and its int8 twin), at 1 and 2 threads, at
//! 640x480 and 320x240, over a 100-frame sequence of a real photograph seen by a moving camera
//! (`matchgs_benches::trajectory_frames`). This is what `matchgs track` runs.
//!
//! ```text
//! cargo bench -p matchgs-benches --bench stream                        # sequence table + criterion
//! MATCHGS_BENCH_QUICK=1 cargo bench -p matchgs-benches --bench stream  # the sequence table only
//! ```
//!
//! * `MATCHGS_BENCH_SIZES=640x480,320x224` (the default): the frame sizes (sides multiples of 32).
//! * `MATCHGS_BENCH_FRAMES_N=100`: the sequence length; `MATCHGS_BENCH_FRAMES=DIR`: the sorted
//!   images of DIR (resized to each size) instead of the synthetic camera loop.
//! * `MATCHGS_BENCH_WEIGHTS=a.mgw,b.mgw`: other weights files (default: the two default models).
//! * `MATCHGS_BENCH_THREADS=1,2` (default): thread counts.
//! * `MATCHGS_BENCH_QUICK=1`: only the sequence table, no criterion groups.
//!
//! The sequence table gives, per variant, the median and 90th percentile of a frame's time
//! (its backbone plus its pair, the time a robot waits for a frame's matches), the frames per
//! second that median gives, the split between the frame's backbone and the pair, the median
//! match count and the stream's workspace. The first frame (backbone only) is left out. Each
//! criterion sample is one frame step of the same loop, the frames cycling through the sequence.

use std::path::{Path, PathBuf};
use std::time::Instant;

use criterion::{BenchmarkId, Criterion, SamplingMode, Throughput};
use matchgs::threads::ScopedThreads;
use matchgs_benches::{
    cores, cpu_model, env_or, env_secs, load_average, median, parse_model_size, trajectory_frames, PhaseClock,
};
use matchgs_core::{stream_workspace_len, GrayImage, Match, MatchMode, MatchOptions, Model, Parallel, Phase, Stream};
use matchgs_weights::{AlignedVec, WeightsFile};

/// The phases of a pair after the backbone, as the table names them.
const PHASES: [(Phase, &str); 6] = [
    (Phase::Transformer, "transformer"),
    (Phase::Head, "head"),
    (Phase::CoarseMatching, "coarse"),
    (Phase::FineFpn, "fine FPN"),
    (Phase::FineMatching, "fine"),
    (Phase::Refinement, "refine"),
];

/// One frame step: the new frame's backbone into `cur`, then its pair with `prev`.
/// Returns (backbone seconds, pair seconds, the pair's phase seconds, matches).
#[allow(clippy::too_many_arguments)]
fn step(
    stream: &mut Stream,
    frame: &[u8],
    size: (usize, usize),
    cur: usize,
    prev: Option<usize>,
    opts: &MatchOptions,
    out: &mut [Match],
    par: &dyn Parallel,
) -> (f64, f64, [f64; 6], usize) {
    let (w, h) = size;
    let t = Instant::now();
    stream.put(cur, &GrayImage::new(frame, w, h), par).unwrap_or_else(|e| panic!("Stream::put: {e}"));
    let backbone = t.elapsed().as_secs_f64();
    let Some(prev) = prev else { return (backbone, 0.0, [0.0; 6], 0) };
    let t = Instant::now();
    let mut clock = PhaseClock::start(PHASES.map(|(p, _)| p));
    let st = stream
        .match_frames(prev, cur, opts, out, &mut clock, par)
        .unwrap_or_else(|e| panic!("Stream::match_frames: {e}"));
    (backbone, t.elapsed().as_secs_f64(), clock.secs, st.written)
}

fn percentile(v: &[f64], p: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    s.get(((s.len().max(1) - 1) as f64 * p).round() as usize).copied().unwrap_or(f64::NAN)
}

fn weights_files() -> Vec<PathBuf> {
    match std::env::var("MATCHGS_BENCH_WEIGHTS") {
        Ok(list) => list.split(',').map(|s| PathBuf::from(s.trim())).filter(|p| !p.as_os_str().is_empty()).collect(),
        Err(_) => {
            let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
            vec![models.join("matchgs_default.mgw"), models.join("matchgs_default_int8.mgw")]
        }
    }
}

fn list<T>(name: &str, default: &str, parse: impl Fn(&str) -> Option<T>) -> Vec<T> {
    let s = std::env::var(name).unwrap_or_else(|_| default.into());
    s.split(',')
        .map(str::trim)
        .filter(|x| !x.is_empty())
        .map(|x| parse(x).unwrap_or_else(|| panic!("{name}={s:?}: cannot read {x:?}")))
        .collect()
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    let quick = env_or("MATCHGS_BENCH_QUICK", 0usize) > 0;
    let n = env_or("MATCHGS_BENCH_FRAMES_N", 100usize).max(2);
    let sizes = list("MATCHGS_BENCH_SIZES", "640x480,320x224", parse_model_size);
    let threads = list("MATCHGS_BENCH_THREADS", "1,2", |s| s.parse::<usize>().ok().filter(|&t| t >= 1));
    let files = weights_files();
    println!(
        "stream bench: {} ({} cores), load {:.2}; frame = its backbone + its pair with the previous frame",
        cpu_model(),
        cores(),
        load_average().unwrap_or(f64::NAN)
    );
    let mut rows = Vec::new();
    for &(w, h) in &sizes {
        let (frames, what) = trajectory_frames(w, h, n).unwrap_or_else(|e| panic!("frames: {e}"));
        println!("{w}x{h}: {what}");
        for path in &files {
            let bytes = AlignedVec::read_file(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let file = WeightsFile::parse(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let model = Model::from_weights(&file).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let opts = MatchOptions::from_config(model.config(), MatchMode::Full);
            let name = path.file_stem().map_or_else(|| "model".into(), |s| s.to_string_lossy().into_owned());
            for &t in &threads {
                let par = ScopedThreads::new(t);
                let len = stream_workspace_len(model.config(), (h, w), 2, par.tasks())
                    .unwrap_or_else(|e| panic!("{name}: {e}"));
                let mut ws = vec![0u8; len];
                let mut out = vec![Match::default(); (h / 8) * (w / 8)];
                let mut stream =
                    Stream::new(&model, (h, w), 2, par.tasks(), &mut ws).unwrap_or_else(|e| panic!("{name}: {e}"));
                // The sequence, once: frame k goes to slot k % 2, its predecessor is in the other.
                let (mut totals, mut backbones, mut pairs, mut counts) = (vec![], vec![], vec![], vec![]);
                let mut phases: Vec<[f64; 6]> = vec![];
                for (k, f) in frames.iter().enumerate() {
                    let prev = (k > 0).then_some((k + 1) % 2);
                    let (b, p, ph, m) = step(&mut stream, f, (w, h), k % 2, prev, &opts, &mut out, &par);
                    if k > 0 {
                        totals.push(b + p);
                        backbones.push(b);
                        pairs.push(p);
                        counts.push(m as f64);
                        phases.push(ph);
                    }
                }
                let row = format!(
                    "| {w}x{h} | {name} | {t} | {:.0} | {:.0} | **{:.2}** | {:.0} / {:.0} | {:.0} | {:.1} |",
                    1e3 * median(&totals),
                    1e3 * percentile(&totals, 0.9),
                    1.0 / median(&totals),
                    1e3 * median(&backbones),
                    1e3 * median(&pairs),
                    median(&counts),
                    len as f64 / 1e6
                );
                println!("{row}");
                let split: Vec<String> = PHASES
                    .iter()
                    .enumerate()
                    .map(|(i, (_, p))| {
                        format!("{p} {:.0}", 1e3 * median(&phases.iter().map(|x| x[i]).collect::<Vec<_>>()))
                    })
                    .collect();
                println!("    pair phases, median ms: {}", split.join(", "));
                rows.push(row);
                if quick {
                    continue;
                }
                let mut g = c.benchmark_group(format!("stream_{w}x{h}"));
                g.sampling_mode(SamplingMode::Flat)
                    .sample_size(10)
                    .warm_up_time(env_secs("MATCHGS_BENCH_WARMUP", 0.5))
                    .measurement_time(env_secs("MATCHGS_BENCH_TIME", 1.0))
                    .throughput(Throughput::Elements(1));
                let mut k = frames.len();
                g.bench_function(BenchmarkId::new(&name, format!("{t}_threads")), |b| {
                    b.iter(|| {
                        let f = &frames[k % frames.len()];
                        let r = step(&mut stream, f, (w, h), k % 2, Some((k + 1) % 2), &opts, &mut out, &par);
                        k += 1;
                        r
                    })
                });
                g.finish();
            }
        }
    }
    println!();
    println!(
        "| size | weights | threads | median ms a frame | p90 ms | frames/s | backbone / pair ms | matches | workspace MB |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for r in rows {
        println!("{r}");
    }
    c.final_summary();
}
