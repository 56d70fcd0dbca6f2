//! 7x7 convolution, stride 2, zero padding 3, on a single input channel: LoFTR's ResNet stem
//! (`backbone.conv1`, its BatchNorm folded into weights and bias). Output `(h/2, w/2)` for even
//! sides; every value is `act((sum over ky, then kx, in order of w[co][ky][kx] * x[2y+ky-3][2x+kx-3]) + b[co])`.
//!
//!
//! The scalar backend runs that order; the SIMD ones (`simd.rs`) one FMA chain over the same taps
//! in the same order, vectors along output columns, output rows split into tasks (the split does
//! not change any bit: every output is computed alone).

#[allow(unsafe_code)]
mod simd;

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::parallel::{run_row_bands, task_count, Parallel, SharedRows};
use crate::tensor::SlabMut;

/// `out[co][y][x]` for the `h x w` plane `input` (`out` holds `cout * (h/2) * (w/2)`).
#[allow(clippy::too_many_arguments)]
pub fn conv7x7_s2(
    be: Kernels,
    par: &dyn Parallel,
    weight: &[f32],
    bias: &[f32],
    cout: usize,
    input: &[f32],
    h: usize,
    w: usize,
    act: Act,
    out: &mut [f32],
) -> Result<(), Error> {
    let (oh, ow) = (h / 2, w / 2);
    if weight.len() != cout * 49 || bias.len() != cout || input.len() < h * w || out.len() < cout * oh * ow {
        return Err(internal("conv7x7 shapes"));
    }
    if oh == 0 || ow == 0 {
        return Err(internal("conv7x7 input under 2x2"));
    }
    if be.backend() == Backend::Scalar {
        return scalar(weight, bias, input, h, w, act, out);
    }
    let mut o = SlabMut::full(out, cout, oh, ow)?;
    let shared = SharedRows::new(&mut o);
    run_row_bands(par, task_count(par, oh), &shared, 0, oh, &mut [], 0, &|_, band| {
        let mut staged = [0.0f32; 14 * simd::STAGED];
        let (y0, y1) = band.range();
        for y in y0..y1 {
            for x0 in (0..ow).step_by(simd::CHUNK) {
                let n = simd::CHUNK.min(ow - x0);
                simd::stage(input, h, w, y, x0, &mut staged);
                let c = simd::Chunk { stage: &staged, n, weight, bias, act };
                simd::chunk(be, &c, &mut |co| {
                    band.row_mut(co, y).and_then(|r| r.get_mut(x0..x0 + n)).map(|r| r.as_mut_ptr())
                })?;
            }
        }
        Ok(())
    })
}

fn scalar(
    weight: &[f32],
    bias: &[f32],
    input: &[f32],
    h: usize,
    w: usize,
    act: Act,
    out: &mut [f32],
) -> Result<(), Error> {
    let (oh, ow) = (h / 2, w / 2);
    for ((plane, k), &b) in out.chunks_exact_mut(oh * ow).zip(weight.chunks_exact(49)).zip(bias) {
        for (oy, row) in plane.chunks_exact_mut(ow).enumerate() {
            row.iter_mut().for_each(|v| *v = 0.0);
            for (ky, krow) in k.chunks_exact(7).enumerate() {
                let iy = (2 * oy + ky) as isize - 3;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                let src = input.get(iy as usize * w..(iy as usize + 1) * w).ok_or(internal("conv7x7 input row"))?;
                for (kx, &wv) in krow.iter().enumerate() {
                    // Columns whose tap 2x + kx - 3 is inside the row.
                    let x_lo = (3usize.saturating_sub(kx)).div_ceil(2);
                    let x_hi = ((w + 3).saturating_sub(kx).div_ceil(2)).min(ow);
                    if x_lo >= x_hi {
                        continue;
                    }
                    let first = (2 * x_lo + kx).checked_sub(3).ok_or(internal("conv7x7 tap"))?;
                    let taps = src.get(first..).ok_or(internal("conv7x7 tap"))?.iter().step_by(2);
                    let outs = row.get_mut(x_lo..x_hi).ok_or(internal("conv7x7 output row"))?;
                    for (o, &x) in outs.iter_mut().zip(taps) {
                        *o += wv * x;
                    }
                }
            }
            row.iter_mut().for_each(|v| *v = act.apply(*v + b));
        }
    }
    Ok(())
}
