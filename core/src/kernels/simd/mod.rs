//! The per-ISA layer of the kernels: the [`Simd`] trait of f32 vector operations, implemented
//! once per instruction set ([`x86`]: AVX2+FMA and AVX-512F; [`neon`]: aarch64 Advanced SIMD),
//! the vector exponential and the tiling constants every family shares.
//!
//! The pattern is `matrixmultiply`'s: each kernel family (`kernels::conv3x3`, `kernels::gemm`, ...)
//! writes one generic body over [`Simd`] (`#[inline(always)]`) and instantiates it inside thin
//! `#[target_feature]` entry points per instruction set, so the intrinsics inline into code compiled
//! for that set. The family's safe entry point checks every bound the body relies on and dispatches
//! on the [`Kernels`](crate::kernels::Kernels) token it is handed, which only ever holds a backend
//! whose instructions the CPU has (it is resolved once, when the model is built).
//!
//! Numerics: every output is computed in a fixed order that depends only on the operation's shape,
//! never on its position in a tile, a row band or a thread's share, so SIMD results are
//! reproducible whatever the blocking (the tiled coarse matching relies on it):
//!
//! * 3x3 conv: bias, then (ky, ci, kx) with fused multiply-adds (scalar: (ci, ky, kx) unfused);
//! * 1x1 conv and the packed GEMM: one FMA chain over the inputs in order, then bias/addend;
//! * unpacked GEMM, sums of exponentials, LayerNorm moments: per-lane partial sums and a fixed
//!   reduction tree;
//! * the vector exponential [`exp_poly`] (within 2 ulp of `libm::expf`, the same bits on every
//!   backend);
//! * bilinear x2 rows, max pooling and the depthwise aggregation use the scalar operations in the
//!   scalar order and give the scalar bits.
//!
//! Elsewhere a SIMD result differs from its scalar twin only by rounding (tests:
//! `core/tests/simd_*.rs`, relative tolerance 1e-5).

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use super::activation::Act;
use super::backend::{Backend, Kernels};

#[cfg(target_arch = "aarch64")]
pub(crate) mod neon;
#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

/// Packed output channels per 3x3 weight panel (every backend uses the same panel layout).
pub(crate) const PK: usize = 8;
/// Widest vector of any backend, in f32 lanes (sizes the conv staging rows).
pub(crate) const LANES_MAX: usize = 16;

/// One instruction set's f32 vector operations.
///
/// # Safety
///
/// Every method may only run on a CPU that has the instruction set (callers are the
/// `#[target_feature]` functions reached from a [`Kernels`](crate::kernels::Kernels) token); pointer arguments must be
/// valid for the lanes they access: `LANES` elements, or the first `n` of them for the `_part`
/// variants (which never touch the others).
pub(crate) trait Simd: Copy {
    const LANES: usize;
    type V: Copy;
    unsafe fn zero() -> Self::V;
    unsafe fn splat(x: f32) -> Self::V;
    unsafe fn load(p: *const f32) -> Self::V;
    /// Lanes `0..n` from `p`, the others zero (`n < LANES`).
    unsafe fn load_part(p: *const f32, n: usize) -> Self::V;
    unsafe fn store(p: *mut f32, v: Self::V);
    /// Lanes `0..n` to `p` (`n < LANES`).
    unsafe fn store_part(p: *mut f32, v: Self::V, n: usize);
    /// `a * b + c` with one rounding.
    unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
    /// `x > 0 ? x : 0` lane-wise (NaN gives 0, like [`Act::apply`]).
    unsafe fn relu(x: Self::V) -> Self::V;
    /// `x > 0 ? x : x * s` lane-wise.
    unsafe fn leaky(x: Self::V, s: f32) -> Self::V;
    unsafe fn div(a: Self::V, b: Self::V) -> Self::V;
    /// Lanes `0..n` of `v`, the others zero (`n < LANES`).
    unsafe fn keep(v: Self::V, n: usize) -> Self::V;
    /// `v > c ? v : c` lane-wise (a NaN `v` keeps `c`, like the scalar `if v > c { c = v }`).
    unsafe fn max_keep(c: Self::V, v: Self::V) -> Self::V;
    /// Whether some lane has `a >= b` (ordered: NaN lanes do not count).
    unsafe fn any_ge(a: Self::V, b: Self::V) -> bool;
    /// `e^x` lane-wise, see [`exp_poly`] (the same function on every backend up to FMA
    /// contraction, which every backend has).
    unsafe fn exp(x: Self::V) -> Self::V;
    /// Sum of the lanes in a fixed tree (lane `i` with `i + LANES/2` first, then halving).
    unsafe fn hsum(v: Self::V) -> f32;
    /// `s > d || s is NaN ? s : d` lane-wise (max pooling with NaN propagation, as the scalar
    /// kernel).
    unsafe fn max_nan(d: Self::V, s: Self::V) -> Self::V;
    /// Interleaves `a` and `b`: `(a0 b0 a1 b1 ..., ... a(L-1) b(L-1))` as two vectors.
    unsafe fn zip(a: Self::V, b: Self::V) -> (Self::V, Self::V);
    /// The inverse of [`Simd::zip`]: the even and the odd lanes of `(a, b)` read as one vector of
    /// `2 * LANES` values.
    unsafe fn unzip(a: Self::V, b: Self::V) -> (Self::V, Self::V);

    #[inline(always)]
    unsafe fn act(v: Self::V, a: Act) -> Self::V {
        match a {
            Act::None => v,
            Act::Relu => Self::relu(v),
            Act::LeakyRelu(s) => Self::leaky(v, s),
        }
    }

    /// Loads `n` lanes (`n == LANES`: a full load).
    #[inline(always)]
    unsafe fn load_n(p: *const f32, n: usize) -> Self::V {
        if n >= Self::LANES {
            Self::load(p)
        } else {
            Self::load_part(p, n)
        }
    }

    /// Stores `n` lanes (`n == LANES`: a full store).
    #[inline(always)]
    unsafe fn store_n(p: *mut f32, v: Self::V, n: usize) {
        if n >= Self::LANES {
            Self::store(p, v)
        } else {
            Self::store_part(p, v, n)
        }
    }
}

/// The vector exponential, one lane, in scalar code (documentation and tests; the backends
/// implement the same steps with their intrinsics). Within 2 ulp of the correctly rounded
/// `e^x` for `-87.33 <= x <= 88.3`; below that range it returns 0 (the true value is under
/// `1.2e-38`), above it the backends call `libm::expf`, and NaN stays NaN.
///
/// `n = round(x log2 e)`, `r = x - n ln2` (ln2 in two parts, fused), Cephes' degree-6 polynomial
/// `p(r) = 1 + r + r^2 (c0 + c1 r + ... + c5 r^5)`, then `p(r) 2^n` by exponent arithmetic.
pub fn exp_poly(x: f32) -> f32 {
    if x.is_nan() || x > EXP_HI {
        return libm::expf(x);
    }
    if x < EXP_LO {
        return 0.0;
    }
    let n = libm::rintf(x * core::f32::consts::LOG2_E);
    let r = libm::fmaf(-n, EXP_LN2_HI, x);
    let r = libm::fmaf(-n, EXP_LN2_LO, r);
    let mut p = EXP_C[0];
    for &c in &EXP_C[1..] {
        p = libm::fmaf(p, r, c);
    }
    let y = libm::fmaf(p, r * r, r) + 1.0;
    y * f32::from_bits((((n as i32) + 127) as u32) << 23)
}

pub(crate) const EXP_LO: f32 = -87.33;
pub(crate) const EXP_HI: f32 = 88.3;
pub(crate) const EXP_LN2_HI: f32 = 0.693_359_4;
pub(crate) const EXP_LN2_LO: f32 = -2.121_944_4e-4;
/// Cephes `expf` coefficients, highest degree first.
pub(crate) const EXP_C: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];

/// f32 lanes of a backend's vectors (1 for scalar).
pub(crate) fn lanes(be: Kernels) -> usize {
    match be.backend() {
        Backend::Scalar => 1,
        Backend::Avx2Fma => 8,
        Backend::Avx512 => 16,
        Backend::Neon => 4,
    }
}

/// the last two balanced so that no tile is much narrower than the others.
#[inline(always)]
pub(crate) fn tile_vectors(rem: usize, max: usize) -> usize {
    if rem <= max {
        rem
    } else if rem < 2 * max {
        rem.div_ceil(2)
    } else {
        max
    }
}
