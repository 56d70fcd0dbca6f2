//! Per-Gaussian preprocessing (INRIA `preprocessCUDA`): the view constants, EWA projection,
//! SH colour and the tile rectangle a splat covers.

use super::{RenderOptions, TILE};
use crate::camera::Camera;
use crate::scene::Scene;

/// A projected Gaussian, as the blend loop reads it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Splat {
    pub mx: f32,
    pub my: f32,
    /// Conic (inverse 2D covariance) `[[ca, cb], [cb, cc]]`.
    pub ca: f32,
    pub cb: f32,
    pub cc: f32,
    pub opacity: f32,
    /// View-space z of the mean.
    pub z: f32,
    pub color: [f32; 3],
    /// Camera-frame plane normal, facing the camera.
    pub normal: [f32; 3],
    /// Plane distance |n·μ_cam|.
    pub dist: f32,
    /// Half extents of the α ≥ 1/255 ellipse (conservative), for block skipping.
    pub ex: f32,
    pub ey: f32,
}

/// The per-view constants of the projection, in f32 as the rasterizer uses them.
#[derive(Clone, Copy, Debug)]
pub struct View {
    pub r: [[f32; 3]; 3],
    pub t: [f32; 3],
    pub campos: [f32; 3],
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: usize,
    pub height: usize,
    pub grid_x: usize,
    pub grid_y: usize,
    lim_x_pos: f32,
    lim_x_neg: f32,
    lim_y_pos: f32,
    lim_y_neg: f32,
}

impl View {
    pub fn new(cam: &Camera) -> View {
        let w = cam.width as usize;
        let h = cam.height as usize;
        let f = |x: f64| x as f32;
        let c = cam.center();
        // gsplat's limits in the continuous convention (principal point cx + 0.5); with the centre
        // principal point both equal INRIA's 1.3·tan(fov/2).
        let tan_x = 0.5 * w as f64 / cam.fx;
        let tan_y = 0.5 * h as f64 / cam.fy;
        let ccx = cam.cx + 0.5;
        let ccy = cam.cy + 0.5;
        View {
            r: cam.rotation.map(|row| row.map(f)),
            t: cam.translation.map(f),
            campos: c.map(f),
            fx: f(cam.fx),
            fy: f(cam.fy),
            cx: f(cam.cx),
            cy: f(cam.cy),
            width: w,
            height: h,
            grid_x: w.div_ceil(TILE),
            grid_y: h.div_ceil(TILE),
            lim_x_pos: f((w as f64 - ccx) / cam.fx + 0.3 * tan_x),
            lim_x_neg: f(ccx / cam.fx + 0.3 * tan_x),
            lim_y_pos: f((h as f64 - ccy) / cam.fy + 0.3 * tan_y),
            lim_y_neg: f(ccy / cam.fy + 0.3 * tan_y),
        }
    }
}

const SH_C0: f32 = 0.282_094_8;
const SH_C1: f32 = 0.488_602_52;
const SH_C2: [f32; 5] = [1.092_548_4, -1.092_548_4, 0.315_391_57, -1.092_548_4, 0.546_274_2];
const SH_C3: [f32; 7] =
    [-0.590_043_6, 2.890_611_4, -0.457_045_8, 0.373_176_33, -0.457_045_8, 1.445_305_7, -0.590_043_6];

/// View-dependent colour from SH (INRIA `computeColorFromSH`), `sh[k*3 + c]`.
pub fn eval_sh(degree: u32, sh: &[f32], dir: [f32; 3]) -> [f32; 3] {
    let mut out = [0f32; 3];
    let [x, y, z] = dir;
    for (c, o) in out.iter_mut().enumerate() {
        let s = |k: usize| sh[k * 3 + c];
        let mut r = SH_C0 * s(0);
        if degree > 0 {
            r = r - SH_C1 * y * s(1) + SH_C1 * z * s(2) - SH_C1 * x * s(3);
            if degree > 1 {
                let (xx, yy, zz) = (x * x, y * y, z * z);
                let (xy, yz, xz) = (x * y, y * z, x * z);
                r = r
                    + SH_C2[0] * xy * s(4)
                    + SH_C2[1] * yz * s(5)
                    + SH_C2[2] * (2.0 * zz - xx - yy) * s(6)
                    + SH_C2[3] * xz * s(7)
                    + SH_C2[4] * (xx - yy) * s(8);
                if degree > 2 {
                    r = r
                        + SH_C3[0] * y * (3.0 * xx - yy) * s(9)
                        + SH_C3[1] * xy * z * s(10)
                        + SH_C3[2] * y * (4.0 * zz - xx - yy) * s(11)
                        + SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * s(12)
                        + SH_C3[4] * x * (4.0 * zz - xx - yy) * s(13)
                        + SH_C3[5] * z * (xx - yy) * s(14)
                        + SH_C3[6] * x * (xx - 3.0 * yy) * s(15);
                }
            }
        }
        *o = (r + 0.5).max(0.0);
    }
    out
}

/// Tile rectangle `[x0, y0, x1, y1)` of INRIA's `getRect` (integer truncation, clamped to the grid).
fn get_rect(px: f32, py: f32, radius: i32, gx: usize, gy: usize) -> [u32; 4] {
    let r = radius as f32;
    let t = TILE as f32;
    let lo = |p: f32, g: usize| (((p - r) / t) as i32).clamp(0, g as i32) as u32;
    let hi = |p: f32, g: usize| (((p + r + t - 1.0) / t) as i32).clamp(0, g as i32) as u32;
    [lo(px, gx), lo(py, gy), hi(px, gx), hi(py, gy)]
}

/// Preprocesses Gaussian `i` for `view` (INRIA `preprocessCUDA`): `None` if culled.
pub fn project(scene: &Scene, i: usize, view: &View, opts: &RenderOptions) -> Option<(Splat, [u32; 4])> {
    project_sh(scene, &scene.sh, i, view, opts)
}

/// [`project`] with the colour taken from `sh` (laid out as [`Scene::sh`]) instead of the scene's
/// own coefficients: how a relit copy of the colours is rendered without copying the scene.
pub fn project_sh(scene: &Scene, sh: &[f32], i: usize, view: &View, opts: &RenderOptions) -> Option<(Splat, [u32; 4])> {
    let p = scene.positions[i];
    let r = &view.r;
    let pv = [
        r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + view.t[0],
        r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + view.t[1],
        r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + view.t[2],
    ];
    if !(pv[2] > opts.near) {
        return None;
    }
    let inv_z = 1.0 / pv[2];
    let mx = view.fx * pv[0] * inv_z + view.cx;
    let my = view.fy * pv[1] * inv_z + view.cy;
    // EWA: Jacobian at the mean clamped to the extended field of view.
    let tz = pv[2];
    let tx = (pv[0] / tz).clamp(-view.lim_x_neg, view.lim_x_pos) * tz;
    let ty = (pv[1] / tz).clamp(-view.lim_y_neg, view.lim_y_pos) * tz;
    let j00 = view.fx / tz;
    let j02 = -(view.fx * tx) / (tz * tz);
    let j11 = view.fy / tz;
    let j12 = -(view.fy * ty) / (tz * tz);
    // T = J W (2 x 3).
    let t0 = [j00 * r[0][0] + j02 * r[2][0], j00 * r[0][1] + j02 * r[2][1], j00 * r[0][2] + j02 * r[2][2]];
    let t1 = [j11 * r[1][0] + j12 * r[2][0], j11 * r[1][1] + j12 * r[2][1], j11 * r[1][2] + j12 * r[2][2]];
    let s = scene.cov3d[i];
    let sv = |v: [f32; 3]| {
        [
            s[0] * v[0] + s[1] * v[1] + s[2] * v[2],
            s[1] * v[0] + s[3] * v[1] + s[4] * v[2],
            s[2] * v[0] + s[4] * v[1] + s[5] * v[2],
        ]
    };
    let st0 = sv(t0);
    let st1 = sv(t1);
    let a0 = t0[0] * st0[0] + t0[1] * st0[1] + t0[2] * st0[2];
    let b = t0[0] * st1[0] + t0[1] * st1[1] + t0[2] * st1[2];
    let c0 = t1[0] * st1[0] + t1[1] * st1[1] + t1[2] * st1[2];
    let a = a0 + 0.3;
    let c = c0 + 0.3;
    let det = a * c - b * b;
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    let mut opacity = scene.opacity[i];
    if opts.antialias {
        let det0 = a0 * c0 - b * b;
        opacity *= (det0 / det).max(0.000_025).sqrt();
    }
    let inv = 1.0 / det;
    let (ca, cb, cc) = (c * inv, -b * inv, a * inv);
    let mid = 0.5 * (a + c);
    let disc = (mid * mid - det).max(0.1).sqrt();
    let lambda = (mid + disc).max(mid - disc);
    let radius = (3.0 * lambda.sqrt()).ceil();
    if !(radius.is_finite() && mx.is_finite() && my.is_finite() && ca.is_finite() && cb.is_finite() && cc.is_finite()) {
        return None;
    }
    let rect = get_rect(mx, my, radius.min(1e9) as i32, view.grid_x, view.grid_y);
    if (rect[2] - rect[0]) * (rect[3] - rect[1]) == 0 {
        return None;
    }
    // Colour from SH: direction from the camera centre to the mean, world frame.
    let d = [p[0] - view.campos[0], p[1] - view.campos[1], p[2] - view.campos[2]];
    let dl = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let dir = if dl > 0.0 { [d[0] / dl, d[1] / dl, d[2] / dl] } else { [0.0, 0.0, 1.0] };
    let k = scene.sh_coeffs() * 3;
    let color = eval_sh(scene.sh_degree, &sh[i * k..(i + 1) * k], dir);
    // PGSR plane: normal in the camera frame, flipped to face the camera; distance |n·μ_cam|.
    let nw = scene.normals[i];
    let mut n = [
        r[0][0] * nw[0] + r[0][1] * nw[1] + r[0][2] * nw[2],
        r[1][0] * nw[0] + r[1][1] * nw[1] + r[1][2] * nw[2],
        r[2][0] * nw[0] + r[2][1] * nw[1] + r[2][2] * nw[2],
    ];
    let nd = n[0] * pv[0] + n[1] * pv[1] + n[2] * pv[2];
    if nd > 0.0 {
        n = [-n[0], -n[1], -n[2]];
    }
    // Extent of the α ≥ 1/255 region: dᵀ conic d ≤ 2 ln(255 o)  =>  |dx| ≤ sqrt(2 ln(255 o) a).
    let k2 = 2.0 * (255.0 * opacity).max(1.0).ln();
    let ex = (k2 * a).sqrt() * 1.001 + 0.01;
    let ey = (k2 * c).sqrt() * 1.001 + 0.01;
    Some((Splat { mx, my, ca, cb, cc, opacity, z: pv[2], color, normal: n, dist: nd.abs(), ex, ey }, rect))
}
