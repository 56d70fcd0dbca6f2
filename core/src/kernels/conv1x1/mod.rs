//! 1x1 convolution without bias on channel-major rows: `y[co][p] = sum over ci in order of
//! w[co][ci] * x[ci][p]` (PyTorch weight layout `[cout][cin][1][1]`). SIMD variants: the same
//! order with fused multiply-adds, a register tile of output channels by vectors of columns.

#[allow(unsafe_code)]
mod simd;

use self::simd::Conv1Row;
use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};
use crate::tensor::{Slab, SlabMut};

/// Output channels computed together.
const NB: usize = 4;
const CHUNK: usize = 64;

/// Computes absolute rows `[a, b)` of `out` from the same rows of `input`.
/// When `accumulate` is set the result is added to what `out` holds (`out + conv(x)`, the sum
/// computed as `conv(x) + out` like upstream's `outconv(x) + upsampled`).
pub fn conv1x1_rows(
    be: Kernels,
    weight: &[f32],
    input: &Slab,
    out: &mut SlabMut,
    a: usize,
    b: usize,
    accumulate: bool,
) -> Result<(), Error> {
    let (cin, cout) = (input.c, out.c);
    if weight.len() != cin * cout || input.w != out.w {
        return Err(internal("conv1x1 shapes"));
    }
    if a >= b {
        return Ok(());
    }
    if a < input.row0 || b > input.row0 + input.rows || a < out.row0 || b > out.row0 + out.rows {
        return Err(internal("conv1x1 rows outside slabs"));
    }
    match be.backend() {
        Backend::Scalar => scalar(weight, input, out, a, b, accumulate),
        _ => {
            let (ci, co, w) = (input.c, out.c, out.w);
            for y in a..b {
                let args = Conv1Row {
                    weight,
                    cin: ci,
                    cout: co,
                    w,
                    inp: input.data,
                    ibase: (y - input.row0) * w,
                    ics: input.rows * w,
                    accumulate,
                };
                simd::conv1x1_row(be, &args, out.data, (y - out.row0) * w, out.rows * w)?;
            }
            Ok(())
        }
    }
}

fn scalar(weight: &[f32], input: &Slab, out: &mut SlabMut, a: usize, b: usize, accumulate: bool) -> Result<(), Error> {
    let (cin, cout, w) = (input.c, out.c, out.w);
    let mut acc = [0.0f32; NB * CHUNK];
    for y in a..b {
        let mut co0 = 0;
        while co0 < cout {
            let nb = NB.min(cout - co0);
            let mut x0 = 0;
            while x0 < w {
                let x1 = (x0 + CHUNK).min(w);
                let n = x1 - x0;
                acc.iter_mut().for_each(|v| *v = 0.0);
                for ci in 0..cin {
                    let mut w4 = [0.0f32; NB];
                    for (k, v) in w4.iter_mut().enumerate().take(nb) {
                        *v = weight.get((co0 + k) * cin + ci).copied().unwrap_or(0.0);
                    }
                    let row = input.row(ci, y).ok_or(internal("conv1x1 input row"))?;
                    let src = row.get(x0..x1).ok_or(internal("conv1x1 input row"))?;
                    for (px, &v) in acc.chunks_exact_mut(NB).take(n).zip(src) {
                        px[0] += w4[0] * v;
                        px[1] += w4[1] * v;
                        px[2] += w4[2] * v;
                        px[3] += w4[3] * v;
                    }
                }
                for k in 0..nb {
                    let orow = out.row_mut(co0 + k, y).ok_or(internal("conv1x1 output row"))?;
                    let dst = orow.get_mut(x0..x1).ok_or(internal("conv1x1 output row"))?;
                    for (d, px) in dst.iter_mut().zip(acc.chunks_exact(NB)) {
                        *d = if accumulate { px[k] + *d } else { px[k] };
                    }
                }
                x0 = x1;
            }
            co0 += nb;
        }
    }
    Ok(())
}
