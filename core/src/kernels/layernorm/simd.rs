//! LayerNorm rows on channels-last token grids, SIMD.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::Simd;

/// Normalises each `d`-row of `x` in place (`x.len()` a multiple of `d`, `gamma`, `beta` of
/// length `d`: checked by `layernorm::layernorm`). Moments: lane-wise partial sums in two passes
/// and a fixed tree; then `(x * rstd + shift) * gamma + beta` unfused, as the scalar kernel.
pub(crate) fn layernorm(
    be: Kernels,
    x: &mut [f32],
    d: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) -> Result<(), Error> {
    if d == 0 || !x.len().is_multiple_of(d) || gamma.len() < d || beta.len() < d {
        return Err(internal("layernorm simd shapes"));
    }
    let p = LnArgs { x: x.as_mut_ptr(), rows: x.len() / d, d, g: gamma.as_ptr(), b: beta.as_ptr(), eps };
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); rows * d elements of x and d of gamma and
        // beta checked above, tails masked.
        Backend::Avx512 => unsafe { x86::layernorm_avx512(&p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::layernorm_avx2(&p) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::layernorm_neon(&p) },
        _ => return Err(internal("layernorm simd without a SIMD backend")),
    }
    Ok(())
}

pub(crate) struct LnArgs {
    x: *mut f32,
    rows: usize,
    d: usize,
    g: *const f32,
    b: *const f32,
    eps: f32,
}

/// # Safety
/// `S` available; `p` built by [`layernorm`].
#[inline(always)]
pub(crate) unsafe fn layernorm_body<S: Simd>(p: &LnArgs) {
    let l = S::LANES;
    for r in 0..p.rows {
        let row = p.x.add(r * p.d);
        let mut acc = S::zero();
        let mut j = 0;
        while j < p.d {
            acc = S::add(acc, S::load_n(row.add(j), l.min(p.d - j)));
            j += l;
        }
        let mean = S::hsum(acc) / p.d as f32;
        let mv = S::splat(mean);
        let mut acc = S::zero();
        let mut j = 0;
        while j < p.d {
            let k = l.min(p.d - j);
            let t = S::sub(S::load_n(row.add(j), k), mv);
            let t = if k < l { S::keep(t, k) } else { t };
            acc = S::add(acc, S::mul(t, t));
            j += l;
        }
        let var = S::hsum(acc) / p.d as f32;
        let rstd = 1.0 / libm::sqrtf(var + p.eps);
        let (rv, sv) = (S::splat(rstd), S::splat(-rstd * mean));
        let mut j = 0;
        while j < p.d {
            let k = l.min(p.d - j);
            let v = S::load_n(row.add(j), k);
            let y = S::add(S::mul(S::add(S::mul(v, rv), sv), S::load_n(p.g.add(j), k)), S::load_n(p.b.add(j), k));
            S::store_n(row.add(j), y, k);
            j += l;
        }
    }
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn layernorm_avx512(p: &LnArgs) {
        super::layernorm_body::<Avx512>(p)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn layernorm_avx2(p: &LnArgs) {
        super::layernorm_body::<Avx2>(p)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn layernorm_neon(p: &LnArgs) {
        super::layernorm_body::<Neon>(p)
    }
}
