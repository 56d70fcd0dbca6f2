//! The vector pieces of the Winograd F(2x2, 3x3) convolution (`conv3x3::winograd`): the input
//! transform `V = B^T d B` of one channel over a row of 4x4 tiles, and the output transform
//! `Y = A^T M A` (+ bias, activation) of one output channel over a row of tiles. Vectors run
//! along tiles; the 16 products in between are [`super::gemm_packed_x`] calls.
//!
//! `B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]`, `A^T = [1 1 1 0; 0 1 -1 -1]`. Output row 0 of
//! a tile reads transformed rows 0..=2 only (input rows 0..=2), row 1 reads rows 1..=3: a tile
//! whose top (bottom) input row is unavailable still gives its bottom (top) output row exactly.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::gemm::packed::pack_rows;
use crate::kernels::simd::{lanes, Simd};

/// Input transform of one channel over `tiles` tiles (a multiple of the lane count).
pub(crate) struct WinoIn {
    /// The tile row's four input rows, zero padded: padded column `p` = input column `p - 1`.
    pub(crate) rows: [*const f32; 4],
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
pub(crate) struct WinoOut {
    /// Component `c` of tile `t` at `m + c * comp_stride + t`.
    pub(crate) m: *const f32,
    pub(crate) comp_stride: usize,
    /// Vectors of tiles to transform (`tiles` rounded up to the lanes; `m` holds them).
    pub(crate) tiles: usize,
    pub(crate) bias: f32,
    pub(crate) act: Act,
    /// Output rows 0 and 1 of the tile row (null: not wanted), `ow` columns each.
    pub(crate) out: [*mut f32; 2],
    pub(crate) ow: usize,
}

/// # Safety
/// `S` available; every padded row holds `2 * tiles + 2 * LANES` floats; `v` as documented.
#[inline(always)]
pub(crate) unsafe fn input_body<S: Simd>(p: &WinoIn) {
    let l = S::LANES;
    let mut t = 0;
    while t < p.tiles {
        // e[r][c]: row r of the tile, column c (padded columns 2t + c).
        let mut e = [[S::zero(); 4]; 4];
        for (r, er) in e.iter_mut().enumerate() {
            // Padded columns 2t + 2i + c for lanes i: (c = 0, 1) from one pair of vectors,
            // (c = 2, 3) from the pair two columns on.
            let row = p.rows[r].add(2 * t);
            let (c0, c1) = S::unzip(S::load(row), S::load(row.add(l)));
            let (c2, c3) = S::unzip(S::load(row.add(2)), S::load(row.add(l + 2)));
            *er = [c0, c1, c2, c3];
        }
        // B^T over rows, then over columns.
        let rows = [
            col4::<S>(&e[0], &e[2], false),
            col4::<S>(&e[1], &e[2], true),
            sub4::<S>(&e[2], &e[1]),
            sub4::<S>(&e[1], &e[3]),
        ];
        let u = p.m0 + t;
        let dst = p.v.add((u / p.mb) * p.block_stride + u % p.mb);
        for (i, r) in rows.iter().enumerate() {
            let cols = [S::sub(r[0], r[2]), S::add(r[1], r[2]), S::sub(r[2], r[1]), S::sub(r[1], r[3])];
            for (j, &v) in cols.iter().enumerate() {
                S::store(dst.add((i * 4 + j) * p.comp_stride), v);
            }
        }
        t += l;
    }
}

/// `a - b` (`add == false`) or `a + b` lane-wise over four vectors.
#[inline(always)]
unsafe fn col4<S: Simd>(a: &[S::V; 4], b: &[S::V; 4], add: bool) -> [S::V; 4] {
    let f = |x, y| if add { S::add(x, y) } else { S::sub(x, y) };
    [f(a[0], b[0]), f(a[1], b[1]), f(a[2], b[2]), f(a[3], b[3])]
}

#[inline(always)]
unsafe fn sub4<S: Simd>(a: &[S::V; 4], b: &[S::V; 4]) -> [S::V; 4] {
    col4::<S>(a, b, false)
}

/// # Safety
/// `S` available; `m` holds 16 components of `tiles` floats; each non-null output row `ow`.
#[inline(always)]
pub(crate) unsafe fn output_body<S: Simd>(p: &WinoOut) {
    let l = S::LANES;
    let bias = S::splat(p.bias);
    let mut t = 0;
    while t < p.tiles {
        let x0 = 2 * t;
        if x0 >= p.ow {
            break;
        }
        let m = |c: usize| S::load(p.m.add(c * p.comp_stride + t));
        // A^T over rows: s0 = M0 + M1 + M2, s1 = M1 - M2 - M3 (per column j).
        let mut s = [[S::zero(); 4]; 2];
        for j in 0..4 {
            let (m0, m1, m2, m3) = (m(j), m(4 + j), m(8 + j), m(12 + j));
            s[0][j] = S::add(S::add(m0, m1), m2);
            s[1][j] = S::sub(S::sub(m1, m2), m3);
        }
        for (r, sr) in s.iter().enumerate() {
            let out = p.out[r];
            if out.is_null() {
                continue;
            }
            let y0 = S::act(S::add(S::add(S::add(sr[0], sr[1]), sr[2]), bias), p.act);
            let y1 = S::act(S::add(S::sub(S::sub(sr[1], sr[2]), sr[3]), bias), p.act);
            let (lo, hi) = S::zip(y0, y1);
            S::store_n(out.add(x0), lo, p.ow - x0);
            if x0 + l < p.ow {
                S::store_n(out.add(x0 + l), hi, p.ow - x0 - l);
            }
        }
        t += l;
    }
}

/// Input transform of channel `ci` (of `cin`) over one tile row into `v` (16 components of
/// `m_pad * cin` floats in packed blocks of `mb` rows), the row's tiles at `m0..m0 + tiles`;
/// `rows` the four zero-padded input rows. Backend `be` must be a SIMD one.
#[allow(clippy::too_many_arguments)]
pub(crate) fn input(
    be: Kernels,
    rows: [&[f32]; 4],
    tiles: usize,
    v: &mut [f32],
    m0: usize,
    m_pad: usize,
    ci: usize,
    cin: usize,
) -> Result<(), Error> {
    let (l, mb) = (lanes(be), pack_rows(be));
    let rows_fit = rows.iter().all(|r| r.len() >= 2 * tiles + 2 * l);
    let v_fits = 16usize.checked_mul(m_pad).and_then(|x| x.checked_mul(cin)).is_some_and(|x| x <= v.len());
    let aligned = l > 1 && tiles.is_multiple_of(l) && m0.is_multiple_of(l) && mb % l == 0 && m_pad.is_multiple_of(mb);
    if !rows_fit || !v_fits || !aligned || m0 + tiles > m_pad || ci >= cin {
        return Err(internal("winograd input transform bounds"));
    }
    let p = WinoIn {
        rows: rows.map(|r| r.as_ptr()),
        tiles,
        v: v[ci * mb..].as_mut_ptr(),
        m0,
        comp_stride: m_pad * cin,
        block_stride: cin * mb,
        mb,
    };
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F present (the `Kernels` token). Loads reach padded index `2 * tiles + 2 * LANES - 1`
        // (checked);
        // component c of tile t < tiles is stored at c * m_pad * cin + (u / mb) * cin * mb + ci *
        // mb + u % mb with u = m0 + t < m_pad, below 16 * m_pad * cin (checked), and a vector of
        // lanes never crosses a block (m0, t multiples of the lanes, which divide mb).
        Backend::Avx512 => unsafe { x86::wino_in_avx512(&p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::wino_in_avx2(&p) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::wino_in_neon(&p) },
        _ => return Err(internal("winograd without a SIMD backend")),
    }
    Ok(())
}

/// Output transform of one output channel over one tile row: component `c` of tile `t` at
/// `m[c * comp_stride + t]` (`tiles` a multiple of the lanes), `+ bias`, `act`, into output rows
/// 0 and 1 of the tile row (`None`: not wanted) of width `ow`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn output(
    be: Kernels,
    m: &[f32],
    comp_stride: usize,
    tiles: usize,
    bias: f32,
    act: Act,
    out: [Option<&mut [f32]>; 2],
    ow: usize,
) -> Result<(), Error> {
    let l = lanes(be);
    let m_fits = 15usize.checked_mul(comp_stride).and_then(|x| x.checked_add(tiles)).is_some_and(|x| x <= m.len());
    let out_fits = out.iter().all(|r| r.as_ref().is_none_or(|r| r.len() >= ow));
    if l <= 1 || !tiles.is_multiple_of(l) || !m_fits || !out_fits || 2 * tiles < ow {
        return Err(internal("winograd output transform bounds"));
    }
    let p = WinoOut {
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
        // SAFETY: AVX-512F present (the `Kernels` token). Loads reach m[15 * comp_stride + tiles - 1]
        // (checked); stores stay below `ow` in each given row (checked to hold `ow`).
        Backend::Avx512 => unsafe { x86::wino_out_avx512(&p) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, with AVX2 and FMA detected.
        Backend::Avx2Fma => unsafe { x86::wino_out_avx2(&p) },
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above, with NEON detected.
        Backend::Neon => unsafe { neon::wino_out_neon(&p) },
        _ => return Err(internal("winograd without a SIMD backend")),
    }
    Ok(())
}

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn wino_in_avx512(p: &super::WinoIn) {
        super::input_body::<Avx512>(p)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn wino_in_avx2(p: &super::WinoIn) {
        super::input_body::<Avx2>(p)
    }

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn wino_out_avx512(p: &super::WinoOut) {
        super::output_body::<Avx512>(p)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn wino_out_avx2(p: &super::WinoOut) {
        super::output_body::<Avx2>(p)
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn wino_in_neon(p: &super::WinoIn) {
        super::input_body::<Neon>(p)
    }

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn wino_out_neon(p: &super::WinoOut) {
        super::output_body::<Neon>(p)
    }
}
