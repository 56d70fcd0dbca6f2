//! Novel-view sampling and the pre-rendering check (paper §III-B).
//!
//! A novel view is a bounded perturbation of a training view: the camera turns about its own centre
//! by a rotation of uniformly random axis and angle in [0, `max_rotation_deg`], its centre moves in a
//! uniformly random direction by a distance uniform in [0, `translation_factor` × the mean training
//! translation ‖t‖], and its focal lengths are multiplied by a factor uniform in
//! [`focal_min`, `focal_max`] (principal point and image size unchanged).
//!
//! The check renders a candidate (at `check_scale` resolution) and computes
//! Φ = {N_v, ᾱ, ρ_valid, ρ_near}; a candidate is rejected when any statistic is more than `sigma`
//! standard deviations from the mean of the reference population (the training views, or all
//! candidates as in the paper's wording, see [`CheckReference`]).

use serde::{Deserialize, Serialize};

use super::camera::Camera;
use glam::{DMat3, DVec3};

use super::camera;
use super::render::{DepthMode, Frame};
use super::rng::Rng;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplingConfig {
    pub max_rotation_deg: f64,
    pub translation_factor: f64,
    pub focal_min: f64,
    pub focal_max: f64,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        SamplingConfig { max_rotation_deg: 45.0, translation_factor: 0.3, focal_min: 0.85, focal_max: 1.25 }
    }
}

/// Mean ‖t‖ over the training views (the paper's "average train-view translation").
pub fn mean_translation(cams: &[Camera]) -> f64 {
    if cams.is_empty() {
        return 0.0;
    }
    cams.iter().map(|c| c.t().length()).sum::<f64>() / cams.len() as f64
}

/// One perturbed copy of `base`.
pub fn sample_novel(base: &Camera, cfg: &SamplingConfig, mean_t: f64, rng: &mut Rng, name: &str) -> Camera {
    let axis = rng.unit_vector();
    let angle = rng.range(0.0, cfg.max_rotation_deg.to_radians());
    let dr = DMat3::from_axis_angle(DVec3::from(axis).normalize_or_zero(), angle);
    let dir = rng.unit_vector();
    let dist = rng.range(0.0, cfg.translation_factor * mean_t);
    let s = rng.range(cfg.focal_min, cfg.focal_max);
    let center = base.c() + DVec3::from(dir) * dist;
    let rotation = dr * base.r();
    let translation = -(rotation * center);
    Camera {
        name: name.to_string(),
        fx: base.fx * s,
        fy: base.fy * s,
        rotation: camera::to_rows(rotation),
        translation: translation.into(),
        ..base.clone()
    }
}

/// Who defines "normal" for the 2σ test.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CheckReference {
    /// Mean and σ of the training views' statistics (default).
    Train,
    /// Mean and σ across all candidates (the paper's wording).
    Candidates,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckConfig {
    /// Resolution factor of the check renders.
    pub check_scale: f64,
    /// Rejection threshold in standard deviations.
    pub sigma: f64,
    /// τ_α: a pixel is valid when its alpha exceeds this.
    pub tau_alpha: f64,
    /// τ_D as a fraction of the scene extent: a pixel is near when 0 < depth < τ_D.
    pub tau_near: f64,
    pub reference: CheckReference,
}

impl Default for CheckConfig {
    fn default() -> Self {
        CheckConfig { check_scale: 0.25, sigma: 2.0, tau_alpha: 0.5, tau_near: 0.05, reference: CheckReference::Train }
    }
}

/// Φ(v) of one view.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CheckStats {
    /// N_v: Gaussians blended into at least one pixel.
    pub contributing: f64,
    /// ᾱ: mean pixel alpha.
    pub mean_alpha: f64,
    /// ρ_valid: fraction of pixels with alpha > τ_α.
    pub valid_fraction: f64,
    /// ρ_near: fraction of pixels with a valid depth below τ_D.
    pub near_fraction: f64,
}

impl CheckStats {
    pub fn as_array(&self) -> [f64; 4] {
        [self.contributing, self.mean_alpha, self.valid_fraction, self.near_fraction]
    }
    pub const NAMES: [&'static str; 4] = ["contributing", "mean_alpha", "valid_fraction", "near_fraction"];
}

/// Φ of a rendered frame; `near` is τ_D in scene units.
pub fn check_stats(frame: &Frame, mode: DepthMode, tau_alpha: f64, near: f64) -> CheckStats {
    let p = (frame.width * frame.height).max(1) as f64;
    let depth = frame.depth(mode);
    let mut sum_a = 0.0;
    let mut valid = 0usize;
    let mut close = 0usize;
    for (i, &a) in frame.alpha.iter().enumerate() {
        sum_a += a as f64;
        if a as f64 > tau_alpha {
            valid += 1;
            let d = depth[i] as f64;
            if d > 0.0 && d < near {
                close += 1;
            }
        }
    }
    CheckStats {
        contributing: frame.stats.contributing as f64,
        mean_alpha: sum_a / p,
        valid_fraction: valid as f64 / p,
        near_fraction: close as f64 / p,
    }
}

/// Mean and standard deviation of each statistic, with σ floors (1 % of the mean for N_v, 0.01 for
/// the fractions) so that a population with no spread does not reject every candidate.
pub fn reference_stats(pop: &[CheckStats]) -> ([f64; 4], [f64; 4]) {
    let n = pop.len().max(1) as f64;
    let mut mean = [0.0; 4];
    for s in pop {
        for (m, v) in mean.iter_mut().zip(s.as_array()) {
            *m += v / n;
        }
    }
    let mut var = [0.0; 4];
    for s in pop {
        for k in 0..4 {
            var[k] += (s.as_array()[k] - mean[k]).powi(2) / n;
        }
    }
    let floors = [0.01 * mean[0].abs().max(1.0), 0.01, 0.01, 0.01];
    let mut sd = [0.0; 4];
    for k in 0..4 {
        sd[k] = var[k].sqrt().max(floors[k]);
    }
    (mean, sd)
}

/// The names of the statistics on which `s` is rejected (empty: accepted).
pub fn rejected_on(s: &CheckStats, mean: &[f64; 4], sd: &[f64; 4], sigma: f64) -> Vec<&'static str> {
    let v = s.as_array();
    (0..4).filter(|&k| (v[k] - mean[k]).abs() > sigma * sd[k]).map(|k| CheckStats::NAMES[k]).collect()
}
