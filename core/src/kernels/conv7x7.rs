//! 7x7 convolution, stride 2, zero padding 3, on a single input channel: LoFTR's ResNet stem
//! (`backbone.conv1`, its BatchNorm folded into weights and bias). Output `(h/2, w/2)` for even
//! sides; every value is `act((sum over ky, then kx, in order of w[co][ky][kx] * x[2y+ky-3][2x+kx-3]) + b[co])`.
//!
//! Only the portable kernel exists so far: every backend runs it (the token is taken so that a
//! SIMD body can be added without changing callers).

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};

/// `out[co][y][x]` for the `h x w` plane `input` (`out` holds `cout * (h/2) * (w/2)`).
#[allow(clippy::too_many_arguments)]
pub fn conv7x7_s2(
    be: Kernels,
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
    match be.backend() {
        Backend::Scalar | Backend::Avx2Fma | Backend::Avx512 | Backend::Neon => {
            scalar(weight, bias, input, h, w, act, out)
        }
    }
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
                    let x_hi = ((w + 3 - kx).div_ceil(2)).min(ow);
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
