//! SIMD kernel bodies and their per-ISA entry points. All of the crate's `unsafe` is here.
//!
//! The pattern is `matrixmultiply`'s: one generic body per kernel over the [`Simd`] trait
//! (`#[inline(always)]`), instantiated inside thin `#[target_feature]` functions per instruction
//! set ([`x86`]: AVX2+FMA and AVX-512F; [`neon`]: aarch64 Advanced SIMD), so the intrinsics inline
//! into code compiled for that set. The safe entry points of this module check every bound the
//! bodies rely on and dispatch on [`Backend::resolve`], which only yields a backend whose
//! instructions the CPU has (run-time detection with `std`, compile-time target features without).
//!
//! Numerics: every output is computed in a fixed order that depends only on the operation's shape,
//! never on its position in a tile, a row band or a thread's share, so SIMD results are
//! reproducible whatever the blocking (the tiled coarse matching relies on it):
//!
//! * 3x3 conv: bias, then (ky, ci, kx) with fused multiply-adds (scalar: (ci, ky, kx) unfused);
//! * 1x1 conv and the packed GEMM: one FMA chain over the inputs in order, then bias/addend;
//! * unpacked GEMM, sums of exponentials, LayerNorm moments: per-lane partial sums and a fixed
//!   reduction tree;
//! * the vector exponential [`exp_poly`] (within 2 ulp of `libm::expf`, the same bits on every
//!   backend);
//! * bilinear x2 rows, max pooling and the depthwise aggregation use the scalar operations in the
//!   scalar order and give the scalar bits.
//!
//! Elsewhere a SIMD result differs from its scalar twin only by rounding (tests:
//! `core/tests/simd_*.rs`, relative tolerance 1e-5).

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use super::activation::Act;
use super::Backend;
use crate::error::{internal, Error};

pub(crate) mod autovec;
#[cfg(target_arch = "aarch64")]
pub(crate) mod neon;
pub(crate) mod winograd;
#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

/// Packed output channels per 3x3 weight panel (every backend uses the same panel layout).
pub(crate) const PK: usize = 8;
/// Widest vector of any backend, in f32 lanes (sizes the conv staging rows).
pub(crate) const LANES_MAX: usize = 16;

/// One instruction set's f32 vector operations.
///
/// # Safety
///
/// Every method may only run on a CPU that has the instruction set (callers are the
/// `#[target_feature]` functions reached after [`Backend::resolve`]); pointer arguments must be
/// valid for the lanes they access: `LANES` elements, or the first `n` of them for the `_part`
/// variants (which never touch the others).
pub(crate) trait Simd: Copy {
    const LANES: usize;
    type V: Copy;
    unsafe fn zero() -> Self::V;
    unsafe fn splat(x: f32) -> Self::V;
    unsafe fn load(p: *const f32) -> Self::V;
    /// Lanes `0..n` from `p`, the others zero (`n < LANES`).
    unsafe fn load_part(p: *const f32, n: usize) -> Self::V;
    unsafe fn store(p: *mut f32, v: Self::V);
    /// Lanes `0..n` to `p` (`n < LANES`).
    unsafe fn store_part(p: *mut f32, v: Self::V, n: usize);
    /// `a * b + c` with one rounding.
    unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
    /// `x > 0 ? x : 0` lane-wise (NaN gives 0, like [`Act::apply`]).
    unsafe fn relu(x: Self::V) -> Self::V;
    /// `x > 0 ? x : x * s` lane-wise.
    unsafe fn leaky(x: Self::V, s: f32) -> Self::V;
    unsafe fn div(a: Self::V, b: Self::V) -> Self::V;
    /// Lanes `0..n` of `v`, the others zero (`n < LANES`).
    unsafe fn keep(v: Self::V, n: usize) -> Self::V;
    /// `v > c ? v : c` lane-wise (a NaN `v` keeps `c`, like the scalar `if v > c { c = v }`).
    unsafe fn max_keep(c: Self::V, v: Self::V) -> Self::V;
    /// Whether some lane has `a >= b` (ordered: NaN lanes do not count).
    unsafe fn any_ge(a: Self::V, b: Self::V) -> bool;
    /// `e^x` lane-wise, see [`exp_poly`] (the same function on every backend up to FMA
    /// contraction, which every backend has).
    unsafe fn exp(x: Self::V) -> Self::V;
    /// Sum of the lanes in a fixed tree (lane `i` with `i + LANES/2` first, then halving).
    unsafe fn hsum(v: Self::V) -> f32;
    /// `s > d || s is NaN ? s : d` lane-wise (max pooling with NaN propagation, as the scalar
    /// kernel).
    unsafe fn max_nan(d: Self::V, s: Self::V) -> Self::V;
    /// Interleaves `a` and `b`: `(a0 b0 a1 b1 ..., ... a(L-1) b(L-1))` as two vectors.
    unsafe fn zip(a: Self::V, b: Self::V) -> (Self::V, Self::V);
    /// The inverse of [`Simd::zip`]: the even and the odd lanes of `(a, b)` read as one vector of
    /// `2 * LANES` values.
    unsafe fn unzip(a: Self::V, b: Self::V) -> (Self::V, Self::V);

    #[inline(always)]
    unsafe fn act(v: Self::V, a: Act) -> Self::V {
        match a {
            Act::None => v,
            Act::Relu => Self::relu(v),
            Act::LeakyRelu(s) => Self::leaky(v, s),
        }
    }

    /// Loads `n` lanes (`n == LANES`: a full load).
    #[inline(always)]
    unsafe fn load_n(p: *const f32, n: usize) -> Self::V {
        if n >= Self::LANES {
            Self::load(p)
        } else {
            Self::load_part(p, n)
        }
    }

    /// Stores `n` lanes (`n == LANES`: a full store).
    #[inline(always)]
    unsafe fn store_n(p: *mut f32, v: Self::V, n: usize) {
        if n >= Self::LANES {
            Self::store(p, v)
        } else {
            Self::store_part(p, v, n)
        }
    }
}

/// The vector exponential, one lane, in scalar code (documentation and tests; the backends
/// implement the same steps with their intrinsics). Within 2 ulp of the correctly rounded
/// `e^x` for `-87.33 <= x <= 88.3`; below that range it returns 0 (the true value is under
/// `1.2e-38`), above it the backends call `libm::expf`, and NaN stays NaN.
///
/// `n = round(x log2 e)`, `r = x - n ln2` (ln2 in two parts, fused), Cephes' degree-6 polynomial
/// `p(r) = 1 + r + r^2 (c0 + c1 r + ... + c5 r^5)`, then `p(r) 2^n` by exponent arithmetic.
pub fn exp_poly(x: f32) -> f32 {
    if x.is_nan() || x > EXP_HI {
        return libm::expf(x);
    }
    if x < EXP_LO {
        return 0.0;
    }
    let n = libm::rintf(x * core::f32::consts::LOG2_E);
    let r = libm::fmaf(-n, EXP_LN2_HI, x);
    let r = libm::fmaf(-n, EXP_LN2_LO, r);
    let mut p = EXP_C[0];
    for &c in &EXP_C[1..] {
        p = libm::fmaf(p, r, c);
    }
    let y = libm::fmaf(p, r * r, r) + 1.0;
    y * f32::from_bits((((n as i32) + 127) as u32) << 23)
}

pub(crate) const EXP_LO: f32 = -87.33;
pub(crate) const EXP_HI: f32 = 88.3;
pub(crate) const EXP_LN2_HI: f32 = 0.693_359_4;
pub(crate) const EXP_LN2_LO: f32 = -2.121_944_4e-4;
/// Cephes `expf` coefficients, highest degree first.
pub(crate) const EXP_C: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];

/// f32 lanes of a backend's vectors (1 for scalar).
pub(crate) fn lanes(be: Backend) -> usize {
    match be.resolve() {
        Backend::Scalar => 1,
        Backend::Avx2Fma => 8,
        Backend::Avx512 => 16,
        Backend::Neon => 4,
    }
}

// ---------------------------------------------------------------------------------------------
// 3x3 convolution: one output row of every output channel from staged input rows.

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
pub(crate) fn conv3x3_row(be: Backend, a: &Conv3Row, out: &mut [f32], obase: usize, ocs: usize) -> Result<(), Error> {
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
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: resolve() returned Avx512 only because the CPU has AVX-512F, AVX2 and FMA; every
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

/// One output row of the int8 3x3 convolution (`kernels::conv3x3_int8`): byte offsets into
/// `stage`, every output channel's row of `owp` (a multiple of 16) values into `out`.
pub(crate) struct Conv3RowI8<'a> {
    /// Weight panels `[ceil(cout/PK)][9][cq][PK][4]`.
    pub packed: &'a [i8],
    /// Staged rows, `[cq][column][4]` bytes each.
    pub stage: &'a [u8],
    /// Input channel quads.
    pub cq: usize,
    pub cout: usize,
    /// Output columns computed (a multiple of 16).
    pub owp: usize,
    /// Bytes between the staged rows of consecutive channel quads.
    pub cs: usize,
    /// Tap `kx` of output column `x` reads column group `offs[kx] + x`.
    pub offs: [usize; 3],
    /// Byte offset of the staged row of kernel row `ky` (only `ky0..ky1` are used).
    pub rows: [usize; 3],
    pub ky0: usize,
    pub ky1: usize,
    /// Activation zero point.
    pub z: i32,
    /// `[padded cout][3]`: the sum of every weight of kernel row `ky`.
    pub wsum: &'a [i32],
    /// `s_x * s_w[co]`, padded to whole panels.
    pub cscale: &'a [f32],
    pub bias: Option<&'a [f32]>,
    /// The plain AVX2 kernel even where AVX-VNNI is present ([`Int8Kernel::PlainAvx2`](super::conv3x3_int8::Int8Kernel)).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub plain_avx2: bool,
}

/// Whether the CPU runs the AVX-512 VNNI integer kernels.
pub(crate) fn has_avx512_vnni() -> bool {
    #[cfg(all(target_arch = "x86_64", feature = "std"))]
    {
        Backend::Avx512.is_supported()
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(all(target_arch = "x86_64", not(feature = "std")))]
    {
        Backend::Avx512.is_supported() && cfg!(all(target_feature = "avx512bw", target_feature = "avx512vnni"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the CPU runs the AVX-VNNI (256-bit) integer kernels.
pub(crate) fn has_avx_vnni() -> bool {
    #[cfg(all(target_arch = "x86_64", feature = "std"))]
    {
        Backend::Avx2Fma.is_supported() && std::is_x86_feature_detected!("avxvnni")
    }
    #[cfg(all(target_arch = "x86_64", not(feature = "std")))]
    {
        Backend::Avx2Fma.is_supported() && cfg!(target_feature = "avxvnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the CPU runs the NEON dot-product (`sdot`) integer kernels.
pub(crate) fn has_neon_dotprod() -> bool {
    #[cfg(all(target_arch = "aarch64", feature = "std"))]
    {
        Backend::Neon.is_supported() && std::arch::is_aarch64_feature_detected!("dotprod")
    }
    #[cfg(all(target_arch = "aarch64", not(feature = "std")))]
    {
        Backend::Neon.is_supported() && cfg!(target_feature = "dotprod")
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        false
    }
}

/// Runs the integer row kernel of backend `be` after checking every access it makes.
pub(crate) fn conv3x3_row_i8(be: Backend, a: &Conv3RowI8, out: &mut [f32]) -> Result<(), Error> {
    let bad = || internal("int8 conv simd bounds");
    if a.cout == 0 || a.owp == 0 {
        return Ok(());
    }
    let blocks = a.cout.div_ceil(PK);
    if a.owp % 16 != 0 || a.ky0 > a.ky1 || a.ky1 > 3 || a.cq == 0 {
        return Err(bad());
    }
    if a.packed.len() < blocks * 9 * a.cq * PK * 4 || a.wsum.len() < blocks * PK * 3 || a.cscale.len() < blocks * PK {
        return Err(bad());
    }
    if a.bias.is_some_and(|b| b.len() < a.cout) || out.len() < a.cout * a.owp {
        return Err(bad());
    }
    // The last byte any load of any used row touches.
    let reach = (a.cq - 1) * a.cs + (a.offs.iter().copied().max().unwrap_or(0) + a.owp) * 4;
    for ky in a.ky0..a.ky1 {
        if a.rows[ky].checked_add(reach).is_none_or(|end| end > a.stage.len()) {
            return Err(bad());
        }
    }
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: has_avx512_vnni() confirmed AVX-512F/BW/VNNI; every staged byte, weight and output
        // element the body touches was bounds-checked above.
        Backend::Avx512 if has_avx512_vnni() => unsafe { x86::conv3x3_row_i8_avx512(a, out.as_mut_ptr()) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: has_avx_vnni() confirmed AVX2, FMA and AVX-VNNI; the same checked bounds.
        Backend::Avx2Fma if has_avx_vnni() && !a.plain_avx2 => unsafe {
            x86::conv3x3_row_i8_avxvnni(a, out.as_mut_ptr())
        },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA detected (resolve); the same checked bounds.
        Backend::Avx2Fma => unsafe { x86::conv3x3_row_i8_avx2(a, out.as_mut_ptr()) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: has_neon_dotprod() confirmed NEON and the dot-product extension; the same
        // checked bounds.
        Backend::Neon if has_neon_dotprod() => unsafe { neon::conv3x3_row_i8_neon(a, out.as_mut_ptr()) },
        _ => return Err(internal("int8 conv simd without an integer kernel")),
    }
    Ok(())
}

/// Vectors per tile for `rem` remaining vectors and tiles of at most `max` (2 or more): full tiles,
/// the last two balanced so that no tile is much narrower than the others.
#[inline(always)]
fn tile_vectors(rem: usize, max: usize) -> usize {
    if rem <= max {
        rem
    } else if rem < 2 * max {
        rem.div_ceil(2)
    } else {
        max
    }
}

/// The body of [`conv3x3_row`] for vectors `S` and `MR` output channels per register tile.
///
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

// ---------------------------------------------------------------------------------------------
// 1x1 convolution on channel-major rows.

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
pub(crate) fn conv1x1_row(be: Backend, a: &Conv1Row, out: &mut [f32], obase: usize, ocs: usize) -> Result<(), Error> {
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
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA detected (resolve); input, weight and output ranges checked above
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

// ---------------------------------------------------------------------------------------------
// Row-major products in the `nn.Linear` layout, dot-product form (both operands are contiguous
// along k, so no packing is needed): `y[i][j] = act(sum_k x[i][k] w[j][k] + b[j])`.

/// Checked by the caller (`gemm::linear`): `x` holds `m * k`, `w` holds `n * k`, `y` holds
/// `(m - 1) * ldy + n`, `bias` (when given) holds `n`, `k > 0`.
pub(crate) fn linear(
    be: Backend,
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
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA detected (resolve); the operand extents were checked above and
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
fn linear_operands_fit(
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
    x: *const f32,
    m: usize,
    k: usize,
    w: *const f32,
    w_panels: bool,
    n: usize,
    bias: Option<&'a [f32]>,
    act: Act,
    y: *mut f32,
    ldy: usize,
    /// Packed products only: `y` column-major (`y[j * ldy + i]`, whole blocks of rows stored).
    y_cols: bool,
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

// ---------------------------------------------------------------------------------------------
// Row-major products in the `nn.Linear` layout, outer-product form over packed rows of `x`:
// vectors run along m (rows of x, packed into `[block][k][MB]` panels), broadcasts along n (rows
// of w, read in place), so there is no horizontal reduction and each output is one FMA chain
// over k in order, then `+ b`, then the activation.

/// Rows of `x` per packed block for each backend (all divide [`PACK_M`]).
pub(crate) fn pack_rows(be: Backend) -> usize {
    match be.resolve() {
        Backend::Avx512 => 32,
        _ => 16,
    }
}

/// Alignment of the packed row count: `round_up(m, PACK_M) * k` floats cover every backend.
pub(crate) const PACK_M: usize = 32;

/// Columns of `w` per panel for each backend (all divide [`PANEL_N`]).
pub(crate) fn panel_cols(be: Backend) -> usize {
    match be.resolve() {
        Backend::Avx512 => 12,
        _ => 6,
    }
}

/// Alignment of the paneled column count: `round_up(n, PANEL_N) * k` floats cover every backend.
pub(crate) const PANEL_N: usize = 12;

/// `w` (`n x k`, rows contiguous) into column panels of [`panel_cols`]: panel `p`, step `kk`,
/// lane `j` holds `w[min(p*nr + j, n - 1)][kk]`, so the packed product reads `w` as one stream.
pub(crate) fn pack_w(be: Backend, w: &[f32], n: usize, k: usize, out: &mut [f32]) -> Result<(), Error> {
    let nr = panel_cols(be);
    let panels = n.div_ceil(nr);
    if w.len() < n * k || out.len() < panels * nr * k {
        return Err(internal("pack_w bounds"));
    }
    for (p, panel) in out.chunks_exact_mut(k * nr).take(panels).enumerate() {
        for (kk, lanes) in panel.chunks_exact_mut(nr).enumerate() {
            for (j, d) in lanes.iter_mut().enumerate() {
                let row = (p * nr + j).min(n - 1);
                *d = w.get(row * k + kk).copied().unwrap_or(0.0);
            }
        }
    }
    Ok(())
}

/// Checked by the caller (`gemm::linear_with`): as [`linear`], and `packed` holds
/// `round_up(m, PACK_M) * k`. With `w_panels`, `w` is [`pack_w`]'s output for this backend.
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_packed(
    be: Backend,
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    w_panels: bool,
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    ldy: usize,
    packed: &mut [f32],
) -> Result<(), Error> {
    if m == 0 || n == 0 {
        return Ok(());
    }
    let mb = pack_rows(be);
    let blocks = m.div_ceil(mb);
    let packed_fits = blocks.checked_mul(mb).and_then(|v| v.checked_mul(k)).is_some_and(|v| v <= packed.len());
    // Panels hold at least the `n * k` rows do, so the row check covers both layouts.
    let panels_fit = !w_panels || w.len() >= n.div_ceil(panel_cols(be)) * panel_cols(be) * k;
    if !linear_operands_fit(x, m, k, w, n, bias, y, ldy) || !panels_fit || !packed_fits {
        return Err(internal("linear packed bounds"));
    }
    // Pack: block b, step kk, lane i holds x[b*mb + i][kk] (zero past m).
    for (b, panel) in packed.chunks_exact_mut(k * mb).take(blocks).enumerate() {
        let rows = x.get(b * mb * k..).unwrap_or(&[]);
        let valid = mb.min(m - b * mb);
        for (kk, lanes) in panel.chunks_exact_mut(mb).enumerate() {
            let (head, tail) = lanes.split_at_mut(valid);
            for (d, row) in head.iter_mut().zip(rows.chunks(k)) {
                *d = row.get(kk).copied().unwrap_or(0.0);
            }
            tail.iter_mut().for_each(|d| *d = 0.0);
        }
    }
    let g =
        Gemm { x: packed.as_ptr(), m, k, w: w.as_ptr(), w_panels, n, bias, act, y: y.as_mut_ptr(), ldy, y_cols: false };
    run_packed(be, &g)
}

/// The packed product of `x` already in [`linear_packed`]'s packed layout (`m` rows in blocks of
/// [`pack_rows`]) and `w` in panels of [`panel_cols`], no bias or activation, into `y` stored
/// column-major: `y[j * ldy + i]` for column `j`, row `i`, whole blocks of rows (so `ldy` must hold
/// `m` rounded up to the block).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_packed_x(
    be: Backend,
    xp: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    y: &mut [f32],
    ldy: usize,
) -> Result<(), Error> {
    if m == 0 || n == 0 {
        return Ok(());
    }
    let mb = pack_rows(be);
    let rows = m.div_ceil(mb) * mb;
    let x_fits = rows.checked_mul(k).is_some_and(|v| v <= xp.len());
    let w_fits = n.div_ceil(panel_cols(be)).checked_mul(panel_cols(be) * k).is_some_and(|v| v <= w.len());
    let y_fits =
        ldy >= rows && (n - 1).checked_mul(ldy).and_then(|v| v.checked_add(rows)).is_some_and(|v| v <= y.len());
    if !x_fits || !w_fits || !y_fits {
        return Err(internal("packed product bounds"));
    }
    let g = Gemm {
        x: xp.as_ptr(),
        m,
        k,
        w: w.as_ptr(),
        w_panels: true,
        n,
        bias: None,
        act: Act::None,
        y: y.as_mut_ptr(),
        ldy,
        y_cols: true,
    };
    run_packed(be, &g)
}

fn run_packed(be: Backend, g: &Gemm) -> Result<(), Error> {
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA detected (resolve); the callers checked that x holds whole
        // packed blocks of 32 rows by k, w its rows or panels of 12, and y and bias their extents.
        Backend::Avx512 => unsafe { x86::linear_packed_avx512(g) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above (blocks of 16 rows, panels of 6), with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::linear_packed_avx2(g) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above (blocks of 16 rows, panels of 6), with NEON detected.
        Backend::Neon => unsafe { neon::linear_packed_neon(g) },
        _ => return Err(internal("linear simd without a SIMD backend")),
    }
    Ok(())
}

/// `MRV` vectors of rows (`MB = MRV * LANES` rows per packed block) by `NR` columns.
///
/// # Safety
/// `S` available; `g` satisfies the checks of [`linear_packed`] with `MB == pack_rows(be)`.
#[inline(always)]
pub(crate) unsafe fn linear_packed_body<S: Simd, const MRV: usize, const NR: usize, const MB: usize, const WP: bool>(
    g: &Gemm,
) {
    let l = S::LANES;
    let blocks = g.m.div_ceil(MB);
    let mut tbuf = [[0.0f32; MB]; NR];
    // Columns outer, row blocks inner: the `NR` rows of `w` stay in L1 while every packed block
    // of `x` passes over them (`w` is the large operand in the similarity and MLP products).
    let mut n0 = 0;
    while n0 < g.n {
        let nvalid = NR.min(g.n - n0);
        let mut wr = [g.w; NR];
        if !WP {
            for j in 0..NR {
                wr[j] = g.w.add((n0 + j.min(nvalid - 1)) * g.k);
            }
        }
        let panel = g.w.add(n0 * g.k); // panel n0 / NR starts at (n0 / NR) * k * NR = n0 * k
        for b in 0..blocks {
            let xp = g.x.add(b * g.k * MB);
            let mvalid = MB.min(g.m - b * MB);
            let mut acc = [[S::zero(); NR]; MRV];
            for kk in 0..g.k {
                let mut xv = [S::zero(); MRV];
                for v in 0..MRV {
                    xv[v] = S::load(xp.add(kk * MB + v * l));
                }
                for j in 0..NR {
                    let wv = S::splat(if WP { *panel.add(kk * NR + j) } else { *wr[j].add(kk) });
                    for v in 0..MRV {
                        acc[v][j] = S::fmadd(xv[v], wv, acc[v][j]);
                    }
                }
            }
            if g.y_cols {
                for j in 0..nvalid {
                    for v in 0..MRV {
                        S::store(g.y.add((n0 + j) * g.ldy + b * MB + v * l), acc[v][j]);
                    }
                }
                continue;
            }
            for j in 0..NR {
                let bj = match g.bias {
                    Some(bs) if j < nvalid => Some(S::splat(*bs.get_unchecked(n0 + j))),
                    _ => None,
                };
                for v in 0..MRV {
                    let mut t = acc[v][j];
                    if let Some(bv) = bj {
                        t = S::add(t, bv);
                    }
                    S::store(tbuf[j].as_mut_ptr().add(v * l), S::act(t, g.act));
                }
            }
            for i in 0..mvalid {
                let yr = g.y.add((b * MB + i) * g.ldy + n0);
                for j in 0..nvalid {
                    *yr.add(j) = tbuf[j][i];
                }
            }
        }
        n0 += NR;
    }
}

// ---------------------------------------------------------------------------------------------
// Softmax pieces over rows (the tiled coarse matching and the fine matching).

/// One of the row operations of [`super::softmax`].
#[derive(Clone, Copy)]
pub(crate) enum RowOp {
    /// Returns `sum_j e^(row[j] - m)`.
    SumExp { m: f32 },
    /// `acc[j] += e^(row[j] - shift[j])`.
    AddExpCols,
    /// `row[j] = (e^(row[j] - cmax[j]) / csum[j]) * (e^(row[j] - m) * inv)` (the dual softmax).
    /// With `floor_row`: 0 for a vector whose lanes all lie below `max(floor[j], floor_row)`
    /// (`floor` in the third column pointer).
    DualSoftmax { m: f32, inv: f32, floor_row: Option<f32> },
    /// `acc[j] = row[j] > acc[j] ? row[j] : acc[j]`.
    MaxInto,
    /// `row[j] = e^row[j]`.
    Exp,
    /// `row[j] = e^(row[j] - m)`, returns their sum.
    ExpShiftSum { m: f32 },
    /// Returns the maximum, NaN never replacing (`-inf` for an empty row).
    Max,
    /// Returns the maximum, NaN propagating (as `softmax::max`).
    MaxNan,
}

/// `sum_j e^(x[j] - m)`.
pub(crate) fn sum_exp(be: Backend, x: &[f32], m: f32) -> f32 {
    dispatch_row(be, RowOp::SumExp { m }, &Rows::read(x))
}

/// Maximum of `x`; `nan`: a NaN propagates (as `softmax::max`), else it never replaces.
pub(crate) fn row_max(be: Backend, x: &[f32], nan: bool) -> f32 {
    dispatch_row(be, if nan { RowOp::MaxNan } else { RowOp::Max }, &Rows::read(x))
}

/// `x[j] = e^x[j]`.
pub(crate) fn exp_in_place(be: Backend, x: &mut [f32]) {
    if let Some(r) = Rows::in_place(x, &[], &[]) {
        dispatch_row(be, RowOp::Exp, &r);
    }
}

/// `x[j] = e^(x[j] - m)`, returns their sum.
pub(crate) fn exp_shift_sum(be: Backend, x: &mut [f32], m: f32) -> f32 {
    match Rows::in_place(x, &[], &[]) {
        Some(r) => dispatch_row(be, RowOp::ExpShiftSum { m }, &r),
        None => 0.0,
    }
}

/// `x[j] = (e^(x[j] - cmax[j]) / csum[j]) * (e^(x[j] - m) * inv)`; with `floor = (f, fr)`, 0 for
/// a vector of lanes all below `max(f[j], fr)`.
pub(crate) fn dual_softmax(
    be: Backend,
    x: &mut [f32],
    m: f32,
    inv: f32,
    cmax: &[f32],
    csum: &[f32],
    floor: Option<(&[f32], f32)>,
) -> Result<(), Error> {
    let mut r = Rows::in_place(x, cmax, csum).ok_or(internal("dual softmax lengths"))?;
    if let Some((f, _)) = floor {
        if f.len() < r.n {
            return Err(internal("dual softmax floor length"));
        }
        r.c3 = f.as_ptr();
    }
    dispatch_row(be, RowOp::DualSoftmax { m, inv, floor_row: floor.map(|(_, fr)| fr) }, &r);
    Ok(())
}

/// `acc[j] = x[j] > acc[j] ? x[j] : acc[j]`.
pub(crate) fn max_into(be: Backend, acc: &mut [f32], x: &[f32]) -> Result<(), Error> {
    let r = Rows::into_acc(x, acc, &[]).ok_or(internal("max_into lengths"))?;
    dispatch_row(be, RowOp::MaxInto, &r);
    Ok(())
}

/// `acc[j] += e^(x[j] - shift[j])`.
pub(crate) fn add_exp_cols(be: Backend, acc: &mut [f32], x: &[f32], shift: &[f32]) -> Result<(), Error> {
    if shift.len() < x.len() {
        return Err(internal("add_exp_cols lengths"));
    }
    let r = Rows::into_acc(x, acc, shift).ok_or(internal("add_exp_cols lengths"))?;
    dispatch_row(be, RowOp::AddExpCols, &r);
    Ok(())
}

/// Runs `op` (the pointers of `r` come from the constructor matching it, see the wrappers above).
fn dispatch_row(be: Backend, op: RowOp, r: &Rows) -> f32 {
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA detected (resolve); each wrapper above builds `r` with the
        // constructor its operation needs, whose checks make every pointer used cover `n` elements;
        // tails use masked accesses.
        Backend::Avx512 => unsafe { x86::row_op_avx512(op, r) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::row_op_avx2(op, r) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::row_op_neon(op, r) },
        _ => 0.0,
    }
}

/// Pointers of one row operation, built only by the checked constructors below.
pub(crate) struct Rows {
    x: *const f32,
    out: *mut f32,
    acc: *mut f32,
    c1: *const f32,
    c2: *const f32,
    /// Third column vector (DualSoftmaxAbove's floors), set after `in_place`.
    c3: *const f32,
    n: usize,
}

impl Rows {
    /// A read-only row (SumExp).
    fn read(x: &[f32]) -> Rows {
        Rows {
            x: x.as_ptr(),
            out: core::ptr::null_mut(),
            acc: core::ptr::null_mut(),
            c1: core::ptr::null(),
            c2: core::ptr::null(),
            c3: core::ptr::null(),
            n: x.len(),
        }
    }

    /// A row rewritten in place (Exp; DualSoftmax with `cmax`, `csum` of at least its length).
    fn in_place(x: &mut [f32], c1: &[f32], c2: &[f32]) -> Option<Rows> {
        let n = x.len();
        let ptr = x.as_mut_ptr();
        let ok = (c1.is_empty() && c2.is_empty()) || (c1.len() >= n && c2.len() >= n);
        ok.then_some(Rows {
            x: ptr,
            out: ptr,
            acc: core::ptr::null_mut(),
            c1: c1.as_ptr(),
            c2: c2.as_ptr(),
            c3: core::ptr::null(),
            n,
        })
    }

    /// A row read into an accumulator of at least its length (MaxInto; AddExpCols with `shift`).
    fn into_acc(x: &[f32], acc: &mut [f32], shift: &[f32]) -> Option<Rows> {
        let n = x.len();
        let ok = acc.len() >= n && (shift.is_empty() || shift.len() >= n);
        ok.then_some(Rows {
            x: x.as_ptr(),
            out: core::ptr::null_mut(),
            acc: acc.as_mut_ptr(),
            c1: shift.as_ptr(),
            c2: core::ptr::null(),
            c3: core::ptr::null(),
            n,
        })
    }
}

/// # Safety
/// `S` available; `r` comes from the constructor that matches `op` (`read` for SumExp,
/// `in_place` for Exp and, with both column vectors, DualSoftmax (with `floor_row`: and `c3`
/// covering `n`), `into_acc` for MaxInto and, with the shifts, AddExpCols).
#[inline(always)]
pub(crate) unsafe fn row_op_body<S: Simd>(op: RowOp, r: &Rows) -> f32 {
    let l = S::LANES;
    if let RowOp::Max | RowOp::MaxNan = op {
        // Full vectors lane-wise, then the lanes and the tail in order (a maximum is exact, so
        // the order does not change the value; NaN handling is the scalar one).
        let nan = matches!(op, RowOp::MaxNan);
        let full = r.n - r.n % l;
        let mut acc = S::splat(f32::NEG_INFINITY);
        let mut j = 0;
        while j < full {
            let v = S::load(r.x.add(j));
            acc = if nan { S::max_nan(acc, v) } else { S::max_keep(acc, v) };
            j += l;
        }
        let mut lanes = [f32::NEG_INFINITY; 16];
        S::store(lanes.as_mut_ptr(), acc);
        let mut m = f32::NEG_INFINITY;
        let tail = core::slice::from_raw_parts(r.x.add(full), r.n - full);
        for &v in lanes.iter().take(l).chain(tail) {
            if v > m || (nan && v.is_nan()) {
                m = v;
            }
        }
        return m;
    }
    let mut sum = S::zero();
    let mut j = 0;
    while j < r.n {
        let k = l.min(r.n - j);
        let v = S::load_n(r.x.add(j), k);
        match op {
            RowOp::SumExp { m } => {
                let e = S::exp(S::sub(v, S::splat(m)));
                // The zero-filled tail lanes must not add e^(0 - m).
                let e = if k < l { S::keep(e, k) } else { e };
                sum = S::add(sum, e);
            }
            RowOp::AddExpCols => {
                let e = S::exp(S::sub(v, S::load_n(r.c1.add(j), k)));
                let acc = r.acc.add(j);
                S::store_n(acc, S::add(S::load_n(acc, k), e), k);
            }
            RowOp::DualSoftmax { m, inv, floor_row } => {
                // Zero-filled tail lanes may pass the floor: they are computed and not stored.
                let above =
                    floor_row.is_none_or(|fr| S::any_ge(v, S::max_keep(S::load_n(r.c3.add(j), k), S::splat(fr))));
                let conf = if above {
                    let col = S::div(S::exp(S::sub(v, S::load_n(r.c1.add(j), k))), S::load_n(r.c2.add(j), k));
                    S::mul(col, S::mul(S::exp(S::sub(v, S::splat(m))), S::splat(inv)))
                } else {
                    S::zero()
                };
                S::store_n(r.out.add(j), conf, k);
            }
            RowOp::MaxInto => {
                let acc = r.acc.add(j);
                S::store_n(acc, S::max_keep(S::load_n(acc, k), v), k);
            }
            RowOp::Exp => S::store_n(r.out.add(j), S::exp(v), k),
            RowOp::ExpShiftSum { m } => {
                let e = S::exp(S::sub(v, S::splat(m)));
                S::store_n(r.out.add(j), e, k);
                sum = S::add(sum, if k < l { S::keep(e, k) } else { e });
            }
            RowOp::Max | RowOp::MaxNan => {}
        }
        j += l;
    }
    match op {
        RowOp::SumExp { .. } | RowOp::ExpShiftSum { .. } => S::hsum(sum),
        _ => 0.0,
    }
}

// ---------------------------------------------------------------------------------------------
// Bilinear x2 upsampling of one row (the fine FPN), bit-identical to the scalar kernel: the same
// multiplications and additions in the same order, vectorised over input columns, with the even
// and odd output columns interleaved.

/// Weights of the interior even and odd output columns and the row weights.
#[derive(Clone, Copy)]
pub(crate) struct Up2 {
    pub le: (f32, f32),
    pub lo: (f32, f32),
    pub h: (f32, f32),
}

/// Output columns `2k, 2k+1` for `k` in `[1, kend)` (`kend <= n - 1`); returns the first `k` not
/// written (the caller computes the rest, and columns 0, 1, 2n-2, 2n-1, with the scalar formula).
pub(crate) fn up2_row(be: Backend, r0: &[f32], r1: &[f32], w: Up2, out: &mut [f32]) -> usize {
    let n = r0.len();
    if n < 3 || r1.len() != n || out.len() != 2 * n {
        return 1;
    }
    let p = Up2Row { r0: r0.as_ptr(), r1: r1.as_ptr(), n, w, out: out.as_mut_ptr() };
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA detected (resolve); the body reads input columns
        // `k - 1 ..= k + 1 < n` and writes output columns `2k, 2k + 1 < 2n` for full vectors of
        // `k` inside `[1, n - 1)` only (lengths checked above).
        Backend::Avx512 => unsafe { x86::up2_avx512(&p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::up2_avx2(&p) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::up2_neon(&p) },
        _ => 1,
    }
}

pub(crate) struct Up2Row {
    r0: *const f32,
    r1: *const f32,
    n: usize,
    w: Up2,
    out: *mut f32,
}

/// # Safety
/// `S` available; `p` built by [`up2_row`].
#[inline(always)]
pub(crate) unsafe fn up2_body<S: Simd>(p: &Up2Row) -> usize {
    let l = S::LANES;
    let (e0, e1) = (S::splat(p.w.le.0), S::splat(p.w.le.1));
    let (o0, o1) = (S::splat(p.w.lo.0), S::splat(p.w.lo.1));
    let (h0, h1) = (S::splat(p.w.h.0), S::splat(p.w.h.1));
    let mut k = 1;
    // The full vectors from column 1, then one more ending at column n - 2 (overlapping the
    // last, which recomputes the same values) instead of a scalar tail.
    while k < p.n - 1 && p.n >= l + 2 {
        let at = if k + l < p.n { k } else { p.n - 1 - l };
        let (a, b, c) = (S::load(p.r0.add(at - 1)), S::load(p.r0.add(at)), S::load(p.r0.add(at + 1)));
        let (a1, b1, c1) = (S::load(p.r1.add(at - 1)), S::load(p.r1.add(at)), S::load(p.r1.add(at + 1)));
        // (a*l0 + b*l1)*h0 + (c*l0 + d*l1)*h1, unfused, as the scalar kernel.
        let even = S::add(
            S::mul(S::add(S::mul(a, e0), S::mul(b, e1)), h0),
            S::mul(S::add(S::mul(a1, e0), S::mul(b1, e1)), h1),
        );
        let odd = S::add(
            S::mul(S::add(S::mul(b, o0), S::mul(c, o1)), h0),
            S::mul(S::add(S::mul(b1, o0), S::mul(c1, o1)), h1),
        );
        let (lo, hi) = S::zip(even, odd);
        S::store(p.out.add(2 * at), lo);
        S::store(p.out.add(2 * at + l), hi);
        k = at + l;
    }
    k
}

// ---------------------------------------------------------------------------------------------
// LayerNorm rows, max pooling and the depthwise aggregation on channels-last token grids.

/// Normalises each `d`-row of `x` in place (`x.len()` a multiple of `d`, `gamma`, `beta` of
/// length `d`: checked by `layernorm::layernorm`). Moments: lane-wise partial sums in two passes
/// and a fixed tree; then `(x * rstd + shift) * gamma + beta` unfused, as the scalar kernel.
pub(crate) fn layernorm(
    be: Backend,
    x: &mut [f32],
    d: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) -> Result<(), Error> {
    if d == 0 || !x.len().is_multiple_of(d) || gamma.len() < d || beta.len() < d {
        return Err(internal("layernorm simd shapes"));
    }
    let p = LnArgs { x: x.as_mut_ptr(), rows: x.len() / d, d, g: gamma.as_ptr(), b: beta.as_ptr(), eps };
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA detected (resolve); rows * d elements of x and d of gamma and
        // beta checked above, tails masked.
        Backend::Avx512 => unsafe { x86::layernorm_avx512(&p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::layernorm_avx2(&p) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::layernorm_neon(&p) },
        _ => return Err(internal("layernorm simd without a SIMD backend")),
    }
    Ok(())
}

pub(crate) struct LnArgs {
    x: *mut f32,
    rows: usize,
    d: usize,
    g: *const f32,
    b: *const f32,
    eps: f32,
}

/// # Safety
/// `S` available; `p` built by [`layernorm`].
#[inline(always)]
pub(crate) unsafe fn layernorm_body<S: Simd>(p: &LnArgs) {
    let l = S::LANES;
    for r in 0..p.rows {
        let row = p.x.add(r * p.d);
        let mut acc = S::zero();
        let mut j = 0;
        while j < p.d {
            acc = S::add(acc, S::load_n(row.add(j), l.min(p.d - j)));
            j += l;
        }
        let mean = S::hsum(acc) / p.d as f32;
        let mv = S::splat(mean);
        let mut acc = S::zero();
        let mut j = 0;
        while j < p.d {
            let k = l.min(p.d - j);
            let t = S::sub(S::load_n(row.add(j), k), mv);
            let t = if k < l { S::keep(t, k) } else { t };
            acc = S::add(acc, S::mul(t, t));
            j += l;
        }
        let var = S::hsum(acc) / p.d as f32;
        let rstd = 1.0 / libm::sqrtf(var + p.eps);
        let (rv, sv) = (S::splat(rstd), S::splat(-rstd * mean));
        let mut j = 0;
        while j < p.d {
            let k = l.min(p.d - j);
            let v = S::load_n(row.add(j), k);
            let y = S::add(S::mul(S::add(S::mul(v, rv), sv), S::load_n(p.g.add(j), k)), S::load_n(p.b.add(j), k));
            S::store_n(row.add(j), y, k);
            j += l;
        }
    }
}

/// `a x a` max pooling with stride `a` on a `[h][w][c]` grid (shapes checked by
/// `maxpool::maxpool`): the scalar kernel's order and NaN rule, vectorised over channels, so the
/// result is the scalar one bit for bit.
pub(crate) fn maxpool(
    be: Backend,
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
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA detected (resolve); grid extents checked above.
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
    be: Backend,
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
    match be.resolve() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA detected (resolve); grid and weight extents checked above.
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
