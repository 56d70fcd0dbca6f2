//! Splat renderer and PLY loader speed (issue 6, "Must show" 3): an 832x832 view of a 1M-Gaussian
//! procedural scene (SH degree 3) with colour and plane depth (one pass gives every output), and
//! loading the same scene's 248 MB PLY (read + parse + prepare).
//!
//! `cargo bench -p matchgs-benches --bench render`; `MATCHGS_BENCH_THREADS` picks the thread count
//! (default 2), `MATCHGS_BENCH_GAUSSIANS` the scene size (default 1,000,000).

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use matchgs_splat::ply;
use matchgs_splat::render::{RenderOptions, Renderer};
use matchgs_splat::scene::Scene;
use matchgs_splat::synth::{room, SynthConfig};

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// This process's user + system CPU time in seconds (Linux `/proc/self/stat`; 0 elsewhere). On a
/// shared machine the wall time depends on the neighbours; CPU time per view does much less.
fn cpu_seconds() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else { return 0.0 };
    let Some(rest) = s.rsplit(')').next() else { return 0.0 };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // Fields 14 and 15 of the full line are the 12th and 13th after the command name.
    (ticks(11) + ticks(12)) / 100.0
}

fn bench(c: &mut Criterion) {
    let threads = env("MATCHGS_BENCH_THREADS", 2);
    let n = env("MATCHGS_BENCH_GAUSSIANS", 1_000_000);
    let cfg = SynthConfig { gaussians: n, width: 832, height: 832, views: 12, ..Default::default() };
    let s = room(&cfg, None).expect("procedural scene");
    let path = std::env::temp_dir().join(format!("matchgs_bench_{}_{}.ply", n, std::process::id()));
    ply::write(&path, &s.gaussians).expect("write PLY");
    let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    let gaussians = s.gaussians.len() as u64;
    let scene = Scene::from_gaussians(s.gaussians);
    let opts = RenderOptions { threads, ..Default::default() };
    let mut r = Renderer::new();

    // A plain summary over every camera of the ring, for Gaussians/s and blended pairs/s.
    r.render(&scene, &s.cameras[0], &opts, None);
    let (mut secs, mut blended, mut phases) = (0.0, 0u64, [0.0f64; 5]);
    let cpu0 = cpu_seconds();
    for cam in &s.cameras {
        let t = Instant::now();
        let f = r.render(&scene, cam, &opts, None);
        secs += t.elapsed().as_secs_f64();
        blended += f.stats.blended;
        for (p, q) in phases.iter_mut().zip(f.timings) {
            *p += q;
        }
    }
    let cpu = cpu_seconds() - cpu0;
    let k = s.cameras.len() as f64;
    eprintln!(
        "render 832x832, {gaussians} Gaussians, {threads} threads: {:.1} ms/view wall, {:.1} ms/view CPU, {:.2e} Gaussians/s, \
         {:.2e} blended pairs/s ({:.1} M pairs/view); phases ms: preprocess {:.1}, sort {:.1}, binning {:.1}, blend {:.1}, untile {:.1}",
        1e3 * secs / k,
        1e3 * cpu / k,
        gaussians as f64 * k / secs,
        blended as f64 / secs,
        blended as f64 / k / 1e6,
        1e3 * phases[0] / k,
        1e3 * phases[1] / k,
        1e3 * phases[2] / k,
        1e3 * phases[3] / k,
        1e3 * phases[4] / k
    );

    let mut g = c.benchmark_group("splat");
    g.sample_size(10);
    g.throughput(Throughput::Elements(gaussians));
    g.bench_function(format!("render_832x832_{n}_gaussians_{threads}_threads"), |b| {
        b.iter(|| r.render(&scene, &s.cameras[0], &opts, None).stats.blended)
    });
    g.throughput(Throughput::Bytes(size));
    g.bench_function(format!("load_ply_{n}_gaussians"), |b| {
        b.iter(|| Scene::from_gaussians(ply::read(&path).expect("read PLY")).len())
    });
    g.finish();
    std::fs::remove_file(&path).ok();
}

criterion_group!(benches, bench);
criterion_main!(benches);
