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
//!
//! Reliability (docs/reliability.md): the configuration is validated and the memory estimated
//! before anything is written; the folder is locked ([`lock`]); every view's files are recorded
//! with size and CRC-32 in its `meta/` file, and the finished dataset in `manifest.json`
//! ([`manifest`]); a resume re-checks what it skips and renders damaged views again; [`verify()`]
//! checks a whole dataset.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::appearance::{self, AppearanceConfig, Shader};
use super::camera::{self, Camera};
use super::image_io::write_atomic;
use super::ply;
use super::render::{DepthMode, Frame, RenderOptions, Renderer};
use super::rng::Rng;
use super::scene::{self, Scene};
use super::views::{self, CheckConfig, CheckReference, CheckStats, SamplingConfig};
use super::{serr, Result};
use crate::{features, npy};

mod eval;
pub mod lock;
pub mod manifest;
mod pairs;
mod sheet;
pub mod stats;
pub mod validate;
pub mod verify;
mod view;
pub use eval::{evaluate, read_geometry, AnalyticErrors, EvalReport, EvalRow};
pub use lock::{DatasetLock, LockMode};
pub use manifest::{FileRecord, Manifest};
use pairs::load_depth;
pub use pairs::Report;
pub use stats::{find_datasets, write_stats, StatsOptions, StatsReport};
pub use validate::{estimate_memory, MemoryEstimate};
pub use verify::{verify, VerifyReport};
pub use view::{view_done, view_files, view_state, ViewMeta, ViewState};

use manifest::MANIFEST_FILE;

/// The lighting states of a run with `--appearance`.
pub const LIGHTS_FILE: &str = "lights.json";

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
    /// Per-view lighting and camera response (`--appearance`); left out of `config.json` when it
    /// is the default (off), so older datasets keep their bytes and resume.
    #[serde(default, skip_serializing_if = "AppearanceConfig::is_default")]
    pub appearance: AppearanceConfig,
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
            appearance: AppearanceConfig::default(),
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
    /// Refuse to start when the estimated peak memory ([`estimate_memory`]) exceeds this many bytes.
    pub memory_limit: Option<u64>,
}

/// Summary returned by [`run`].
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RunSummary {
    pub views_total: usize,
    pub views_rendered: usize,
    pub views_skipped: usize,
    pub pairs: Option<usize>,
    /// Finished views whose files did not match their records, rendered again (one line each).
    #[serde(default)]
    pub repaired: Vec<String>,
    /// Temporary files of an interrupted run, removed.
    #[serde(default)]
    pub temporaries_removed: Vec<String>,
    /// The estimated peak memory.
    #[serde(default)]
    pub estimated_memory: u64,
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
    write_atomic(path, &npy_bytes(path, data, shape)?)
}

fn npy_bytes<T: npy::NpyElement>(path: &Path, data: &[T], shape: &[usize]) -> Result<Vec<u8>> {
    npy::to_bytes(data, shape).map_err(|e| serr!("{}: {e}", path.display()))
}

/// Writes `bytes` unless the file already holds exactly them (a resume repairs, never rewrites).
fn write_if_changed(path: &Path, bytes: &[u8]) -> Result<()> {
    match std::fs::read(path) {
        Ok(old) if old == bytes => Ok(()),
        _ => write_atomic(path, bytes),
    }
}

fn npy_write_if_changed<T: npy::NpyElement>(path: &Path, data: &[T], shape: &[usize]) -> Result<()> {
    write_if_changed(path, &npy_bytes(path, data, shape)?)
}

/// Writes the file `rel` of `out` and records its size and checksum.
fn put(out: &Path, rel: String, bytes: &[u8], records: &mut Vec<FileRecord>) -> Result<()> {
    write_atomic(&out.join(&rel), bytes)?;
    records.push(FileRecord::of_bytes(&rel, bytes));
    Ok(())
}

/// Canonical absolute form of an input path (a missing file is an error naming `flag`).
fn canonical(flag: &str, p: &Path) -> Result<PathBuf> {
    p.canonicalize().map_err(|e| serr!("{flag} {}: {e}", p.display()))
}

impl DatasetConfig {
    /// The configuration with its input paths made canonical and absolute (so the same files given
    /// by different relative paths are the same configuration, and the dataset can be used from any
    /// working directory). Fails, naming the option, when an input does not exist.
    pub fn resolved(&self) -> Result<DatasetConfig> {
        let mut c = self.clone();
        c.scene = canonical("--scene", &self.scene)?;
        c.cameras = canonical("--cameras", &self.cameras)?;
        c.geometry = self.geometry.as_deref().map(|g| canonical("--geometry", g)).transpose()?;
        Ok(c)
    }

    /// A recorded configuration's paths resolved where they can be: relative ones against the
    /// working directory, then against `dir` (the dataset folder); unresolvable ones unchanged.
    pub fn resolved_lenient(&self, dir: &Path) -> DatasetConfig {
        let fix = |p: &Path| -> PathBuf {
            p.canonicalize().or_else(|_| dir.join(p).canonicalize()).unwrap_or_else(|_| p.to_path_buf())
        };
        let mut c = self.clone();
        c.scene = fix(&self.scene);
        c.cameras = fix(&self.cameras);
        c.geometry = self.geometry.as_deref().map(fix);
        c
    }
}

/// Loads the scene (PLY) and the training cameras of a configuration.
pub fn load_inputs(cfg: &DatasetConfig) -> Result<(Scene, Vec<Camera>)> {
    let cams = load_cameras(cfg)?;
    let g = ply::read(&cfg.scene)?;
    Ok((Scene::from_gaussians(g), cams))
}

/// The training cameras of a configuration at its `--scale`, their sizes checked after scaling.
pub fn load_cameras(cfg: &DatasetConfig) -> Result<Vec<Camera>> {
    let cams = camera::load_cameras(&cfg.cameras)?;
    let cams = if cfg.image_scale != 1.0 { cams.iter().map(|c| c.resized(cfg.image_scale)).collect() } else { cams };
    cfg.check_cameras(&cams)?;
    Ok(cams)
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

pub(crate) fn progress_bar(show: bool, len: u64, what: &str) -> indicatif::ProgressBar {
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

/// Checks `config.json` against `cfg` (refusing a different configuration) or creates it. The
/// creation is atomic and create-if-absent (a hard link of a complete temporary file), so of two
/// shards racing with different configurations exactly one writes it and the other is refused.
fn ensure_config(out: &Path, cfg: &DatasetConfig) -> Result<()> {
    let p = out.join("config.json");
    if !p.exists() {
        let bytes = serde_json::to_vec_pretty(cfg).map_err(|e| serr!("JSON encoding failed: {e}"))?;
        let tmp = crate::atomic_file::tmp_path(&p);
        write_atomic(&tmp, &bytes)?;
        let linked = std::fs::hard_link(&tmp, &p);
        std::fs::remove_file(&tmp).ok();
        match linked {
            Ok(()) => return Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            // No hard links on this file system: an exclusive create (still never two writers).
            Err(_) => match std::fs::OpenOptions::new().write(true).create_new(true).open(&p) {
                Ok(mut f) => {
                    use std::io::Write;
                    return f.write_all(&bytes).map_err(|e| serr!("cannot write {}: {e}", p.display()));
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(serr!("cannot create {}: {e}", p.display())),
            },
        }
    }
    let old: DatasetConfig = read_json(&p)?;
    let old = old.resolved_lenient(out);
    if old != *cfg {
        let (a, b) = (serde_json::to_value(&old).unwrap_or_default(), serde_json::to_value(cfg).unwrap_or_default());
        let differ: Vec<String> = match (a.as_object(), b.as_object()) {
            (Some(a), Some(b)) => a
                .iter()
                .filter(|(k, v)| b.get(*k) != Some(*v))
                .map(|(k, v)| format!("{k}: {} there, {} here", v, b.get(k).cloned().unwrap_or_default()))
                .collect(),
            _ => Vec::new(),
        };
        return Err(serr!(
            "{} was made with a different configuration ({}; see its config.json): use another --out folder, or delete it",
            out.display(),
            differ.join("; ")
        ));
    }
    Ok(())
}

/// Whether the plan arrays exist and parse with consistent shapes.
fn plan_arrays_valid(out: &Path) -> bool {
    let shape = |name: &str| npy::read::<f64>(&out.join(name)).ok().map(|(_, s)| s);
    match (shape("intrinsics.npy"), shape("poses.npy"), shape("check_stats.npy")) {
        (Some(k), Some(p), Some(c)) => {
            k.len() == 3 && k[1..] == [3, 3] && p.len() == 3 && p[1..] == [4, 4] && c.len() == 2 && c[1] == 4 && {
                let n = k[0];
                p[0] == n && c[0] == n
            }
        }
        _ => false,
    }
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
    npy_write_if_changed(&out.join("intrinsics.npy"), &k, &[n, 3, 3])?;
    npy_write_if_changed(&out.join("poses.npy"), &poses, &[n, 4, 4])?;
    npy_write_if_changed(&out.join("check_stats.npy"), &stats, &[n, 4])
}

/// Runs (or resumes) the dataset generation into `out`.
///
/// Before anything is written: the configuration is validated ([`DatasetConfig::validate`]), its
/// inputs resolved ([`DatasetConfig::resolved`]), the scaled camera sizes checked and the memory
/// estimated against [`RunOptions::memory_limit`], the scene read and the voxel size checked
/// against it. Then the folder is locked ([`DatasetLock`]: exclusive, or shared for a shard), the
/// temporary files of a killed run removed (exclusive only), and only then `config.json` written
/// or compared. Finished views are re-checked against their records and rendered again when
/// damaged; the run that completes the dataset writes `manifest.json` last.
pub fn run(cfg: &DatasetConfig, out: &Path, ro: &RunOptions) -> Result<RunSummary> {
    cfg.validate()?;
    let cfg = &cfg.resolved()?;
    let train = load_cameras(cfg)?;
    let gaussians = ply::header_vertex_count(&cfg.scene)?;
    let ply_bytes = std::fs::metadata(&cfg.scene).map(|m| m.len()).unwrap_or(0);
    let est = estimate_memory(cfg, &train, gaussians, ply_bytes);
    if let Some(limit) = ro.memory_limit {
        if est.total > limit {
            return Err(serr!(
                "this run needs about {est} of memory, above the limit of {} (--memory-limit): lower --scale, \
                 --novel-per-view or the scene size, or raise --memory-limit",
                validate::human_bytes(limit)
            ));
        }
    }
    if let Some((i, k)) = ro.shard {
        if k == 0 || i >= k {
            return Err(serr!("bad shard {i}/{k}: need 0 <= i < n"));
        }
    }
    if let Some(r) = &ro.views {
        if r.end < r.start {
            return Err(serr!("bad view range {}..{}: end before start", r.start, r.end));
        }
    }
    // Every input is read (and the voxel size checked against the scene) before anything is
    // written; a second writer pays for this read before it is refused, never with a mixed dataset.
    let scene = Scene::from_gaussians(ply::read(&cfg.scene)?);
    if scene.is_empty() {
        return Err(serr!("{}: the scene has no Gaussians", cfg.scene.display()));
    }
    if cfg.features {
        let (lo, hi) = scene.bounds();
        let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        validate::check_voxel_size(cfg.voxel_size.unwrap_or_else(|| features::default_voxel_size(&scene)), side)?;
    }
    let partial = ro.shard.is_some() || ro.views.is_some();
    mkdir(out)?;
    let mode = if partial { LockMode::Shared } else { LockMode::Exclusive };
    let _lock = DatasetLock::acquire(out, mode, "write the dataset")?;
    let mut summary = RunSummary { estimated_memory: est.total, ..Default::default() };
    if mode == LockMode::Exclusive {
        summary.temporaries_removed = manifest::remove_temporaries(out)?;
    }
    ensure_config(out, cfg)?;
    // The plan files of a finished dataset are checked against its manifest before it is removed:
    // the dataset is unfinished from here until this run (or a later one) completes it.
    let old_manifest = Manifest::read(out).ok().flatten();
    let plan_files = ["views.json", "intrinsics.npy", "poses.npy", "check_stats.npy"];
    let plan_damaged = match &old_manifest {
        Some(m) => plan_files.iter().any(|f| m.get(f).is_some_and(|r| r.problem(out).is_some())),
        None => false,
    };
    match std::fs::remove_file(out.join(MANIFEST_FILE)) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(serr!("cannot remove {}: {e}", out.join(MANIFEST_FILE).display()))
        }
        _ => {}
    }
    let plan_path = out.join("views.json");
    let existing: Option<Plan> = match std::fs::read(&plan_path) {
        Ok(b) if !plan_damaged && plan_arrays_valid(out) => serde_json::from_slice(&b).ok(),
        _ => None,
    };
    let plan: Plan = match existing {
        Some(p) => p,
        None => {
            // Missing or damaged: the plan is deterministic, so computing it again is a repair.
            let p = make_plan(&scene, &train, cfg, ro.threads, ro.progress);
            write_plan_arrays(out, &p)?;
            write_json(&plan_path, &p)?;
            p
        }
    };
    let n = plan.views.len();
    let mut range = 0..n;
    if let Some((i, k)) = ro.shard {
        range = (i * n / k)..((i + 1) * n / k);
    }
    if let Some(r) = &ro.views {
        range = r.start.max(range.start)..r.end.min(range.end).max(r.start.max(range.start));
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
    summary.views_total = n;
    let mut records: BTreeMap<String, FileRecord> = BTreeMap::new();
    let mut todo = Vec::new();
    for i in range.clone() {
        match view_state(out, i, cfg) {
            ViewState::Done(recs) => records.extend(recs.into_iter().map(|r| (r.path.clone(), r))),
            ViewState::Missing => todo.push(i),
            ViewState::Damaged(why) => {
                summary.repaired.push(format!("view {}: {why}", view_name(i)));
                todo.push(i);
            }
        }
    }
    summary.views_skipped = range.len() - todo.len();
    // The lighting states are cheap and recorded by every run; the shadow maps are rendered only
    // when there is a view to render.
    let mut shader = None;
    if cfg.appearance.enabled {
        let lights = appearance::draw_lights(&cfg.appearance, cfg.seed, &scene, &train);
        let bytes = serde_json::to_vec_pretty(&lights).map_err(|e| serr!("JSON encoding failed: {e}"))?;
        write_if_changed(&out.join(LIGHTS_FILE), &bytes)?;
        if !todo.is_empty() {
            shader = Some(Shader::new(&scene, lights, &cfg.appearance, &opts));
        }
    }
    let bar = progress_bar(ro.progress, todo.len() as u64, "render");
    for &i in &todo {
        let recs = view::render_view(&mut r, &scene, &plan.views[i], cfg, &opts, shader.as_mut(), out)?;
        records.extend(recs.into_iter().map(|r| (r.path.clone(), r)));
        summary.views_rendered += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    if ro.views_only || partial {
        return Ok(summary);
    }
    summary.pairs = Some(pairs::pairs_stage(&scene, &plan, cfg, out, ro)?);
    write_manifest(out, &records)?;
    Ok(summary)
}

/// Writes `manifest.json`: every file of `out`, with the records in `known` taken as they are
/// (checked or written by this run) and every other file checksummed.
fn write_manifest(out: &Path, known: &BTreeMap<String, FileRecord>) -> Result<()> {
    let mut files = Vec::new();
    for rel in manifest::list_files(out)? {
        if rel == MANIFEST_FILE {
            continue;
        }
        files.push(match known.get(&rel) {
            Some(r) => r.clone(),
            None => manifest::record_file(out, &rel)?,
        });
    }
    write_atomic(&out.join(MANIFEST_FILE), &Manifest::new(files).to_bytes()?)
}

/// Adds (or updates) the record of the file `rel` in the manifest of the finished dataset `out`
/// (`eval` records its `eval.json` this way). The caller holds the exclusive lock.
pub fn add_to_manifest(out: &Path, rel: &str) -> Result<()> {
    let mut m = Manifest::read(out)?.ok_or_else(|| serr!("{} has no {MANIFEST_FILE}", out.display()))?;
    let rec = manifest::record_file(out, rel)?;
    m.files.retain(|r| r.path != rel);
    m.files.push(rec);
    write_atomic(&out.join(MANIFEST_FILE), &Manifest::new(m.files).to_bytes()?)
}
