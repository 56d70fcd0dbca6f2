//! `a x a` max pooling with stride `a` on a token grid (`[H][W][C]`), the key/value aggregation.
//! SIMD variants vectorise over channels with the same order and NaN rule (identical results).

use super::backend::{Backend, Kernels};
use crate::error::{internal, Error};

/// `x` is `[h][w][c]`; `y` gets `[h/a][w/a][c]`. The maximum is taken in row-major window order
/// (a NaN input propagates, as in PyTorch).
pub fn maxpool(be: Kernels, x: &[f32], h: usize, w: usize, c: usize, a: usize, y: &mut [f32]) -> Result<(), Error> {
    if a == 0 || !h.is_multiple_of(a) || !w.is_multiple_of(a) || x.len() < h * w * c || y.len() < (h / a) * (w / a) * c
    {
        return Err(internal("maxpool shapes"));
    }
    match be.backend() {
        Backend::Scalar => {
            let (oh, ow) = (h / a, w / a);
            for i in 0..oh {
                for j in 0..ow {
                    let dst = y.get_mut((i * ow + j) * c..(i * ow + j + 1) * c).ok_or(internal("maxpool out"))?;
                    dst.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
                    for ky in 0..a {
                        for kx in 0..a {
                            let p = (a * i + ky) * w + a * j + kx;
                            let src = x.get(p * c..(p + 1) * c).ok_or(internal("maxpool in"))?;
                            for (d, &s) in dst.iter_mut().zip(src) {
                                if s > *d || s.is_nan() {
                                    *d = s;
                                }
                            }
                        }
                    }
                }
            }
            Ok(())
        }
        _ => super::pool_simd::maxpool(be, x, h, w, c, a, y),
    }
}
