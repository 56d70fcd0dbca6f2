//! The int8 row kernels on x86-64: AVX-512 VNNI, AVX-VNNI and plain AVX2.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use core::arch::x86_64::*;

use super::row_args::Conv3RowI8;
use crate::kernels::simd::tile_vectors;

/// The int8 3x3 row kernel: tiles of 8 output channels x 3 vectors of 16 columns (24 zmm i32
/// accumulators), `vpdpbusd` of 64 staged bytes (16 columns x 4 channels) by one broadcast
/// 4-byte weight group per channel, over (ky, kx, channel quad); then the float epilogue.
///
/// # Safety
///
/// AVX-512F/BW/VNNI present; `a` satisfies the bounds `conv3x3_row_i8` checks; `out` holds
/// `cout * owp` floats.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni,avx2,fma")]
pub(crate) unsafe fn conv3x3_row_i8_avx512(a: &Conv3RowI8, out: *mut f32) {
    let nvec = a.owp / 16;
    for cb in 0..a.cout.div_ceil(crate::kernels::simd::PK) {
        let mut v0 = 0;
        while v0 < nvec {
            // Balanced last tiles (3 + 1 vectors run as 2 + 2).
            let nv = tile_vectors(nvec - v0, 3);
            match nv {
                1 => tile_i8::<1>(a, out, cb, v0),
                2 => tile_i8::<2>(a, out, cb, v0),
                _ => tile_i8::<3>(a, out, cb, v0),
            }
            v0 += nv;
        }
    }
}

/// One register tile: channels `cb * 8 ..`, column vectors `v0 .. v0 + NV`.
#[inline(always)]
unsafe fn tile_i8<const NV: usize>(a: &Conv3RowI8, out: *mut f32, cb: usize, v0: usize) {
    const PK: usize = crate::kernels::simd::PK;
    let (stage, packed) = (a.stage.as_ptr(), a.packed.as_ptr());
    let mut acc = [[_mm512_setzero_si512(); NV]; PK];
    for ky in a.ky0..a.ky1 {
        for kx in 0..3 {
            let srow = stage.add(a.rows[ky] + (a.offs[kx] + v0 * 16) * 4);
            let wrow = packed.add((cb * 9 + ky * 3 + kx) * a.cq * PK * 4);
            for g in 0..a.cq {
                let sp = srow.add(g * a.cs);
                let wp = wrow.add(g * PK * 4) as *const i32;
                let mut x = [_mm512_setzero_si512(); NV];
                for (v, xv) in x.iter_mut().enumerate() {
                    *xv = _mm512_loadu_si512(sp.add(v * 64) as *const __m512i);
                }
                for (m, accm) in acc.iter_mut().enumerate() {
                    let w = _mm512_set1_epi32(wp.add(m).read_unaligned());
                    for (av, &xv) in accm.iter_mut().zip(x.iter()) {
                        *av = _mm512_dpbusd_epi32(*av, xv, w);
                    }
                }
            }
        }
    }
    for (m, accm) in acc.iter().enumerate() {
        let co = cb * PK + m;
        if co >= a.cout {
            break;
        }
        let mut zw = 0i32;
        for ky in a.ky0..a.ky1 {
            zw += a.z * *a.wsum.get_unchecked(co * 3 + ky);
        }
        let zw = _mm512_set1_epi32(zw);
        let cs = _mm512_set1_ps(*a.cscale.get_unchecked(co));
        let b = _mm512_set1_ps(a.bias.map_or(0.0, |b| *b.get_unchecked(co)));
        for (v, &acc_v) in accm.iter().enumerate() {
            let f = _mm512_cvtepi32_ps(_mm512_sub_epi32(acc_v, zw));
            let y = _mm512_add_ps(_mm512_mul_ps(f, cs), b);
            _mm512_storeu_ps(out.add(co * a.owp + (v0 + v) * 16), y);
        }
    }
}

/// The int8 3x3 row kernel on AVX-VNNI (256-bit `vpdpbusd`): tiles of 4 output channels x 3
/// vectors of 8 columns (12 ymm i32 accumulators); the same integer sums and float epilogue as
/// the AVX-512 kernel and the scalar twin.
///
/// # Safety
///
/// AVX2 and AVX-VNNI present; `a` satisfies the bounds `conv3x3_row_i8` checks; `out` holds
/// `cout * owp` floats.
#[target_feature(enable = "avx2,fma,avxvnni")]
pub(crate) unsafe fn conv3x3_row_i8_avxvnni(a: &Conv3RowI8, out: *mut f32) {
    row_i8_avx2::<true>(a, out)
}

/// The int8 3x3 row kernel on plain AVX2: as [`conv3x3_row_i8_avxvnni`] with each `vpdpbusd`
/// replaced by `vpmaddubsw` (u8 x s8 pairs summed into a saturating i16) and `vpmaddwd` (pairs
/// of those into i32). A full-range pair sum (`2 * 255 * 128`) would saturate, so each weight is
/// split as `w = 2 * h + l`, `h = w >> 1` (`-64..=63`) and `l = w & 1`: the `h` pairs (at most
/// `2 * 255 * 64 < 32768` in size) are summed into i32 by `vpmaddwd` with 2, the `l` pairs with
/// 1, so the integer sums are exact, as on every other backend.
///
/// # Safety
///
/// AVX2 present; `a` satisfies the bounds `conv3x3_row_i8` checks; `out` holds `cout * owp`
/// floats.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn conv3x3_row_i8_avx2(a: &Conv3RowI8, out: *mut f32) {
    row_i8_avx2::<false>(a, out)
}

#[inline(always)]
unsafe fn row_i8_avx2<const VNNI: bool>(a: &Conv3RowI8, out: *mut f32) {
    let nvec = a.owp / 8;
    for c4 in 0..a.cout.div_ceil(4) {
        let mut v0 = 0;
        while v0 < nvec {
            // Balanced last tiles (3 + 1 vectors run as 2 + 2).
            let nv = tile_vectors(nvec - v0, 3);
            match nv {
                1 => tile_i8_avx2::<1, VNNI>(a, out, c4, v0),
                2 => tile_i8_avx2::<2, VNNI>(a, out, c4, v0),
                _ => tile_i8_avx2::<3, VNNI>(a, out, c4, v0),
            }
            v0 += nv;
        }
    }
}

/// One register tile: channels `c4 * 4 ..` (half of a weight panel), column vectors `v0 ..`.
#[inline(always)]
unsafe fn tile_i8_avx2<const NV: usize, const VNNI: bool>(a: &Conv3RowI8, out: *mut f32, c4: usize, v0: usize) {
    let (ones, twos) = (_mm256_set1_epi16(1), _mm256_set1_epi16(2));
    let (low_bit, high_bits, sign_bit) = (_mm256_set1_epi8(1), _mm256_set1_epi8(-2), _mm256_set1_epi8(-128));
    const PK: usize = crate::kernels::simd::PK;
    let (cb, m0) = (c4 * 4 / PK, c4 * 4 % PK);
    let (stage, packed) = (a.stage.as_ptr(), a.packed.as_ptr());
    let mut acc = [[_mm256_setzero_si256(); NV]; 4];
    for ky in a.ky0..a.ky1 {
        for kx in 0..3 {
            let srow = stage.add(a.rows[ky] + (a.offs[kx] + v0 * 8) * 4);
            let wrow = packed.add((cb * 9 + ky * 3 + kx) * a.cq * PK * 4);
            for g in 0..a.cq {
                let sp = srow.add(g * a.cs);
                let wp = wrow.add(g * PK * 4 + m0 * 4) as *const i32;
                let mut x = [_mm256_setzero_si256(); NV];
                for (v, xv) in x.iter_mut().enumerate() {
                    *xv = _mm256_loadu_si256(sp.add(v * 32) as *const __m256i);
                }
                for (m, accm) in acc.iter_mut().enumerate() {
                    let w = _mm256_set1_epi32(wp.add(m).read_unaligned());
                    if VNNI {
                        for (av, &xv) in accm.iter_mut().zip(x.iter()) {
                            *av = _mm256_dpbusd_avx_epi32(*av, xv, w);
                        }
                    } else {
                        // Per byte: h = w >> 1 (arithmetic: the sign bit kept), l = w & 1.
                        let l = _mm256_and_si256(w, low_bit);
                        let h = _mm256_or_si256(
                            _mm256_srli_epi16::<1>(_mm256_and_si256(w, high_bits)),
                            _mm256_and_si256(w, sign_bit),
                        );
                        for (av, &xv) in accm.iter_mut().zip(x.iter()) {
                            let hs = _mm256_madd_epi16(_mm256_maddubs_epi16(xv, h), twos);
                            let ls = _mm256_madd_epi16(_mm256_maddubs_epi16(xv, l), ones);
                            *av = _mm256_add_epi32(*av, _mm256_add_epi32(hs, ls));
                        }
                    }
                }
            }
        }
    }
    for (m, accm) in acc.iter().enumerate() {
        let co = c4 * 4 + m;
        if co >= a.cout {
            break;
        }
        let mut zw = 0i32;
        for ky in a.ky0..a.ky1 {
            zw += a.z * *a.wsum.get_unchecked(co * 3 + ky);
        }
        let zw = _mm256_set1_epi32(zw);
        let cs = _mm256_set1_ps(*a.cscale.get_unchecked(co));
        let b = _mm256_set1_ps(a.bias.map_or(0.0, |b| *b.get_unchecked(co)));
        for (v, &acc_v) in accm.iter().enumerate() {
            let f = _mm256_cvtepi32_ps(_mm256_sub_epi32(acc_v, zw));
            let y = _mm256_add_ps(_mm256_mul_ps(f, cs), b);
            _mm256_storeu_ps(out.add(co * a.owp + (v0 + v) * 8), y);
        }
    }
}
