//! The int8 row kernel on aarch64 with the dot-product extension.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use core::arch::aarch64::*;

use super::row_args::Conv3RowI8;
use crate::kernels::simd::tile_vectors;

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

/// One register tile: channels `cb * 8 ..`, column vectors `v0 .. v0 + NV` (4 columns each).
#[target_feature(enable = "neon,dotprod")]
#[inline]
unsafe fn tile_i8<const NV: usize>(a: &Conv3RowI8, out: *mut f32, cb: usize, v0: usize) {
    const PK: usize = crate::kernels::simd::PK;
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
