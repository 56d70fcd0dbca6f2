//! 1x1 convolution without bias on channel-major rows: `y[co][p] = sum over ci in order of
//! w[co][ci] * x[ci][p]` (PyTorch weight layout `[cout][cin][1][1]`). SIMD variants: the same
//! order with fused multiply-adds, a register tile of output channels by vectors of columns
//! ([`conv1x1_rows`]), or, with scratch and tasks, the packed matrix product on chunks of
//! [`PIXELS`] pixels ([`conv1x1_rows_with`]: pixels along the vectors, output channels
//! broadcast); both are one FMA chain over `ci` from zero per output, so they give the same bits.

#[allow(unsafe_code)]
mod simd;

use self::simd::Conv1Row;
use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::gemm::packed::{gemm_packed_x, pack_rows, pack_w, PANEL_N};
use crate::parallel::{run_row_bands, task_count, Parallel, SharedRows, MAX_TASKS};
use crate::tensor::{Slab, SlabMut};

/// Pixels of a row per packed product in [`conv1x1_rows_with`] (a multiple of every backend's
/// packed block).
pub const PIXELS: usize = 128;

/// f32 elements of scratch [`conv1x1_rows_with`] needs for `cin -> cout` and up to `tasks` tasks:
/// the weights in column panels, then per task a packed chunk and its output.
pub fn scratch_len(cin: usize, cout: usize, tasks: usize) -> usize {
    cout.div_ceil(PANEL_N) * PANEL_N * cin + tasks.clamp(1, MAX_TASKS) * PIXELS * (cin + cout)
}

/// [`conv1x1_rows`] with the rows split into tasks of `par`, and on SIMD backends the packed
/// product (the same bits as [`conv1x1_rows`] on the same backend); `scratch` of at least
/// [`scratch_len`] for `par`'s task count (SIMD backends; the scalar one ignores it).
#[allow(clippy::too_many_arguments)]
pub fn conv1x1_rows_with(
    be: Kernels,
    par: &dyn Parallel,
    weight: &[f32],
    input: &Slab,
    out: &mut SlabMut,
    a: usize,
    b: usize,
    accumulate: bool,
    scratch: &mut [f32],
) -> Result<(), Error> {
    let (cin, cout, w) = (input.c, out.c, out.w);
    if be.backend() == Backend::Scalar || a >= b || cin == 0 || cout == 0 || w == 0 {
        return conv1x1_rows(be, weight, input, out, a, b, accumulate);
    }
    check(weight, input, out, a, b)?;
    let tasks = task_count(par, b - a);
    let wlen = cout.div_ceil(PANEL_N) * PANEL_N * cin;
    let slot = PIXELS * (cin + cout);
    let need = wlen + tasks * slot;
    let (wp, slots) =
        scratch.get_mut(..need).ok_or(internal("conv1x1 scratch smaller than scratch_len"))?.split_at_mut(wlen);
    pack_w(be, weight, cout, cin, wp)?;
    let wp = &*wp;
    let mb = pack_rows(be);
    let shared = SharedRows::new(out);
    run_row_bands(par, tasks, &shared, a, b, slots, slot, &|slot, band| {
        let (xp, yp) = slot.split_at_mut(PIXELS * cin);
        let (y0, y1) = band.range();
        for y in y0..y1 {
            for x0 in (0..w).step_by(PIXELS) {
                let m = PIXELS.min(w - x0);
                // Block `bk`, channel `ci`, lane `i` holds x[ci][y][x0 + bk * mb + i] (zero past m).
                for (bk, block) in xp.chunks_exact_mut(cin * mb).take(m.div_ceil(mb)).enumerate() {
                    let (p0, p1) = (x0 + bk * mb, (x0 + (bk + 1) * mb).min(x0 + m));
                    for (ci, lanes) in block.chunks_exact_mut(mb).enumerate() {
                        let row = input.row(ci, y).and_then(|r| r.get(p0..p1)).ok_or(internal("conv1x1 input row"))?;
                        let (head, tail) = lanes.split_at_mut(p1 - p0);
                        head.copy_from_slice(row);
                        tail.iter_mut().for_each(|v| *v = 0.0);
                    }
                }
                gemm_packed_x(be, xp, m, cin, wp, cout, yp, PIXELS)?;
                for (co, col) in yp.chunks_exact(PIXELS).enumerate().take(cout) {
                    let dst = band
                        .row_mut(co, y)
                        .and_then(|r| r.get_mut(x0..x0 + m))
                        .ok_or(internal("conv1x1 output row"))?;
                    for (d, &v) in dst.iter_mut().zip(col) {
                        *d = if accumulate { v + *d } else { v };
                    }
                }
            }
        }
        Ok(())
    })
}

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
    check(weight, input, out, a, b)?;
    if a >= b {
        return Ok(());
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

/// The shapes agree and both slabs hold rows `[a, b)` (no rows to hold when `a >= b`).
fn check(weight: &[f32], input: &Slab, out: &SlabMut, a: usize, b: usize) -> Result<(), Error> {
    if weight.len() != input.c * out.c || input.w != out.w {
        return Err(internal("conv1x1 shapes"));
    }
    if a < b && (a < input.row0 || b > input.row0 + input.rows || a < out.row0 || b > out.row0 + out.rows) {
        return Err(internal("conv1x1 rows outside slabs"));
    }
    Ok(())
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
