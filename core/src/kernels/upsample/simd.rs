//! Bilinear x2 upsampling of one row (the fine FPN), bit-identical to the scalar kernel: the same
//! multiplications and additions in the same order, vectorised over input columns, with the even
//! and odd output columns interleaved.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::Simd;

/// Weights of the interior even and odd output columns and the row weights.
#[derive(Clone, Copy)]
pub(crate) struct Up2 {
    pub le: (f32, f32),
    pub lo: (f32, f32),
    pub h: (f32, f32),
}

/// Output columns `2k, 2k+1` for `k` in `[1, kend)` (`kend <= n - 1`); returns the first `k` not
/// written (the caller computes the rest, and columns 0, 1, 2n-2, 2n-1, with the scalar formula).
pub(crate) fn up2_row(be: Kernels, r0: &[f32], r1: &[f32], w: Up2, out: &mut [f32]) -> usize {
    let n = r0.len();
    if n < 3 || r1.len() != n || out.len() != 2 * n {
        return 1;
    }
    let p = Up2Row { r0: r0.as_ptr(), r1: r1.as_ptr(), n, w, out: out.as_mut_ptr() };
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the body reads input columns
        // `k - 1 ..= k + 1 < n` and writes output columns `2k, 2k + 1 < 2n` for full vectors of
        // `k` inside `[1, n - 1)` only (lengths checked above).
        Backend::Avx512 => unsafe { x86::up2_avx512(&p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::up2_avx2(&p) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::up2_neon(&p) },
        _ => 1,
    }
}

pub(crate) struct Up2Row {
    r0: *const f32,
    r1: *const f32,
    n: usize,
    w: Up2,
    out: *mut f32,
}

/// # Safety
/// `S` available; `p` built by [`up2_row`].
#[inline(always)]
pub(crate) unsafe fn up2_body<S: Simd>(p: &Up2Row) -> usize {
    let l = S::LANES;
    let (e0, e1) = (S::splat(p.w.le.0), S::splat(p.w.le.1));
    let (o0, o1) = (S::splat(p.w.lo.0), S::splat(p.w.lo.1));
    let (h0, h1) = (S::splat(p.w.h.0), S::splat(p.w.h.1));
    let mut k = 1;
    // The full vectors from column 1, then one more ending at column n - 2 (overlapping the
    // last, which recomputes the same values) instead of a scalar tail.
    while k < p.n - 1 && p.n >= l + 2 {
        let at = if k + l < p.n { k } else { p.n - 1 - l };
        let (a, b, c) = (S::load(p.r0.add(at - 1)), S::load(p.r0.add(at)), S::load(p.r0.add(at + 1)));
        let (a1, b1, c1) = (S::load(p.r1.add(at - 1)), S::load(p.r1.add(at)), S::load(p.r1.add(at + 1)));
        // (a*l0 + b*l1)*h0 + (c*l0 + d*l1)*h1, unfused, as the scalar kernel.
        let even = S::add(
            S::mul(S::add(S::mul(a, e0), S::mul(b, e1)), h0),
            S::mul(S::add(S::mul(a1, e0), S::mul(b1, e1)), h1),
        );
        let odd = S::add(
            S::mul(S::add(S::mul(b, o0), S::mul(c, o1)), h0),
            S::mul(S::add(S::mul(b1, o0), S::mul(c1, o1)), h1),
        );
        let (lo, hi) = S::zip(even, odd);
        S::store(p.out.add(2 * at), lo);
        S::store(p.out.add(2 * at + l), hi);
        k = at + l;
    }
    k
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn up2_avx512(p: &Up2Row) -> usize {
        super::up2_body::<Avx512>(p)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn up2_avx2(p: &Up2Row) -> usize {
        super::up2_body::<Avx2>(p)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn up2_neon(p: &Up2Row) -> usize {
        super::up2_body::<Neon>(p)
    }
}
