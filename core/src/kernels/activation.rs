//! Pointwise activations.

use super::backend::{Backend, Kernels};

/// Activation applied by a kernel after its accumulation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Act {
    None,
    Relu,
    /// `x > 0 ? x : slope * x` (PyTorch `LeakyReLU`, default slope 0.01).
    LeakyRelu(f32),
}

impl Act {
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Act::None => x,
            Act::Relu => {
                if x > 0.0 {
                    x
                } else {
                    0.0
                }
            }
            Act::LeakyRelu(s) => {
                if x > 0.0 {
                    x
                } else {
                    x * s
                }
            }
        }
    }
}

/// The slope of upstream's `nn.LeakyReLU()`.
pub const LEAKY_SLOPE: f32 = 0.01;

/// Applies `act` in place.
pub fn apply(be: Kernels, act: Act, x: &mut [f32]) {
    match be.backend() {
        // No SIMD variant of this kernel: every backend runs the portable one.
        Backend::Scalar | Backend::Avx2Fma | Backend::Avx512 | Backend::Neon => match act {
            Act::None => {}
            _ => x.iter_mut().for_each(|v| *v = act.apply(*v)),
        },
    }
}
