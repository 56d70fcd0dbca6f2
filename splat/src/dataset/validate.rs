//! Checks of a [`DatasetConfig`] before any work or any file write, and the memory a run will need.
//!
//! Every message names the `matchgs datagen run` option that sets the value (the library's field
//! name follows in parentheses), so a CLI user and a library user both know what to change.

use super::DatasetConfig;
use crate::camera::{Camera, MAX_SIDE};
use crate::{serr, Result};

/// Most novel views per training view (each slot has its own random stream, derived from
/// `view * 10000 + slot`, so more than 9999 would reuse streams).
pub const MAX_NOVEL_PER_VIEW: usize = 1000;
/// Most candidates drawn per novel view.
pub const MAX_TRIES: usize = 10_000;
/// Most pairs per view.
pub const MAX_PAIRS_PER_VIEW: usize = 10_000;
/// Most voxels along the scene's largest side at the finest voxel scale (the indices are i32).
pub const MAX_VOXELS_PER_SIDE: f64 = (1u64 << 24) as f64;

fn finite_in(flag: &str, field: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<()> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(serr!("{flag} {v}: must be a finite number in [{lo}, {hi}]{unit} ({field})"))
    }
}

fn positive_upto(flag: &str, field: &str, v: f64, hi: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 && v <= hi {
        Ok(())
    } else {
        Err(serr!("{flag} {v}: must be a finite number in (0, {hi}] ({field})"))
    }
}

fn count_in(flag: &str, field: &str, v: usize, lo: usize, hi: usize) -> Result<()> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(serr!("{flag} {v}: must be in {lo}..={hi} ({field})"))
    }
}

impl DatasetConfig {
    /// Checks every numeric value (finite, in range, consistent); the sizes that depend on the
    /// inputs are checked by [`DatasetConfig::check_cameras`] and [`check_voxel_size`].
    pub fn validate(&self) -> Result<()> {
        positive_upto("--scale", "image_scale", self.image_scale, 64.0)?;
        count_in("--novel-per-view", "novel_per_view", self.novel_per_view, 0, MAX_NOVEL_PER_VIEW)?;
        count_in("--max-tries", "max_tries", self.max_tries, 1, MAX_TRIES)?;
        let s = &self.sampling;
        finite_in("--max-rotation", "sampling.max_rotation_deg", s.max_rotation_deg, 0.0, 180.0, " degrees")?;
        finite_in("--translation-factor", "sampling.translation_factor", s.translation_factor, 0.0, 100.0, "")?;
        positive_upto("--focal-min", "sampling.focal_min", s.focal_min, 100.0)?;
        positive_upto("--focal-max", "sampling.focal_max", s.focal_max, 100.0)?;
        if s.focal_min > s.focal_max {
            return Err(serr!("--focal-min {} is above --focal-max {}: need 0 < min <= max", s.focal_min, s.focal_max));
        }
        let c = &self.check;
        positive_upto("--check-scale", "check.check_scale", c.check_scale, 4.0)?;
        positive_upto("--check-sigma", "check.sigma", c.sigma, 1e6)?;
        finite_in("--tau-alpha", "check.tau_alpha", c.tau_alpha, 0.0, 1.0, "")?;
        finite_in("--tau-near", "check.tau_near", c.tau_near, 0.0, 100.0, " (fraction of the scene extent)")?;
        let r = &self.render;
        finite_in("--tau", "render.tau_dominant", r.tau_dominant as f64, 0.0, 1.0, "")?;
        for (k, &b) in r.background.iter().enumerate() {
            finite_in("--background", &format!("render.background[{k}]"), b as f64, 0.0, 1.0, "")?;
        }
        positive_upto("(near plane)", "render.near", r.near as f64, 1e6)?;
        let v = &self.validity;
        finite_in("--alpha-min", "validity.alpha_min", v.alpha_min, 0.0, 1.0, "")?;
        finite_in("--coherence-min", "validity.coherence_min", v.coherence_min, 0.0, 1.0, "")?;
        finite_in("--grazing-max", "validity.grazing_max_deg", v.grazing_max_deg, 0.0, 90.0, " degrees")?;
        positive_upto("--gt-eps", "gt_eps", self.gt_eps, 1.0)?;
        let p = &self.pairs;
        finite_in("--covisibility-min", "pairs.covisibility_min", p.covisibility_min, 0.0, 1.0, "")?;
        finite_in("--overlap-min", "pairs.overlap_min", p.overlap_min, 0.0, 1.0, "")?;
        finite_in("--overlap-max", "pairs.overlap_max", p.overlap_max, 0.0, 1.0, "")?;
        if p.overlap_min > p.overlap_max {
            return Err(serr!("--overlap-min {} is above --overlap-max {}", p.overlap_min, p.overlap_max));
        }
        count_in("--pairs-per-view", "pairs.per_view", p.per_view, 1, MAX_PAIRS_PER_VIEW)?;
        if let Some(vs) = self.voxel_size {
            if !(vs.is_finite() && vs > 0.0) {
                return Err(serr!("--voxel-size {vs}: must be a positive finite length (voxel_size)"));
            }
        }
        self.appearance.validate()
    }

    /// The training cameras at `--scale`: every side within 1..=[`MAX_SIDE`] (checked after the
    /// scaling, which is what the renderer will allocate).
    pub fn check_cameras(&self, scaled: &[Camera]) -> Result<()> {
        if scaled.is_empty() {
            return Err(serr!("{}: no cameras", self.cameras.display()));
        }
        for c in scaled {
            if c.width == 0 || c.height == 0 || c.width as u64 > MAX_SIDE || c.height as u64 > MAX_SIDE {
                return Err(serr!(
                    "--scale {}: camera {} would be {}x{}; sides must be within 1..={MAX_SIDE}",
                    self.image_scale,
                    c.name,
                    c.width,
                    c.height
                ));
            }
        }
        Ok(())
    }
}

/// Checks that `voxel_size` keeps the voxel indices of a scene whose largest side is `side`
/// within [`MAX_VOXELS_PER_SIDE`] (far inside i32).
pub fn check_voxel_size(voxel_size: f64, side: f64) -> Result<()> {
    if !(voxel_size.is_finite() && voxel_size > 0.0) {
        return Err(serr!("--voxel-size {voxel_size}: must be a positive finite length (voxel_size)"));
    }
    let n = side / voxel_size;
    if !(n <= MAX_VOXELS_PER_SIDE) {
        return Err(serr!(
            "--voxel-size {voxel_size}: the scene's largest side {side:.4} would span {n:.3e} voxels; at most \
             {MAX_VOXELS_PER_SIDE:.0} (use a voxel size of at least {:.3e})",
            side / MAX_VOXELS_PER_SIDE
        ));
    }
    Ok(())
}

/// The memory a run needs, estimated from the sizes before anything is loaded.
#[derive(Clone, Debug, PartialEq)]
pub struct MemoryEstimate {
    /// Peak bytes (the scene, plus the larger of the render and the pairs stage).
    pub total: u64,
    pub scene: u64,
    pub render: u64,
    pub pairs: u64,
}

impl std::fmt::Display for MemoryEstimate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (scene {}, render {}, pairs stage {})",
            human_bytes(self.total),
            human_bytes(self.scene),
            human_bytes(self.render),
            human_bytes(self.pairs)
        )
    }
}

/// `1234567` -> `"1.2 MB"` (decimal units).
pub fn human_bytes(b: u64) -> String {
    let units = ["B", "kB", "MB", "GB", "TB", "PB", "EB"];
    let mut v = b as f64;
    let mut k = 0;
    while v >= 1000.0 && k + 1 < units.len() {
        v /= 1000.0;
        k += 1;
    }
    if k == 0 {
        format!("{b} B")
    } else {
        format!("{v:.1} {}", units[k])
    }
}

/// Estimates the peak memory of a run over `gaussians` Gaussians read from a PLY of `ply_bytes`,
/// with the (scaled) training cameras `cams`. Deliberately on the high side: the renderer's frame
/// (11 floats per pixel), the written arrays and their encodings, the per-Gaussian scene, splat
/// and feature-export arrays, the co-visibility bit sets and depth maps of the pairs stage.
pub fn estimate_memory(cfg: &DatasetConfig, cams: &[Camera], gaussians: u64, ply_bytes: u64) -> MemoryEstimate {
    let pixels = cams.iter().map(|c| c.width as u64 * c.height as u64).max().unwrap_or(0);
    let views = cams.len() as u64 * (1 + cfg.novel_per_view as u64);
    let g = gaussians;
    // The file, its parsed copy, the scene (activated values, covariances, normals), the renderer's
    // per-Gaussian splats and rectangles, and the feature export (features, voxels, their bytes).
    let scene = ply_bytes
        .saturating_mul(2)
        .saturating_add(g.saturating_mul(160 + 128 + if cfg.features { 2 * 59 * 4 + 2 * 48 } else { 0 }));
    let mut per_pixel = 44 + 1 + 4 + 3 + 4 + 4 + 8;
    if cfg.all_depths {
        per_pixel += 3 * 8;
    }
    if cfg.extras {
        per_pixel += 32;
    }
    let render = pixels
        .saturating_mul(per_pixel)
        .saturating_add(g.saturating_mul(8))
        .saturating_add(cfg.appearance.memory_estimate(g));
    // Co-visibility bit sets, quarter-resolution depths of every view, full depths of up to 17.
    let pairs =
        views.saturating_mul(g.div_ceil(64) * 8 + pixels / 16 * 4 + 64).saturating_add(pixels.saturating_mul(17 * 4));
    MemoryEstimate { total: scene.saturating_add(render.max(pairs)), scene, render, pairs }
}
