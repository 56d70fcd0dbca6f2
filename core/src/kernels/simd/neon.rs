//! aarch64 Advanced SIMD (4 lanes); the families instantiate their generic bodies with it. Register
//! tiles as for AVX-512 (32 registers): conv
//! `8 channels x 3 vectors`, dot-product GEMM `4 x 6`, int8 convolution `8 channels x 3 vectors`
//! of `sdot`.

use core::arch::aarch64::*;

use super::{Simd, EXP_C, EXP_HI, EXP_LN2_HI, EXP_LN2_LO, EXP_LO};

#[derive(Clone, Copy)]
pub(crate) struct Neon;

impl Simd for Neon {
    const LANES: usize = 4;
    type V = float32x4_t;
    #[inline(always)]
    unsafe fn zero() -> float32x4_t {
        vdupq_n_f32(0.0)
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> float32x4_t {
        vdupq_n_f32(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> float32x4_t {
        vld1q_f32(p)
    }
    #[inline(always)]
    unsafe fn load_part(p: *const f32, n: usize) -> float32x4_t {
        let mut t = [0.0f32; 4];
        for (i, v) in t.iter_mut().enumerate().take(n.min(4)) {
            *v = *p.add(i);
        }
        vld1q_f32(t.as_ptr())
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: float32x4_t) {
        vst1q_f32(p, v)
    }
    #[inline(always)]
    unsafe fn store_part(p: *mut f32, v: float32x4_t, n: usize) {
        let mut t = [0.0f32; 4];
        vst1q_f32(t.as_mut_ptr(), v);
        for (i, x) in t.iter().enumerate().take(n.min(4)) {
            *p.add(i) = *x;
        }
    }
    #[inline(always)]
    unsafe fn fmadd(a: float32x4_t, b: float32x4_t, c: float32x4_t) -> float32x4_t {
        vfmaq_f32(c, a, b)
    }
    #[inline(always)]
    unsafe fn add(a: float32x4_t, b: float32x4_t) -> float32x4_t {
        vaddq_f32(a, b)
    }
    #[inline(always)]
    unsafe fn sub(a: float32x4_t, b: float32x4_t) -> float32x4_t {
        vsubq_f32(a, b)
    }
    #[inline(always)]
    unsafe fn mul(a: float32x4_t, b: float32x4_t) -> float32x4_t {
        vmulq_f32(a, b)
    }
    #[inline(always)]
    unsafe fn relu(x: float32x4_t) -> float32x4_t {
        // fmax would propagate NaN; select on `x > 0` like the scalar reference.
        let z = vdupq_n_f32(0.0);
        vbslq_f32(vcgtq_f32(x, z), x, z)
    }
    #[inline(always)]
    unsafe fn leaky(x: float32x4_t, s: f32) -> float32x4_t {
        let gt = vcgtq_f32(x, vdupq_n_f32(0.0));
        vbslq_f32(gt, x, vmulq_n_f32(x, s))
    }
    #[inline(always)]
    unsafe fn div(a: float32x4_t, b: float32x4_t) -> float32x4_t {
        vdivq_f32(a, b)
    }
    #[inline(always)]
    unsafe fn keep(v: float32x4_t, n: usize) -> float32x4_t {
        let idx: [u32; 4] = [0, 1, 2, 3];
        let m = vcltq_u32(vld1q_u32(idx.as_ptr()), vdupq_n_u32(n as u32));
        vbslq_f32(m, v, vdupq_n_f32(0.0))
    }
    #[inline(always)]
    unsafe fn max_keep(c: float32x4_t, v: float32x4_t) -> float32x4_t {
        vbslq_f32(vcgtq_f32(v, c), v, c)
    }
    #[inline(always)]
    unsafe fn any_ge(a: float32x4_t, b: float32x4_t) -> bool {
        vmaxvq_u32(vcgeq_f32(a, b)) != 0
    }
    #[inline(always)]
    unsafe fn exp(x: float32x4_t) -> float32x4_t {
        // Clamp keeping NaN: select on the comparisons (false for NaN).
        let lo = vdupq_n_f32(EXP_LO);
        let hi = vdupq_n_f32(EXP_HI);
        let xc = vbslq_f32(vcltq_f32(x, lo), lo, x);
        let xc = vbslq_f32(vcgtq_f32(xc, hi), hi, xc);
        let n = vrndnq_f32(vmulq_n_f32(xc, core::f32::consts::LOG2_E));
        let r = vfmsq_f32(xc, n, vdupq_n_f32(EXP_LN2_HI));
        let r = vfmsq_f32(r, n, vdupq_n_f32(EXP_LN2_LO));
        let mut p = vdupq_n_f32(EXP_C[0]);
        for &c in &EXP_C[1..] {
            p = vfmaq_f32(vdupq_n_f32(c), p, r);
        }
        let y = vaddq_f32(vfmaq_f32(r, p, vmulq_f32(r, r)), vdupq_n_f32(1.0));
        let e = vshlq_n_s32::<23>(vaddq_s32(vcvtq_s32_f32(n), vdupq_n_s32(127)));
        let v = vmulq_f32(y, vreinterpretq_f32_s32(e));
        let v = vbslq_f32(vcltq_f32(x, lo), vdupq_n_f32(0.0), v);
        if vmaxvq_u32(vcgtq_f32(x, hi)) != 0 {
            let (mut xs, mut vs) = ([0.0f32; 4], [0.0f32; 4]);
            vst1q_f32(xs.as_mut_ptr(), x);
            vst1q_f32(vs.as_mut_ptr(), v);
            for (a, b) in xs.iter().zip(vs.iter_mut()) {
                if *a > EXP_HI {
                    *b = libm::expf(*a);
                }
            }
            vld1q_f32(vs.as_ptr())
        } else {
            v
        }
    }
    #[inline(always)]
    unsafe fn max_nan(d: float32x4_t, s: float32x4_t) -> float32x4_t {
        // s != s is true exactly for NaN.
        let take = vorrq_u32(vcgtq_f32(s, d), vmvnq_u32(vceqq_f32(s, s)));
        vbslq_f32(take, s, d)
    }
    #[inline(always)]
    unsafe fn zip(a: float32x4_t, b: float32x4_t) -> (float32x4_t, float32x4_t) {
        (vzip1q_f32(a, b), vzip2q_f32(a, b))
    }
    #[inline(always)]
    unsafe fn unzip(a: float32x4_t, b: float32x4_t) -> (float32x4_t, float32x4_t) {
        (vuzp1q_f32(a, b), vuzp2q_f32(a, b))
    }
    #[inline(always)]
    unsafe fn hsum(v: float32x4_t) -> f32 {
        let s = vadd_f32(vget_low_f32(v), vget_high_f32(v));
        vget_lane_f32::<0>(s) + vget_lane_f32::<1>(s)
    }
}
