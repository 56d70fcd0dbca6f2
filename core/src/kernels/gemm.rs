//! Row-major matrix products in the `nn.Linear` layout: `y[m][n] = sum_k x[m][k] * w[n][k] (+ b[n])`.
//!
//! Every output is one dot product (8 interleaved partial sums, fixed tree, tail), so
//! the result of an entry does not depend on blocking or on how rows are split across threads.

use super::activation::Act;
use super::{dot, Backend};
use crate::error::{internal, Error};

/// Rows of `w` processed per tile (kept in cache while all rows of `x` pass over them).
const N_TILE: usize = 64;

/// `y[M][N] = act(x[M][K] * w[N][K]^T + b)`, with `ldy` the row stride of `y` (>= N).
#[allow(clippy::too_many_arguments)]
pub fn linear(
    be: Backend,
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
    match be {
        Backend::Scalar => {
            scalar(x, m, k, w, n, bias, act, y, ldy);
            Ok(())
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
