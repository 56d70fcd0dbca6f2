//! Numerical kernels, one module per family.
//!
//! Every kernel has a public entry point that takes a [`Kernels`] token and dispatches to an
//! implementation: the portable scalar reference (written so that the compiler can auto-vectorise
//! its inner loops) or a SIMD variant (AVX2+FMA, AVX-512F, NEON; docs/architecture.md §4). The scalar
//! implementations fix the accumulation order, so results do not depend on how work is split;
//! each SIMD variant fixes its own order (per output: FMA chains in a fixed lane pattern, then a
//! fixed reduction tree), so its results do not depend on blocking, row bands or thread splits
//! either, and differ from the scalar twin only by rounding (tests in `core/tests/simd_*.rs`).
//!
//! Each family lives in its own module (`conv3x3/`, `gemm/`, `int8/`, ...): the public API and the
//! scalar twin, then one generic SIMD body per kernel over the `simd::Simd` trait, instantiated in
//! thin `#[target_feature]` entry points per instruction set (the `matrixmultiply` pattern). `unsafe`
//! lives only in those SIMD modules (crate-private, each marked `allow(unsafe_code)`). The token is
//! resolved once ([`Kernels::new`]: a requested [`Backend`] the CPU cannot run becomes the best
//! supported one below it) and is the only way to name a backend to a kernel, so nothing detects
//! CPU features per call and nothing ever executes an instruction the CPU lacks.

pub mod activation;
pub(crate) mod backend;
pub mod batchnorm;
pub mod conv1x1;
pub mod conv3x3;
pub mod conv7x7;
pub mod depthwise;
pub(crate) mod dot;
pub mod gemm;
pub mod int8;
pub mod layernorm;
pub mod maxpool;
#[allow(unsafe_code)]
mod pool_simd;
pub mod resize;
#[allow(unsafe_code)]
pub(crate) mod simd;
pub mod softmax;
pub mod upsample;

pub use backend::{Backend, Kernels};
// The int8 kernels' paths before they became one family.
pub use int8::conv3x3 as conv3x3_int8;
pub use int8::linear as linear_int8;
