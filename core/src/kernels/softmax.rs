//! Softmax pieces. PyTorch's CPU softmax over a contiguous (last) dimension is
//! `e = exp(x - max)`, `s = sum e`, `y = e * (1 / s)`; over a strided dimension it divides,
//! `y = e / s`. Both are provided so callers can follow the reference.

use super::Backend;

/// Maximum of `x` (`-inf` for an empty slice; NaN propagates).
#[inline]
pub fn max(x: &[f32]) -> f32 {
    let mut m = f32::NEG_INFINITY;
    for &v in x {
        if v > m || v.is_nan() {
            m = v;
        }
    }
    m
}

/// `exp(x)` of the backend.
#[inline(always)]
pub fn exp(be: Backend, x: f32) -> f32 {
    match be {
        Backend::Scalar => libm::expf(x),
    }
}

/// In-place softmax over the whole slice, multiplying by the reciprocal of the sum.
pub fn softmax_inplace(be: Backend, x: &mut [f32]) {
    let m = max(x);
    let mut s = 0.0f32;
    for v in x.iter_mut() {
        *v = exp(be, *v - m);
        s += *v;
    }
    let inv = 1.0 / s;
    x.iter_mut().for_each(|v| *v *= inv);
}
