//! Row-major matrix products in the `nn.Linear` layout: `y[m][n] = sum_k x[m][k] * w[n][k] (+ b[n])`.
//!
//! Every output is computed in an order fixed by `k` alone, so the result of an entry does not
//! depend on blocking or on how rows are split across threads (the tiled coarse matching
//! recomputes blocks and single rows and compares them exactly):
//!
//! * scalar: one dot product, 8 interleaved partial sums, fixed tree, then the tail;
//! * [`linear`] on a SIMD backend (no scratch): dot-product form on register tiles of rows of `x`
//!   by rows of `w` (both contiguous along k), one FMA chain per vector lane with the k tail
//!   zero-filled, then a fixed lane tree;
//! * [`linear_with`] on a SIMD backend (packing scratch of [`scratch_len`]): outer-product form,
//!   rows of `x` packed into panels so that vectors run along m and broadcasts along n (AVX-512
//!   tile: 32 rows by 12 columns), one FMA chain over k in order per output; no horizontal sums.
//!
//! Then `+ b[n]` and the activation, in that order.

#[allow(unsafe_code)]
mod dot;
#[allow(unsafe_code)]
pub(crate) mod packed;

use self::packed::{PACK_M, PANEL_N};
use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::dot::dot;

/// Rows of `w` processed per tile (kept in cache while all rows of `x` pass over them).
const N_TILE: usize = 64;

/// `y[M][N] = act(x[M][K] * w[N][K]^T + b)`, with `ldy` the row stride of `y` (>= N).
#[allow(clippy::too_many_arguments)]
pub fn linear(
    be: Kernels,
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    ldy: usize,
) -> Result<(), Error> {
    if x.len() < m * k || w.len() < n * k || ldy < n || (m > 0 && y.len() < (m - 1) * ldy + n) {
        return Err(internal("linear shapes"));
    }
    if let Some(b) = bias {
        if b.len() < n {
            return Err(internal("linear bias length"));
        }
    }
    match be.backend() {
        // An empty reduction (k = 0) is the bias alone: the scalar loop covers it.
        b if b == Backend::Scalar || k == 0 => {
            scalar(x, m, k, w, n, bias, act, y, ldy);
            Ok(())
        }
        _ => dot::linear(be, x, m, k, w, n, bias, act, y, ldy),
    }
}

/// f32 elements of scratch [`linear_with`] needs for `m` rows of length `k` (every backend).
pub fn scratch_len(m: usize, k: usize) -> usize {
    m.div_ceil(PACK_M) * PACK_M * k
}

/// [`linear`] with packing scratch of at least [`scratch_len`] elements (an error otherwise, for a
/// SIMD backend; the scalar one ignores it). SIMD backends then run the outer-product kernel over
/// packed rows of `x`: each output is one FMA chain over `k` in order, `+ b`, then `act`, whatever
/// the blocking (so rows computed alone or in any block give the same bits).
#[allow(clippy::too_many_arguments)]
pub fn linear_with(
    be: Kernels,
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    packed_product(be, x, m, k, w, false, n, bias, act, y, ldy, scratch)
}

/// f32 elements [`pack_weights`] writes for an `n x k` matrix (every backend).
pub fn packed_weights_len(n: usize, k: usize) -> usize {
    n.div_ceil(PANEL_N) * PANEL_N * k
}

/// `w` (`n x k`) in the layout [`linear_prepacked`] reads on backend `be` (SIMD: column panels
/// read as one stream; scalar: `w` as is). Pack once, multiply many row blocks by it.
pub fn pack_weights(be: Kernels, w: &[f32], n: usize, k: usize, out: &mut [f32]) -> Result<(), Error> {
    match be.backend() {
        Backend::Scalar => {
            let dst = out.get_mut(..n * k).ok_or(internal("pack_weights output"))?;
            dst.copy_from_slice(w.get(..n * k).ok_or(internal("pack_weights input"))?);
            Ok(())
        }
        _ => packed::pack_w(be, w, n, k, out),
    }
}

/// [`linear_with`] with `w` packed by [`pack_weights`] for the same backend: the same bits as
/// [`linear_with`] on the unpacked `w` (each output is the same FMA chain).
#[allow(clippy::too_many_arguments)]
pub fn linear_prepacked(
    be: Kernels,
    x: &[f32],
    m: usize,
    k: usize,
    w_packed: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    packed_product(be, x, m, k, w_packed, true, n, bias, act, y, ldy, scratch)
}

/// [`linear_with`] (`w` in rows) or [`linear_prepacked`] (`w` in [`pack_weights`]'s layout, which
/// on the scalar backend is the rows).
#[allow(clippy::too_many_arguments)]
fn packed_product(
    be: Kernels,
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    w_panels: bool,
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    match be.backend() {
        b if b == Backend::Scalar || k == 0 => linear(Kernels::SCALAR, x, m, k, w, n, bias, act, y, ldy),
        _ => {
            if scratch.len() < scratch_len(m, k) {
                return Err(internal("linear scratch smaller than scratch_len"));
            }
            packed::linear_packed(be, x, m, k, w, w_panels, n, bias, act, y, ldy, scratch)
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn scalar(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    ldy: usize,
) {
    if k == 0 {
        for (r, row) in y.chunks_mut(ldy).take(m).enumerate() {
            let _ = r;
            for (j, v) in row.iter_mut().take(n).enumerate() {
                *v = act.apply(bias.and_then(|b| b.get(j).copied()).unwrap_or(0.0));
            }
        }
        return;
    }
    let mut n0 = 0;
    while n0 < n {
        let n1 = (n0 + N_TILE).min(n);
        for (xr, yr) in x.chunks_exact(k).take(m).zip(y.chunks_mut(ldy)) {
            for ((j, wr), out) in w.chunks_exact(k).enumerate().skip(n0).take(n1 - n0).zip(yr.iter_mut().skip(n0)) {
                let mut v = dot(xr, wr);
                if let Some(b) = bias {
                    v += b.get(j).copied().unwrap_or(0.0);
                }
                *out = act.apply(v);
            }
        }
        n0 = n1;
    }
}
