//! The training-time Gaussian feature export (paper §III-A; docs/architecture.md §8): a 59-d vector per Gaussian
//! and its voxel indices at scales 1, 1/2, 1/4, 1/8.
//!
//! Layout of the 59 features (f32):
//! | columns | content | normalisation |
//! |---|---|---|
//! | 0..3 | position μ | world units (the same frame as `poses.npy`) |
//! | 3 | opacity | sigmoid of the stored logit, in (0, 1) |
//! | 4..52 | SH | the 16 × 3 coefficients, coefficient-major (`4 + 3k + c`, k = 0 is DC), as stored; bands above the scene's degree are 0 |
//! | 52..55 | scale | exp of the stored log-scale divided by the scene extent (1.1 × the largest camera distance from the camera centroid, INRIA's `cameras_extent`) |
//! | 55..59 | rotation | unit quaternion (w, x, y, z) with w ≥ 0 |
//!
//! Voxel indices (i32, [G, 4, 3]): `floor((μ − origin) / (voxel_size · 2^s))` for s = 0..3, i.e. scales
//! 1, 1/2, 1/4, 1/8 of the finest resolution; `origin` is the minimum corner of the Gaussian centres.

use super::scene::Scene;

pub const FEATURE_DIM: usize = 59;
pub const VOXEL_SCALES: usize = 4;

/// The G x 59 feature matrix.
pub fn gaussian_features(scene: &Scene, extent: f64) -> Vec<f32> {
    let n = scene.len();
    let k = scene.sh_coeffs();
    let inv_e = (1.0 / extent) as f32;
    let mut out = vec![0f32; n * FEATURE_DIM];
    for (g, row) in out.chunks_exact_mut(FEATURE_DIM).enumerate() {
        row[0..3].copy_from_slice(&scene.positions[g]);
        row[3] = scene.opacity[g];
        row[4..4 + k * 3].copy_from_slice(&scene.sh[g * k * 3..(g + 1) * k * 3]);
        for a in 0..3 {
            row[52 + a] = scene.scales[g][a] * inv_e;
        }
        let q = scene.quats[g];
        let s = if q[0] < 0.0 { -1.0 } else { 1.0 };
        for a in 0..4 {
            row[55 + a] = q[a] * s;
        }
    }
    out
}

/// The finest voxel size used when none is given: 1/256 of the largest side of the centres' bounds.
pub fn default_voxel_size(scene: &Scene) -> f64 {
    let (lo, hi) = scene.bounds();
    let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
    if side > 0.0 {
        side / 256.0
    } else {
        1.0
    }
}

/// The G x 4 x 3 voxel indices and the origin used.
pub fn voxel_indices(scene: &Scene, voxel_size: f64) -> (Vec<i32>, [f64; 3]) {
    let (origin, _) = scene.bounds();
    let mut out = Vec::with_capacity(scene.len() * VOXEL_SCALES * 3);
    for p in &scene.positions {
        for s in 0..VOXEL_SCALES {
            let size = voxel_size * (1u32 << s) as f64;
            for k in 0..3 {
                out.push(((p[k] as f64 - origin[k]) / size).floor() as i32);
            }
        }
    }
    (out, origin)
}
