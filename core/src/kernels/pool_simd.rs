//! Max pooling and the depthwise aggregation on channels-last token grids, SIMD (the scalar
//! order, so the scalar bits).

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::Simd;

/// `a x a` max pooling with stride `a` on a `[h][w][c]` grid (shapes checked by
/// `maxpool::maxpool`): the scalar kernel's order and NaN rule, vectorised over channels, so the
/// result is the scalar one bit for bit.
pub(crate) fn maxpool(
    be: Kernels,
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    a: usize,
    y: &mut [f32],
) -> Result<(), Error> {
    let ok =
        a > 0 && h.is_multiple_of(a) && w.is_multiple_of(a) && x.len() >= h * w * c && y.len() >= (h / a) * (w / a) * c;
    if !ok {
        return Err(internal("maxpool simd shapes"));
    }
    let p = PoolArgs { x: x.as_ptr(), w: core::ptr::null(), h, wd: w, c, a, y: y.as_mut_ptr() };
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); grid extents checked above.
        Backend::Avx512 => unsafe { x86::pool_avx512(&p, false) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::pool_avx2(&p, false) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::pool_neon(&p, false) },
        _ => return Err(internal("maxpool simd without a SIMD backend")),
    }
    Ok(())
}

/// The depthwise `a x a` aggregation with stride `a` on a `[h][w][c]` grid, weights `[c][a][a]`
/// (shapes checked by `depthwise::aggregate`): per output, taps in row-major order accumulated
/// from zero with an unfused multiply and add, as the scalar kernel, so the result is the scalar
/// one bit for bit.
pub(crate) fn aggregate(
    be: Kernels,
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    weight: &[f32],
    a: usize,
    y: &mut [f32],
) -> Result<(), Error> {
    let ok = a > 0
        && h.is_multiple_of(a)
        && w.is_multiple_of(a)
        && x.len() >= h * w * c
        && weight.len() >= c * a * a
        && y.len() >= (h / a) * (w / a) * c;
    if !ok {
        return Err(internal("aggregate simd shapes"));
    }
    let p = PoolArgs { x: x.as_ptr(), w: weight.as_ptr(), h, wd: w, c, a, y: y.as_mut_ptr() };
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); grid and weight extents checked above.
        Backend::Avx512 => unsafe { x86::pool_avx512(&p, true) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::pool_avx2(&p, true) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::pool_neon(&p, true) },
        _ => return Err(internal("aggregate simd without a SIMD backend")),
    }
    Ok(())
}

pub(crate) struct PoolArgs {
    x: *const f32,
    /// Depthwise weights `[c][a][a]`, or null for max pooling.
    w: *const f32,
    h: usize,
    wd: usize,
    c: usize,
    a: usize,
    y: *mut f32,
}

/// # Safety
/// `S` available; `p` built by [`maxpool`] (`depthwise == false`) or [`aggregate`].
#[inline(always)]
pub(crate) unsafe fn pool_body<S: Simd>(p: &PoolArgs, depthwise: bool) {
    let l = S::LANES;
    let (oh, ow, a, c) = (p.h / p.a, p.wd / p.a, p.a, p.c);
    // Tap weights of channels c0.. (stride a*a in memory) gathered into lanes once per channel
    // chunk when there are at most 64 taps; else per use.
    let mut wbuf = [[0.0f32; 16]; 64];
    let cached = a * a <= 64;
    let mut c0 = 0;
    while c0 < c {
        let k = l.min(c - c0);
        if depthwise && cached {
            for (t, lanes) in wbuf.iter_mut().enumerate().take(a * a) {
                for (q, v) in lanes.iter_mut().enumerate().take(k) {
                    *v = *p.w.add((c0 + q) * a * a + t);
                }
            }
        }
        for i in 0..oh {
            for j in 0..ow {
                let mut d = if depthwise { S::zero() } else { S::splat(f32::NEG_INFINITY) };
                for ky in 0..a {
                    for kx in 0..a {
                        let src = p.x.add(((a * i + ky) * p.wd + a * j + kx) * c + c0);
                        let s = S::load_n(src, k);
                        d = if depthwise {
                            let t = ky * a + kx;
                            let wv = if cached {
                                S::load_n(wbuf[t].as_ptr(), k)
                            } else {
                                let mut wt = [0.0f32; 16];
                                for (q, v) in wt.iter_mut().enumerate().take(k) {
                                    *v = *p.w.add((c0 + q) * a * a + t);
                                }
                                S::load_n(wt.as_ptr(), k)
                            };
                            S::add(d, S::mul(wv, s))
                        } else {
                            S::max_nan(d, s)
                        };
                    }
                }
                S::store_n(p.y.add((i * ow + j) * c + c0), d, k);
            }
        }
        c0 += l;
    }
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn pool_avx512(p: &PoolArgs, depthwise: bool) {
        super::pool_body::<Avx512>(p, depthwise)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pool_avx2(p: &PoolArgs, depthwise: bool) {
        super::pool_body::<Avx2>(p, depthwise)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn pool_neon(p: &PoolArgs, depthwise: bool) {
        super::pool_body::<Neon>(p, depthwise)
    }
}
