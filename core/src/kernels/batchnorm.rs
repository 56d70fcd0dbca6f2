//! Eval-mode BatchNorm on channel-major rows, computed the way PyTorch's CPU kernel does:
//! `alpha = w / sqrt(var + eps)` (as `(1 / sqrt(var + eps)) * w`), `beta = b - mean * alpha`,
//! `y = x * alpha + beta`. Mathematically `(x - mean) / sqrt(var + eps) * w + b`.

use super::activation::Act;
use super::backend::{Backend, Kernels};
use crate::error::{internal, Error};
use crate::tensor::SlabMut;

/// BatchNorm epsilon used everywhere upstream.
pub const BN_EPS: f32 = 1e-5;

/// Parameters of one eval BatchNorm.
#[derive(Clone, Copy, Debug)]
pub struct BatchNorm<'w> {
    pub weight: &'w [f32],
    pub bias: &'w [f32],
    pub mean: &'w [f32],
    pub var: &'w [f32],
}

impl BatchNorm<'_> {
    /// `(alpha, beta)` of channel `c`.
    pub fn coefficients(&self, c: usize) -> (f32, f32) {
        let g = |s: &[f32]| s.get(c).copied().unwrap_or(0.0);
        let invstd = 1.0 / libm::sqrtf(g(self.var) + BN_EPS);
        let alpha = invstd * g(self.weight);
        (alpha, g(self.bias) - g(self.mean) * alpha)
    }
}

/// Applies `bn` then `act` to absolute rows `[lo, hi)` of `x` in place.
pub fn batchnorm_rows(
    be: Kernels,
    bn: &BatchNorm,
    act: Act,
    x: &mut SlabMut,
    lo: usize,
    hi: usize,
) -> Result<(), Error> {
    if bn.weight.len() < x.c || bn.bias.len() < x.c || bn.mean.len() < x.c || bn.var.len() < x.c {
        return Err(internal("batchnorm parameters shorter than the channel count"));
    }
    match be.backend() {
        // No SIMD variant of this kernel: every backend runs the portable one.
        Backend::Scalar | Backend::Avx2Fma | Backend::Avx512 | Backend::Neon => {
            for ch in 0..x.c {
                let (alpha, beta) = bn.coefficients(ch);
                for y in lo..hi {
                    let row = x.row_mut(ch, y).ok_or(internal("batchnorm row outside slab"))?;
                    for v in row.iter_mut() {
                        *v = act.apply(*v * alpha + beta);
                    }
                }
            }
            Ok(())
        }
    }
}
