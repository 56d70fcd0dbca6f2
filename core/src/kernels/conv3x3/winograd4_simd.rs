//! The vector pieces of the Winograd F(4x4, 3x3) convolution (`conv3x3::winograd4`): the input
//! transform `V = B^T d B` of one channel over a row of 6x6 tiles, and the output transform
//! `Y = A^T M A` (+ bias, activation) of one output channel over a row of tiles. Vectors run
//! along tiles; the 36 products in between are [`super::gemm_packed_x`] calls.
//!
//! ```text
//! B^T = [4  0 -5  0 1 0      A^T = [1 1  1 1  1 0
//!        0 -4 -4  1 1 0             0 1 -1 2 -2 0
//!        0  4 -4 -1 1 0             0 1  1 4  4 0
//!        0 -2 -1  2 1 0             0 1 -1 8 -8 1]
//!        0  2 -1 -2 1 0
//!        0  4  0 -5 0 1]
//! ```
//!
//! The input rows come staged split by column modulo 4 (`winograd4::stage_row`), so that column
//! `k` of the tiles `t .. t + LANES` is one contiguous vector.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::gemm::packed::pack_rows;
use crate::kernels::simd::{lanes, Simd};

/// Input transform of one channel over `tiles` tiles (a multiple of the lane count).
pub(crate) struct Wino4In {
    /// The tile row's six input rows, staged: padded column `4j + k` (input column `4j + k - 1`)
    /// at `k * phase + j`.
    pub(crate) rows: [*const f32; 6],
    pub(crate) phase: usize,
    pub(crate) tiles: usize,
    /// Tile `t`, component `c` goes to `v + c * comp_stride + (u / mb) * block_stride + u % mb`
    /// with `u = m0 + t` (`m0` and `mb` multiples of the lanes).
    pub(crate) v: *mut f32,
    pub(crate) m0: usize,
    pub(crate) comp_stride: usize,
    pub(crate) block_stride: usize,
    pub(crate) mb: usize,
}

/// Output transform of one output channel over `tiles` tiles.
pub(crate) struct Wino4Out {
    /// Component `c` of tile `t` at `m + c * comp_stride + t`.
    pub(crate) m: *const f32,
    pub(crate) comp_stride: usize,
    /// Vectors of tiles to transform (`tiles` rounded up to the lanes; `m` holds them).
    pub(crate) tiles: usize,
    pub(crate) bias: f32,
    pub(crate) act: Act,
    /// Output rows 0..4 of the tile row (null: not wanted), `ow` columns each.
    pub(crate) out: [*mut f32; 4],
    pub(crate) ow: usize,
}

/// The constants of the transforms, splat once per call.
struct K<S: Simd> {
    p2: S::V,
    m2: S::V,
    p4: S::V,
    m4: S::V,
    m5: S::V,
    p8: S::V,
}

impl<S: Simd> K<S> {
    #[inline(always)]
    unsafe fn new() -> K<S> {
        K {
            p2: S::splat(2.0),
            m2: S::splat(-2.0),
            p4: S::splat(4.0),
            m4: S::splat(-4.0),
            m5: S::splat(-5.0),
            p8: S::splat(8.0),
        }
    }
}

/// `B^T d` for one column `d` of six vectors.
#[inline(always)]
unsafe fn bt6<S: Simd>(k: &K<S>, d: &[S::V; 6]) -> [S::V; 6] {
    let d31 = S::sub(d[3], d[1]);
    let d42 = S::sub(d[4], d[2]);
    [
        S::fmadd(k.p4, d[0], S::fmadd(k.m5, d[2], d[4])),
        S::fmadd(k.m4, S::add(d[1], d[2]), S::add(d[3], d[4])),
        S::fmadd(k.p4, S::sub(d[1], d[2]), S::sub(d[4], d[3])),
        S::fmadd(k.p2, d31, d42),
        S::fmadd(k.m2, d31, d42),
        S::fmadd(k.p4, d[1], S::fmadd(k.m5, d[3], d[5])),
    ]
}

/// `A^T m` for one column `m` of six vectors.
#[inline(always)]
unsafe fn at6<S: Simd>(k: &K<S>, m: &[S::V; 6]) -> [S::V; 4] {
    let (a, b) = (S::add(m[1], m[2]), S::sub(m[1], m[2]));
    let (c, d) = (S::add(m[3], m[4]), S::sub(m[3], m[4]));
    [S::add(S::add(m[0], a), c), S::fmadd(k.p2, d, b), S::fmadd(k.p4, c, a), S::fmadd(k.p8, d, S::add(b, m[5]))]
}

/// # Safety
/// `S` available; every staged row holds `4 * phase` floats with `phase >= tiles + 1`; `v` as
/// documented.
#[inline(always)]
pub(crate) unsafe fn input_body<S: Simd>(p: &Wino4In) {
    let l = S::LANES;
    let k = K::<S>::new();
    let mut t = 0;
    while t < p.tiles {
        // Vertical pass: column c of the tiles (padded columns 4t + c) of the six rows.
        let mut cols = [[S::zero(); 6]; 6];
        for (c, col) in cols.iter_mut().enumerate() {
            let off = (c % 4) * p.phase + t + c / 4;
            let d = [
                S::load(p.rows[0].add(off)),
                S::load(p.rows[1].add(off)),
                S::load(p.rows[2].add(off)),
                S::load(p.rows[3].add(off)),
                S::load(p.rows[4].add(off)),
                S::load(p.rows[5].add(off)),
            ];
            *col = bt6::<S>(&k, &d);
        }
        let u = p.m0 + t;
        let dst = p.v.add((u / p.mb) * p.block_stride + u % p.mb);
        // Horizontal pass: row i of the vertical result over the six columns.
        for i in 0..6 {
            let row = [cols[0][i], cols[1][i], cols[2][i], cols[3][i], cols[4][i], cols[5][i]];
            let out = bt6::<S>(&k, &row);
            for (j, &v) in out.iter().enumerate() {
                S::store(dst.add((i * 6 + j) * p.comp_stride), v);
            }
        }
        t += l;
    }
}

/// # Safety
/// `S` available; `m` holds 36 components of `tiles` floats; each non-null output row `ow`.
#[inline(always)]
pub(crate) unsafe fn output_body<S: Simd>(p: &Wino4Out) {
    let l = S::LANES;
    let k = K::<S>::new();
    let bias = S::splat(p.bias);
    let mut t = 0;
    while t < p.tiles {
        let x0 = 4 * t;
        if x0 >= p.ow {
            break;
        }
        // A^T over rows (per column j of M). (No closures or array `map` here: they are compiled
        // outside the caller's target features, and their intrinsics are then not inlined.)
        let base = p.m.add(t);
        let cs = p.comp_stride;
        let mut s = [[S::zero(); 6]; 4];
        for j in 0..6 {
            let col = [
                S::load(base.add(j * cs)),
                S::load(base.add((6 + j) * cs)),
                S::load(base.add((12 + j) * cs)),
                S::load(base.add((18 + j) * cs)),
                S::load(base.add((24 + j) * cs)),
                S::load(base.add((30 + j) * cs)),
            ];
            let r = at6::<S>(&k, &col);
            for i in 0..4 {
                s[i][j] = r[i];
            }
        }
        for (i, si) in s.iter().enumerate() {
            let out = p.out[i];
            if out.is_null() {
                continue;
            }
            let r = at6::<S>(&k, si);
            let y = [
                S::act(S::add(r[0], bias), p.act),
                S::act(S::add(r[1], bias), p.act),
                S::act(S::add(r[2], bias), p.act),
                S::act(S::add(r[3], bias), p.act),
            ];
            // Columns 4t' + c of the lanes' tiles t' = t .. t + LANES, interleaved.
            let (p0, p1) = S::zip(y[0], y[2]);
            let (q0, q1) = S::zip(y[1], y[3]);
            let (o0, o1) = S::zip(p0, q0);
            let (o2, o3) = S::zip(p1, q1);
            for (n, &o) in [o0, o1, o2, o3].iter().enumerate() {
                let x = x0 + n * l;
                if x >= p.ow {
                    break;
                }
                S::store_n(out.add(x), o, p.ow - x);
            }
        }
        t += l;
    }
}

/// Input transform of channel `ci` (of `cin`) over one tile row into `v` (36 components of
/// `m_pad * cin` floats in packed blocks of `mb` rows), the row's tiles at `m0..m0 + tiles`;
/// `rows` the six staged input rows (phases of `phase` floats). Backend `be` must be a SIMD one.
pub(crate) fn input(
    be: Kernels,
    rows: [&[f32]; 6],
    phase: usize,
    tiles: usize,
    v: &mut [f32],
    m0: usize,
    m_pad: usize,
    ci: usize,
    cin: usize,
) -> Result<(), Error> {
    let (l, mb) = (lanes(be), pack_rows(be));
    let rows_fit = phase > tiles && rows.iter().all(|r| r.len() >= 4 * phase);
    let v_fits = 36usize.checked_mul(m_pad).and_then(|x| x.checked_mul(cin)).is_some_and(|x| x <= v.len());
    let aligned = l > 1 && tiles.is_multiple_of(l) && m0.is_multiple_of(l) && mb % l == 0 && m_pad.is_multiple_of(mb);
    if !rows_fit || !v_fits || !aligned || m0 + tiles > m_pad || ci >= cin {
        return Err(internal("winograd4 input transform bounds"));
    }
    let p = Wino4In {
        rows: rows.map(|r| r.as_ptr()),
        phase,
        tiles,
        v: v[ci * mb..].as_mut_ptr(),
        m0,
        comp_stride: m_pad * cin,
        block_stride: cin * mb,
        mb,
    };
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F present (the `Kernels` token). Loads of tiles t < tiles (t a multiple
        // of the lanes) reach staged index 3 * phase + tiles - 1 < 4 * phase (checked; column
        // c >= 4 reads phase c - 4 one further, below phase + tiles); component c of tile t is
        // stored at c * m_pad * cin + (u / mb) * cin * mb + ci * mb + u % mb with u = m0 + t <
        // m_pad, below 36 * m_pad * cin (checked), and a vector of lanes never crosses a block
        // (m0, t multiples of the lanes, which divide mb).
        Backend::Avx512 => unsafe { x86::wino4_in_avx512(&p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::wino4_in_avx2(&p) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::wino4_in_neon(&p) },
        _ => return Err(internal("winograd4 without a SIMD backend")),
    }
    Ok(())
}

/// Output transform of one output channel over one tile row: component `c` of tile `t` at
/// `m[c * comp_stride + t]` (`tiles` a multiple of the lanes), `+ bias`, `act`, into output rows
/// 0..4 of the tile row (`None`: not wanted) of width `ow`.
pub(crate) fn output(
    be: Kernels,
    m: &[f32],
    comp_stride: usize,
    tiles: usize,
    bias: f32,
    act: Act,
    out: [Option<&mut [f32]>; 4],
    ow: usize,
) -> Result<(), Error> {
    let l = lanes(be);
    let m_fits = 35usize.checked_mul(comp_stride).and_then(|x| x.checked_add(tiles)).is_some_and(|x| x <= m.len());
    let out_fits = out.iter().all(|r| r.as_ref().is_none_or(|r| r.len() >= ow));
    if l <= 1 || !tiles.is_multiple_of(l) || !m_fits || !out_fits || 4 * tiles < ow {
        return Err(internal("winograd4 output transform bounds"));
    }
    let p = Wino4Out {
        m: m.as_ptr(),
        comp_stride,
        tiles,
        bias,
        act,
        out: out.map(|r| r.map_or(core::ptr::null_mut(), |r| r.as_mut_ptr())),
        ow,
    };
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F present (the `Kernels` token). Loads reach m[35 * comp_stride + tiles - 1]
        // (checked); stores stay below `ow` in each given row (checked to hold `ow`).
        Backend::Avx512 => unsafe { x86::wino4_out_avx512(&p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::wino4_out_avx2(&p) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::wino4_out_neon(&p) },
        _ => return Err(internal("winograd4 without a SIMD backend")),
    }
    Ok(())
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn wino4_in_avx512(p: &super::Wino4In) {
        super::input_body::<Avx512>(p)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn wino4_in_avx2(p: &super::Wino4In) {
        super::input_body::<Avx2>(p)
    }

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn wino4_out_avx512(p: &super::Wino4Out) {
        super::output_body::<Avx512>(p)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn wino4_out_avx2(p: &super::Wino4Out) {
        super::output_body::<Avx2>(p)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn wino4_in_neon(p: &super::Wino4In) {
        super::input_body::<Neon>(p)
    }

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn wino4_out_neon(p: &super::Wino4Out) {
        super::output_body::<Neon>(p)
    }
}
