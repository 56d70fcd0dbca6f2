//! Row-major products in the `nn.Linear` layout, dot-product form (both operands are contiguous
//! along k, so no packing is needed): `y[i][j] = act(sum_k x[i][k] w[j][k] + b[j])`.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::Simd;

/// Checked by the caller (`gemm::linear`): `x` holds `m * k`, `w` holds `n * k`, `y` holds
/// `(m - 1) * ldy + n`, `bias` (when given) holds `n`, `k > 0`.
pub(crate) fn linear(
    be: Kernels,
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    ldy: usize,
) -> Result<(), Error> {
    if m == 0 || n == 0 {
        return Ok(());
    }
    if !linear_operands_fit(x, m, k, w, n, bias, y, ldy) {
        return Err(internal("linear simd bounds"));
    }
    let g = Gemm {
        x: x.as_ptr(),
        m,
        k,
        w: w.as_ptr(),
        w_panels: false,
        n,
        bias,
        act,
        y: y.as_mut_ptr(),
        ldy,
        y_cols: false,
    };
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the operand extents were checked above and
        // the k tail uses masked loads.
        Backend::Avx512 => unsafe { x86::linear_avx512(&g) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::linear_avx2(&g) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::linear_neon(&g) },
        _ => return Err(internal("linear simd without a SIMD backend")),
    }
    Ok(())
}

/// The operand extents both products need (`m, n > 0`): `x` holds `m * k`, `w` `n * k`, `y`
/// `(m - 1) * ldy + n`, `bias` `n`, with `k > 0` and `ldy >= n`, all without overflow.
#[allow(clippy::too_many_arguments)]
pub(super) fn linear_operands_fit(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    y: &[f32],
    ldy: usize,
) -> bool {
    let fits = |len: usize, a: usize, b: usize, c: usize| {
        a.checked_mul(b).and_then(|v| v.checked_add(c)).is_some_and(|v| v <= len)
    };
    k > 0
        && ldy >= n
        && fits(x.len(), m, k, 0)
        && fits(w.len(), n, k, 0)
        && fits(y.len(), m - 1, ldy, n)
        && bias.is_none_or(|b| b.len() >= n)
}

/// The operands of one product (`x` is the packed panels in the packed form; `w` is in column
/// panels, see [`pack_w`], when `w_panels`).
pub(crate) struct Gemm<'a> {
    pub(super) x: *const f32,
    pub(super) m: usize,
    pub(super) k: usize,
    pub(super) w: *const f32,
    pub(super) w_panels: bool,
    pub(super) n: usize,
    pub(super) bias: Option<&'a [f32]>,
    pub(super) act: Act,
    pub(super) y: *mut f32,
    pub(super) ldy: usize,
    /// Packed products only: `y` column-major (`y[j * ldy + i]`, whole blocks of rows stored).
    pub(super) y_cols: bool,
}

/// # Safety
/// `S` available; `g` satisfies the checks of [`linear`].
#[inline(always)]
pub(crate) unsafe fn linear_body<S: Simd, const MR: usize, const NR: usize>(g: &Gemm) {
    let mut n0 = 0;
    while n0 < g.n {
        let nvalid = NR.min(g.n - n0);
        let mut wr = [g.w; NR];
        for j in 0..NR {
            wr[j] = g.w.add((n0 + j.min(nvalid - 1)) * g.k);
        }
        let mut m0 = 0;
        while m0 < g.m {
            let mvalid = MR.min(g.m - m0);
            let mut xr = [g.x; MR];
            for i in 0..MR {
                xr[i] = g.x.add((m0 + i.min(mvalid - 1)) * g.k);
            }
            let r = dot_tile::<S, MR, NR>(&xr, &wr, g.k);
            for i in 0..mvalid {
                let yr = g.y.add((m0 + i) * g.ldy + n0);
                for j in 0..nvalid {
                    let mut v = r[i][j];
                    if let Some(b) = g.bias {
                        v += *b.get_unchecked(n0 + j);
                    }
                    *yr.add(j) = g.act.apply(v);
                }
            }
            m0 += MR;
        }
        n0 += NR;
    }
}

/// `MR x NR` dot products of length `k`: lane `l` accumulates `k = l mod LANES` in order (the
/// last partial vector zero-filled), then [`Simd::hsum`].
#[inline(always)]
unsafe fn dot_tile<S: Simd, const MR: usize, const NR: usize>(
    xr: &[*const f32; MR],
    wr: &[*const f32; NR],
    k: usize,
) -> [[f32; NR]; MR] {
    let l = S::LANES;
    let mut acc = [[S::zero(); NR]; MR];
    let mut kk = 0;
    while kk + l <= k {
        let mut xv = [S::zero(); MR];
        for i in 0..MR {
            xv[i] = S::load(xr[i].add(kk));
        }
        for j in 0..NR {
            let wv = S::load(wr[j].add(kk));
            for i in 0..MR {
                acc[i][j] = S::fmadd(xv[i], wv, acc[i][j]);
            }
        }
        kk += l;
    }
    if kk < k {
        let n = k - kk;
        let mut xv = [S::zero(); MR];
        for i in 0..MR {
            xv[i] = S::load_part(xr[i].add(kk), n);
        }
        for j in 0..NR {
            let wv = S::load_part(wr[j].add(kk), n);
            for i in 0..MR {
                acc[i][j] = S::fmadd(xv[i], wv, acc[i][j]);
            }
        }
    }
    let mut r = [[0.0f32; NR]; MR];
    for i in 0..MR {
        for j in 0..NR {
            r[i][j] = S::hsum(acc[i][j]);
        }
    }
    r
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn linear_avx512(g: &Gemm) {
        super::linear_body::<Avx512, 4, 6>(g)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn linear_avx2(g: &Gemm) {
        super::linear_body::<Avx2, 2, 6>(g)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn linear_neon(g: &Gemm) {
        super::linear_body::<Neon, 4, 6>(g)
    }
}
