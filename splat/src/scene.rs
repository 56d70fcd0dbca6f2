//! A loaded 3DGS scene with the per-Gaussian quantities every view needs, computed once
//! (`docs/research/splat-reference.md` §1.2, §8.1 item 1): activated opacity, exp scales, normalised
//! quaternions, the 3D covariance and the PGSR plane normal (the rotation column of the smallest scale).
//! All in f32, as the INRIA rasterizer computes them.

use super::camera::Camera;
use super::ply::Gaussians;
use glam::DVec3;

#[derive(Clone, Debug, Default)]
pub struct Scene {
    pub sh_degree: u32,
    pub positions: Vec<[f32; 3]>,
    /// sigmoid(logit).
    pub opacity: Vec<f32>,
    /// exp(log-scale).
    pub scales: Vec<[f32; 3]>,
    /// Normalised `(w, x, y, z)`.
    pub quats: Vec<[f32; 4]>,
    /// Σ = R diag(s²) Rᵀ, upper triangle `[xx, xy, xz, yy, yz, zz]`.
    pub cov3d: Vec<[f32; 6]>,
    /// World-space unit normal of the Gaussian's plane (smallest-scale axis), not yet camera-facing.
    pub normals: Vec<[f32; 3]>,
    /// SH coefficients, coefficient-major: `sh[(g*K + k)*3 + c]`, K = (sh_degree+1)².
    pub sh: Vec<f32>,
}

/// The rotation matrix (rows) of a normalised `(w, x, y, z)` quaternion, in f32 as INRIA builds it.
pub fn quat_rotation_f32(q: [f32; 4]) -> [[f32; 3]; 3] {
    let [r, x, y, z] = q;
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - r * z), 2.0 * (x * z + r * y)],
        [2.0 * (x * y + r * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - r * x)],
        [2.0 * (x * z - r * y), 2.0 * (y * z + r * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

impl Scene {
    /// Prepares a scene (consumes the SH array to avoid a copy of the largest buffer).
    pub fn from_gaussians(g: Gaussians) -> Scene {
        let n = g.len();
        let mut s = Scene {
            sh_degree: g.sh_degree,
            opacity: Vec::with_capacity(n),
            scales: Vec::with_capacity(n),
            quats: Vec::with_capacity(n),
            cov3d: Vec::with_capacity(n),
            normals: Vec::with_capacity(n),
            ..Default::default()
        };
        for i in 0..n {
            let o = 1.0 / (1.0 + (-g.opacity_logits[i]).exp());
            let ls = g.log_scales[i];
            let sc = [ls[0].exp(), ls[1].exp(), ls[2].exp()];
            let q = g.rotations[i];
            let qn = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt().max(1e-12);
            let q = [q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn];
            let r = quat_rotation_f32(q);
            let s2 = [sc[0] * sc[0], sc[1] * sc[1], sc[2] * sc[2]];
            let c =
                |a: usize, b: usize| r[a][0] * s2[0] * r[b][0] + r[a][1] * s2[1] * r[b][1] + r[a][2] * s2[2] * r[b][2];
            s.cov3d.push([c(0, 0), c(0, 1), c(0, 2), c(1, 1), c(1, 2), c(2, 2)]);
            let k = if sc[0] <= sc[1] && sc[0] <= sc[2] {
                0
            } else if sc[1] <= sc[2] {
                1
            } else {
                2
            };
            s.normals.push([r[0][k], r[1][k], r[2][k]]);
            s.opacity.push(o);
            s.scales.push(sc);
            s.quats.push(q);
        }
        s.positions = g.positions;
        s.sh = g.sh;
        s
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    pub fn sh_coeffs(&self) -> usize {
        super::ply::sh_coeffs(self.sh_degree)
    }

    /// Axis-aligned bounds of the Gaussian centres.
    pub fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &self.positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] as f64);
                hi[k] = hi[k].max(p[k] as f64);
            }
        }
        if self.is_empty() {
            return ([0.0; 3], [0.0; 3]);
        }
        (lo, hi)
    }
}

/// The INRIA scene extent (`getNerfppNorm`): 1.1 × the largest distance of a camera centre from the
/// mean camera centre. Used to normalise Gaussian scales in the feature export.
pub fn camera_extent(cams: &[Camera]) -> f64 {
    if cams.is_empty() {
        return 1.0;
    }
    let mean = cams.iter().fold(DVec3::ZERO, |m, c| m + c.c()) * (1.0 / cams.len() as f64);
    let r = cams.iter().map(|c| (c.c() - mean).length()).fold(0.0, f64::max);
    let e = r * 1.1;
    if e > 0.0 && e.is_finite() {
        e
    } else {
        1.0
    }
}
