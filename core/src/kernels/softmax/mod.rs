//! Softmax pieces. PyTorch's CPU softmax over a contiguous (last) dimension is
//! `e = exp(x - max)`, `s = sum e`, `y = e * (1 / s)`; over a strided dimension it divides,
//! `y = e / s`. Both are provided so callers can follow the reference.
//!
//! The row functions ([`sum_exp`], [`add_exp_cols`], [`dual_softmax_row`], [`max_into`],
//! [`exp_inplace`]) are the inner loops of the tiled coarse matching and of the fine matching.
//! Scalar: `libm::expf` and sums in order. SIMD: the vector exponential [`exp_poly`] (within 2 ulp
//! of `libm::expf`, identical on every SIMD backend) and, for [`sum_exp`], lane-wise partial sums
//! with a fixed reduction tree. Every element's value depends only on its own inputs, never on
//! its position in the row, so recomputing a row (or part of one) reproduces it bit for bit.

#[allow(unsafe_code)]
mod rows;

use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};

pub use crate::kernels::simd::exp_poly;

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

/// [`max`] on the backend (`nan`: a NaN propagates, as [`max`]; else a NaN never replaces, and
/// an all-NaN row gives `-inf`). Exact, so every backend returns the same value.
pub fn row_max(be: Kernels, x: &[f32], nan: bool) -> f32 {
    match be.backend() {
        Backend::Scalar if nan => max(x),
        Backend::Scalar => x.iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m }),
        _ => rows::row_max(be, x, nan),
    }
}

/// `exp(x)` of the backend.
#[inline(always)]
pub fn exp(be: Kernels, x: f32) -> f32 {
    match be.backend() {
        // No SIMD variant of this kernel: every backend runs the portable one.
        Backend::Scalar | Backend::Avx2Fma | Backend::Avx512 | Backend::Neon => libm::expf(x),
    }
}

/// In-place softmax over the whole slice, multiplying by the reciprocal of the sum (SIMD: the
/// vector exponential and lane-wise partial sums).
pub fn softmax_inplace(be: Kernels, x: &mut [f32]) {
    let m = row_max(be, x, true);
    let s = match be.backend() {
        Backend::Scalar => {
            let mut s = 0.0f32;
            for v in x.iter_mut() {
                *v = exp(be, *v - m);
                s += *v;
            }
            s
        }
        _ => rows::exp_shift_sum(be, x, m),
    };
    let inv = 1.0 / s;
    x.iter_mut().for_each(|v| *v *= inv);
}

/// `sum_j exp(x[j] - m)`.
pub fn sum_exp(be: Kernels, x: &[f32], m: f32) -> f32 {
    match be.backend() {
        Backend::Scalar => {
            let mut s = 0.0f32;
            for &v in x {
                s += exp(be, v - m);
            }
            s
        }
        _ => rows::sum_exp(be, x, m),
    }
}

/// `acc[j] += exp(x[j] - shift[j])` (column sums of a softmax over rows).
pub fn add_exp_cols(be: Kernels, acc: &mut [f32], x: &[f32], shift: &[f32]) -> Result<(), Error> {
    if acc.len() < x.len() || shift.len() < x.len() {
        return Err(internal("add_exp_cols lengths"));
    }
    match be.backend() {
        Backend::Scalar => {
            for ((c, &m), &v) in acc.iter_mut().zip(shift).zip(x) {
                *c += exp(be, v - m);
            }
            Ok(())
        }
        _ => rows::add_exp_cols(be, acc, x, shift),
    }
}

/// The dual-softmax confidences of one row in place:
/// `x[j] = (exp(x[j] - cmax[j]) / csum[j]) * (exp(x[j] - m) * inv)`, with the row's maximum `m`
/// and reciprocal sum `inv` and the columns' maxima and sums.
pub fn dual_softmax_row(be: Kernels, x: &mut [f32], m: f32, inv: f32, cmax: &[f32], csum: &[f32]) -> Result<(), Error> {
    dual_softmax(be, x, m, inv, cmax, csum, None)
}

/// [`dual_softmax_row`] that may skip the work where the confidence cannot exceed a threshold:
/// every element becomes either its exact [`dual_softmax_row`] value or `0.0`, and it is exact
/// wherever `x[j] >= max(floor[j], floor_row)` (callers derive the floors from the threshold, see
/// `coarse_matching::floor`). Scalar: each element below its floor is 0; SIMD: each vector
/// (counted from the row's start) whose lanes all lie below their floors is 0.
#[allow(clippy::too_many_arguments)]
pub fn dual_softmax_row_above(
    be: Kernels,
    x: &mut [f32],
    m: f32,
    inv: f32,
    cmax: &[f32],
    csum: &[f32],
    floor: &[f32],
    floor_row: f32,
) -> Result<(), Error> {
    dual_softmax(be, x, m, inv, cmax, csum, Some((floor, floor_row)))
}

fn dual_softmax(
    be: Kernels,
    x: &mut [f32],
    m: f32,
    inv: f32,
    cmax: &[f32],
    csum: &[f32],
    floor: Option<(&[f32], f32)>,
) -> Result<(), Error> {
    if cmax.len() < x.len() || csum.len() < x.len() || floor.is_some_and(|(f, _)| f.len() < x.len()) {
        return Err(internal("dual softmax lengths"));
    }
    match be.backend() {
        Backend::Scalar => {
            for (j, ((v, &cm), &cs)) in x.iter_mut().zip(cmax).zip(csum).enumerate() {
                let above = floor.is_none_or(|(f, fr)| *v >= f.get(j).copied().unwrap_or(0.0) && *v >= fr);
                *v = if above { (exp(be, *v - cm) / cs) * (exp(be, *v - m) * inv) } else { 0.0 };
            }
            Ok(())
        }
        _ => rows::dual_softmax(be, x, m, inv, cmax, csum, floor),
    }
}

/// `acc[j] = x[j] > acc[j] ? x[j] : acc[j]` (running column maxima; a NaN never replaces).
pub fn max_into(be: Kernels, acc: &mut [f32], x: &[f32]) -> Result<(), Error> {
    if acc.len() < x.len() {
        return Err(internal("max_into lengths"));
    }
    match be.backend() {
        Backend::Scalar => {
            for (c, &v) in acc.iter_mut().zip(x) {
                if v > *c {
                    *c = v;
                }
            }
            Ok(())
        }
        _ => rows::max_into(be, acc, x),
    }
}

/// `x[j] = elu(x[j]) + 1` in place (LoFTR's linear-attention feature map). Scalar: PyTorch's
/// `expm1(x) + 1` below 0; SIMD: the vector exponential ([`exp_poly`]), so within a few ulp.
pub fn elu_plus_one(be: Kernels, x: &mut [f32]) {
    match be.backend() {
        Backend::Scalar => x.iter_mut().for_each(|v| *v = if *v > 0.0 { *v } else { libm::expm1f(*v) } + 1.0),
        _ => rows::elu_plus_one_in_place(be, x),
    }
}

/// `x[j] = exp(x[j])` in place.
pub fn exp_inplace(be: Kernels, x: &mut [f32]) {
    match be.backend() {
        Backend::Scalar => x.iter_mut().for_each(|v| *v = exp(be, *v)),
        _ => rows::exp_in_place(be, x),
    }
}
