//! The dataset writer (`matchgs datagen run`) and the evaluator (`matchgs datagen eval`).
//!
//! The layout is documented in `docs/datagen.md`. Three stages, each resumable:
//! 1. **plan**: sample novel views around the training views and run the pre-rendering check;
//!    writes `config.json`, `views.json`, `intrinsics.npy`, `poses.npy`, `check_stats.npy`. Every
//!    shard computes the same plan (deterministic from the seed) and writes it atomically.
//! 2. **views**: render the views of this shard (`--shard i/n` or a view range); a view is finished
//!    when `meta/NNNNNN.json` exists (written last), finished views are skipped.
//! 3. **pairs**: once every view is finished: pair selection by co-visibility, overlaps, the
//!    Gaussian feature export, the report and the contact sheet.
//!
//! Every file is written to a temporary name and renamed, so an interrupted run leaves either the
//! old state or the new file, never a partial one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::camera::{self, Camera};
use super::corr::{self, DepthView, Pair, TableI, TableISum};
use super::features;
use super::image_io::{write_atomic, Rgb8};
use super::ply;
use super::render::{DepthMode, Frame, RenderOptions, Renderer};
use super::rng::Rng;
use super::scene::{self, Scene};
use super::views::{self, CheckConfig, CheckReference, CheckStats, SamplingConfig};
use super::{serr, Result, SplatError};
use crate::npy;

mod eval;
mod sheet;
pub use eval::{evaluate, read_geometry, AnalyticErrors, EvalReport, EvalRow};

/// Which pixels get a depth (all others are exactly 0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Validity {
    /// Minimum accumulated alpha.
    pub alpha_min: f64,
    /// Minimum |Σ w n| / Σ w: blended normals that disagree (edges between planes, floaters) fail.
    pub coherence_min: f64,
    /// Maximum angle between the blended normal and the viewing ray (PGSR's depth filter: 80°).
    pub grazing_max_deg: f64,
}

impl Default for Validity {
    fn default() -> Self {
        Validity { alpha_min: 0.9, coherence_min: 0.9, grazing_max_deg: 80.0 }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairConfig {
    /// Minimum co-visibility |V_i ∩ V_j| / min(|V_i|, |V_j|) of contributing Gaussians to consider a pair.
    pub covisibility_min: f64,
    /// Accepted range of the depth-warp overlap min(o_ij, o_ji).
    pub overlap_min: f64,
    pub overlap_max: f64,
    /// Each view takes part in at most this many pairs.
    pub per_view: usize,
}

impl Default for PairConfig {
    fn default() -> Self {
        PairConfig { covisibility_min: 0.05, overlap_min: 0.1, overlap_max: 0.9, per_view: 4 }
    }
}

/// Everything that determines the dataset's content (stored as `config.json`; a re-run with a
/// different configuration into the same folder is refused).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetConfig {
    pub scene: PathBuf,
    pub cameras: PathBuf,
    /// Resolution factor applied to the training cameras.
    pub image_scale: f64,
    /// Novel views per training view (0: training views only).
    pub novel_per_view: usize,
    /// Candidates tried per novel view before giving up on it.
    pub max_tries: usize,
    pub sampling: SamplingConfig,
    pub check: CheckConfig,
    pub render: RenderOptions,
    pub depth: DepthMode,
    pub validity: Validity,
    /// Relative depth-consistency ε of the ground-truth warp (overlaps, contact sheet, report).
    pub gt_eps: f64,
    pub pairs: PairConfig,
    /// Write the Gaussian feature export.
    pub features: bool,
    /// Finest voxel size; None = 1/256 of the scene's largest side.
    pub voxel_size: Option<f64>,
    /// Also write `depths_alpha/`, `depths_dominant/`, `depths_plane/` (for Table I).
    pub all_depths: bool,
    /// Also write `normals/` and `alpha/` per view.
    pub extras: bool,
    pub seed: u64,
    /// Exact geometry (procedural scenes), used by `eval`.
    pub geometry: Option<PathBuf>,
}

impl DatasetConfig {
    pub fn new(scene: PathBuf, cameras: PathBuf) -> DatasetConfig {
        DatasetConfig {
            scene,
            cameras,
            image_scale: 1.0,
            novel_per_view: 1,
            max_tries: 8,
            sampling: SamplingConfig::default(),
            check: CheckConfig::default(),
            render: RenderOptions::default(),
            depth: DepthMode::Plane,
            validity: Validity::default(),
            gt_eps: 0.05,
            pairs: PairConfig::default(),
            features: true,
            voxel_size: None,
            all_depths: false,
            extras: false,
            seed: 0,
            geometry: None,
        }
    }
}

/// One planned view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewPlan {
    pub index: usize,
    /// "train" or "novel".
    pub source: String,
    /// The training view it comes from.
    pub base: usize,
    pub camera: Camera,
    /// Φ of the check render.
    pub check: CheckStats,
    /// Candidates drawn for this slot (1 for training views).
    pub tries: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub views: Vec<ViewPlan>,
    pub reference_mean: [f64; 4],
    pub reference_sd: [f64; 4],
    pub candidates: usize,
    pub rejected: usize,
    /// Rejections by statistic.
    pub rejected_on: BTreeMap<String, usize>,
    /// Novel slots for which no candidate passed.
    pub slots_failed: usize,
    pub extent: f64,
    pub mean_translation: f64,
}

/// What a run does besides the configuration.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Render only these view indices (None: all).
    pub views: Option<std::ops::Range<usize>>,
    /// `(i, n)`: render the i-th of n contiguous blocks of views.
    pub shard: Option<(usize, usize)>,
    /// Skip the pairs stage.
    pub views_only: bool,
    /// Show progress bars.
    pub progress: bool,
    pub threads: usize,
}

/// Summary returned by [`run`].
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RunSummary {
    pub views_total: usize,
    pub views_rendered: usize,
    pub views_skipped: usize,
    pub pairs: Option<usize>,
}

pub fn view_name(i: usize) -> String {
    format!("{i:06}")
}

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| serr!("cannot create {}: {e}", p.display()))
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let s = serde_json::to_string_pretty(v).map_err(|e| serr!("JSON encoding failed: {e}"))?;
    write_atomic(path, s.as_bytes())
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let b = std::fs::read(path).map_err(|e| serr!("cannot read {}: {e}", path.display()))?;
    serde_json::from_slice(&b).map_err(|e| serr!("{}: {e}", path.display()))
}

/// `.npy` output through [`write_atomic`] (a temporary name unique to this process, so shards that
/// race on the shared plan arrays never interleave; `npy::write` uses one fixed temporary name).
fn npy_write<T: npy::NpyElement>(path: &Path, data: &[T], shape: &[usize]) -> Result<()> {
    write_atomic(path, &npy::to_bytes(data, shape).map_err(|e| serr!("{}: {e}", path.display()))?)
}

/// Loads the scene (PLY) and the training cameras of a configuration.
pub fn load_inputs(cfg: &DatasetConfig) -> Result<(Scene, Vec<Camera>)> {
    let g = ply::read(&cfg.scene)?;
    let cams = camera::load_cameras(&cfg.cameras)?;
    let cams = if cfg.image_scale != 1.0 { cams.iter().map(|c| c.resized(cfg.image_scale)).collect() } else { cams };
    Ok((Scene::from_gaussians(g), cams))
}

/// The per-view validity mask applied to every depth kind.
pub fn valid_mask(frame: &Frame, cam: &Camera, v: &Validity) -> Vec<bool> {
    let cos_max = v.grazing_max_deg.to_radians().cos();
    let (w, h) = (frame.width, frame.height);
    let mut out = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let a = frame.alpha[p] as f64;
            if !(a >= v.alpha_min) {
                continue;
            }
            let ns = &frame.normal_sum[p * 3..p * 3 + 3];
            let nl = ((ns[0] * ns[0] + ns[1] * ns[1] + ns[2] * ns[2]) as f64).sqrt();
            if nl / a < v.coherence_min {
                continue;
            }
            let r = cam.ray(x as f64, y as f64).normalize();
            let c = (ns[0] as f64 * r[0] + ns[1] as f64 * r[1] + ns[2] as f64 * r[2]).abs() / nl;
            out[p] = c >= cos_max;
        }
    }
    out
}

/// The depth of `mode` with `mask` applied: exactly 0 where invalid or non-finite.
pub fn masked_depth(frame: &Frame, mode: DepthMode, mask: &[bool]) -> Vec<f32> {
    frame.depth(mode).iter().zip(mask).map(|(&d, &m)| if m && d > 0.0 && d.is_finite() { d } else { 0.0 }).collect()
}

fn check_render(
    r: &mut Renderer,
    scene: &Scene,
    cam: &Camera,
    cfg: &DatasetConfig,
    opts: &RenderOptions,
    extent: f64,
) -> CheckStats {
    let small = cam.resized(cfg.check.check_scale);
    let f = r.render(scene, &small, opts, None);
    views::check_stats(f, cfg.depth, cfg.check.tau_alpha, cfg.check.tau_near * extent)
}

/// Stage 1: the view plan (novel-view sampling with the pre-rendering check).
pub fn make_plan(scene: &Scene, train: &[Camera], cfg: &DatasetConfig, threads: usize, progress: bool) -> Plan {
    let opts = RenderOptions { threads, ..cfg.render.clone() };
    let extent = scene::camera_extent(train);
    let mean_t = views::mean_translation(train);
    let mut r = Renderer::new();
    let bar = progress_bar(progress, (train.len() * (1 + cfg.novel_per_view)) as u64, "check");
    let train_stats: Vec<CheckStats> = train
        .iter()
        .map(|c| {
            bar.inc(1);
            check_render(&mut r, scene, c, cfg, &opts, extent)
        })
        .collect();
    // Candidates per (training view, slot), drawn from an independent stream per slot.
    let mut cands: Vec<Vec<(Camera, Option<CheckStats>)>> = Vec::new();
    for (i, base) in train.iter().enumerate() {
        for k in 0..cfg.novel_per_view {
            let mut rng = Rng::derive(cfg.seed, 0x4e56, (i * 10_000 + k) as u64);
            let slot = (0..cfg.max_tries.max(1))
                .map(|_| (views::sample_novel(base, &cfg.sampling, mean_t, &mut rng, &format!("novel_{i}_{k}")), None))
                .collect();
            cands.push(slot);
        }
    }
    let (mean, sd) = match cfg.check.reference {
        CheckReference::Train => views::reference_stats(&train_stats),
        CheckReference::Candidates => {
            let mut all = Vec::new();
            for slot in cands.iter_mut() {
                for c in slot.iter_mut() {
                    let s = check_render(&mut r, scene, &c.0, cfg, &opts, extent);
                    c.1 = Some(s);
                    all.push(s);
                }
            }
            views::reference_stats(&all)
        }
    };
    let mut plan = Plan {
        views: Vec::new(),
        reference_mean: mean,
        reference_sd: sd,
        candidates: 0,
        rejected: 0,
        rejected_on: BTreeMap::new(),
        slots_failed: 0,
        extent,
        mean_translation: mean_t,
    };
    for (i, c) in train.iter().enumerate() {
        let mut cam = c.clone();
        cam.name = c.name.clone();
        plan.views.push(ViewPlan {
            index: 0,
            source: "train".into(),
            base: i,
            camera: cam,
            check: train_stats[i],
            tries: 1,
        });
    }
    for (si, slot) in cands.iter_mut().enumerate() {
        let base = si / cfg.novel_per_view.max(1);
        let mut accepted = None;
        for (tries, c) in slot.iter_mut().enumerate() {
            let s = match c.1 {
                Some(s) => s,
                None => check_render(&mut r, scene, &c.0, cfg, &opts, extent),
            };
            plan.candidates += 1;
            let bad = views::rejected_on(&s, &mean, &sd, cfg.check.sigma);
            if bad.is_empty() {
                accepted = Some((c.0.clone(), s, tries + 1));
                break;
            }
            plan.rejected += 1;
            for b in bad {
                *plan.rejected_on.entry(b.to_string()).or_default() += 1;
            }
        }
        bar.inc(1);
        match accepted {
            Some((cam, s, tries)) => {
                plan.views.push(ViewPlan { index: 0, source: "novel".into(), base, camera: cam, check: s, tries })
            }
            None => plan.slots_failed += 1,
        }
    }
    bar.finish_and_clear();
    for (i, v) in plan.views.iter_mut().enumerate() {
        v.index = i;
        if v.source == "novel" {
            v.camera.name = format!("{}.png", view_name(i));
        }
    }
    plan
}

fn progress_bar(show: bool, len: u64, what: &str) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(len);
    b.set_style(
        indicatif::ProgressStyle::with_template("{prefix:>6} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    b.set_prefix(what.to_string());
    b
}

/// Checks `config.json` against `cfg` (refusing a different configuration) or writes it.
fn ensure_config(out: &Path, cfg: &DatasetConfig) -> Result<()> {
    let p = out.join("config.json");
    if p.exists() {
        let old: DatasetConfig = read_json(&p)?;
        if old != *cfg {
            return Err(serr!(
                "{} was made with a different configuration (see its config.json): use another --out folder, or delete it",
                out.display()
            ));
        }
        return Ok(());
    }
    write_json(&p, cfg)
}

fn write_plan_arrays(out: &Path, plan: &Plan) -> Result<()> {
    let n = plan.views.len();
    let mut k: Vec<f64> = Vec::with_capacity(n * 9);
    let mut poses: Vec<f64> = Vec::with_capacity(n * 16);
    let mut stats: Vec<f64> = Vec::with_capacity(n * 4);
    for v in &plan.views {
        k.extend(v.camera.k().iter().flatten());
        poses.extend(v.camera.pose().iter().flatten());
        stats.extend(v.check.as_array());
    }
    npy_write(&out.join("intrinsics.npy"), &k, &[n, 3, 3])?;
    npy_write(&out.join("poses.npy"), &poses, &[n, 4, 4])?;
    npy_write(&out.join("check_stats.npy"), &stats, &[n, 4])
}

/// Per-view metadata, written last (its presence marks the view finished).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ViewMeta {
    pub index: usize,
    pub name: String,
    pub source: String,
    pub width: usize,
    pub height: usize,
    pub valid_fraction: f64,
    pub stats: super::render::FrameStats,
    pub render_seconds: f64,
}

/// The files of view `i` that must exist for it to count as finished.
fn view_files(out: &Path, i: usize, cfg: &DatasetConfig) -> Vec<PathBuf> {
    let n = view_name(i);
    let mut v = vec![
        out.join("images").join(format!("{n}.png")),
        out.join("depths").join(format!("{n}.npy")),
        out.join("visible").join(format!("{n}.npy")),
    ];
    if cfg.all_depths {
        for m in DepthMode::ALL {
            v.push(out.join(format!("depths_{}", m.name())).join(format!("{n}.npy")));
        }
    }
    if cfg.extras {
        v.push(out.join("normals").join(format!("{n}.npy")));
        v.push(out.join("alpha").join(format!("{n}.npy")));
    }
    v.push(out.join("meta").join(format!("{n}.json")));
    v
}

pub fn view_done(out: &Path, i: usize, cfg: &DatasetConfig) -> bool {
    view_files(out, i, cfg).iter().all(|p| p.exists())
}

fn render_view(
    r: &mut Renderer,
    scene: &Scene,
    v: &ViewPlan,
    cfg: &DatasetConfig,
    opts: &RenderOptions,
    out: &Path,
) -> Result<()> {
    let t0 = Instant::now();
    let cam = &v.camera;
    let frame = r.render(scene, cam, opts, None);
    let secs = t0.elapsed().as_secs_f64();
    let (w, h) = (frame.width, frame.height);
    let n = view_name(v.index);
    let mask = valid_mask(frame, cam, &cfg.validity);
    let depth = masked_depth(frame, cfg.depth, &mask);
    Rgb8::from_f32(w, h, &frame.color).write_png(&out.join("images").join(format!("{n}.png")))?;
    npy_write(&out.join("depths").join(format!("{n}.npy")), &depth, &[h, w])?;
    if cfg.all_depths {
        for m in DepthMode::ALL {
            let d = masked_depth(frame, m, &mask);
            npy_write(&out.join(format!("depths_{}", m.name())).join(format!("{n}.npy")), &d, &[h, w])?;
        }
    }
    if cfg.extras {
        npy_write(&out.join("normals").join(format!("{n}.npy")), &frame.normals(), &[h, w, 3])?;
        npy_write(&out.join("alpha").join(format!("{n}.npy")), &frame.alpha, &[h, w])?;
    }
    let ids: Vec<i32> = frame.contributing_ids().into_iter().map(|g| g as i32).collect();
    npy_write(&out.join("visible").join(format!("{n}.npy")), &ids, &[ids.len()])?;
    let meta = ViewMeta {
        index: v.index,
        name: cam.name.clone(),
        source: v.source.clone(),
        width: w,
        height: h,
        valid_fraction: depth.iter().filter(|&&d| d > 0.0).count() as f64 / (w * h).max(1) as f64,
        stats: frame.stats,
        render_seconds: secs,
    };
    write_json(&out.join("meta").join(format!("{n}.json")), &meta)
}

/// Runs (or resumes) the dataset generation into `out`.
pub fn run(cfg: &DatasetConfig, out: &Path, ro: &RunOptions) -> Result<RunSummary> {
    mkdir(out)?;
    ensure_config(out, cfg)?;
    let (scene, train) = load_inputs(cfg)?;
    if scene.is_empty() {
        return Err(serr!("{}: the scene has no Gaussians", cfg.scene.display()));
    }
    let plan_path = out.join("views.json");
    let plan: Plan = if plan_path.exists() {
        read_json(&plan_path)?
    } else {
        let p = make_plan(&scene, &train, cfg, ro.threads, ro.progress);
        write_plan_arrays(out, &p)?;
        write_json(&plan_path, &p)?;
        p
    };
    let n = plan.views.len();
    let mut range = 0..n;
    if let Some((i, k)) = ro.shard {
        if k == 0 || i >= k {
            return Err(serr!("bad shard {i}/{k}: need 0 <= i < n"));
        }
        range = (i * n / k)..((i + 1) * n / k);
    }
    if let Some(r) = &ro.views {
        range = r.start.max(range.start)..r.end.min(range.end);
    }
    let mut dirs = vec!["images", "depths", "visible", "meta"];
    if cfg.extras {
        dirs.extend(["normals", "alpha"]);
    }
    for d in dirs {
        mkdir(&out.join(d))?;
    }
    if cfg.all_depths {
        for m in DepthMode::ALL {
            mkdir(&out.join(format!("depths_{}", m.name())))?;
        }
    }
    let opts = RenderOptions { threads: ro.threads, ..cfg.render.clone() };
    let mut r = Renderer::new();
    let mut summary = RunSummary { views_total: n, ..Default::default() };
    let todo: Vec<usize> = range.clone().filter(|&i| !view_done(out, i, cfg)).collect();
    summary.views_skipped = range.len() - todo.len();
    let bar = progress_bar(ro.progress, todo.len() as u64, "render");
    for &i in &todo {
        render_view(&mut r, &scene, &plan.views[i], cfg, &opts, out)?;
        summary.views_rendered += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let partial = ro.shard.is_some() || ro.views.is_some();
    if ro.views_only || partial {
        return Ok(summary);
    }
    let missing = (0..n).filter(|&i| !view_done(out, i, cfg)).count();
    if missing > 0 {
        return Err(serr!("{missing} of {n} views are not finished: run the remaining shards first"));
    }
    summary.pairs = Some(pairs_stage(&scene, &plan, cfg, out, ro)?);
    Ok(summary)
}

fn load_depth(out: &Path, dir: &str, i: usize) -> Result<Vec<f32>> {
    let p = out.join(dir).join(format!("{}.npy", view_name(i)));
    npy::read::<f32>(&p).map(|(d, _)| d).map_err(SplatError)
}

/// A depth map and camera at 1/`s` resolution (nearest samples), for cheap overlap estimates.
fn low_res(cam: &Camera, depth: &[f32], s: usize) -> (Camera, Vec<f32>) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (lw, lh) = ((w / s).max(1), (h / s).max(1));
    let mut d = vec![0f32; lw * lh];
    for y in 0..lh {
        for x in 0..lw {
            d[y * lw + x] = depth[((y * s + s / 2).min(h - 1)) * w + (x * s + s / 2).min(w - 1)];
        }
    }
    let c = Camera {
        width: lw as u32,
        height: lh as u32,
        fx: cam.fx / s as f64,
        fy: cam.fy / s as f64,
        cx: (cam.cx + 0.5) / s as f64 - 0.5,
        cy: (cam.cy + 0.5) / s as f64 - 0.5,
        ..cam.clone()
    };
    (c, d)
}

/// The scene report (`report.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Report {
    pub scene: String,
    pub gaussians: usize,
    pub sh_degree: u32,
    pub extent: f64,
    pub views: usize,
    pub train_views: usize,
    pub novel_views: usize,
    pub candidates: usize,
    pub rejected: usize,
    pub rejected_on: BTreeMap<String, usize>,
    pub slots_failed: usize,
    pub check_reference_mean: [f64; 4],
    pub check_reference_sd: [f64; 4],
    pub mean_valid_fraction: f64,
    pub mean_render_seconds: f64,
    pub pairs: usize,
    pub overlap_histogram: Vec<(f64, usize)>,
    pub voxel_size: Option<f64>,
    pub voxel_origin: Option<[f64; 3]>,
    /// Table I of the stored depth over all pairs (both directions, every 4th pixel).
    pub table_i: TableI,
}

fn pairs_stage(scene: &Scene, plan: &Plan, cfg: &DatasetConfig, out: &Path, ro: &RunOptions) -> Result<usize> {
    let n = plan.views.len();
    let words = scene.len().div_ceil(64);
    // Co-visibility from the contributing-Gaussian sets.
    let mut sets: Vec<Vec<u64>> = Vec::with_capacity(n);
    let mut counts = Vec::with_capacity(n);
    for i in 0..n {
        let p = out.join("visible").join(format!("{}.npy", view_name(i)));
        let (ids, _) = npy::read::<i32>(&p).map_err(SplatError)?;
        let mut b = vec![0u64; words];
        for &g in &ids {
            let g = g as usize;
            if g < scene.len() {
                b[g >> 6] |= 1 << (g & 63);
            }
        }
        counts.push(ids.len());
        sets.push(b);
    }
    let mut cand: Vec<(f64, usize, usize)> = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            let inter: u32 = sets[i].iter().zip(&sets[j]).map(|(a, b)| (a & b).count_ones()).sum();
            let c = inter as f64 / counts[i].min(counts[j]).max(1) as f64;
            if c >= cfg.pairs.covisibility_min {
                cand.push((c, i, j));
            }
        }
    }
    cand.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let lows: Vec<(Camera, Vec<f32>)> = (0..n)
        .map(|i| load_depth(out, "depths", i).map(|d| low_res(&plan.views[i].camera, &d, 4)))
        .collect::<Result<_>>()?;
    let mut per_view = vec![0usize; n];
    let mut pairs: Vec<(usize, usize, f32)> = Vec::new();
    let bar = progress_bar(ro.progress, cand.len() as u64, "pairs");
    for &(_, i, j) in &cand {
        bar.inc(1);
        if per_view[i] >= cfg.pairs.per_view || per_view[j] >= cfg.pairs.per_view {
            continue;
        }
        let a = DepthView { cam: &lows[i].0, depth: &lows[i].1 };
        let b = DepthView { cam: &lows[j].0, depth: &lows[j].1 };
        let o = Pair::new(a, b).overlap(cfg.gt_eps, 1).min(Pair::new(b, a).overlap(cfg.gt_eps, 1));
        if o >= cfg.pairs.overlap_min && o <= cfg.pairs.overlap_max {
            per_view[i] += 1;
            per_view[j] += 1;
            pairs.push((i, j, o as f32));
        }
    }
    bar.finish_and_clear();
    let flat: Vec<i64> = pairs.iter().flat_map(|p| [p.0 as i64, p.1 as i64]).collect();
    npy_write(&out.join("pairs.npy"), &flat, &[pairs.len(), 2])?;
    let ov: Vec<f32> = pairs.iter().map(|p| p.2).collect();
    npy_write(&out.join("overlaps.npy"), &ov, &[pairs.len()])?;

    // Gaussian features.
    let (mut vsize, mut vorigin) = (None, None);
    if cfg.features {
        let fpath = out.join("gaussians.npy");
        if !fpath.exists() {
            let f = features::gaussian_features(scene, plan.extent);
            npy_write(&fpath, &f, &[scene.len(), features::FEATURE_DIM])?;
        }
        let size = cfg.voxel_size.unwrap_or_else(|| features::default_voxel_size(scene));
        let (vox, origin) = features::voxel_indices(scene, size);
        let vpath = out.join("gaussian_voxels.npy");
        if !vpath.exists() {
            npy_write(&vpath, &vox, &[scene.len(), features::VOXEL_SCALES, 3])?;
        }
        vsize = Some(size);
        vorigin = Some(origin);
        mkdir(&out.join("pair_gaussians"))?;
        for (k, &(i, j, _)) in pairs.iter().enumerate() {
            let p = out.join("pair_gaussians").join(format!("{}.npy", view_name(k)));
            if p.exists() {
                continue;
            }
            let mut ids = Vec::new();
            for (w, (a, b)) in sets[i].iter().zip(&sets[j]).enumerate() {
                let mut bits = a | b;
                while bits != 0 {
                    ids.push((w * 64) as i32 + bits.trailing_zeros() as i32);
                    bits &= bits - 1;
                }
            }
            npy_write(&p, &ids, &[ids.len()])?;
        }
    }

    // Report: Table I of the stored depth, contact sheet.
    let mut sum = TableISum::default();
    let mut full: BTreeMap<usize, Vec<f32>> = BTreeMap::new();
    let get = |i: usize, full: &mut BTreeMap<usize, Vec<f32>>| -> Result<()> {
        if let std::collections::btree_map::Entry::Vacant(e) = full.entry(i) {
            e.insert(load_depth(out, "depths", i)?);
        }
        Ok(())
    };
    for &(i, j, _) in pairs.iter().take(64) {
        get(i, &mut full)?;
        get(j, &mut full)?;
        let a = DepthView { cam: &plan.views[i].camera, depth: &full[&i] };
        let b = DepthView { cam: &plan.views[j].camera, depth: &full[&j] };
        sum.add(corr::table_i_pair(&Pair::new(a, b), 0.2, 4));
        sum.add(corr::table_i_pair(&Pair::new(b, a), 0.2, 4));
        if full.len() > 16 {
            full.clear();
        }
    }
    let metas: Vec<ViewMeta> =
        (0..n).map(|i| read_json(&out.join("meta").join(format!("{}.json", view_name(i))))).collect::<Result<_>>()?;
    let mut hist = [0usize; 10];
    for p in &pairs {
        hist[((p.2 * 10.0) as usize).min(9)] += 1;
    }
    let report = Report {
        scene: cfg.scene.display().to_string(),
        gaussians: scene.len(),
        sh_degree: scene.sh_degree,
        extent: plan.extent,
        views: n,
        train_views: plan.views.iter().filter(|v| v.source == "train").count(),
        novel_views: plan.views.iter().filter(|v| v.source == "novel").count(),
        candidates: plan.candidates,
        rejected: plan.rejected,
        rejected_on: plan.rejected_on.clone(),
        slots_failed: plan.slots_failed,
        check_reference_mean: plan.reference_mean,
        check_reference_sd: plan.reference_sd,
        mean_valid_fraction: metas.iter().map(|m| m.valid_fraction).sum::<f64>() / n.max(1) as f64,
        mean_render_seconds: metas.iter().map(|m| m.render_seconds).sum::<f64>() / n.max(1) as f64,
        pairs: pairs.len(),
        overlap_histogram: hist.iter().enumerate().map(|(k, &c)| (k as f64 / 10.0, c)).collect(),
        voxel_size: vsize,
        voxel_origin: vorigin,
        table_i: sum.finish(),
    };
    write_json(&out.join("report.json"), &report)?;
    sheet::contact_sheet(out, plan, &pairs, cfg)?;
    Ok(pairs.len())
}
