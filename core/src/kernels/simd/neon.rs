//! aarch64 Advanced SIMD (4 lanes) and the `#[target_feature]` entry points that instantiate the
//! generic bodies of the parent module. Register tiles as for AVX-512 (32 registers): conv
//! `8 channels x 3 vectors`, dot-product GEMM `4 x 6`, int8 convolution `8 channels x 3 vectors`
//! of `sdot`.

use core::arch::aarch64::*;

use super::{
    Conv1Row, Conv3Row, Conv3RowI8, Gemm, LnArgs, PoolArgs, RowOp, Rows, Simd, Up2Row, EXP_C, EXP_HI, EXP_LN2_HI,
    EXP_LN2_LO, EXP_LO,
};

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

// Entry points. Safety (all of them): the caller has checked that the CPU has NEON and that the
// arguments satisfy the bounds the generic body documents.

#[target_feature(enable = "neon")]
pub(crate) unsafe fn conv3x3_row_neon(a: &Conv3Row, out: *mut f32, obase: usize, ocs: usize) {
    super::conv3x3_row_body::<Neon, 8, 3>(a, out, obase, ocs)
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn conv1x1_row_neon(a: &Conv1Row, out: *mut f32, obase: usize, ocs: usize) {
    super::conv1x1_row_body::<Neon, 8>(a, out, obase, ocs)
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn linear_neon(g: &Gemm) {
    super::linear_body::<Neon, 4, 6>(g)
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn row_op_neon(op: RowOp, r: &Rows) -> f32 {
    super::row_op_body::<Neon>(op, r)
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn linear_packed_neon(g: &Gemm) {
    if g.w_panels {
        super::linear_packed_body::<Neon, 4, 6, 16, true>(g)
    } else {
        super::linear_packed_body::<Neon, 4, 6, 16, false>(g)
    }
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn up2_neon(p: &Up2Row) -> usize {
    super::up2_body::<Neon>(p)
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn layernorm_neon(p: &LnArgs) {
    super::layernorm_body::<Neon>(p)
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn pool_neon(p: &PoolArgs, depthwise: bool) {
    super::pool_body::<Neon>(p, depthwise)
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn wino_in_neon(p: &super::winograd::WinoIn) {
    super::winograd::input_body::<Neon>(p)
}

#[target_feature(enable = "neon")]
pub(crate) unsafe fn wino_out_neon(p: &super::winograd::WinoOut) {
    super::winograd::output_body::<Neon>(p)
}

/// `acc += sdot(x, w.4b[LANE])`: four dot products of 4 signed bytes of `x` with the 4-byte group
/// `LANE` of `w` (inline assembly: the dot-product intrinsics are not stable).
macro_rules! sdot_lane {
    ($acc:expr, $x:expr, $w:expr, $lane:literal) => {{
        let mut acc: int32x4_t = $acc;
        // SAFETY: register-only arithmetic; the enclosing function enables `dotprod`.
        unsafe {
            core::arch::asm!(
                concat!("sdot {a:v}.4s, {x:v}.16b, {w:v}.4b[", $lane, "]"),
                a = inout(vreg) acc,
                x = in(vreg) $x,
                w = in(vreg) $w,
                options(pure, nomem, nostack, preserves_flags)
            );
        }
        acc
    }};
}

/// The int8 3x3 row kernel on NEON with the dot-product extension: tiles of 8 output channels x
/// 3 vectors of 4 columns (24 accumulators), `sdot` by element of 16 staged bytes (4 columns x 4
/// channels) with one 4-byte weight group per channel. `sdot` multiplies signed bytes, so the
/// staged activations `u` are read as `u - 128` (top bit flipped) and the epilogue adds `128` times
/// the weight sums back: the scalar twin's integer sums, and its float epilogue.
///
/// # Safety
///
/// NEON and dotprod present; `a` satisfies the bounds `conv3x3_row_i8` checks; `out` holds
/// `cout * owp` floats.
#[target_feature(enable = "neon,dotprod")]
pub(crate) unsafe fn conv3x3_row_i8_neon(a: &Conv3RowI8, out: *mut f32) {
    let nvec = a.owp / 4;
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

/// One register tile: channels `cb * 8 ..`, column vectors `v0 .. v0 + NV` (4 columns each).
#[target_feature(enable = "neon,dotprod")]
#[inline]
unsafe fn tile_i8<const NV: usize>(a: &Conv3RowI8, out: *mut f32, cb: usize, v0: usize) {
    const PK: usize = super::PK;
    let (stage, packed) = (a.stage.as_ptr(), a.packed.as_ptr());
    let flip = vdupq_n_u8(0x80);
    let mut acc = [[vdupq_n_s32(0); NV]; PK];
    for ky in a.ky0..a.ky1 {
        for kx in 0..3 {
            let srow = stage.add(a.rows[ky] + (a.offs[kx] + v0 * 4) * 4);
            let wrow = packed.add((cb * 9 + ky * 3 + kx) * a.cq * PK * 4);
            for g in 0..a.cq {
                let sp = srow.add(g * a.cs);
                let wp = wrow.add(g * PK * 4);
                let (w0, w1) = (vld1q_s8(wp), vld1q_s8(wp.add(16)));
                for v in 0..NV {
                    let x = vreinterpretq_s8_u8(veorq_u8(vld1q_u8(sp.add(v * 16)), flip));
                    acc[0][v] = sdot_lane!(acc[0][v], x, w0, "0");
                    acc[1][v] = sdot_lane!(acc[1][v], x, w0, "1");
                    acc[2][v] = sdot_lane!(acc[2][v], x, w0, "2");
                    acc[3][v] = sdot_lane!(acc[3][v], x, w0, "3");
                    acc[4][v] = sdot_lane!(acc[4][v], x, w1, "0");
                    acc[5][v] = sdot_lane!(acc[5][v], x, w1, "1");
                    acc[6][v] = sdot_lane!(acc[6][v], x, w1, "2");
                    acc[7][v] = sdot_lane!(acc[7][v], x, w1, "3");
                }
            }
        }
    }
    for (m, accm) in acc.iter().enumerate() {
        let co = cb * PK + m;
        if co >= a.cout {
            break;
        }
        // sum (u - 128) w = sum u w - 128 W, so acc - (z - 128) W = sum u w - z W.
        let mut zw = 0i32;
        for ky in a.ky0..a.ky1 {
            zw += (a.z - 128) * *a.wsum.get_unchecked(co * 3 + ky);
        }
        let zw = vdupq_n_s32(zw);
        let cs = vdupq_n_f32(*a.cscale.get_unchecked(co));
        let b = vdupq_n_f32(a.bias.map_or(0.0, |b| *b.get_unchecked(co)));
        for (v, &acc_v) in accm.iter().enumerate() {
            let f = vcvtq_f32_s32(vsubq_s32(acc_v, zw));
            vst1q_f32(out.add(co * a.owp + (v0 + v) * 4), vaddq_f32(vmulq_f32(f, cs), b));
        }
    }
}
