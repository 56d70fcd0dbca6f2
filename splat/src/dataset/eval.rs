//! Evaluation of a finished dataset: Table I and, for procedural scenes, errors against the exact
//! geometry.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::manifest::{Manifest, MANIFEST_FILE};
use super::{load_depth, read_json, view_name, DatasetConfig, Plan};
use crate::corr::{self, DepthView, Pair, TableI, TableISum};
use crate::npy;
use crate::render::DepthMode;
use crate::synth::Geometry;
use crate::{serr, Result, SplatError};

/// Errors against the exact geometry of a procedural scene.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AnalyticErrors {
    /// Pixels with a depth.
    pub depth_pixels: u64,
    pub depth_rel_median: f64,
    pub depth_rel_p90: f64,
    /// Ground-truth matches (ε = the dataset's gt_eps) whose analytic counterpart is visible, away
    /// from exact silhouettes and creases by the margin.
    pub matches: u64,
    pub match_px_median: f64,
    pub match_px_p99: f64,
    /// Fraction of matches within 0.1 px of the analytic correspondence.
    pub within_0_1px: f64,
    /// The same on planar surfaces only, and on curved ones only.
    pub planar_matches: u64,
    pub planar_within_0_1px: f64,
    pub curved_matches: u64,
    pub curved_within_0_1px: f64,
    pub curved_px_median: f64,
    /// Silhouette margin in projected Gaussian σ.
    pub margin_sigma: f64,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalRow {
    pub depth: String,
    pub table_i: TableI,
    pub analytic: Option<AnalyticErrors>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub pairs: usize,
    pub stride: usize,
    pub rows: Vec<EvalRow>,
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Table I (and, with `geometry`, errors against the exact geometry) for every depth kind stored in
/// `dir`, over at most `max_pairs` pairs, every `stride`-th pixel, both directions of each pair.
///
/// `dir` must be a finished dataset (with `manifest.json`); every file read is checked against the
/// manifest first, and a missing or damaged one is named in the error.
pub fn evaluate(
    dir: &Path,
    geometry: Option<&Geometry>,
    max_pairs: usize,
    stride: usize,
    margin_sigma: f64,
) -> Result<EvalReport> {
    if stride == 0 {
        return Err(serr!("--stride 0: the pixel stride must be at least 1"));
    }
    if !(margin_sigma.is_finite() && margin_sigma >= 0.0) {
        return Err(serr!("--margin-sigma {margin_sigma}: must be a finite number >= 0"));
    }
    if !dir.join("config.json").exists() {
        return Err(serr!(
            "{} has no config.json: it is not a dataset made by `matchgs datagen run`",
            dir.join("config.json").display()
        ));
    }
    let manifest = Manifest::read(dir)?.ok_or_else(|| {
        serr!(
            "{} has no {MANIFEST_FILE}: the dataset is not finished (run `matchgs datagen run` on it again to finish it)",
            dir.display()
        )
    })?;
    let damaged = |paths: &[String]| -> Result<()> {
        let problems = manifest.check(dir, Some(paths));
        if problems.is_empty() {
            Ok(())
        } else {
            Err(serr!(
                "{} is damaged: {} (`matchgs datagen run` with the same options repairs it)",
                dir.display(),
                problems.join("; ")
            ))
        }
    };
    damaged(&["config.json".into(), "views.json".into(), "pairs.npy".into()])?;
    let cfg: DatasetConfig = read_json(&dir.join("config.json"))?;
    let plan: Plan = read_json(&dir.join("views.json"))?;
    let (pairs, shape) = npy::read::<i64>(&dir.join("pairs.npy")).map_err(SplatError)?;
    if shape.len() != 2 || shape[1] != 2 {
        return Err(serr!("pairs.npy has shape {shape:?}, expected [P, 2]"));
    }
    let pairs: Vec<(usize, usize)> =
        pairs.chunks_exact(2).take(max_pairs).map(|p| (p[0] as usize, p[1] as usize)).collect();
    if pairs.iter().any(|p| p.0 >= plan.views.len() || p.1 >= plan.views.len()) {
        return Err(serr!("pairs.npy refers to views that views.json does not have"));
    }
    let mut sources: Vec<(String, String)> = Vec::new();
    for m in DepthMode::ALL {
        let d = format!("depths_{}", m.name());
        if dir.join(&d).exists() {
            sources.push((m.name().to_string(), d));
        }
    }
    if sources.is_empty() {
        sources.push((cfg.depth.name().to_string(), "depths".to_string()));
    }
    let mut used: Vec<String> = Vec::new();
    for (_, d) in &sources {
        for &(i, j) in &pairs {
            used.push(format!("{d}/{}.npy", view_name(i)));
            used.push(format!("{d}/{}.npy", view_name(j)));
        }
    }
    used.sort();
    used.dedup();
    damaged(&used)?;
    let mut analytic_depth: BTreeMap<usize, Vec<f32>> = BTreeMap::new();
    let mut interior: BTreeMap<usize, Vec<bool>> = BTreeMap::new();
    if let Some(g) = geometry {
        for &(i, j) in &pairs {
            for v in [i, j] {
                let cam = &plan.views[v].camera;
                if let std::collections::btree_map::Entry::Vacant(e) = analytic_depth.entry(v) {
                    interior.insert(v, g.interior_mask(cam, margin_sigma));
                    e.insert(g.depth_map(cam));
                }
            }
        }
    }
    let mut rows = Vec::new();
    for (name, d) in &sources {
        let mut sum = TableISum::default();
        let mut depth_rel = Vec::new();
        let mut px_err = Vec::new();
        let mut planar = Vec::new();
        let mut curved = Vec::new();
        let mut cache: BTreeMap<usize, Vec<f32>> = BTreeMap::new();
        for &(i, j) in &pairs {
            for v in [i, j] {
                if let std::collections::btree_map::Entry::Vacant(e) = cache.entry(v) {
                    e.insert(load_depth(dir, d, v)?);
                }
            }
            for (a, b) in [(i, j), (j, i)] {
                let (ca, cb) = (&plan.views[a].camera, &plan.views[b].camera);
                let pair =
                    Pair::new(DepthView { cam: ca, depth: &cache[&a] }, DepthView { cam: cb, depth: &cache[&b] });
                sum.add(corr::table_i_pair(&pair, 0.2, stride));
                if let Some(g) = geometry {
                    let (ta, tb) = (&analytic_depth[&a], &analytic_depth[&b]);
                    let exact = Pair::new(DepthView { cam: ca, depth: ta }, DepthView { cam: cb, depth: tb });
                    let w = ca.width as usize;
                    let wb = cb.width as usize;
                    let (ia, ib) = (&interior[&a], &interior[&b]);
                    for y in (0..ca.height as usize).step_by(stride) {
                        for x in (0..w).step_by(stride) {
                            let dv = cache[&a][y * w + x] as f64;
                            let dt = ta[y * w + x] as f64;
                            if dv > 0.0 && dt > 0.0 && a == i {
                                depth_rel.push((dv - dt).abs() / dt);
                            }
                            if !ia[y * w + x] {
                                continue;
                            }
                            if let (Ok(m), true) = (pair.warp(x, y, cfg.gt_eps), dt > 0.0) {
                                // The analytic correspondence, if the exact surface point is visible in b
                                // and away from b's silhouettes too.
                                if let Ok(e) = exact.warp_with_depth(x as f64, y as f64, dt) {
                                    let vis = g.depth_at(cb, e.u, e.v).is_some_and(|z| (z - e.z).abs() < 1e-4 * e.z);
                                    let pb = (e.v.round() as usize).min(cb.height as usize - 1) * wb
                                        + (e.u.round() as usize).min(wb - 1);
                                    if vis && ib[pb] {
                                        let err = ((m.u - e.u).powi(2) + (m.v - e.v).powi(2)).sqrt();
                                        px_err.push(err);
                                        let sid = g.surface_at(ca, x as f64, y as f64);
                                        if sid.is_some_and(|k| g.is_curved(k)) {
                                            curved.push(err);
                                        } else {
                                            planar.push(err);
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
            if cache.len() > 32 {
                cache.clear();
            }
        }
        let analytic = geometry.map(|_| {
            let frac = |v: &[f64]| v.iter().filter(|&&e| e <= 0.1).count() as f64 / v.len().max(1) as f64;
            let within = frac(&px_err);
            AnalyticErrors {
                planar_matches: planar.len() as u64,
                planar_within_0_1px: frac(&planar),
                curved_matches: curved.len() as u64,
                curved_within_0_1px: frac(&curved),
                curved_px_median: percentile(&mut curved, 0.5),
                margin_sigma,
                depth_pixels: depth_rel.len() as u64,
                depth_rel_median: percentile(&mut depth_rel, 0.5),
                depth_rel_p90: percentile(&mut depth_rel, 0.9),
                matches: px_err.len() as u64,
                match_px_median: percentile(&mut px_err, 0.5),
                match_px_p99: percentile(&mut px_err, 0.99),
                within_0_1px: within,
            }
        });
        rows.push(EvalRow { depth: name.clone(), table_i: sum.finish(), analytic });
    }
    Ok(EvalReport { pairs: pairs.len(), stride, rows })
}

/// Reads the geometry JSON written by `matchgs datagen synth`.
pub fn read_geometry(path: &Path) -> Result<Geometry> {
    read_json(path)
}
