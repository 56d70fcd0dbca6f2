//! Ground-truth correspondences (back-projection, reprojection, depth-consistency check) and the
//! annotation-error metrics of paper Table I.
//!
//! Pixel `(x, y)` of view i (index coordinates, see the module docs of [`crate`]) with depth
//! `d = D_i[y, x] > 0` back-projects to `X_i = d K_i⁻¹ (x, y, 1)ᵀ`, moves to `X_j = R_ji X_i + t_ji`
//! and reprojects to `p_j ~ K_j X_j`. It is a valid ground-truth match when `z_j > 0`, `p_j` rounds
//! to a pixel inside image j, that pixel has depth `d' > 0`, and `|d' − z_j| < ε·d'` (relative depth
//! consistency; LoFTR hard-codes ε = 0.2, we default to 0.05).

use serde::{Deserialize, Serialize};

use super::camera::Camera;
use glam::{DMat3, DVec3, Mat3, Vec3};

/// A view with its depth map (H x W, 0 = invalid).
#[derive(Clone, Copy)]
pub struct DepthView<'a> {
    pub cam: &'a Camera,
    pub depth: &'a [f32],
}

/// Why a pixel has no match.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Miss {
    NoDepth,
    Behind,
    OutOfView,
    NoTargetDepth,
    Inconsistent,
}

/// The warp of one pixel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Warp {
    /// Index coordinates in view j.
    pub u: f64,
    pub v: f64,
    /// z of the point in camera j (the paper's d̂').
    pub z: f64,
    /// Depth of view j at the nearest pixel (d').
    pub target_depth: f64,
}

/// Precomputed relative geometry i → j.
pub struct Pair<'a> {
    pub a: DepthView<'a>,
    pub b: DepthView<'a>,
    r: DMat3,
    t: DVec3,
}

impl<'a> Pair<'a> {
    pub fn new(a: DepthView<'a>, b: DepthView<'a>) -> Pair<'a> {
        let (r, t) = a.cam.relative_to(b.cam);
        Pair { a, b, r, t }
    }

    /// Warps pixel (x, y) of view a with depth `d` (no consistency check).
    pub fn warp_with_depth(&self, x: f64, y: f64, d: f64) -> Result<Warp, Miss> {
        if !(d > 0.0) {
            return Err(Miss::NoDepth);
        }
        let xa = self.a.cam.unproject(x, y, d);
        let xb = self.r * xa + self.t;
        if !(xb.z > 1e-9) {
            return Err(Miss::Behind);
        }
        let (u, v) = self.b.cam.project_cam(xb);
        let (w, h) = (self.b.cam.width as f64, self.b.cam.height as f64);
        if !(u >= -0.5 && u < w - 0.5 && v >= -0.5 && v < h - 0.5) {
            return Err(Miss::OutOfView);
        }
        let (iu, iv) = ((u.round() as usize).min(w as usize - 1), (v.round() as usize).min(h as usize - 1));
        let dt = self.b.depth[iv * self.b.cam.width as usize + iu] as f64;
        if !(dt > 0.0) {
            return Err(Miss::NoTargetDepth);
        }
        Ok(Warp { u, v, z: xb.z, target_depth: dt })
    }

    /// Warps pixel (x, y) of view a with its own depth, then applies the consistency check.
    pub fn warp(&self, x: usize, y: usize, eps: f64) -> Result<Warp, Miss> {
        let d = self.a.depth[y * self.a.cam.width as usize + x] as f64;
        let w = self.warp_with_depth(x as f64, y as f64, d)?;
        if (w.target_depth - w.z).abs() < eps * w.target_depth {
            Ok(w)
        } else {
            Err(Miss::Inconsistent)
        }
    }

    /// Fraction of valid-depth pixels of a (sampled every `stride` pixels) with a valid match in b.
    pub fn overlap(&self, eps: f64, stride: usize) -> f64 {
        let (w, h) = (self.a.cam.width as usize, self.a.cam.height as usize);
        let stride = stride.max(1);
        let (mut valid, mut matched) = (0usize, 0usize);
        for y in (0..h).step_by(stride) {
            for x in (0..w).step_by(stride) {
                if self.a.depth[y * w + x] > 0.0 {
                    valid += 1;
                    if self.warp(x, y, eps).is_ok() {
                        matched += 1;
                    }
                }
            }
        }
        if valid == 0 {
            0.0
        } else {
            matched as f64 / valid as f64
        }
    }

    /// The essential matrix `E = [t]× R` of the pair (normalised coordinates, a → b).
    pub fn essential(&self) -> DMat3 {
        // [t]× applied to each column of R.
        let r = self.r;
        DMat3::from_cols(self.t.cross(r.x_axis), self.t.cross(r.y_axis), self.t.cross(r.z_axis))
    }

    /// The trainer's warp of pixel (x, y) of view a: LoFTR / EfficientLoFTR `warp_kpts`, in f32 as the
    /// trainer runs it (see [`LoftrWarp`]). Returns the warped index coordinates in view b, or None
    /// where `warp_kpts` marks the keypoint invalid.
    pub fn warp_loftr(&self, lw: &LoftrWarp, x: f32, y: f32) -> Option<(f32, f32)> {
        let (wa, ha) = (self.a.cam.width as usize, self.a.cam.height as usize);
        let (xr, yr) = (x.round_ties_even(), y.round_ties_even()); // torch.round
        if !(xr >= 0.0 && yr >= 0.0 && (xr as usize) < wa && (yr as usize) < ha) {
            return None;
        }
        let d = self.a.depth[yr as usize * wa + xr as usize];
        if d == 0.0 {
            return None;
        }
        // Unproject (K0⁻¹ · (x d, y d, d)), rigid transform, project with K1 and divide by z + 1e-4.
        let x1 = lw.r * (lw.k0_inv * Vec3::new(x * d, y * d, d)) + lw.t;
        let p = lw.k1 * x1;
        let (u, v) = (p.x / (p.z + lw.z_eps), p.y / (p.z + lw.z_eps));
        let (wb, hb) = (self.b.cam.width as f32, self.b.cam.height as f32);
        if !(u > 0.0 && u < wb - 1.0 && v > 0.0 && v < hb - 1.0) {
            return None;
        }
        // The target depth is read at the truncated coordinates (torch `.long()`), not the rounded ones.
        let d1 = self.b.depth[v as usize * self.b.cam.width as usize + u as usize];
        // d1 = 0 gives ±inf or NaN here: both fail, as in torch.
        (((d1 - x1.z) / d1).abs() < lw.eps).then_some((u, v))
    }
}

/// The f32 quantities LoFTR's `warp_kpts` works with for one pair, built from our dataset files the
/// way the LoFTR / EfficientLoFTR MegaDepth and ScanNet loaders build them: `T_0to1 = T1 · T0⁻¹` in
/// f64 cast to f32, `K` cast to f32 and inverted in f32 (depth maps are stored in f32 already).
pub struct LoftrWarp {
    k0_inv: Mat3,
    k1: Mat3,
    r: Mat3,
    t: Vec3,
    /// Added to the projected z before the division (LoFTR: 1e-4, "to avoid zero depth").
    pub z_eps: f32,
    /// Relative depth-consistency threshold (LoFTR hard-codes 0.2).
    pub eps: f32,
}

impl LoftrWarp {
    /// LoFTR's constants: `z_eps` = 1e-4, `eps` = 0.2.
    pub fn new(pair: &Pair) -> LoftrWarp {
        Self::with_constants(pair, 1e-4, 0.2)
    }

    pub fn with_constants(pair: &Pair, z_eps: f32, eps: f32) -> LoftrWarp {
        let (a, b) = (pair.a.cam, pair.b.cam);
        let (fx, fy, cx, cy) = (a.fx as f32, a.fy as f32, a.cx as f32, a.cy as f32);
        let k0_inv = Mat3::from_cols(
            Vec3::new(1.0 / fx, 0.0, 0.0),
            Vec3::new(0.0, 1.0 / fy, 0.0),
            Vec3::new(-cx / fx, -cy / fy, 1.0),
        );
        let k1 = super::camera::from_rows(&b.k()).as_mat3();
        LoftrWarp { k0_inv, k1, r: pair.r.as_mat3(), t: pair.t.as_vec3(), z_eps, eps }
    }
}

/// Symmetric epipolar error (paper Table I) of the match (pa in a, pb in b), in normalised image
/// coordinates: ½(|x̃bᵀE x̃a| / ‖(E x̃a)₁,₂‖ + |x̃aᵀEᵀ x̃b| / ‖(Eᵀ x̃b)₁,₂‖).
pub fn symmetric_epipolar(e: &DMat3, ka: &Camera, kb: &Camera, pa: (f64, f64), pb: (f64, f64)) -> f64 {
    let (xa, xb) = (ka.ray(pa.0, pa.1), kb.ray(pb.0, pb.1));
    let l = *e * xa;
    let lt = e.transpose() * xb;
    let num = xb.dot(l).abs();
    let n1 = l.truncate().length();
    let n2 = lt.truncate().length();
    if n1 == 0.0 || n2 == 0.0 {
        return 0.0;
    }
    0.5 * (num / n1 + num / n2)
}

/// Accumulated Table I metrics over many matches.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TableI {
    /// Matches evaluated.
    pub matches: u64,
    /// Mean symmetric epipolar error (normalised coordinates) of our f64 ground-truth matches.
    pub epipolar: f64,
    /// Mean relative reprojection error |d̂' − d'| / d'.
    pub relative: f64,
    /// Matches LoFTR's f32 `warp_kpts` keeps on the same pixels.
    #[serde(default)]
    pub loftr_matches: u64,
    /// Mean symmetric epipolar error (f64, against the f64 essential matrix) of those matches.
    #[serde(default)]
    pub loftr_epipolar: f64,
}

/// Sums for [`TableI`].
#[derive(Clone, Copy, Debug, Default)]
pub struct TableISum {
    pub n: u64,
    pub epi: f64,
    pub rel: f64,
    pub n_loftr: u64,
    pub epi_loftr: f64,
}

impl TableISum {
    pub fn add(&mut self, o: TableISum) {
        self.n += o.n;
        self.epi += o.epi;
        self.rel += o.rel;
        self.n_loftr += o.n_loftr;
        self.epi_loftr += o.epi_loftr;
    }
    pub fn finish(&self) -> TableI {
        let n = self.n.max(1) as f64;
        TableI {
            matches: self.n,
            epipolar: self.epi / n,
            relative: self.rel / n,
            loftr_matches: self.n_loftr,
            loftr_epipolar: self.epi_loftr / self.n_loftr.max(1) as f64,
        }
    }
}

/// Table I sums of one pair: every `stride`-th pixel of a with depth whose warp lands on a pixel of b
/// with depth and passes the (loose) consistency check `eps` (LoFTR's 0.2 by default, so occlusions
/// are excluded but depth errors are measured rather than filtered). On the same pixels, the
/// epipolar error of the matches LoFTR's f32 `warp_kpts` computes from the same files (`loftr`).
pub fn table_i_pair(pair: &Pair, eps: f64, stride: usize) -> TableISum {
    table_i_pair_with(pair, eps, stride, &LoftrWarp::new(pair))
}

/// [`table_i_pair`] with other `warp_kpts` constants.
pub fn table_i_pair_with(pair: &Pair, eps: f64, stride: usize, loftr: &LoftrWarp) -> TableISum {
    let e = pair.essential();
    let (w, h) = (pair.a.cam.width as usize, pair.a.cam.height as usize);
    let mut s = TableISum::default();
    for y in (0..h).step_by(stride.max(1)) {
        for x in (0..w).step_by(stride.max(1)) {
            let pa = (x as f64, y as f64);
            if let Ok(m) = pair.warp(x, y, eps) {
                s.n += 1;
                s.epi += symmetric_epipolar(&e, pair.a.cam, pair.b.cam, pa, (m.u, m.v));
                s.rel += (m.z - m.target_depth).abs() / m.target_depth;
            }
            if let Some((u, v)) = pair.warp_loftr(loftr, x as f32, y as f32) {
                s.n_loftr += 1;
                s.epi_loftr += symmetric_epipolar(&e, pair.a.cam, pair.b.cam, pa, (u as f64, v as f64));
            }
        }
    }
    s
}
