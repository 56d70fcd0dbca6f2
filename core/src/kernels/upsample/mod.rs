//! Bilinear upsampling by an integer factor with `align_corners=False`, as PyTorch computes it.
//!
//! Source coordinate of output index `d`: `src = scale * (d + 0.5) - 0.5` with
//! `scale = f32(1 / factor)`, clamped at 0; `i0 = min(floor(src), n - 1)`,
//! `i1 = i0 + 1` unless `i0 = n - 1`, `l1 = clamp(src - i0, 0, 1)`, `l0 = 1 - l1`. At the last
//! index both taps are the same sample and the weights are still applied.
//!
//! PyTorch has two loop orders. A contiguous NCHW tensor (the fine FPN) takes the nested form
//! `(a*w0 + b*w1)*h0 + (c*w0 + d*w1)*h1`; a channels-last tensor (the transformer's merged
//! message, a permuted view) takes `a*(h0*w0) + b*(h0*w1) + c*(h1*w0) + d*(h1*w1)`.
//!
//! SIMD ([`row_nested`] at factor 2): the interior columns vectorised with the same unfused
//! multiplications and additions in the same order, so every backend gives the scalar bits.

#[allow(unsafe_code)]
mod simd;

use self::simd::Up2;
use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};

/// Taps and weights of one output index.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Taps {
    pub i0: usize,
    pub i1: usize,
    pub l0: f32,
    pub l1: f32,
}

/// Taps of output index `d` for an input axis of length `n` upsampled by `factor`.
pub fn taps(d: usize, n: usize, factor: usize) -> Taps {
    if n == 0 || factor == 0 {
        return Taps { i0: 0, i1: 0, l0: 1.0, l1: 0.0 };
    }
    if factor == 1 {
        return Taps { i0: d.min(n - 1), i1: d.min(n - 1), l0: 1.0, l1: 0.0 };
    }
    let scale = (1.0f64 / factor as f64) as f32;
    let mut src = scale * (d as f32 + 0.5) - 0.5;
    if src < 0.0 {
        src = 0.0;
    }
    let i0 = (libm::floorf(src) as usize).min(n - 1);
    let l1 = (src - i0 as f32).clamp(0.0, 1.0);
    let i1 = if i0 < n - 1 { i0 + 1 } else { i0 };
    Taps { i0, i1, l0: 1.0 - l1, l1 }
}

/// One output row of a channel-major plane, nested order: `out[x]` for all `x` of an output
/// width `ow = factor * iw`, from input rows `r0`, `r1` with row weights `h0`, `h1`.
pub fn row_nested(
    be: Kernels,
    r0: &[f32],
    r1: &[f32],
    h0: f32,
    h1: f32,
    factor: usize,
    out: &mut [f32],
) -> Result<(), Error> {
    let iw = r0.len();
    if r1.len() != iw || out.len() != iw * factor {
        return Err(internal("upsample row lengths"));
    }
    let one = |x: usize| {
        let t = taps(x, iw, factor);
        let a = r0.get(t.i0).copied().unwrap_or(0.0);
        let b = r0.get(t.i1).copied().unwrap_or(0.0);
        let c = r1.get(t.i0).copied().unwrap_or(0.0);
        let d = r1.get(t.i1).copied().unwrap_or(0.0);
        (a * t.l0 + b * t.l1) * h0 + (c * t.l0 + d * t.l1) * h1
    };
    // SIMD: factor 2, where the interior columns follow one even and one odd pattern.
    let (te, to) = (taps(2, iw, 2), taps(1, iw, 2));
    if be.backend() != Backend::Scalar && factor == 2 && iw >= 3 && (te.i0, te.i1, to.i0, to.i1) == (0, 1, 0, 1) {
        let w = Up2 { le: (te.l0, te.l1), lo: (to.l0, to.l1), h: (h0, h1) };
        let k = simd::up2_row(be, r0, r1, w, out);
        // Columns 0 and 1, then 2k.. that the vectors did not cover.
        for x in (0..2).chain(2 * k..2 * iw) {
            if let Some(o) = out.get_mut(x) {
                *o = one(x);
            }
        }
        return Ok(());
    }
    for (x, o) in out.iter_mut().enumerate() {
        *o = one(x);
    }
    Ok(())
}

/// Value of one output pixel of a channel-major plane (`plane` is `h x w`), nested order.
#[inline]
pub fn pixel_nested(plane: &[f32], w: usize, ty: Taps, tx: Taps) -> f32 {
    let g = |y: usize, x: usize| plane.get(y * w + x).copied().unwrap_or(0.0);
    (g(ty.i0, tx.i0) * tx.l0 + g(ty.i0, tx.i1) * tx.l1) * ty.l0
        + (g(ty.i1, tx.i0) * tx.l0 + g(ty.i1, tx.i1) * tx.l1) * ty.l1
}

/// One output token of a channels-last grid (`grid` is `[h][w][c]`), channels-last order.
pub fn token_channels_last(
    be: Kernels,
    grid: &[f32],
    w: usize,
    c: usize,
    ty: Taps,
    tx: Taps,
    out: &mut [f32],
) -> Result<(), Error> {
    let cell = |y: usize, x: usize| grid.get((y * w + x) * c..(y * w + x + 1) * c);
    let (p00, p01, p10, p11) = match (cell(ty.i0, tx.i0), cell(ty.i0, tx.i1), cell(ty.i1, tx.i0), cell(ty.i1, tx.i1)) {
        (Some(a), Some(b), Some(cc), Some(d)) => (a, b, cc, d),
        _ => return Err(internal("upsample token outside grid")),
    };
    if out.len() != c {
        return Err(internal("upsample token length"));
    }
    let (w00, w01, w10, w11) = (ty.l0 * tx.l0, ty.l0 * tx.l1, ty.l1 * tx.l0, ty.l1 * tx.l1);
    match be.backend() {
        // No SIMD variant of this kernel: every backend runs the portable one.
        Backend::Scalar | Backend::Avx2Fma | Backend::Avx512 | Backend::Neon => {
            for ((((o, &a), &b), &cc), &d) in out.iter_mut().zip(p00).zip(p01).zip(p10).zip(p11) {
                *o = a * w00 + b * w01 + cc * w10 + d * w11;
            }
            Ok(())
        }
    }
}
