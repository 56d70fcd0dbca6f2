//! x86-64 vector types (AVX2+FMA: 8 lanes, AVX-512F: 16 lanes) and the `#[target_feature]` entry
//! points that instantiate the generic bodies of the parent module.
//!
//! Register tiles: 3x3 conv `8 channels x 3 vectors` (AVX-512: 24 of 32 zmm accumulators) and
//! `4 x 3` (AVX2: 12 of 16 ymm); 1x1 conv the same; dot-product GEMM `4 x 6` (AVX-512) and `2 x 6`
//! (AVX2).

use core::arch::x86_64::*;

use crate::kernels::activation::Act;

use super::{
    Conv1Row, Conv3Row, Conv3RowI8, Gemm, LnArgs, PoolArgs, RowOp, Rows, Simd, Up2Row, EXP_C, EXP_HI, EXP_LN2_HI,
    EXP_LN2_LO, EXP_LO,
};

#[derive(Clone, Copy)]
pub(crate) struct Avx2;

#[derive(Clone, Copy)]
pub(crate) struct Avx512;

impl Simd for Avx2 {
    const LANES: usize = 8;
    type V = __m256;
    #[inline(always)]
    unsafe fn zero() -> __m256 {
        _mm256_setzero_ps()
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m256 {
        _mm256_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        _mm256_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn load_part(p: *const f32, n: usize) -> __m256 {
        _mm256_maskload_ps(p, mask8(n))
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m256) {
        _mm256_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn store_part(p: *mut f32, v: __m256, n: usize) {
        _mm256_maskstore_ps(p, mask8(n), v)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
        _mm256_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn add(a: __m256, b: __m256) -> __m256 {
        _mm256_add_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sub(a: __m256, b: __m256) -> __m256 {
        _mm256_sub_ps(a, b)
    }
    #[inline(always)]
    unsafe fn mul(a: __m256, b: __m256) -> __m256 {
        _mm256_mul_ps(a, b)
    }
    #[inline(always)]
    unsafe fn relu(x: __m256) -> __m256 {
        // vmaxps returns the second operand unless the first is greater: NaN and -0 give +0.
        _mm256_max_ps(x, _mm256_setzero_ps())
    }
    #[inline(always)]
    unsafe fn leaky(x: __m256, s: f32) -> __m256 {
        let gt = _mm256_cmp_ps::<_CMP_GT_OQ>(x, _mm256_setzero_ps());
        _mm256_blendv_ps(_mm256_mul_ps(x, _mm256_set1_ps(s)), x, gt)
    }
    #[inline(always)]
    unsafe fn div(a: __m256, b: __m256) -> __m256 {
        _mm256_div_ps(a, b)
    }
    #[inline(always)]
    unsafe fn keep(v: __m256, n: usize) -> __m256 {
        _mm256_and_ps(v, _mm256_castsi256_ps(mask8(n)))
    }
    #[inline(always)]
    unsafe fn max_keep(c: __m256, v: __m256) -> __m256 {
        // vmaxps(v, c) = v > c ? v : c.
        _mm256_max_ps(v, c)
    }
    #[inline(always)]
    unsafe fn any_ge(a: __m256, b: __m256) -> bool {
        _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(a, b)) != 0
    }
    #[inline(always)]
    unsafe fn exp(x: __m256) -> __m256 {
        let xc = _mm256_max_ps(_mm256_set1_ps(EXP_LO), x); // NaN stays (second operand)
        let xc = _mm256_min_ps(_mm256_set1_ps(EXP_HI), xc);
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
            xc,
            _mm256_set1_ps(core::f32::consts::LOG2_E),
        ));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_HI), xc);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_LO), r);
        let mut p = _mm256_set1_ps(EXP_C[0]);
        for &c in &EXP_C[1..] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let y = _mm256_add_ps(_mm256_fmadd_ps(p, _mm256_mul_ps(r, r), r), _mm256_set1_ps(1.0));
        let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
        let v = _mm256_mul_ps(y, _mm256_castsi256_ps(e));
        let v = _mm256_blendv_ps(v, _mm256_setzero_ps(), _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(EXP_LO)));
        let big = _mm256_cmp_ps::<_CMP_GT_OQ>(x, _mm256_set1_ps(EXP_HI));
        if _mm256_movemask_ps(big) != 0 {
            exp_fixup::<8>(x, v)
        } else {
            v
        }
    }
    #[inline(always)]
    unsafe fn max_nan(d: __m256, s: __m256) -> __m256 {
        let take = _mm256_or_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(s, d), _mm256_cmp_ps::<_CMP_UNORD_Q>(s, s));
        _mm256_blendv_ps(d, s, take)
    }
    #[inline(always)]
    unsafe fn zip(a: __m256, b: __m256) -> (__m256, __m256) {
        let t0 = _mm256_unpacklo_ps(a, b);
        let t1 = _mm256_unpackhi_ps(a, b);
        (_mm256_permute2f128_ps::<0x20>(t0, t1), _mm256_permute2f128_ps::<0x31>(t0, t1))
    }
    #[inline(always)]
    unsafe fn unzip(a: __m256, b: __m256) -> (__m256, __m256) {
        // Per 128-bit half (a0 a2 b0 b2 | a4 a6 b4 b6), then the 64-bit quarters in order 0 2 1 3.
        let even = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
        let odd = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
        (
            _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(even))),
            _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(odd))),
        )
    }
    #[inline(always)]
    unsafe fn hsum(v: __m256) -> f32 {
        let a = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let b = _mm_add_ps(a, _mm_movehl_ps(a, a));
        _mm_cvtss_f32(_mm_add_ss(b, _mm_shuffle_ps::<1>(b, b)))
    }
}

/// Lanes above [`EXP_HI`] recomputed with `libm::expf` (never reached by the softmaxes, whose
/// arguments are at most 0).
#[cold]
unsafe fn exp_fixup<const L: usize>(x: __m256, v: __m256) -> __m256 {
    let (mut xs, mut vs) = ([0.0f32; 8], [0.0f32; 8]);
    _mm256_storeu_ps(xs.as_mut_ptr(), x);
    _mm256_storeu_ps(vs.as_mut_ptr(), v);
    for (a, b) in xs.iter().zip(vs.iter_mut()) {
        if *a > EXP_HI {
            *b = libm::expf(*a);
        }
    }
    _mm256_loadu_ps(vs.as_ptr())
}

/// Lanes `0..n` set (`n <= 8`).
#[inline(always)]
unsafe fn mask8(n: usize) -> __m256i {
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

impl Simd for Avx512 {
    const LANES: usize = 16;
    type V = __m512;
    #[inline(always)]
    unsafe fn zero() -> __m512 {
        _mm512_setzero_ps()
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m512 {
        _mm512_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        _mm512_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn load_part(p: *const f32, n: usize) -> __m512 {
        _mm512_maskz_loadu_ps(mask16(n), p)
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m512) {
        _mm512_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn store_part(p: *mut f32, v: __m512, n: usize) {
        _mm512_mask_storeu_ps(p, mask16(n), v)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
        _mm512_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn add(a: __m512, b: __m512) -> __m512 {
        _mm512_add_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sub(a: __m512, b: __m512) -> __m512 {
        _mm512_sub_ps(a, b)
    }
    #[inline(always)]
    unsafe fn mul(a: __m512, b: __m512) -> __m512 {
        _mm512_mul_ps(a, b)
    }
    #[inline(always)]
    unsafe fn relu(x: __m512) -> __m512 {
        // vmaxps returns the second operand unless the first is greater: NaN and -0 give +0.
        _mm512_max_ps(x, _mm512_setzero_ps())
    }
    #[inline(always)]
    unsafe fn leaky(x: __m512, s: f32) -> __m512 {
        let gt = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, _mm512_setzero_ps());
        _mm512_mask_blend_ps(gt, _mm512_mul_ps(x, _mm512_set1_ps(s)), x)
    }
    #[inline(always)]
    unsafe fn div(a: __m512, b: __m512) -> __m512 {
        _mm512_div_ps(a, b)
    }
    #[inline(always)]
    unsafe fn keep(v: __m512, n: usize) -> __m512 {
        _mm512_maskz_mov_ps(mask16(n), v)
    }
    #[inline(always)]
    unsafe fn max_keep(c: __m512, v: __m512) -> __m512 {
        // vmaxps(v, c) = v > c ? v : c.
        _mm512_max_ps(v, c)
    }
    #[inline(always)]
    unsafe fn any_ge(a: __m512, b: __m512) -> bool {
        _mm512_cmp_ps_mask::<_CMP_GE_OQ>(a, b) != 0
    }
    #[inline(always)]
    unsafe fn exp(x: __m512) -> __m512 {
        let xc = _mm512_max_ps(_mm512_set1_ps(EXP_LO), x); // NaN stays (second operand)
        let xc = _mm512_min_ps(_mm512_set1_ps(EXP_HI), xc);
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
            xc,
            _mm512_set1_ps(core::f32::consts::LOG2_E),
        ));
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(EXP_LN2_HI), xc);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(EXP_LN2_LO), r);
        let mut p = _mm512_set1_ps(EXP_C[0]);
        for &c in &EXP_C[1..] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let y = _mm512_add_ps(_mm512_fmadd_ps(p, _mm512_mul_ps(r, r), r), _mm512_set1_ps(1.0));
        let e = _mm512_slli_epi32::<23>(_mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127)));
        let v = _mm512_mul_ps(y, _mm512_castsi512_ps(e));
        let small = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, _mm512_set1_ps(EXP_LO));
        let v = _mm512_mask_mov_ps(v, small, _mm512_setzero_ps());
        let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, _mm512_set1_ps(EXP_HI));
        if big != 0 {
            let lo = exp_fixup::<8>(_mm512_castps512_ps256(x), _mm512_castps512_ps256(v));
            let hx = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(x)));
            let hv = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)));
            let hi = exp_fixup::<8>(hx, hv);
            _mm512_castpd_ps(_mm512_insertf64x4::<1>(
                _mm512_castps_pd(_mm512_castps256_ps512(lo)),
                _mm256_castps_pd(hi),
            ))
        } else {
            v
        }
    }
    #[inline(always)]
    unsafe fn max_nan(d: __m512, s: __m512) -> __m512 {
        let take = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(s, d) | _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(s, s);
        _mm512_mask_blend_ps(take, d, s)
    }
    #[inline(always)]
    unsafe fn zip(a: __m512, b: __m512) -> (__m512, __m512) {
        let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
        let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
        (_mm512_permutex2var_ps(a, lo, b), _mm512_permutex2var_ps(a, hi, b))
    }
    #[inline(always)]
    unsafe fn unzip(a: __m512, b: __m512) -> (__m512, __m512) {
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        (_mm512_permutex2var_ps(a, even, b), _mm512_permutex2var_ps(a, odd, b))
    }
    #[inline(always)]
    unsafe fn hsum(v: __m512) -> f32 {
        let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)));
        Avx2::hsum(_mm256_add_ps(_mm512_castps512_ps256(v), hi))
    }
}

/// Lanes `0..n` set (`n <= 16`).
#[inline(always)]
fn mask16(n: usize) -> __mmask16 {
    ((1u32 << n.min(16)) - 1) as __mmask16
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn conv3x3_row_avx512(a: &Conv3Row, out: *mut f32, obase: usize, ocs: usize) {
    super::conv3x3_row_body::<Avx512, 8, 3>(a, out, obase, ocs)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn conv3x3_row_avx2(a: &Conv3Row, out: *mut f32, obase: usize, ocs: usize) {
    super::conv3x3_row_body::<Avx2, 4, 3>(a, out, obase, ocs)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn conv1x1_row_avx512(a: &Conv1Row, out: *mut f32, obase: usize, ocs: usize) {
    super::conv1x1_row_body::<Avx512, 8>(a, out, obase, ocs)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn conv1x1_row_avx2(a: &Conv1Row, out: *mut f32, obase: usize, ocs: usize) {
    super::conv1x1_row_body::<Avx2, 4>(a, out, obase, ocs)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn linear_avx512(g: &Gemm) {
    super::linear_body::<Avx512, 4, 6>(g)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn linear_avx2(g: &Gemm) {
    super::linear_body::<Avx2, 2, 6>(g)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn row_op_avx512(op: RowOp, r: &Rows) -> f32 {
    super::row_op_body::<Avx512>(op, r)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn row_op_avx2(op: RowOp, r: &Rows) -> f32 {
    super::row_op_body::<Avx2>(op, r)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn linear_packed_avx512(g: &Gemm) {
    if g.w_panels {
        super::linear_packed_body::<Avx512, 2, 12, 32, true>(g)
    } else {
        super::linear_packed_body::<Avx512, 2, 12, 32, false>(g)
    }
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn linear_packed_avx2(g: &Gemm) {
    if g.w_panels {
        super::linear_packed_body::<Avx2, 2, 6, 16, true>(g)
    } else {
        super::linear_packed_body::<Avx2, 2, 6, 16, false>(g)
    }
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn up2_avx512(p: &Up2Row) -> usize {
    super::up2_body::<Avx512>(p)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn up2_avx2(p: &Up2Row) -> usize {
    super::up2_body::<Avx2>(p)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn layernorm_avx512(p: &LnArgs) {
    super::layernorm_body::<Avx512>(p)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn layernorm_avx2(p: &LnArgs) {
    super::layernorm_body::<Avx2>(p)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn pool_avx512(p: &PoolArgs, depthwise: bool) {
    super::pool_body::<Avx512>(p, depthwise)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn pool_avx2(p: &PoolArgs, depthwise: bool) {
    super::pool_body::<Avx2>(p, depthwise)
}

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
    for cb in 0..a.cout.div_ceil(super::PK) {
        let mut v0 = 0;
        while v0 < nvec {
            // Balanced last tiles (3 + 1 vectors run as 2 + 2).
            let nv = super::tile_vectors(nvec - v0, 3);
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
    const PK: usize = super::PK;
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
            let nv = super::tile_vectors(nvec - v0, 3);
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
    const PK: usize = super::PK;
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

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn wino_in_avx512(p: &super::winograd::WinoIn) {
    super::winograd::input_body::<Avx512>(p)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn wino_in_avx2(p: &super::winograd::WinoIn) {
    super::winograd::input_body::<Avx2>(p)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(crate) unsafe fn wino_out_avx512(p: &super::winograd::WinoOut) {
    super::winograd::output_body::<Avx512>(p)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn wino_out_avx2(p: &super::winograd::WinoOut) {
    super::winograd::output_body::<Avx2>(p)
}

#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
pub(crate) unsafe fn quantize_quads_avx512(src: [&[f32]; 4], inv: f32, z: f32, dst: &mut [u32]) {
    super::autovec::quantize_quads_body(src, inv, z, dst)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn quantize_quads_avx2(src: [&[f32]; 4], inv: f32, z: f32, dst: &mut [u32]) {
    super::autovec::quantize_quads_body(src, inv, z, dst)
}

#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
pub(crate) unsafe fn min_max_avx512(row: &[f32], mins: &mut [f32; 16], maxs: &mut [f32; 16]) {
    super::autovec::min_max_body(row, mins, maxs)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn min_max_avx2(row: &[f32], mins: &mut [f32; 16], maxs: &mut [f32; 16]) {
    super::autovec::min_max_body(row, mins, maxs)
}

#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
pub(crate) unsafe fn epilogue_avx512(src: &[f32], diag: Option<(f32, &[f32])>, act: Act, dst: &mut [f32]) {
    super::autovec::epilogue_body(src, diag, act, dst)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn epilogue_avx2(src: &[f32], diag: Option<(f32, &[f32])>, act: Act, dst: &mut [f32]) {
    super::autovec::epilogue_body(src, diag, act, dst)
}

#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
pub(crate) unsafe fn quantize_words_avx512(row: &[f32], inv: f32, z: f32, dst: &mut [u32]) {
    super::autovec::quantize_words_body(row, inv, z, dst)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn quantize_words_avx2(row: &[f32], inv: f32, z: f32, dst: &mut [u32]) {
    super::autovec::quantize_words_body(row, inv, z, dst)
}

#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
pub(crate) unsafe fn quantize_columns_avx512(src: &[f32], inv: &[f32], z: &[f32], shift: u32, dst: &mut [u32]) {
    super::autovec::quantize_columns_body(src, inv, z, shift, dst)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn quantize_columns_avx2(src: &[f32], inv: &[f32], z: &[f32], shift: u32, dst: &mut [u32]) {
    super::autovec::quantize_columns_body(src, inv, z, shift, dst)
}

#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
pub(crate) unsafe fn min_max_columns_avx512(src: &[f32], mins: &mut [f32], maxs: &mut [f32]) {
    super::autovec::min_max_columns_body(src, mins, maxs)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn min_max_columns_avx2(src: &[f32], mins: &mut [f32], maxs: &mut [f32]) {
    super::autovec::min_max_columns_body(src, mins, maxs)
}

#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
pub(crate) unsafe fn token_epilogue_avx512(
    row: &mut [f32],
    c: super::autovec::ChannelScale,
    scale: &[f32],
    zero: &[f32],
    act: Act,
) {
    super::autovec::token_epilogue_body(row, c, scale, zero, act)
}

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn token_epilogue_avx2(
    row: &mut [f32],
    c: super::autovec::ChannelScale,
    scale: &[f32],
    zero: &[f32],
    act: Act,
) {
    super::autovec::token_epilogue_body(row, c, scale, zero, act)
}
