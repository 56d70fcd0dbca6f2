//! Numerical kernels, one module per family.
//!
//! Every kernel has a public entry point that takes a [`Backend`] and dispatches to an
//! implementation. Only the portable scalar implementation exists today (written so that the
//! compiler can auto-vectorise its inner loops); SIMD variants (AVX2+FMA, AVX-512, NEON, see
//! DESIGN.md §5) slot in as further `Backend` variants and match arms, and are tested against the
//! scalar twin. The scalar implementations fix the accumulation order, so results do not depend
//! on how work is split.

pub mod activation;
pub mod batchnorm;
pub mod conv1x1;
pub mod conv3x3;
pub mod depthwise;
pub mod gemm;
pub mod layernorm;
pub mod maxpool;
pub mod softmax;
pub mod upsample;

/// Which implementation family runs the kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Backend {
    /// Portable Rust, the reference every other variant is compared with.
    #[default]
    Scalar,
}

impl Backend {
    /// The best backend for this target (today always [`Backend::Scalar`]).
    pub fn detect() -> Backend {
        Backend::Scalar
    }
}

/// Sum of the 8 lanes of a partial-sum vector, in a fixed tree order.
#[inline(always)]
pub(crate) fn hsum8(a: [f32; 8]) -> f32 {
    ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]))
}

/// Dot product with 8 interleaved partial sums (lane `l` takes the indices `k = l mod 8`), then
/// the fixed tree [`hsum8`], then the `len % 8` tail in order.
#[inline(always)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = hsum8(acc);
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}
