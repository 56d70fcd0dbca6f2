//! The query aggregation of the coarse transformer: a depthwise `a x a` convolution with stride
//! `a`, no padding, no bias, on a token grid (`[H][W][C]`, channels contiguous):
//! `y[i][j][c] = sum over (ky, kx) in row-major order of w[c][ky][kx] * x[a*i+ky][a*j+kx][c]`.
//! SIMD variants vectorise over channels with the same unfused order (identical results).

use super::backend::{Backend, Kernels};
use crate::error::{internal, Error};

/// `x` is `[h][w][c]`; `weight` is `[c][1][a][a]`; `y` gets `[h/a][w/a][c]`.
#[allow(clippy::too_many_arguments)]
pub fn aggregate(
    be: Kernels,
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    weight: &[f32],
    a: usize,
    y: &mut [f32],
) -> Result<(), Error> {
    if a == 0
        || !h.is_multiple_of(a)
        || !w.is_multiple_of(a)
        || x.len() < h * w * c
        || weight.len() != c * a * a
        || y.len() < (h / a) * (w / a) * c
    {
        return Err(internal("aggregate shapes"));
    }
    match be.backend() {
        Backend::Scalar => {
            let (oh, ow) = (h / a, w / a);
            for i in 0..oh {
                for j in 0..ow {
                    let dst = y.get_mut((i * ow + j) * c..(i * ow + j + 1) * c).ok_or(internal("aggregate out"))?;
                    dst.iter_mut().for_each(|v| *v = 0.0);
                    for ky in 0..a {
                        for kx in 0..a {
                            let p = (a * i + ky) * w + a * j + kx;
                            let src = x.get(p * c..(p + 1) * c).ok_or(internal("aggregate in"))?;
                            let taps = weight.iter().skip(ky * a + kx).step_by(a * a);
                            for ((d, &s), &wt) in dst.iter_mut().zip(src).zip(taps) {
                                *d += wt * s;
                            }
                        }
                    }
                }
            }
            Ok(())
        }
        _ => super::pool_simd::aggregate(be, x, h, w, c, weight, a, y),
    }
}
