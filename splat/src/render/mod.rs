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

mod blend;
pub mod exp;
mod project;
pub mod reference;

use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use super::camera::Camera;
use super::scene::Scene;
use blend::{render_tile, BlendKernel};

pub use exp::exp_f32;
pub use project::{eval_sh, project, project_sh, Splat, View};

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
    /// The blend kernel this CPU runs, detected once.
    blend: BlendKernel,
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
        self.render_sh(scene, &scene.sh, cam, opts, features)
    }

    /// [`Renderer::render`] with the colours from `sh` (laid out as [`Scene::sh`]; the geometry,
    /// hence alpha, depth and normals, is the scene's): renders relit colours without a second scene.
    pub fn render_sh(
        &mut self,
        scene: &Scene,
        sh: &[f32],
        cam: &Camera,
        opts: &RenderOptions,
        features: Option<Features>,
    ) -> &Frame {
        assert!(sh.len() >= scene.sh.len(), "SH array too small");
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
                        match project_sh(scene, sh, ci * chunk + k, view, opts) {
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
        let portable = opts.scalar_kernel || std::env::var_os("MATCHGS_SPLAT_SCALAR").is_some_and(|v| v == "1");
        let kernel = self.blend.for_frame(portable);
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
                            render_tile(tile, list, splats, features, view, opts, kernel, sc, out);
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
