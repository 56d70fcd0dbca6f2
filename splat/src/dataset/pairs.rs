//! Stage 3 of a run: pair selection by co-visibility and depth-warp overlap, the Gaussian feature
//! export, the report (`report.json`) and the contact sheet.
//!
//! Every output is recomputed and compared with what is on disk (a file is rewritten only when its
//! bytes differ), so a resume repairs a damaged or half-exported output instead of trusting that
//! its existence means it is whole.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::progress_bar;
use super::{
    mkdir, npy_write, npy_write_if_changed, read_json, sheet, view_name, write_json, DatasetConfig, Plan, RunOptions,
    ViewMeta,
};
use crate::camera::Camera;
use crate::corr::{self, DepthView, Pair, TableI, TableISum};
use crate::features;
use crate::npy;
use crate::scene::Scene;
use crate::{Result, SplatError};

pub(super) fn load_depth(out: &Path, dir: &str, i: usize) -> Result<Vec<f32>> {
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

pub(super) fn pairs_stage(
    scene: &Scene,
    plan: &Plan,
    cfg: &DatasetConfig,
    out: &Path,
    ro: &RunOptions,
) -> Result<usize> {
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
        let f = features::gaussian_features(scene, plan.extent);
        npy_write_if_changed(&out.join("gaussians.npy"), &f, &[scene.len(), features::FEATURE_DIM])?;
        let size = cfg.voxel_size.unwrap_or_else(|| features::default_voxel_size(scene));
        let (vox, origin) = features::voxel_indices(scene, size);
        npy_write_if_changed(&out.join("gaussian_voxels.npy"), &vox, &[scene.len(), features::VOXEL_SCALES, 3])?;
        vsize = Some(size);
        vorigin = Some(origin);
        mkdir(&out.join("pair_gaussians"))?;
        for (k, &(i, j, _)) in pairs.iter().enumerate() {
            let p = out.join("pair_gaussians").join(format!("{}.npy", view_name(k)));
            let mut ids = Vec::new();
            for (w, (a, b)) in sets[i].iter().zip(&sets[j]).enumerate() {
                let mut bits = a | b;
                while bits != 0 {
                    ids.push((w * 64) as i32 + bits.trailing_zeros() as i32);
                    bits &= bits - 1;
                }
            }
            npy_write_if_changed(&p, &ids, &[ids.len()])?;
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
