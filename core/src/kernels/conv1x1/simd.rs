//! The SIMD row kernel of the 1x1 convolution on channel-major rows.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::{tile_vectors, Simd};

/// One row `y` of a 1x1 convolution: `out[co][x] = sum_ci w[co][ci] * inp[ci][x]` (plus the
/// previous `out` when `accumulate`, added after the sum).
pub(crate) struct Conv1Row<'a> {
    /// `[cout][cin]`.
    pub weight: &'a [f32],
    pub cin: usize,
    pub cout: usize,
    pub w: usize,
    /// Input row of channel `ci` at `inp[ibase + ci * ics ..][..w]`.
    pub inp: &'a [f32],
    pub ibase: usize,
    pub ics: usize,
    pub accumulate: bool,
}

/// Computes the row into `out`: channel `co` at `out[obase + co * ocs ..][..w]`.
pub(crate) fn conv1x1_row(be: Kernels, a: &Conv1Row, out: &mut [f32], obase: usize, ocs: usize) -> Result<(), Error> {
    let bad = || internal("conv1x1 simd bounds");
    if a.cout == 0 || a.w == 0 {
        return Ok(());
    }
    if a.weight.len() < a.cout.checked_mul(a.cin).ok_or(bad())? {
        return Err(bad());
    }
    if a.cin > 0 {
        let iend = (a.cin - 1)
            .checked_mul(a.ics)
            .and_then(|v| v.checked_add(a.ibase))
            .and_then(|v| v.checked_add(a.w))
            .ok_or(bad())?;
        if iend > a.inp.len() {
            return Err(bad());
        }
    }
    let oend = (a.cout - 1)
        .checked_mul(ocs)
        .and_then(|v| v.checked_add(obase))
        .and_then(|v| v.checked_add(a.w))
        .ok_or(bad())?;
    if oend > out.len() {
        return Err(bad());
    }
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); input, weight and output ranges checked above
        // (partial vectors use masked loads and stores that touch only the first `w % LANES` lanes).
        Backend::Avx512 => unsafe { x86::conv1x1_row_avx512(a, out.as_mut_ptr(), obase, ocs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::conv1x1_row_avx2(a, out.as_mut_ptr(), obase, ocs) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::conv1x1_row_neon(a, out.as_mut_ptr(), obase, ocs) },
        _ => return Err(internal("conv1x1 simd without a SIMD backend")),
    }
    Ok(())
}

/// # Safety
/// `S` available; `a`/`out` satisfy the checks of [`conv1x1_row`].
#[inline(always)]
pub(crate) unsafe fn conv1x1_row_body<S: Simd, const MR: usize>(a: &Conv1Row, out: *mut f32, obase: usize, ocs: usize) {
    let l = S::LANES;
    let nvec = a.w.div_ceil(l);
    let nlast = a.w - (nvec - 1) * l;
    let mut co0 = 0;
    while co0 < a.cout {
        let mvalid = MR.min(a.cout - co0);
        // Rows past the last channel repeat it (computed, never stored).
        let mut wr = [a.weight.as_ptr(); MR];
        for m in 0..MR {
            wr[m] = a.weight.as_ptr().add((co0 + m.min(mvalid - 1)) * a.cin);
        }
        let mut v0 = 0;
        while v0 < nvec {
            let nv = tile_vectors(nvec - v0, 3);
            let x0 = v0 * l;
            let nl = if v0 + nv == nvec { nlast } else { l };
            let ip = a.inp.as_ptr().add(a.ibase + x0);
            let o = out.add(obase + co0 * ocs + x0);
            match (nv, nl == l) {
                (3, true) => conv1_tile::<S, MR, 3, false>(&wr, ip, a, o, ocs, mvalid, nl),
                (3, false) => conv1_tile::<S, MR, 3, true>(&wr, ip, a, o, ocs, mvalid, nl),
                (2, true) => conv1_tile::<S, MR, 2, false>(&wr, ip, a, o, ocs, mvalid, nl),
                (2, false) => conv1_tile::<S, MR, 2, true>(&wr, ip, a, o, ocs, mvalid, nl),
                (_, true) => conv1_tile::<S, MR, 1, false>(&wr, ip, a, o, ocs, mvalid, nl),
                (_, false) => conv1_tile::<S, MR, 1, true>(&wr, ip, a, o, ocs, mvalid, nl),
            }
            v0 += nv;
        }
        co0 += MR;
    }
}

#[inline(always)]
unsafe fn conv1_tile<S: Simd, const MR: usize, const NV: usize, const PART: bool>(
    wr: &[*const f32; MR],
    ip: *const f32,
    a: &Conv1Row,
    out: *mut f32,
    ocs: usize,
    mvalid: usize,
    nl: usize,
) {
    let l = S::LANES;
    let mut acc = [[S::zero(); NV]; MR];
    for ci in 0..a.cin {
        let p = ip.add(ci * a.ics);
        let mut xv = [S::zero(); NV];
        for j in 0..NV {
            xv[j] = if PART && j + 1 == NV { S::load_part(p.add(j * l), nl) } else { S::load(p.add(j * l)) };
        }
        for m in 0..MR {
            let wv = S::splat(*wr[m].add(ci));
            for j in 0..NV {
                acc[m][j] = S::fmadd(wv, xv[j], acc[m][j]);
            }
        }
    }
    for m in 0..MR {
        if m < mvalid {
            let o = out.add(m * ocs);
            for j in 0..NV {
                let n = if j + 1 == NV { nl } else { l };
                let mut v = acc[m][j];
                if a.accumulate {
                    v = S::add(v, S::load_n(o.add(j * l), n));
                }
                S::store_n(o.add(j * l), v, n);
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
    pub(super) unsafe fn conv1x1_row_avx512(a: &Conv1Row, out: *mut f32, obase: usize, ocs: usize) {
        super::conv1x1_row_body::<Avx512, 8>(a, out, obase, ocs)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn conv1x1_row_avx2(a: &Conv1Row, out: *mut f32, obase: usize, ocs: usize) {
        super::conv1x1_row_body::<Avx2, 4>(a, out, obase, ocs)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn conv1x1_row_neon(a: &Conv1Row, out: *mut f32, obase: usize, ocs: usize) {
        super::conv1x1_row_body::<Neon, 8>(a, out, obase, ocs)
    }
}
