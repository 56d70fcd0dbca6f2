//! x2 bilinear upsampling with `align_corners=True` (LoFTR's FPN), PyTorch CPU semantics: along
//! each axis `scale = (n - 1) / (2n - 1)` and `src = scale * dst` in f32, `i0 = floor(src)`,
//! `i1 = min(i0 + 1, n - 1)`, `l1 = src - i0`, `l0 = 1 - l1`; the value is the height lerp of
//! width lerps `h0 * (w0 * a + w1 * b) + h1 * (w0 * c + w1 * d)`.

use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};
use crate::parallel::{run_chunks, task_count, Parallel};
use crate::tensor::SlabMut;

/// One output coordinate's taps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tap {
    pub i0: usize,
    pub i1: usize,
    pub l0: f32,
    pub l1: f32,
}

/// The tap of output index `o` when `n` samples are upsampled to `2n`.
pub fn tap_align_corners(o: usize, n: usize) -> Tap {
    let m = 2 * n;
    let scale = if m > 1 { (n as f32 - 1.0) / (m as f32 - 1.0) } else { 0.0 };
    let src = scale * o as f32;
    let i0 = (src as usize).min(n.saturating_sub(1));
    let l1 = (src - i0 as f32).clamp(0.0, 1.0);
    let i1 = if i0 + 1 < n { i0 + 1 } else { i0 };
    Tap { i0, i1, l0: 1.0 - l1, l1 }
}

/// `dst[c][2h][2w]` = `src[c][h][w]` upsampled x2 (overwritten), channels split into tasks of
/// `par` (every output is computed alone, so the split changes no bit).
pub fn up2_align_corners(
    be: Kernels,
    par: &dyn Parallel,
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    dst: &mut [f32],
) -> Result<(), Error> {
    let mut out = SlabMut::full(dst, c, 2 * h, 2 * w)?;
    up2_align_corners_rows(be, par, src, c, h, w, &mut out, 0, 2 * h)
}

/// Output rows `[a, b)` of [`up2_align_corners`] into `out` (a slab of the `c x 2h x 2w` map
/// holding them), the same values as the whole map's.
#[allow(clippy::too_many_arguments)]
pub fn up2_align_corners_rows(
    be: Kernels,
    par: &dyn Parallel,
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    out: &mut SlabMut,
    a: usize,
    b: usize,
) -> Result<(), Error> {
    let (oh, ow) = (2 * h, 2 * w);
    if src.len() < c * h * w || out.c != c || out.w != ow || out.h != oh {
        return Err(internal("upsample shapes"));
    }
    if h == 0 || w == 0 {
        return Err(internal("upsample of an empty map"));
    }
    if a > b || a < out.row0 || b > out.row0 + out.rows {
        return Err(internal("upsample rows outside the output slab"));
    }
    let (row0, rows) = (out.row0, out.rows);
    match be.backend() {
        // No SIMD variant of this kernel: every backend runs the portable one.
        Backend::Scalar | Backend::Avx2Fma | Backend::Avx512 | Backend::Neon => {
            run_chunks(par, task_count(par, c), out.data, c, rows * ow, &mut [], 0, &|c0, planes, _| {
                for (k, dp) in planes.chunks_exact_mut(rows * ow).enumerate() {
                    let sp = src.get((c0 + k) * h * w..(c0 + k + 1) * h * w).ok_or(internal("upsample plane"))?;
                    up2_plane(sp, h, w, dp, row0, a, b)?;
                }
                Ok(())
            })
        }
    }
}

/// Output columns whose horizontal taps are computed together.
const TAP_CHUNK: usize = 64;

/// Rows `[a, b)` of one plane of [`up2_align_corners`] into `dp` (rows from `row0`), the column
/// taps computed once per chunk of columns.
fn up2_plane(sp: &[f32], h: usize, w: usize, dp: &mut [f32], row0: usize, a: usize, b: usize) -> Result<(), Error> {
    let ow = 2 * w;
    let mut taps = [Tap { i0: 0, i1: 0, l0: 0.0, l1: 0.0 }; TAP_CHUNK];
    for x0 in (0..ow).step_by(TAP_CHUNK) {
        let n = TAP_CHUNK.min(ow - x0);
        for (k, t) in taps.iter_mut().enumerate().take(n) {
            *t = tap_align_corners(x0 + k, w);
        }
        let taps = taps.get(..n).ok_or(internal("upsample taps"))?;
        for oy in a..b {
            let ty = tap_align_corners(oy, h);
            let r0 = sp.get(ty.i0 * w..(ty.i0 + 1) * w).ok_or(internal("upsample row"))?;
            let r1 = sp.get(ty.i1 * w..(ty.i1 + 1) * w).ok_or(internal("upsample row"))?;
            let at = (oy - row0) * ow + x0;
            let d = dp.get_mut(at..at + n).ok_or(internal("upsample output"))?;
            for (d, tx) in d.iter_mut().zip(taps) {
                let at = |r: &[f32], i: usize| r.get(i).copied().ok_or(internal("upsample column"));
                let top = tx.l0 * at(r0, tx.i0)? + tx.l1 * at(r0, tx.i1)?;
                let bottom = tx.l0 * at(r1, tx.i0)? + tx.l1 * at(r1, tx.i1)?;
                *d = ty.l0 * top + ty.l1 * bottom;
            }
        }
    }
    Ok(())
}
