//! Photometric sub-pixel refinement of the matches, after the network.
//!
//! Each image-1 point moves to where the patch of image 0 around its image-0 point fits image 1
//! best under an affine warp, comparing zero-mean, unit-variance patches (so that a gain and a
//! bias between the images do not matter), by Gauss-Newton. The image-0 point does not move. The
//! network finds the right pixel neighbourhood; this finds the sub-pixel position in it, which
//! the network's fine stage does not learn at this project's training scale
//! (`docs/decisions.md`, "Photometric refinement after the network", has the measurements).
//!
//! The exact definition (the Python twin `matchgs_train.refine` follows it line by line):
//!
//! - images are read as `pixel / 255` at clamped indices (edge pixels repeat outside);
//!   `I(x, y)` is bilinear, and the gradient at `(x, y)` is the bilinear interpolation of the
//!   central differences `(I[c+1] - I[c-1]) / 2` (and in y) at the four surrounding pixels;
//! - the template is `T(u) = I0((x0, y0) + u)` for `u` in `{-r..r}^2`, normalised to
//!   `Tn = (T - mean) / std` (population statistics); a template with `std < MIN_TEXTURE` is
//!   left alone;
//! - the warp is `p(u) = t + A u`, from `t = (x1, y1)` and `A = I`; each iteration samples
//!   `S(u) = I1(p(u))` with its gradient `(gx, gy)`, takes the mean `m` and std `s` of `S`,
//!   the residual `e = (S - m) / s - Tn` and the Jacobian
//!   `J(u) = (gx, gy, gx u'x, gx u'y, gy u'x, gy u'y) / s` with `u' = u / r`, each column
//!   centred by its mean over the patch (the normalisation absorbs a uniform change); then
//!   `H = sum J J^T`, damped on its diagonal by `DAMPING * trace(H) / 6`, `g = sum J e`,
//!   `d = -H^-1 g` (Cholesky), `t += (d0, d1)` and `A += [[d2, d3], [d4, d5]] / r`; it stops
//!   after `iterations` or once `|(d0, d1)|_inf < STEP_TOL`;
//! - the new point `t` is kept when it is finite, within `max_shift` of `(x1, y1)`,
//!   `det A` is in `(0.25, 4)` and the final zero-mean normalised cross-correlation
//!   `mean(Tn * (S - m) / s)` is at least the initial one; otherwise the match is unchanged.
//!
//! Nothing is allocated: a match's patch lives on the stack (six arrays of `(2r+1)^2` floats:
//! template, samples, two gradients, the offsets; 6.9 KB, sized for [`MAX_RADIUS`]), and matches
//! are refined independently, in tasks.

use matchgs_weights::ModelConfig;

use crate::error::Error;
use crate::interface::{GrayImage, Inspector, Match, MatchOptions, Phase};

use crate::parallel::{run_chunks2, task_count, Parallel, MAX_TASKS};

pub use crate::interface::Refinement;

/// The largest patch radius (a 17 x 17 patch).
pub const MAX_RADIUS: u8 = Refinement::MAX_RADIUS;
const MAX_SIDE: usize = 2 * MAX_RADIUS as usize + 1;
const MAX_PIXELS: usize = MAX_SIDE * MAX_SIDE;
/// Templates flatter than this (std of `pixel / 255`, about a third of a grey level) carry no
/// position.
pub const MIN_TEXTURE: f32 = 1.5e-3;
const DAMPING: f32 = 1e-6;
const STEP_TOL: f32 = 1e-3;

/// The last steps of both architectures, after fine matching: the matches move from the
/// network's raw fine frame to pixel positions, `raw + offset` ([`ModelConfig::output_offset`];
/// kept out of the fine stages so that their parity with the reference stays in the reference's
/// frame), then the photometric refinement runs when `opts` asks for it.
pub(crate) fn finish_matches(
    cfg: &ModelConfig,
    images: [&GrayImage; 2],
    opts: &MatchOptions,
    out: &mut [Match],
    inspector: &mut dyn Inspector,
    par: &dyn Parallel,
) -> Result<(), Error> {
    let offset = cfg.output_offset();
    if offset != 0.0 {
        for m in out.iter_mut() {
            m.x0 += offset;
            m.y0 += offset;
            m.x1 += offset;
            m.y1 += offset;
        }
    }
    inspector.phase_done(Phase::FineMatching);
    if let Some(how) = &opts.refine {
        let [img0, img1] = images;
        crate::refine::refine_matches(par, img0, img1, out, how)?;
        inspector.phase_done(Phase::Refinement);
    }
    Ok(())
}

/// Refines the image-1 point of every match in place (pixel positions of `img0` and `img1`, the
/// OpenCV convention), in tasks on `par`. Returns how many moved. Results do not depend on the
/// executor.
pub fn refine_matches(
    par: &dyn Parallel,
    img0: &GrayImage,
    img1: &GrayImage,
    matches: &mut [Match],
    how: &Refinement,
) -> Result<usize, Error> {
    how.check()?;
    img0.check_buffer(0)?;
    img1.check_buffer(1)?;
    let items = matches.len();
    let n = task_count(par, items);
    // One counter per task, in the tasks' scratch slots (exact as f32 below 2^24 matches).
    let mut moved = [0f32; MAX_TASKS];
    run_chunks2(par, n, matches, 1, &mut [] as &mut [u32], 0, items, &mut moved, 1, &|_, chunk, _, slot| {
        let mut k = 0usize;
        for m in chunk.iter_mut() {
            if let Some((x, y)) = refine_one(img0, img1, m.x0, m.y0, m.x1, m.y1, how) {
                m.x1 = x;
                m.y1 = y;
                k += 1;
            }
        }
        if let Some(c) = slot.first_mut() {
            *c = k as f32;
        }
        Ok(())
    })?;
    Ok(moved.iter().map(|&c| c as usize).sum())
}

/// The refined image-1 point of one match, or `None` when it stays where it is.
pub fn refine_one(
    img0: &GrayImage,
    img1: &GrayImage,
    x0: f32,
    y0: f32,
    x1: f32,
    y1: f32,
    how: &Refinement,
) -> Option<(f32, f32)> {
    let r = how.radius.clamp(1, MAX_RADIUS) as i32;
    let side = (2 * r + 1) as usize;
    let n = side * side;
    let inv_n = 1.0 / n as f32;
    let inv_r = 1.0 / r as f32;
    // The patch offsets u, row-major.
    let (mut uxs, mut uys) = ([0f32; MAX_PIXELS], [0f32; MAX_PIXELS]);
    let mut k = 0;
    for uy in -r..=r {
        for ux in -r..=r {
            uxs[k] = ux as f32;
            uys[k] = uy as f32;
            k += 1;
        }
    }

    // The normalised template.
    let mut tn = [0f32; MAX_PIXELS];
    let (mut sum, mut sum2) = (0f32, 0f32);
    for (k, t) in tn.iter_mut().enumerate().take(n) {
        *t = sample(img0, x0 + uxs[k], y0 + uys[k]).0;
        sum += *t;
    }
    let mean = sum * inv_n;
    for t in tn.iter_mut().take(n) {
        *t -= mean;
        sum2 += *t * *t;
    }
    let std = libm::sqrtf(sum2 * inv_n);
    if std.is_nan() || std < MIN_TEXTURE {
        return None;
    }
    for t in tn.iter_mut().take(n) {
        *t /= std;
    }

    let (mut tx, mut ty) = (x1, y1);
    let mut a = [1f32, 0.0, 0.0, 1.0];
    let mut s = [0f32; MAX_PIXELS];
    let mut gx = [0f32; MAX_PIXELS];
    let mut gy = [0f32; MAX_PIXELS];
    // Samples S(u) and gradients at the warp; returns (mean, std) of S.
    let take = |tx: f32, ty: f32, a: &[f32; 4], s: &mut [f32], gx: &mut [f32], gy: &mut [f32]| {
        let mut sum = 0f32;
        for k in 0..n {
            let (ux, uy) = (uxs[k], uys[k]);
            let (v, dx, dy) = sample(img1, tx + a[0] * ux + a[1] * uy, ty + a[2] * ux + a[3] * uy);
            s[k] = v;
            gx[k] = dx;
            gy[k] = dy;
            sum += v;
        }
        let m = sum * inv_n;
        let mut q = 0f32;
        for v in s.iter().take(n) {
            q += (v - m) * (v - m);
        }
        (m, libm::sqrtf(q * inv_n))
    };
    let zncc = |s: &[f32], m: f32, sd: f32| {
        if sd.is_nan() || sd <= 0.0 {
            return -1.0;
        }
        let mut c = 0f32;
        for k in 0..n {
            c += tn[k] * (s[k] - m);
        }
        c * inv_n / sd
    };

    let (mut m, mut sd) = take(tx, ty, &a, &mut s, &mut gx, &mut gy);
    let z_start = zncc(&s, m, sd);
    for _ in 0..how.iterations {
        if sd.is_nan() || sd <= 0.0 {
            return None;
        }
        let inv_s = 1.0 / sd;
        // Column means of J.
        let mut mu = [0f32; 6];
        for k in 0..n {
            let j = jacobian_row(gx[k], gy[k], uxs[k], uys[k], inv_r, inv_s);
            for (acc, v) in mu.iter_mut().zip(j) {
                *acc += v;
            }
        }
        for v in mu.iter_mut() {
            *v *= inv_n;
        }
        let mut h = [[0f32; 6]; 6];
        let mut g = [0f32; 6];
        for k in 0..n {
            let mut j = jacobian_row(gx[k], gy[k], uxs[k], uys[k], inv_r, inv_s);
            for (v, mu) in j.iter_mut().zip(mu) {
                *v -= mu;
            }
            let e = (s[k] - m) * inv_s - tn[k];
            for p in 0..6 {
                g[p] += j[p] * e;
                for q in 0..=p {
                    h[p][q] += j[p] * j[q];
                }
            }
        }
        let d = solve6(&mut h, &g)?;
        tx -= d[0];
        ty -= d[1];
        a[0] -= d[2] * inv_r;
        a[1] -= d[3] * inv_r;
        a[2] -= d[4] * inv_r;
        a[3] -= d[5] * inv_r;
        (m, sd) = take(tx, ty, &a, &mut s, &mut gx, &mut gy);
        if d[0].abs() < STEP_TOL && d[1].abs() < STEP_TOL {
            break;
        }
    }
    let z_end = zncc(&s, m, sd);
    let (dx, dy) = (tx - x1, ty - y1);
    let det = a[0] * a[3] - a[1] * a[2];
    let keep = tx.is_finite()
        && ty.is_finite()
        && dx * dx + dy * dy < how.max_shift * how.max_shift
        && det > 0.25
        && det < 4.0
        && z_end >= z_start;
    keep.then_some((tx, ty))
}

/// `J(u) = (gx, gy, gx u'x, gx u'y, gy u'x, gy u'y) / s` (before centring).
#[inline]
fn jacobian_row(gx: f32, gy: f32, ux: f32, uy: f32, inv_r: f32, inv_s: f32) -> [f32; 6] {
    let (ux, uy) = (ux * inv_r, uy * inv_r);
    let (gx, gy) = (gx * inv_s, gy * inv_s);
    [gx, gy, gx * ux, gx * uy, gy * ux, gy * uy]
}

/// Solves `H d = g` for the lower triangle of `H` (damped, then Cholesky in place); `None` when
/// `H` is not positive definite or not finite.
#[allow(clippy::needless_range_loop)] // index-heavy linear algebra reads best with indices
fn solve6(h: &mut [[f32; 6]; 6], g: &[f32; 6]) -> Option<[f32; 6]> {
    let trace: f32 = (0..6).map(|i| h[i][i]).sum();
    if !(trace.is_finite() && trace > 0.0) {
        return None;
    }
    let damp = DAMPING * trace / 6.0;
    for (i, row) in h.iter_mut().enumerate() {
        row[i] += damp;
    }
    for i in 0..6 {
        for j in 0..=i {
            let mut v = h[i][j];
            for k in 0..j {
                v -= h[i][k] * h[j][k];
            }
            if i == j {
                if v.is_nan() || v <= 0.0 {
                    return None;
                }
                h[i][i] = libm::sqrtf(v);
            } else {
                h[i][j] = v / h[j][j];
            }
        }
    }
    let mut y = [0f32; 6];
    for i in 0..6 {
        let mut v = g[i];
        for k in 0..i {
            v -= h[i][k] * y[k];
        }
        y[i] = v / h[i][i];
    }
    let mut d = [0f32; 6];
    for i in (0..6).rev() {
        let mut v = y[i];
        for k in i + 1..6 {
            v -= h[k][i] * d[k];
        }
        d[i] = v / h[i][i];
    }
    d.iter().all(|v| v.is_finite()).then_some(d)
}

/// `floor(x)` for `|x| < 2^31` (beyond, a value whose pixel reads clamp anyway); NaN gives 0.
#[inline]
fn floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// Pixel `(x, y)` of `img` as `pixel / 255`, at clamped indices.
#[inline]
fn pixel(img: &GrayImage, x: isize, y: isize) -> f32 {
    let xc = x.clamp(0, img.width as isize - 1) as usize;
    let yc = y.clamp(0, img.height as isize - 1) as usize;
    img.pixels.get(yc * img.stride + xc).map_or(0.0, |&p| p as f32 * (1.0 / 255.0))
}

/// The bilinear value at `(x, y)` and the bilinear interpolation of the central differences at
/// the four pixels around it: `(value, d/dx, d/dy)`.
#[inline]
fn sample(img: &GrayImage, x: f32, y: f32) -> (f32, f32, f32) {
    let (fx, fy) = (floor(x), floor(y));
    let (ix, iy) = (fx as isize, fy as isize);
    let (wx, wy) = (x - fx, y - fy);
    // p[r][c]: pixel (ix - 1 + c, iy - 1 + r) (the corners are not needed).
    let mut p = [[0f32; 4]; 4];
    let stride = img.stride;
    let inside = ix >= 1 && iy >= 1 && ix + 2 < img.width as isize && iy + 2 < img.height as isize;
    let block = || {
        let at = (iy - 1) as usize * stride + (ix - 1) as usize; // only when `inside`: no overflow
        img.pixels.get(at..at + 3 * stride + 4)
    };
    match inside.then(block).flatten() {
        // The common case, away from the borders: the same values without the clamping.
        Some(b) => {
            for (r, row) in p.iter_mut().enumerate() {
                for (c, v) in row.iter_mut().enumerate() {
                    *v = b.get(r * stride + c).map_or(0.0, |&q| q as f32 * (1.0 / 255.0));
                }
            }
        }
        None => {
            for (r, row) in p.iter_mut().enumerate() {
                for (c, v) in row.iter_mut().enumerate() {
                    if (r == 0 || r == 3) && (c == 0 || c == 3) {
                        continue;
                    }
                    *v = pixel(img, ix.saturating_add(c as isize - 1), iy.saturating_add(r as isize - 1));
                }
            }
        }
    }
    let lerp2 = |v00: f32, v01: f32, v10: f32, v11: f32| {
        (v00 * (1.0 - wx) + v01 * wx) * (1.0 - wy) + (v10 * (1.0 - wx) + v11 * wx) * wy
    };
    let dx = |r: usize, c: usize| 0.5 * (p[r][c + 1] - p[r][c - 1]);
    let dy = |r: usize, c: usize| 0.5 * (p[r + 1][c] - p[r - 1][c]);
    let v = lerp2(p[1][1], p[1][2], p[2][1], p[2][2]);
    let gx = lerp2(dx(1, 1), dx(1, 2), dx(2, 1), dx(2, 2));
    let gy = lerp2(dy(1, 1), dy(1, 2), dy(2, 1), dy(2, 2));
    (v, gx, gy)
}
