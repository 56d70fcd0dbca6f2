//! The CPU renderer with INRIA forward semantics (`docs/research/splat-reference.md` §2.1-2.2, §8.1).
//!
//! One pass gives colour, alpha, alpha-blended depth `Σ w z`, dominant-Gaussian depth (the `z` of the
//! first blended Gaussian with α ≥ τ), the PGSR plane maps `N = Σ w n`, `D = Σ w d` and plane depth
//! `D / −(N·K⁻¹p̃)`, and `Σ w f` of any per-Gaussian feature vector (w = α·T).
//!
//! Semantics, exactly as INRIA's `diff-gaussian-rasterization`:
//! * cull `z ≤ near` (0.2); EWA covariance with the Jacobian evaluated at the mean clamped to
//!   1.3 × the half field of view (gsplat's asymmetric form when the principal point is off-centre);
//!   +0.3 px² dilation; `det == 0` dropped; radius `ceil(3·sqrt(λmax))` with the 0.1 floor; the
//!   footprint is INRIA's 16×16 tile rectangle (`getRect`), empty rectangles are culled;
//! * colour from SH (direction from the camera centre to the mean, world frame), +0.5, clamped at 0;
//! * per tile, Gaussians front to back by view z, ties by index (INRIA's stable sort);
//! * per pixel: skip `power > 0`, `α = min(0.99, o·exp(power))`, skip `α < 1/255`, stop *before*
//!   blending the Gaussian that would take T below 1e-4; colour `C + T·background`.
//!
//! Differences, all at float-rounding level: the mean is projected with the exact pinhole model
//! (INRIA divides by `w + 1e-7`), the blend weight is computed as `α·T` before multiplying the
//! value, and `exp` is our [`exp::exp_f32`] (≤ 3 ulp).
//!
//! Implementation: per-Gaussian preprocessing in parallel chunks; one radix sort of the visible
//! Gaussians by depth; per-tile lists built by a counting scatter that keeps depth order; tiles
//! rendered by a pool of scoped threads, each pixel block of 8 lanes processed with lane arrays the
//! compiler vectorises (an AVX2 copy of the same code is selected at run time), with a conservative
//! ellipse-extent test that skips whole blocks before any `exp`. Every buffer lives in [`Renderer`]
//! and is reused: after the first frame of a given size no frame allocates (threads excepted).
//! Output is bit-identical for any thread count, and bit-identical to [`reference::render`].

pub mod exp;
pub mod reference;

use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use super::camera::Camera;
use super::scene::Scene;

pub use exp::exp_f32;

/// Tile side (INRIA `BLOCK_X = BLOCK_Y = 16`).
pub const TILE: usize = 16;
/// Pixels per SIMD block (one row segment of a tile).
pub const LANES: usize = 8;
const TILE_PX: usize = TILE * TILE;
/// Fixed staging channels: colour 3, T, Σwz, dominant z, N 3, D.
const CH_FIXED: usize = 10;

/// Which depth a dataset stores.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthMode {
    /// Alpha-blended `Σ w z` (paper Eq. 2, not normalised by alpha).
    Alpha,
    /// `z` of the first blended Gaussian with `α ≥ τ` (paper Eq. 3).
    Dominant,
    /// PGSR plane depth `D / −(N·K⁻¹p̃)` (paper Eq. 5).
    Plane,
}

impl DepthMode {
    pub fn name(self) -> &'static str {
        match self {
            DepthMode::Alpha => "alpha",
            DepthMode::Dominant => "dominant",
            DepthMode::Plane => "plane",
        }
    }
    pub fn parse(s: &str) -> Option<DepthMode> {
        match s {
            "alpha" => Some(DepthMode::Alpha),
            "dominant" => Some(DepthMode::Dominant),
            "plane" => Some(DepthMode::Plane),
            _ => None,
        }
    }
    pub const ALL: [DepthMode; 3] = [DepthMode::Alpha, DepthMode::Dominant, DepthMode::Plane];
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RenderOptions {
    /// Background colour added with the final transmittance.
    pub background: [f32; 3],
    /// τ of the dominant-Gaussian depth.
    pub tau_dominant: f32,
    /// Near cull on view z (INRIA: 0.2).
    pub near: f32,
    /// Worker threads; 0 = all hardware threads.
    pub threads: usize,
    /// INRIA-2024 / Mip-Splatting antialiasing (opacity × sqrt(det/det₊)); off in the original 3DGS.
    pub antialias: bool,
    /// Force the portable lane-array kernel instead of the AVX2 one (also: `MATCHGS_SPLAT_SCALAR=1`).
    #[serde(default)]
    pub scalar_kernel: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            background: [0.0; 3],
            tau_dominant: 0.5,
            near: 0.2,
            threads: 0,
            antialias: false,
            scalar_kernel: false,
        }
    }
}

/// Per-Gaussian features to accumulate: `data[g*dim + k]`.
#[derive(Clone, Copy, Debug)]
pub struct Features<'a> {
    pub data: &'a [f32],
    pub dim: usize,
}

/// Counters of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameStats {
    /// Gaussians that survived culling (non-empty tile rectangle).
    pub projected: u64,
    /// (Gaussian, tile) list entries.
    pub intersections: u64,
    /// Gaussians blended into at least one pixel (the check statistic N_v).
    pub contributing: u64,
    /// Blended (pixel, Gaussian) pairs.
    pub blended: u64,
}

/// A rendered view. Per-pixel arrays are row-major, H x W (x C).
#[derive(Clone, Debug, Default)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// H x W x 3: `C + T·background` (not clamped).
    pub color: Vec<f32>,
    /// 1 − T.
    pub alpha: Vec<f32>,
    /// Σ w z.
    pub depth_alpha: Vec<f32>,
    /// z of the first blended Gaussian with α ≥ τ; 0 where there is none.
    pub depth_dominant: Vec<f32>,
    /// H x W x 3: Σ w n (camera frame, each n facing the camera; not normalised).
    pub normal_sum: Vec<f32>,
    /// Σ w d, d = |n·μ_cam| (the plane's distance to the camera centre).
    pub dist_sum: Vec<f32>,
    /// D / −(N·ray), ray = ((u − cx)/fx, (v − cy)/fy, 1); 0 where −(N·ray) ≤ 1e-12.
    pub depth_plane: Vec<f32>,
    /// H x W x dim: Σ w f.
    pub features: Vec<f32>,
    pub feature_dim: usize,
    /// Bit g set iff Gaussian g was blended into some pixel.
    pub contributed: Vec<u64>,
    pub stats: FrameStats,
    /// Seconds spent in preprocess, sort, binning, blending, untiling (fast renderer only).
    pub timings: [f64; 5],
}

impl Frame {
    /// The raw depth of `mode` (no validity mask).
    pub fn depth(&self, mode: DepthMode) -> &[f32] {
        match mode {
            DepthMode::Alpha => &self.depth_alpha,
            DepthMode::Dominant => &self.depth_dominant,
            DepthMode::Plane => &self.depth_plane,
        }
    }

    /// Unit camera-frame normal at pixel `p` (zero where nothing was blended).
    pub fn normal(&self, p: usize) -> [f32; 3] {
        let n = &self.normal_sum[p * 3..p * 3 + 3];
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if l > 0.0 {
            [n[0] / l, n[1] / l, n[2] / l]
        } else {
            [0.0; 3]
        }
    }

    /// The normalised normal map, H x W x 3.
    pub fn normals(&self) -> Vec<f32> {
        (0..self.width * self.height).flat_map(|p| self.normal(p)).collect()
    }

    /// Indices of the contributing Gaussians, ascending.
    pub fn contributing_ids(&self) -> Vec<u32> {
        let mut out = Vec::new();
        for (w, &bits) in self.contributed.iter().enumerate() {
            let mut b = bits;
            while b != 0 {
                let t = b.trailing_zeros();
                out.push((w * 64) as u32 + t);
                b &= b - 1;
            }
        }
        out
    }

    fn resize(&mut self, w: usize, h: usize, fdim: usize, n: usize) {
        let p = w * h;
        self.width = w;
        self.height = h;
        self.feature_dim = fdim;
        self.color.resize(p * 3, 0.0);
        self.alpha.resize(p, 0.0);
        self.depth_alpha.resize(p, 0.0);
        self.depth_dominant.resize(p, 0.0);
        self.normal_sum.resize(p * 3, 0.0);
        self.dist_sum.resize(p, 0.0);
        self.depth_plane.resize(p, 0.0);
        self.features.resize(p * fdim, 0.0);
        self.contributed.clear();
        self.contributed.resize(n.div_ceil(64), 0);
        self.stats = FrameStats::default();
    }
}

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
    let color = eval_sh(scene.sh_degree, &scene.sh[i * k..(i + 1) * k], dir);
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

/// One thread's scratch, reused across frames.
#[derive(Default)]
struct Scratch {
    splats: Vec<Splat>,
    gids: Vec<u32>,
    feats: Vec<f32>,
    used: Vec<bool>,
    facc: Vec<f32>,
    bits: Vec<u64>,
    blended: u64,
}

/// Reusable renderer state: every buffer a frame needs.
#[derive(Default)]
pub struct Renderer {
    splats: Vec<Splat>,
    rects: Vec<[u32; 4]>,
    visible: Vec<u32>,
    keys: Vec<u32>,
    sort_ids: Vec<u32>,
    sort_keys: Vec<u32>,
    tile_offsets: Vec<u32>,
    tile_entries: Vec<u32>,
    tile_counts: Vec<u32>,
    tile_cursor: Vec<u32>,
    staging: Vec<f32>,
    scratch: Vec<Scratch>,
    frame: Frame,
}

impl Renderer {
    pub fn new() -> Renderer {
        Renderer::default()
    }

    /// The last rendered frame.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }

    /// Takes the frame out (the next render allocates a new one).
    pub fn take_frame(&mut self) -> Frame {
        std::mem::take(&mut self.frame)
    }

    /// Renders `cam` and returns the frame (valid until the next call).
    pub fn render(&mut self, scene: &Scene, cam: &Camera, opts: &RenderOptions, features: Option<Features>) -> &Frame {
        let threads = if opts.threads == 0 { super::default_threads() } else { opts.threads }.max(1);
        let view = View::new(cam);
        let n = scene.len();
        let fdim = features.map(|f| f.dim).unwrap_or(0);
        if let Some(f) = features {
            assert!(f.data.len() >= n * f.dim, "feature matrix too small");
        }
        self.frame.resize(view.width, view.height, fdim, n);
        let mut clock = std::time::Instant::now();
        let mut lap = |frame: &mut Frame, k: usize| {
            let now = std::time::Instant::now();
            frame.timings[k] = (now - clock).as_secs_f64();
            clock = now;
        };
        if self.scratch.len() < threads {
            self.scratch.resize_with(threads, Scratch::default);
        }

        // 1. Preprocess in parallel chunks.
        self.splats.resize(n, Splat::default());
        self.rects.resize(n, [0; 4]);
        let chunk = n.div_ceil(threads).max(1);
        std::thread::scope(|s| {
            for (ci, (sp, rc)) in self.splats.chunks_mut(chunk).zip(self.rects.chunks_mut(chunk)).enumerate() {
                let view = &view;
                s.spawn(move || {
                    for (k, (sp, rc)) in sp.iter_mut().zip(rc.iter_mut()).enumerate() {
                        match project(scene, ci * chunk + k, view, opts) {
                            Some((s, r)) => {
                                *sp = s;
                                *rc = r;
                            }
                            None => *rc = [0; 4],
                        }
                    }
                });
            }
        });

        lap(&mut self.frame, 0);
        // 2. Sort the visible Gaussians by depth (stable: ties keep index order).
        self.visible.clear();
        self.keys.clear();
        for (i, r) in self.rects.iter().enumerate() {
            if r[2] > r[0] && r[3] > r[1] {
                self.visible.push(i as u32);
                self.keys.push(self.splats[i].z.to_bits());
            }
        }
        radix_sort(&mut self.keys, &mut self.visible, &mut self.sort_keys, &mut self.sort_ids);
        self.frame.stats.projected = self.visible.len() as u64;

        lap(&mut self.frame, 1);
        // 3. Per-tile lists in depth order, built in parallel over bands of tile rows.
        let (gx, gy) = (view.grid_x, view.grid_y);
        let ntiles = gx * gy;
        self.tile_counts.clear();
        self.tile_counts.resize(ntiles, 0);
        let band = gy.div_ceil(threads).max(1);
        {
            let visible = &self.visible;
            let rects = &self.rects;
            std::thread::scope(|s| {
                for (bi, counts) in self.tile_counts.chunks_mut(band * gx).enumerate() {
                    s.spawn(move || {
                        let (y0, y1) = (bi * band, ((bi + 1) * band).min(gy));
                        for &g in visible {
                            let r = rects[g as usize];
                            for ty in (r[1] as usize).max(y0)..(r[3] as usize).min(y1) {
                                for tx in r[0] as usize..r[2] as usize {
                                    counts[(ty - y0) * gx + tx] += 1;
                                }
                            }
                        }
                    });
                }
            });
        }
        self.tile_offsets.clear();
        self.tile_offsets.push(0);
        let mut acc = 0u32;
        for &c in &self.tile_counts {
            acc += c;
            self.tile_offsets.push(acc);
        }
        self.frame.stats.intersections = acc as u64;
        self.tile_entries.resize(acc as usize, 0);
        self.tile_cursor.clear();
        self.tile_cursor.extend_from_slice(&self.tile_offsets[..ntiles]);
        {
            let visible = &self.visible;
            let rects = &self.rects;
            let offsets = &self.tile_offsets;
            let mut rest: &mut [u32] = &mut self.tile_entries;
            std::thread::scope(|s| {
                for (bi, cursor) in self.tile_cursor.chunks_mut(band * gx).enumerate() {
                    let (y0, y1) = (bi * band, ((bi + 1) * band).min(gy));
                    let base = offsets[y0 * gx];
                    let len = (offsets[y1 * gx] - base) as usize;
                    let (mine, tail) = std::mem::take(&mut rest).split_at_mut(len);
                    rest = tail;
                    s.spawn(move || {
                        for &g in visible {
                            let r = rects[g as usize];
                            for ty in (r[1] as usize).max(y0)..(r[3] as usize).min(y1) {
                                for tx in r[0] as usize..r[2] as usize {
                                    let c = &mut cursor[(ty - y0) * gx + tx];
                                    mine[(*c - base) as usize] = g;
                                    *c += 1;
                                }
                            }
                        }
                    });
                }
            });
        }

        lap(&mut self.frame, 2);
        // 4. Rasterise tiles into tile-major staging.
        let scalar = opts.scalar_kernel || std::env::var_os("MATCHGS_SPLAT_SCALAR").is_some_and(|v| v == "1");
        let nch = CH_FIXED + fdim;
        self.staging.resize(ntiles * TILE_PX * nch, 0.0);
        let words = n.div_ceil(64);
        {
            let jobs = Mutex::new(self.staging.chunks_mut(TILE_PX * nch).enumerate());
            let tile_offsets = &self.tile_offsets;
            let tile_entries = &self.tile_entries;
            let splats = &self.splats;
            std::thread::scope(|s| {
                for sc in self.scratch.iter_mut().take(threads) {
                    let jobs = &jobs;
                    let view = &view;
                    s.spawn(move || {
                        sc.bits.clear();
                        sc.bits.resize(words, 0);
                        sc.blended = 0;
                        loop {
                            let job = jobs.lock().ok().and_then(|mut it| it.next());
                            let Some((tile, out)) = job else { break };
                            let list = &tile_entries[tile_offsets[tile] as usize..tile_offsets[tile + 1] as usize];
                            render_tile(tile, list, splats, features, view, opts, scalar, sc, out);
                        }
                    });
                }
            });
        }
        let mut blended = 0;
        for sc in self.scratch.iter().take(threads) {
            blended += sc.blended;
            for (d, &b) in self.frame.contributed.iter_mut().zip(sc.bits.iter()) {
                *d |= b;
            }
        }
        self.frame.stats.blended = blended;
        self.frame.stats.contributing = self.frame.contributed.iter().map(|w| w.count_ones() as u64).sum();

        lap(&mut self.frame, 3);
        // 5. Untile into row-major outputs (parallel over tile rows).
        untile(&mut self.frame, &self.staging, &view, opts, fdim, threads);
        lap(&mut self.frame, 4);
        &self.frame
    }
}

/// Splits `frame`'s row-major outputs into bands of `TILE` rows and fills them from staging.
fn untile(frame: &mut Frame, staging: &[f32], view: &View, opts: &RenderOptions, fdim: usize, threads: usize) {
    let w = view.width;
    let nch = CH_FIXED + fdim;
    let gx = view.grid_x;
    let band_rows = TILE * view.grid_y.div_ceil(threads).max(1);
    let rows = band_rows * w;
    let bg = opts.background;
    std::thread::scope(|s| {
        let it = frame
            .color
            .chunks_mut(rows * 3)
            .zip(frame.alpha.chunks_mut(rows))
            .zip(frame.depth_alpha.chunks_mut(rows))
            .zip(frame.depth_dominant.chunks_mut(rows))
            .zip(frame.normal_sum.chunks_mut(rows * 3))
            .zip(frame.dist_sum.chunks_mut(rows))
            .zip(frame.depth_plane.chunks_mut(rows));
        let mut feats = frame.features.chunks_mut((rows * fdim).max(1));
        for (bi, ((((((col, al), da), dd), ns), ds), dp)) in it.enumerate() {
            let fe = if fdim > 0 { feats.next() } else { None };
            s.spawn(move || {
                let y0 = bi * band_rows;
                let nrows = al.len() / w;
                let mut fe = fe;
                for yy in 0..nrows {
                    let y = y0 + yy;
                    let ty = y / TILE;
                    let vy = (y as f32 - view.cy) / view.fy;
                    for x in 0..w {
                        let tile = ty * gx + x / TILE;
                        let lp = (y % TILE) * TILE + x % TILE;
                        let base = tile * TILE_PX * nch;
                        let g = |c: usize| staging[base + c * TILE_PX + lp];
                        let o = yy * w + x;
                        let t = g(3);
                        for c in 0..3 {
                            col[o * 3 + c] = g(c) + t * bg[c];
                        }
                        al[o] = 1.0 - t;
                        da[o] = g(4);
                        dd[o] = g(5);
                        let nsum = [g(6), g(7), g(8)];
                        ns[o * 3..o * 3 + 3].copy_from_slice(&nsum);
                        let d = g(9);
                        ds[o] = d;
                        let ux = (x as f32 - view.cx) / view.fx;
                        let den = -(nsum[0] * ux + nsum[1] * vy + nsum[2]);
                        dp[o] = if den > 1e-12 { d / den } else { 0.0 };
                        if let Some(fe) = fe.as_deref_mut() {
                            for k in 0..fdim {
                                fe[o * fdim + k] = g(CH_FIXED + k);
                            }
                        }
                    }
                }
            });
        }
    });
}

/// Renders one tile into its staging chunk (channel-major, 256 pixels per channel).
#[allow(clippy::too_many_arguments)]
fn render_tile(
    tile: usize,
    list: &[u32],
    splats: &[Splat],
    features: Option<Features>,
    view: &View,
    opts: &RenderOptions,
    scalar: bool,
    sc: &mut Scratch,
    out: &mut [f32],
) {
    let fdim = features.map(|f| f.dim).unwrap_or(0);
    sc.splats.clear();
    sc.gids.clear();
    sc.feats.clear();
    sc.used.clear();
    for &g in list {
        sc.splats.push(splats[g as usize]);
        sc.gids.push(g);
        if let Some(f) = features {
            sc.feats.extend_from_slice(&f.data[g as usize * f.dim..(g as usize + 1) * f.dim]);
        }
    }
    sc.used.resize(list.len(), false);
    sc.facc.resize(fdim * LANES, 0.0);
    let tx = tile % view.grid_x;
    let ty = tile / view.grid_x;
    let x_base = tx * TILE;
    let y_base = ty * TILE;
    out.fill(0.0);
    let mut blended = 0u64;
    for row in 0..TILE {
        let y = y_base + row;
        if y >= view.height {
            // Rows outside the image: T = 1 so the staging stays well-defined.
            for half in 0..TILE / LANES {
                for l in 0..LANES {
                    out[3 * TILE_PX + row * TILE + half * LANES + l] = 1.0;
                }
            }
            continue;
        }
        for half in 0..TILE / LANES {
            let x0 = x_base + half * LANES;
            let lanes = view.width.saturating_sub(x0).min(LANES);
            let acc = blend_block(
                &sc.splats,
                &sc.feats,
                &mut sc.facc,
                x0 as f32,
                y as f32,
                lanes,
                opts.tau_dominant,
                &mut sc.used,
                scalar,
            );
            blended += acc.blended;
            let p0 = row * TILE + half * LANES;
            for l in 0..LANES {
                let p = p0 + l;
                out[p] = acc.c[0][l];
                out[TILE_PX + p] = acc.c[1][l];
                out[2 * TILE_PX + p] = acc.c[2][l];
                out[3 * TILE_PX + p] = acc.t[l];
                out[4 * TILE_PX + p] = acc.z[l];
                out[5 * TILE_PX + p] = acc.dom[l];
                out[6 * TILE_PX + p] = acc.n[0][l];
                out[7 * TILE_PX + p] = acc.n[1][l];
                out[8 * TILE_PX + p] = acc.n[2][l];
                out[9 * TILE_PX + p] = acc.d[l];
                for k in 0..fdim {
                    out[(CH_FIXED + k) * TILE_PX + p] = sc.facc[k * LANES + l];
                }
            }
        }
    }
    sc.blended += blended;
    for (j, &u) in sc.used.iter().enumerate() {
        if u {
            let g = sc.gids[j] as usize;
            sc.bits[g >> 6] |= 1u64 << (g & 63);
        }
    }
}

/// Accumulators of one 8-pixel block.
pub(crate) struct BlockAcc {
    pub t: [f32; LANES],
    pub c: [[f32; LANES]; 3],
    pub z: [f32; LANES],
    pub dom: [f32; LANES],
    pub n: [[f32; LANES]; 3],
    pub d: [f32; LANES],
    pub blended: u64,
}

#[allow(clippy::too_many_arguments)]
fn blend_block(
    splats: &[Splat],
    feats: &[f32],
    facc: &mut [f32],
    x0: f32,
    y: f32,
    lanes: usize,
    tau: f32,
    used: &mut [bool],
    scalar: bool,
) -> BlockAcc {
    #[cfg(target_arch = "x86_64")]
    {
        if !scalar && std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of
            // `blend_block_avx2`; its memory accesses are bounds-checked slices.
            return unsafe { blend_block_avx2(splats, feats, facc, x0, y, lanes, tau, used) };
        }
    }
    let _ = scalar;
    blend_block_generic(splats, feats, facc, x0, y, lanes, tau, used)
}

/// The same blend loop as [`blend_block_generic`], written with AVX2 intrinsics. Every lane
/// operation mirrors the scalar code (same operations in the same order, no FMA; `min`/`max`
/// operand order chosen so NaN handling matches `f32::min`/`max`), so the output is bit-identical.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn blend_block_avx2(
    splats: &[Splat],
    feats: &[f32],
    facc: &mut [f32],
    x0: f32,
    y: f32,
    lanes: usize,
    tau: f32,
    used: &mut [bool],
) -> BlockAcc {
    use std::arch::x86_64::*;
    let set = |v: f32| _mm256_set1_ps(v);
    let idx = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
    let px = _mm256_add_ps(set(x0), idx);
    let mut live = _mm256_cmp_ps::<_CMP_LT_OQ>(idx, set(lanes as f32));
    let zero = _mm256_setzero_ps();
    let one = set(1.0);
    let mut t = one;
    let (mut c0, mut c1, mut c2, mut z, mut dom, mut found) = (zero, zero, zero, zero, zero, zero);
    let (mut n0, mut n1, mut n2, mut d) = (zero, zero, zero, zero);
    let fdim = facc.len() / LANES;
    facc.fill(0.0);
    let x_last = x0 + (LANES - 1) as f32;
    let mut blended = 0u64;
    let round_bits = _mm256_set1_epi32(exp::ROUND.to_bits() as i32);
    let bias = _mm256_set1_epi32(127);
    for (j, s) in splats.iter().enumerate() {
        let dy = s.my - y;
        if dy.abs() > s.ey || s.mx + s.ex < x0 || s.mx - s.ex > x_last {
            continue;
        }
        let cdy = s.cc * dy * dy;
        let dx = _mm256_sub_ps(set(s.mx), px);
        let q = _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(set(s.ca), dx), dx), set(cdy));
        let power = _mm256_sub_ps(_mm256_mul_ps(set(-0.5), q), _mm256_mul_ps(_mm256_mul_ps(set(s.cb), dx), set(dy)));
        // exp_f32, lane-wise.
        let x = _mm256_min_ps(_mm256_max_ps(power, set(-87.0)), set(88.0));
        let shifted = _mm256_add_ps(_mm256_mul_ps(x, set(exp::LOG2E)), set(exp::ROUND));
        let n = _mm256_sub_ps(shifted, set(exp::ROUND));
        let r = _mm256_sub_ps(_mm256_sub_ps(x, _mm256_mul_ps(n, set(exp::LN2_HI))), _mm256_mul_ps(n, set(exp::LN2_LO)));
        let mut p = set(exp::P[0]);
        for &coef in &exp::P[1..] {
            p = _mm256_add_ps(_mm256_mul_ps(p, r), set(coef));
        }
        let yv = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(p, _mm256_mul_ps(r, r)), r), one);
        let bits =
            _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_sub_epi32(_mm256_castps_si256(shifted), round_bits), bias));
        let e = _mm256_mul_ps(yv, _mm256_castsi256_ps(bits));
        let a = _mm256_min_ps(_mm256_mul_ps(set(s.opacity), e), set(0.99));
        let ok = _mm256_and_ps(
            _mm256_and_ps(live, _mm256_cmp_ps::<_CMP_LE_OQ>(power, zero)),
            _mm256_cmp_ps::<_CMP_GE_OQ>(a, set(1.0 / 255.0)),
        );
        if _mm256_movemask_ps(ok) == 0 {
            continue;
        }
        let a = _mm256_and_ps(a, ok);
        let test_t = _mm256_mul_ps(t, _mm256_sub_ps(one, a));
        let pos = _mm256_cmp_ps::<_CMP_GT_OQ>(a, zero);
        let stop = _mm256_and_ps(pos, _mm256_cmp_ps::<_CMP_LT_OQ>(test_t, set(1e-4)));
        let add = _mm256_andnot_ps(stop, pos);
        live = _mm256_andnot_ps(stop, live);
        let w = _mm256_and_ps(_mm256_mul_ps(a, t), add);
        t = _mm256_blendv_ps(t, test_t, add);
        let first = _mm256_andnot_ps(found, _mm256_and_ps(add, _mm256_cmp_ps::<_CMP_GE_OQ>(a, set(tau))));
        dom = _mm256_blendv_ps(dom, set(s.z), first);
        found = _mm256_or_ps(found, first);
        let add_bits = _mm256_movemask_ps(add);
        if add_bits != 0 {
            blended += add_bits.count_ones() as u64;
            used[j] = true;
            c0 = _mm256_add_ps(c0, _mm256_mul_ps(set(s.color[0]), w));
            c1 = _mm256_add_ps(c1, _mm256_mul_ps(set(s.color[1]), w));
            c2 = _mm256_add_ps(c2, _mm256_mul_ps(set(s.color[2]), w));
            z = _mm256_add_ps(z, _mm256_mul_ps(set(s.z), w));
            n0 = _mm256_add_ps(n0, _mm256_mul_ps(set(s.normal[0]), w));
            n1 = _mm256_add_ps(n1, _mm256_mul_ps(set(s.normal[1]), w));
            n2 = _mm256_add_ps(n2, _mm256_mul_ps(set(s.normal[2]), w));
            d = _mm256_add_ps(d, _mm256_mul_ps(set(s.dist), w));
            if fdim > 0 {
                let fv = &feats[j * fdim..(j + 1) * fdim];
                for (k, &fk) in fv.iter().enumerate() {
                    let acc = &mut facc[k * LANES..(k + 1) * LANES];
                    // SAFETY: `acc` is exactly LANES = 8 f32s long; unaligned load/store.
                    unsafe {
                        let v = _mm256_loadu_ps(acc.as_ptr());
                        _mm256_storeu_ps(acc.as_mut_ptr(), _mm256_add_ps(v, _mm256_mul_ps(set(fk), w)));
                    }
                }
            }
        }
        if _mm256_movemask_ps(live) == 0 {
            break;
        }
    }
    let out = |v: __m256| {
        let mut a = [0f32; LANES];
        // SAFETY: `a` holds 8 f32s; unaligned store.
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) };
        a
    };
    BlockAcc {
        t: out(t),
        c: [out(c0), out(c1), out(c2)],
        z: out(z),
        dom: out(dom),
        n: [out(n0), out(n1), out(n2)],
        d: out(d),
        blended,
    }
}

/// The blend loop over one block of `LANES` pixels in a row (lanes ≥ `lanes` are outside the image).
///
/// Written as straight-line lane loops over arrays with selects instead of branches, so that the
/// compiler turns each loop into a few vector instructions; flags are f32 (0 or 1) for the same reason.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn blend_block_generic(
    splats: &[Splat],
    feats: &[f32],
    facc: &mut [f32],
    x0: f32,
    y: f32,
    lanes: usize,
    tau: f32,
    used: &mut [bool],
) -> BlockAcc {
    let mut t = [1.0f32; LANES];
    let mut c = [[0.0f32; LANES]; 3];
    let mut z = [0.0f32; LANES];
    let mut dom = [0.0f32; LANES];
    let mut found = [0.0f32; LANES];
    let mut nn = [[0.0f32; LANES]; 3];
    let mut d = [0.0f32; LANES];
    let mut live = [0.0f32; LANES];
    for (l, v) in live.iter_mut().enumerate() {
        *v = if l < lanes { 1.0 } else { 0.0 };
    }
    let fdim = facc.len() / LANES;
    facc.fill(0.0);
    let mut px = [0.0f32; LANES];
    for (l, p) in px.iter_mut().enumerate() {
        *p = x0 + l as f32;
    }
    let x_last = x0 + (LANES - 1) as f32;
    let mut blended = 0u64;
    for (j, s) in splats.iter().enumerate() {
        let dy = s.my - y;
        // Conservative skip: the block is outside the α ≥ 1/255 ellipse's bounding box.
        if dy.abs() > s.ey || s.mx + s.ex < x0 || s.mx - s.ex > x_last {
            continue;
        }
        let mut power = [0.0f32; LANES];
        let mut alpha = [0.0f32; LANES];
        let cdy = s.cc * dy * dy;
        for l in 0..LANES {
            let dx = s.mx - px[l];
            power[l] = -0.5 * (s.ca * dx * dx + cdy) - s.cb * dx * dy;
        }
        for l in 0..LANES {
            alpha[l] = (s.opacity * exp_f32(power[l])).min(0.99);
        }
        let mut any = 0u32;
        for l in 0..LANES {
            let ok = (live[l] > 0.0) & (power[l] <= 0.0) & (alpha[l] >= 1.0 / 255.0);
            alpha[l] = if ok { alpha[l] } else { 0.0 };
            any |= ok as u32;
        }
        if any == 0 {
            continue;
        }
        let mut w = [0.0f32; LANES];
        let mut n_added = 0u32;
        let mut n_live = 0u32;
        for l in 0..LANES {
            let a = alpha[l];
            let test_t = t[l] * (1.0 - a);
            let stop = (a > 0.0) & (test_t < 1e-4);
            let add = (a > 0.0) & !stop;
            live[l] = if stop { 0.0 } else { live[l] };
            w[l] = if add { a * t[l] } else { 0.0 };
            t[l] = if add { test_t } else { t[l] };
            let first = add & (a >= tau) & (found[l] == 0.0);
            dom[l] = if first { s.z } else { dom[l] };
            found[l] = if first { 1.0 } else { found[l] };
            n_added += add as u32;
            n_live += (live[l] > 0.0) as u32;
        }
        if n_added > 0 {
            blended += n_added as u64;
            used[j] = true;
            for l in 0..LANES {
                let wl = w[l];
                c[0][l] += s.color[0] * wl;
                c[1][l] += s.color[1] * wl;
                c[2][l] += s.color[2] * wl;
                z[l] += s.z * wl;
                nn[0][l] += s.normal[0] * wl;
                nn[1][l] += s.normal[1] * wl;
                nn[2][l] += s.normal[2] * wl;
                d[l] += s.dist * wl;
            }
            if fdim > 0 {
                let fv = &feats[j * fdim..(j + 1) * fdim];
                for (k, &fk) in fv.iter().enumerate() {
                    let acc = &mut facc[k * LANES..(k + 1) * LANES];
                    for l in 0..LANES {
                        acc[l] += fk * w[l];
                    }
                }
            }
        }
        if n_live == 0 {
            break;
        }
    }
    BlockAcc { t, c, z, dom, n: nn, d, blended }
}

/// LSD radix sort of `(keys, ids)` by key, stable (8-bit digits, passes with one bucket skipped).
fn radix_sort(keys: &mut Vec<u32>, ids: &mut Vec<u32>, tmp_k: &mut Vec<u32>, tmp_i: &mut Vec<u32>) {
    let n = keys.len();
    tmp_k.resize(n, 0);
    tmp_i.resize(n, 0);
    for pass in 0..4 {
        let shift = pass * 8;
        let mut hist = [0usize; 256];
        for &k in keys.iter() {
            hist[((k >> shift) & 255) as usize] += 1;
        }
        if hist.contains(&n) {
            continue;
        }
        let mut sum = 0;
        for h in hist.iter_mut() {
            let c = *h;
            *h = sum;
            sum += c;
        }
        for i in 0..n {
            let k = keys[i];
            let b = ((k >> shift) & 255) as usize;
            tmp_k[hist[b]] = k;
            tmp_i[hist[b]] = ids[i];
            hist[b] += 1;
        }
        std::mem::swap(keys, tmp_k);
        std::mem::swap(ids, tmp_i);
    }
}
