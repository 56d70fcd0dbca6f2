//! The direct SIMD row kernel of the 3x3 convolution: one output row of every output channel
//! from staged input rows, FMA chains in the order bias, (ky, ci, kx).

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::{lanes, tile_vectors, Simd, PK};

/// One output row of a 3x3 convolution, from input rows staged by `conv3x3` (zero padded, and
/// for stride 2 split into even and odd columns so that every tap reads contiguous lanes).
pub(crate) struct Conv3Row<'a> {
    /// Weight panels `[ceil(cout/PK)][cin][9][PK]`, zero past `cout`.
    pub packed: &'a [f32],
    pub stage: &'a [f32],
    pub cin: usize,
    pub cout: usize,
    /// Output width.
    pub ow: usize,
    /// Distance between the staged rows of consecutive input channels.
    pub cs: usize,
    /// Tap `kx` of output column `x` reads staged element `offs[kx] + x` of a row.
    pub offs: [usize; 3],
    /// Staged row of channel 0 for kernel row `ky` (only `ky0..ky1` are used: the rows inside
    /// the map).
    pub rows: [usize; 3],
    pub ky0: usize,
    pub ky1: usize,
    pub bias: Option<&'a [f32]>,
    pub act: Act,
}

/// Computes the row into `out`: channel `co`, column `x` at `out[obase + co * ocs + x]`.
pub(crate) fn conv3x3_row(be: Kernels, a: &Conv3Row, out: &mut [f32], obase: usize, ocs: usize) -> Result<(), Error> {
    let l = lanes(be);
    let bad = || internal("conv3x3 simd bounds");
    if a.cout == 0 || a.ow == 0 {
        return Ok(());
    }
    let nblk = a.cout.div_ceil(PK);
    let wlen = nblk.checked_mul(a.cin * 9 * PK).ok_or(bad())?;
    if a.packed.len() < wlen || a.ky0 > a.ky1 || a.ky1 > 3 {
        return Err(bad());
    }
    if let Some(b) = a.bias {
        if b.len() < a.cout {
            return Err(bad());
        }
    }
    let reach = a.ow.div_ceil(l) * l + a.offs.iter().copied().max().unwrap_or(0);
    if a.cin > 0 {
        for ky in a.ky0..a.ky1 {
            let end = (a.cin - 1)
                .checked_mul(a.cs)
                .and_then(|v| v.checked_add(reach))
                .and_then(|v| v.checked_add(a.rows[ky]))
                .ok_or(bad())?;
            if end > a.stage.len() {
                return Err(bad());
            }
        }
    }
    let oend = (a.cout - 1)
        .checked_mul(ocs)
        .and_then(|v| v.checked_add(obase))
        .and_then(|v| v.checked_add(a.ow))
        .ok_or(bad())?;
    if oend > out.len() {
        return Err(bad());
    }
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a `Kernels` token holds Avx512 only where the CPU has AVX-512F, AVX2 and FMA; every
        // staged row, weight panel and output row the body touches was bounds-checked above.
        Backend::Avx512 => unsafe { x86::conv3x3_row_avx512(a, out.as_mut_ptr(), obase, ocs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::conv3x3_row_avx2(a, out.as_mut_ptr(), obase, ocs) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::conv3x3_row_neon(a, out.as_mut_ptr(), obase, ocs) },
        _ => return Err(internal("conv3x3 simd without a SIMD backend")),
    }
    Ok(())
}

/// # Safety
/// `S`'s instructions are available and `a`/`out` satisfy the checks of [`conv3x3_row`].
#[inline(always)]
pub(crate) unsafe fn conv3x3_row_body<S: Simd, const MR: usize, const NVMAX: usize>(
    a: &Conv3Row,
    out: *mut f32,
    obase: usize,
    ocs: usize,
) {
    let l = S::LANES;
    let nvec = a.ow.div_ceil(l);
    let nlast = a.ow - (nvec - 1) * l;
    let stage = a.stage.as_ptr();
    let nblk = a.cout.div_ceil(PK);
    let panel = a.cin * 9 * PK;
    for cb in 0..nblk {
        let mut mo = 0;
        while mo < PK && cb * PK + mo < a.cout {
            let co0 = cb * PK + mo;
            let mvalid = MR.min(a.cout - co0);
            let mut bias = [0.0f32; MR];
            if let Some(b) = a.bias {
                for m in 0..mvalid {
                    bias[m] = *b.get_unchecked(co0 + m);
                }
            }
            let w = a.packed.as_ptr().add(cb * panel + mo);
            let mut v0 = 0;
            while v0 < nvec {
                let nv = tile_vectors(nvec - v0, NVMAX);
                let x0 = v0 * l;
                let nl = if v0 + nv == nvec { nlast } else { l };
                let rows = [
                    stage.wrapping_add(a.rows[0] + x0),
                    stage.wrapping_add(a.rows[1] + x0),
                    stage.wrapping_add(a.rows[2] + x0),
                ];
                let o = out.add(obase + co0 * ocs + x0);
                let t = Tile3 { w, rows, ky0: a.ky0, ky1: a.ky1, cin: a.cin, cs: a.cs, offs: a.offs };
                match nv {
                    6 => conv3_tile::<S, MR, 6>(&t, &bias, o, ocs, mvalid, nl, a.act),
                    5 => conv3_tile::<S, MR, 5>(&t, &bias, o, ocs, mvalid, nl, a.act),
                    4 => conv3_tile::<S, MR, 4>(&t, &bias, o, ocs, mvalid, nl, a.act),
                    3 => conv3_tile::<S, MR, 3>(&t, &bias, o, ocs, mvalid, nl, a.act),
                    2 => conv3_tile::<S, MR, 2>(&t, &bias, o, ocs, mvalid, nl, a.act),
                    _ => conv3_tile::<S, MR, 1>(&t, &bias, o, ocs, mvalid, nl, a.act),
                }
                v0 += nv;
            }
            mo += MR;
        }
    }
}

struct Tile3 {
    w: *const f32,
    rows: [*const f32; 3],
    ky0: usize,
    ky1: usize,
    cin: usize,
    cs: usize,
    offs: [usize; 3],
}

/// `MR` output channels by `NV` vectors of columns: bias, then every (ky, ci, kx) in that order
/// (kernel rows outermost, so the inner loop is one stride over the channels; the rows outside
/// the map are skipped, as in the scalar twin).
#[inline(always)]
unsafe fn conv3_tile<S: Simd, const MR: usize, const NV: usize>(
    t: &Tile3,
    bias: &[f32; MR],
    out: *mut f32,
    ocs: usize,
    mvalid: usize,
    nl: usize,
    act: Act,
) {
    let l = S::LANES;
    let mut acc = [[S::zero(); NV]; MR];
    for m in 0..MR {
        let b = S::splat(bias[m]);
        for j in 0..NV {
            acc[m][j] = b;
        }
    }
    // Kernel row outermost: the inner loop runs over input channels with two pointer strides.
    for ky in t.ky0..t.ky1 {
        let mut r = t.rows[ky];
        let mut wk = t.w.add(ky * 3 * PK);
        for _ in 0..t.cin {
            for kx in 0..3 {
                let p = r.add(t.offs[kx]);
                let mut xv = [S::zero(); NV];
                for j in 0..NV {
                    xv[j] = S::load(p.add(j * l));
                }
                let wx = wk.add(kx * PK);
                for m in 0..MR {
                    let wv = S::splat(*wx.add(m));
                    for j in 0..NV {
                        acc[m][j] = S::fmadd(wv, xv[j], acc[m][j]);
                    }
                }
            }
            r = r.add(t.cs);
            wk = wk.add(9 * PK);
        }
    }
    for m in 0..MR {
        if m < mvalid {
            let o = out.add(m * ocs);
            for j in 0..NV {
                let v = S::act(acc[m][j], act);
                if j + 1 == NV {
                    S::store_n(o.add(j * l), v, nl);
                } else {
                    S::store(o.add(j * l), v);
                }
            }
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
    pub(super) unsafe fn conv3x3_row_avx512(a: &Conv3Row, out: *mut f32, obase: usize, ocs: usize) {
        super::conv3x3_row_body::<Avx512, 8, 3>(a, out, obase, ocs)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn conv3x3_row_avx2(a: &Conv3Row, out: *mut f32, obase: usize, ocs: usize) {
        super::conv3x3_row_body::<Avx2, 4, 3>(a, out, obase, ocs)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn conv3x3_row_neon(a: &Conv3Row, out: *mut f32, obase: usize, ocs: usize) {
        super::conv3x3_row_body::<Neon, 8, 3>(a, out, obase, ocs)
    }
}
