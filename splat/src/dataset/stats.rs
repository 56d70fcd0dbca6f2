//! `matchgs datagen stats`: what one or many finished datasets contain, as histograms (PNG, drawn
//! with [`crate::draw`]), `stats.json` with the numbers behind every plot, and a labelled contact
//! sheet of pairs spread over the datasets (docs/datagen.md, "stats").
//!
//! Definitions (per pair (i, j), i < j):
//! * **overlap**: `overlaps.npy` (min(o_ij, o_ji) of the run);
//! * **rotation**: the angle of R_j R_iᵀ in degrees, from `poses.npy`;
//! * **scale ratio**: the median, over the ground-truth matches of view i's pixels at a stride, of
//!   log2((z_i / f_i) / (z_j / f_j)), z the depth of the point in each camera and f = sqrt(fx·fy):
//!   the ratio of the two views' pixel footprints on the surface (+1: a pixel of i covers twice the
//!   surface a pixel of j covers, i.e. j sees it twice as large). Pairs without a match have none;
//! * **depth**: the valid depths of every view (`depths/`), subsampled;
//! * **texture-source mix**: the Gaussians per source `kind` and `package` of the scene's
//!   `sources.json` (next to its `scene.ply`, written by `datagen compose`), "unknown" without one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use glam::DMat3;
use serde::{Deserialize, Serialize};

use super::manifest::MANIFEST_FILE;
use super::sheet::{pair_tiles, LineColours};
use super::{load_depth, read_json, DatasetConfig, Plan};
use crate::corr::{DepthView, Pair};
use crate::draw::{self, Rgb8};
use crate::image_io::ramp;
use crate::npy;
use crate::rng::Rng;
use crate::{serr, Result, SplatError};

/// Depth samples kept per dataset at most (spread evenly over its views).
const DEPTH_SAMPLES: usize = 200_000;

/// Options of `datagen stats`.
#[derive(Clone, Debug)]
pub struct StatsOptions {
    /// Pairs on the contact sheet.
    pub sheet_pairs: usize,
    /// Pixel stride of the scale-ratio estimate.
    pub stride: usize,
    /// Seed of the contact sheet's pair choice and lines.
    pub seed: u64,
}

impl Default for StatsOptions {
    fn default() -> Self {
        StatsOptions { sheet_pairs: 8, stride: 8, seed: 0 }
    }
}

/// Counts of values in equal bins over [lo, hi]; values outside go into the outer bins (and are
/// counted in `below` / `above`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Histogram {
    pub edges: Vec<f64>,
    pub counts: Vec<u64>,
    pub below: u64,
    pub above: u64,
}

impl Histogram {
    pub fn new(lo: f64, hi: f64, bins: usize, values: impl IntoIterator<Item = f64>) -> Histogram {
        let edges: Vec<f64> = (0..=bins).map(|k| lo + (hi - lo) * k as f64 / bins as f64).collect();
        let mut h = Histogram { edges, counts: vec![0; bins], below: 0, above: 0 };
        for v in values {
            h.add(lo, hi, v);
        }
        h
    }

    fn add(&mut self, lo: f64, hi: f64, v: f64) {
        if !v.is_finite() {
            return;
        }
        let n = self.counts.len();
        let k = ((v - lo) / (hi - lo) * n as f64).floor();
        if v < lo {
            self.below += 1;
        } else if v > hi {
            self.above += 1;
        }
        self.counts[(k.max(0.0) as usize).min(n - 1)] += 1;
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    fn merge(&mut self, o: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&o.counts) {
            *a += b;
        }
        self.below += o.below;
        self.above += o.above;
    }
}

/// The histograms of one dataset or of all.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Histograms {
    pub overlap: Histogram,
    pub rotation_deg: Histogram,
    pub scale_log2: Histogram,
    pub depth: Histogram,
}

/// Gaussians per source kind and per package.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SourceMix {
    pub by_kind: BTreeMap<String, u64>,
    pub by_package: BTreeMap<String, u64>,
}

impl SourceMix {
    fn merge(&mut self, o: &SourceMix) {
        for (k, v) in &o.by_kind {
            *self.by_kind.entry(k.clone()).or_default() += v;
        }
        for (k, v) in &o.by_package {
            *self.by_package.entry(k.clone()).or_default() += v;
        }
    }
}

/// `sources.json` of a composed scene (the fields `stats` reads; others are ignored).
#[derive(Clone, Debug, Deserialize)]
pub struct SceneSources {
    #[serde(default)]
    pub kind: String,
    #[serde(default)]
    pub gaussians: u64,
    pub sources: Vec<SourceEntry>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct SourceEntry {
    #[serde(default)]
    pub file: String,
    pub kind: String,
    #[serde(default)]
    pub package: String,
    pub gaussians: u64,
}

/// One dataset's numbers.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DatasetStats {
    pub name: String,
    pub path: String,
    pub scene: String,
    /// The `sources.json` read, if any.
    pub sources_file: Option<String>,
    pub views: usize,
    pub pairs: usize,
    /// Per pair, in `pairs.npy` order.
    pub pair_views: Vec<[usize; 2]>,
    pub overlap: Vec<f64>,
    pub rotation_deg: Vec<f64>,
    /// None where the pair has no ground-truth match at the stride.
    pub scale_log2: Vec<Option<f64>>,
    pub depth_samples: usize,
    pub depth_median: f64,
    pub sources: SourceMix,
    pub histograms: Histograms,
}

/// A row of the contact sheet.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SheetRow {
    pub dataset: String,
    pub pair: usize,
    pub views: [usize; 2],
    pub overlap: f64,
}

/// `stats.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StatsReport {
    pub datasets: Vec<DatasetStats>,
    /// Summed over the datasets.
    pub total: Histograms,
    pub total_sources: SourceMix,
    pub scale_stride: usize,
    pub contact_sheet: Vec<SheetRow>,
    /// The files written, relative to the output folder.
    pub plots: Vec<String>,
}

/// The datasets named by `paths`: each a dataset folder (with `views.json`) or a folder searched
/// for datasets below it; with the names used in plots (folder name, or the path below the root).
pub fn find_datasets(paths: &[PathBuf]) -> Result<Vec<(String, PathBuf)>> {
    let mut found: Vec<(String, PathBuf)> = Vec::new();
    for p in paths {
        if !p.exists() {
            return Err(serr!("{}: no such folder", p.display()));
        }
        if !p.is_dir() {
            return Err(serr!("{}: not a folder (give a dataset folder made by `matchgs datagen run`)", p.display()));
        }
        let name = |d: &Path| d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| ".".into());
        if p.join("views.json").is_file() {
            found.push((name(p), p.clone()));
            continue;
        }
        let mut below = Vec::new();
        let mut stack = vec![p.clone()];
        while let Some(d) = stack.pop() {
            let entries = std::fs::read_dir(&d).map_err(|e| serr!("cannot read {}: {e}", d.display()))?;
            for e in entries.flatten() {
                let sub = e.path();
                // Plain folders only: a link could loop.
                if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                    if sub.join("views.json").is_file() {
                        below.push(sub);
                    } else {
                        stack.push(sub);
                    }
                }
            }
        }
        if below.is_empty() {
            return Err(serr!(
                "{}: not a dataset (no views.json) and no dataset below it (`matchgs datagen run` makes one)",
                p.display()
            ));
        }
        below.sort();
        for d in below {
            let rel = d.strip_prefix(p).unwrap_or(&d).to_string_lossy().replace('\\', "/");
            found.push((rel, d));
        }
    }
    // The same folder given twice counts once; equal names get a suffix.
    let mut seen = std::collections::BTreeSet::new();
    found.retain(|(_, d)| seen.insert(d.canonicalize().unwrap_or_else(|_| d.clone())));
    let mut names: BTreeMap<String, usize> = BTreeMap::new();
    for (n, _) in found.iter_mut() {
        let k = names.entry(n.clone()).or_default();
        *k += 1;
        if *k > 1 {
            *n = format!("{n}#{k}");
        }
    }
    Ok(found)
}

/// The rotation angle (degrees) between two world→camera rotations.
pub fn rotation_angle_deg(ri: &DMat3, rj: &DMat3) -> f64 {
    let r = *rj * ri.transpose();
    let c = ((r.x_axis.x + r.y_axis.y + r.z_axis.z - 1.0) / 2.0).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

fn npy_read<T: npy::NpyElement>(p: &Path) -> Result<(Vec<T>, Vec<usize>)> {
    npy::read::<T>(p).map_err(SplatError)
}

/// The numbers of the dataset `dir` (a finished one: `manifest.json` present), its depths sampled.
fn dataset_numbers(name: &str, dir: &Path, stride: usize) -> Result<(DatasetStats, Vec<f64>)> {
    if !dir.join(MANIFEST_FILE).is_file() {
        return Err(serr!(
            "{}: the dataset is not finished (no {MANIFEST_FILE}): finish it with `matchgs datagen run`",
            dir.display()
        ));
    }
    let cfg: DatasetConfig = read_json(&dir.join("config.json"))?;
    let plan: Plan = read_json(&dir.join("views.json"))?;
    let n = plan.views.len();
    let (pairs, ps) = npy_read::<i64>(&dir.join("pairs.npy"))?;
    let (ov, os) = npy_read::<f32>(&dir.join("overlaps.npy"))?;
    let p = pairs.len() / 2;
    if ps.len() != 2 || ps[1] != 2 || os != [p] {
        return Err(serr!("{}: pairs.npy {ps:?} and overlaps.npy {os:?} disagree", dir.display()));
    }
    let pair_views: Vec<[usize; 2]> = pairs.chunks(2).map(|q| [q[0] as usize, q[1] as usize]).collect();
    if let Some(q) = pair_views.iter().find(|q| q[0] >= n || q[1] >= n) {
        return Err(serr!("{}: pairs.npy names view {} of {n}", dir.display(), q[0].max(q[1])));
    }
    let rot = |i: usize| crate::camera::from_rows(&plan.views[i].camera.rotation);
    let rotation_deg: Vec<f64> = pair_views.iter().map(|q| rotation_angle_deg(&rot(q[0]), &rot(q[1]))).collect();

    // Depth: every view, loaded once; the scale ratios need the pairs' depths.
    let mut depths: Vec<Vec<f32>> = Vec::with_capacity(n);
    let mut samples = Vec::new();
    let per_view = (DEPTH_SAMPLES / n.max(1)).max(1);
    for i in 0..n {
        let d = load_depth(dir, "depths", i)?;
        let valid = d.iter().filter(|&&z| z > 0.0 && z.is_finite()).count();
        let step = valid.div_ceil(per_view).max(1);
        samples.extend(d.iter().filter(|&&z| z > 0.0 && z.is_finite()).step_by(step).map(|&z| z as f64));
        depths.push(d);
    }
    let scale_log2: Vec<Option<f64>> = pair_views
        .iter()
        .map(|q| {
            let (ci, cj) = (&plan.views[q[0]].camera, &plan.views[q[1]].camera);
            let pair =
                Pair::new(DepthView { cam: ci, depth: &depths[q[0]] }, DepthView { cam: cj, depth: &depths[q[1]] });
            let (fi, fj) = ((ci.fx * ci.fy).sqrt(), (cj.fx * cj.fy).sqrt());
            let mut r = Vec::new();
            for y in (0..ci.height as usize).step_by(stride) {
                for x in (0..ci.width as usize).step_by(stride) {
                    if let Ok(m) = pair.warp(x, y, cfg.gt_eps) {
                        let zi = depths[q[0]][y * ci.width as usize + x] as f64;
                        r.push(((zi / fi) / (m.z / fj)).log2());
                    }
                }
            }
            median(&mut r)
        })
        .collect();
    drop(depths);

    // Sources: next to the scene.
    let scene_gaussians = read_json::<serde_json::Value>(&dir.join("report.json"))
        .ok()
        .and_then(|r| r.get("gaussians").and_then(|g| g.as_u64()))
        .unwrap_or(0);
    let src_path = cfg.scene.parent().map(|d| d.join("sources.json"));
    let mut mix = SourceMix::default();
    let sources_file = match src_path.filter(|s| s.is_file()) {
        Some(s) => {
            let src: SceneSources = read_json(&s)?;
            for e in &src.sources {
                *mix.by_kind.entry(e.kind.clone()).or_default() += e.gaussians;
                let pkg = if e.package.is_empty() { "(none)".to_string() } else { e.package.clone() };
                *mix.by_package.entry(pkg).or_default() += e.gaussians;
            }
            Some(s.display().to_string())
        }
        None => {
            mix.by_kind.insert("unknown".into(), scene_gaussians);
            mix.by_package.insert("unknown".into(), scene_gaussians);
            None
        }
    };
    let mut sorted = samples.clone();
    let depth_median = median(&mut sorted).unwrap_or(0.0);
    let overlap: Vec<f64> = ov.iter().map(|&o| o as f64).collect();
    let st = DatasetStats {
        name: name.to_string(),
        path: dir.display().to_string(),
        scene: cfg.scene.display().to_string(),
        sources_file,
        views: n,
        pairs: p,
        pair_views,
        overlap,
        rotation_deg,
        scale_log2,
        depth_samples: samples.len(),
        depth_median,
        sources: mix,
        histograms: histograms(&[], &[], &[], &[], 1.0),
    };
    Ok((st, samples))
}

/// Overlap in [0, 1] (20 bins), rotation in [0, 180]° (18), log2 scale ratio in [−2, 2] (16),
/// depth in [0, depth_hi] (20).
fn histograms(overlap: &[f64], rotation: &[f64], scale: &[Option<f64>], depth: &[f64], depth_hi: f64) -> Histograms {
    Histograms {
        overlap: Histogram::new(0.0, 1.0, 20, overlap.iter().copied()),
        rotation_deg: Histogram::new(0.0, 180.0, 18, rotation.iter().copied()),
        scale_log2: Histogram::new(-2.0, 2.0, 16, scale.iter().flatten().copied()),
        depth: Histogram::new(0.0, depth_hi, 20, depth.iter().copied()),
    }
}

fn plots(h: &Histograms, what: &str) -> Vec<(&'static str, Rgb8)> {
    let t = |s: &str| if what.is_empty() { s.to_string() } else { format!("{s}: {what}") };
    vec![
        ("overlap.png", draw::histogram(&t("pair overlap"), "min(o_ij, o_ji)", &h.overlap.edges, &h.overlap.counts)),
        (
            "rotation.png",
            draw::histogram(
                &t("relative rotation"),
                "angle of R_j R_i^T (degrees)",
                &h.rotation_deg.edges,
                &h.rotation_deg.counts,
            ),
        ),
        (
            "scale.png",
            draw::histogram(
                &t("scale ratio"),
                "log2 median (z_i/f_i)/(z_j/f_j) over GT matches (outer bins: beyond)",
                &h.scale_log2.edges,
                &h.scale_log2.counts,
            ),
        ),
        (
            "depth.png",
            draw::histogram(
                &t("depth"),
                "valid depth (scene units; last bin: beyond)",
                &h.depth.edges,
                &h.depth.counts,
            ),
        ),
    ]
}

fn share_bars(title: &str, m: &BTreeMap<String, u64>) -> Rgb8 {
    let total: u64 = m.values().sum();
    let mut items: Vec<(String, f64, String)> = m
        .iter()
        .map(|(k, &v)| {
            let s = if total > 0 { v as f64 / total as f64 } else { 0.0 };
            (k.clone(), s, format!("{:.1} % ({v})", 100.0 * s))
        })
        .collect();
    items.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    draw::bars(title, &items)
}

/// The legend strip of the contact sheet.
fn legend(width: usize) -> Rgb8 {
    let mut l = Rgb8::new(width, 48, [0; 3]);
    let white = [235; 3];
    let x = l.text(8, 6, "depth: near ", white);
    for k in 0..160 {
        l.rect(x + k, 4, 1, 12, ramp(k as f32 / 159.0));
    }
    let x = l.text(x + 166, 6, "far (2nd-98th percentile of each view)   ", white);
    l.rect(x, 4, 12, 12, [0; 3]);
    l.rect(x, 4, 12, 1, white);
    l.rect(x, 15, 12, 1, white);
    l.rect(x, 4, 1, 12, white);
    l.rect(x + 11, 4, 1, 12, white);
    l.text(x + 18, 6, "= no depth", white);
    l.text(8, 26, "columns: image i | image j | depth i | depth j; below: GT matches i -> j,", white);
    l.text(8, 36, "lines coloured by the depth of the point in image i (the depth scale above)", white);
    l
}

/// The labelled contact sheet: `count` pairs, round robin over the datasets, each dataset's pairs
/// drawn without replacement from the seed.
fn contact_sheet(sets: &[(DatasetStats, PathBuf)], o: &StatsOptions) -> Result<(Rgb8, Vec<SheetRow>)> {
    let tw = 200usize;
    let mut order: Vec<Vec<usize>> = sets
        .iter()
        .enumerate()
        .map(|(k, (s, _))| {
            let mut idx: Vec<usize> = (0..s.pairs).collect();
            let mut rng = Rng::derive(o.seed, 0x5757, k as u64);
            for a in (1..idx.len()).rev() {
                idx.swap(a, rng.below(a as u64 + 1) as usize);
            }
            idx
        })
        .collect();
    let mut chosen = Vec::new();
    while chosen.len() < o.sheet_pairs && order.iter().any(|v| !v.is_empty()) {
        for (k, v) in order.iter_mut().enumerate() {
            if chosen.len() < o.sheet_pairs {
                if let Some(p) = v.pop() {
                    chosen.push((k, p));
                }
            }
        }
    }
    let mut parts = vec![legend(4 * tw)];
    let mut rows = Vec::new();
    for (k, p) in chosen {
        let (s, dir) = &sets[k];
        let plan: Plan = read_json(&dir.join("views.json"))?;
        let cfg: DatasetConfig = read_json(&dir.join("config.json"))?;
        let [i, j] = s.pair_views[p];
        let mut rng = Rng::derive(o.seed, 0x5c, (k * 1_000_000 + p) as u64);
        let (ci, cj) = (&plan.views[i].camera, &plan.views[j].camera);
        let t = pair_tiles(dir, ci, cj, (i, j), tw, cfg.gt_eps, 48, LineColours::DepthI, &mut rng)?;
        let mut label = Rgb8::new(4 * tw, 14, [40; 3]);
        let text = format!(
            "{}  pair {p}  views {i} / {j}  overlap {:.2}  rotation {:.1} deg",
            s.name, s.overlap[p], s.rotation_deg[p]
        );
        label.text(4, 3, &text, [255, 230, 120]);
        let mut row = Rgb8::new(4 * tw, t.height, [16; 3]);
        for (c, tile) in [&t.image_i, &t.image_j, &t.depth_i, &t.depth_j].into_iter().enumerate() {
            row.blit(tile, c * tw, 0);
        }
        parts.extend([label, row, t.overlay]);
        rows.push(SheetRow { dataset: s.name.clone(), pair: p, views: [i, j], overlap: s.overlap[p] });
    }
    Ok((draw::stack(&parts, 2, [0; 3]), rows))
}

/// Computes the statistics of `datasets` ((name, folder) as from [`find_datasets`]) and writes
/// the plots, the contact sheet and `stats.json` into `out`.
pub fn write_stats(datasets: &[(String, PathBuf)], out: &Path, o: &StatsOptions) -> Result<StatsReport> {
    if datasets.is_empty() {
        return Err(serr!("no dataset given"));
    }
    let mut sets = Vec::new();
    let mut samples = Vec::new();
    for (name, dir) in datasets {
        let (s, d) = dataset_numbers(name, dir, o.stride.max(1))?;
        sets.push((s, dir.clone()));
        samples.push(d);
    }
    // One depth scale for every dataset: up to the largest 99.5th percentile.
    let depth_hi = samples
        .iter()
        .filter_map(|d| {
            let mut v = d.clone();
            v.sort_by(f64::total_cmp);
            v.get((v.len() * 995 / 1000).min(v.len().saturating_sub(1))).copied()
        })
        .fold(0.0, f64::max);
    let depth_hi = if depth_hi > 0.0 { depth_hi } else { 1.0 };
    let mut total = histograms(&[], &[], &[], &[], depth_hi);
    let mut total_sources = SourceMix::default();
    for ((s, _), d) in sets.iter_mut().zip(&samples) {
        s.histograms = histograms(&s.overlap, &s.rotation_deg, &s.scale_log2, d, depth_hi);
        total.overlap.merge(&s.histograms.overlap);
        total.rotation_deg.merge(&s.histograms.rotation_deg);
        total.scale_log2.merge(&s.histograms.scale_log2);
        total.depth.merge(&s.histograms.depth);
        total_sources.merge(&s.sources);
    }
    std::fs::create_dir_all(out).map_err(|e| serr!("cannot create {}: {e}", out.display()))?;
    let mut written = Vec::new();
    let all = if sets.len() == 1 { sets[0].0.name.clone() } else { format!("{} datasets", sets.len()) };
    for (f, img) in plots(&total, &all) {
        img.write_png(&out.join(f))?;
        written.push(f.to_string());
    }
    let mix = draw::stack(
        &[
            share_bars(&format!("texture sources by kind (share of Gaussians, {all})"), &total_sources.by_kind),
            share_bars("texture sources by package", &total_sources.by_package),
        ],
        0,
        [255; 3],
    );
    mix.write_png(&out.join("sources.png"))?;
    written.push("sources.png".into());
    if sets.len() > 1 {
        for (s, _) in &sets {
            let sub = format!("per_dataset/{}", s.name.replace(['/', '\\', '#'], "_"));
            std::fs::create_dir_all(out.join(&sub)).map_err(|e| serr!("cannot create {}: {e}", out.display()))?;
            for (f, img) in plots(&s.histograms, &s.name) {
                img.write_png(&out.join(&sub).join(f))?;
                written.push(format!("{sub}/{f}"));
            }
        }
    }
    let (sheet, rows) = contact_sheet(&sets, o)?;
    sheet.write_png(&out.join("contact_sheet.png"))?;
    written.push("contact_sheet.png".into());
    let report = StatsReport {
        datasets: sets.into_iter().map(|s| s.0).collect(),
        total,
        total_sources,
        scale_stride: o.stride.max(1),
        contact_sheet: rows,
        plots: written,
    };
    super::write_json(&out.join("stats.json"), &report)?;
    Ok(report)
}
