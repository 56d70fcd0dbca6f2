//! LayerNorm over the last dimension (eps 1e-5, biased variance, affine), PyTorch CPU order:
//! `rstd = 1 / sqrt(var + eps)`, `y = (x * rstd + (-rstd * mean)) * gamma + beta`.
//! SIMD variants: the same formulas with lane-wise partial sums (one vector of lanes and a fixed
//! reduction tree) for the two moments.

#[allow(unsafe_code)]
mod simd;

use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::dot::hsum8;

pub const LN_EPS: f32 = 1e-5;

/// Normalises each of the `x.len() / d` rows of `x` in place.
pub fn layernorm(be: Kernels, x: &mut [f32], d: usize, gamma: &[f32], beta: &[f32]) -> Result<(), Error> {
    if d == 0 || !x.len().is_multiple_of(d) || gamma.len() != d || beta.len() != d {
        return Err(internal("layernorm shapes"));
    }
    match be.backend() {
        Backend::Scalar => {
            for row in x.chunks_exact_mut(d) {
                // Two-pass moments, each with 8 interleaved partial sums.
                let mut acc = [0.0f32; 8];
                let chunks = row.chunks_exact(8);
                let tail = chunks.remainder();
                for c in chunks {
                    for l in 0..8 {
                        acc[l] += c[l];
                    }
                }
                let mut s = hsum8(acc);
                tail.iter().for_each(|v| s += v);
                let mean = s / d as f32;
                let mut acc = [0.0f32; 8];
                let chunks = row.chunks_exact(8);
                let tail = chunks.remainder();
                for c in chunks {
                    for l in 0..8 {
                        let t = c[l] - mean;
                        acc[l] += t * t;
                    }
                }
                let mut s = hsum8(acc);
                tail.iter().for_each(|v| s += (v - mean) * (v - mean));
                let var = s / d as f32;
                let rstd = 1.0 / libm::sqrtf(var + LN_EPS);
                let shift = -rstd * mean;
                for ((v, &g), &b) in row.iter_mut().zip(gamma).zip(beta) {
                    *v = (*v * rstd + shift) * g + b;
                }
            }
            Ok(())
        }
        _ => simd::layernorm(be, x, d, gamma, beta, LN_EPS),
    }
}
