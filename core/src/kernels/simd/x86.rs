//! x86-64 vector types (AVX2+FMA: 8 lanes, AVX-512F: 16 lanes); the families instantiate their
//! generic bodies with them.
//!
//! Register tiles: 3x3 conv `8 channels x 3 vectors` (AVX-512: 24 of 32 zmm accumulators) and
//! `4 x 3` (AVX2: 12 of 16 ymm); 1x1 conv the same; dot-product GEMM `4 x 6` (AVX-512) and `2 x 6`
//! (AVX2).

use core::arch::x86_64::*;

use super::{Simd, EXP_C, EXP_HI, EXP_LN2_HI, EXP_LN2_LO, EXP_LO};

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
