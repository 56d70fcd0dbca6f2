//! Row-major products in the `nn.Linear` layout, outer-product form over packed rows of `x`:
//! vectors run along m (rows of x, packed into `[block][k][MB]` panels), broadcasts along n (rows
//! of w, read in place), so there is no horizontal reduction and each output is one FMA chain
//! over k in order, then `+ b`, then the activation.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

use super::dot::{linear_operands_fit, Gemm};
use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::Simd;

/// Rows of `x` per packed block for each backend (all divide [`PACK_M`]).
pub(crate) fn pack_rows(be: Kernels) -> usize {
    match be.backend() {
        Backend::Avx512 => 32,
        _ => 16,
    }
}

/// Alignment of the packed row count: `round_up(m, PACK_M) * k` floats cover every backend.
pub(crate) const PACK_M: usize = 32;

/// Columns of `w` per panel for each backend (all divide [`PANEL_N`]).
pub(crate) fn panel_cols(be: Kernels) -> usize {
    match be.backend() {
        Backend::Avx512 => 12,
        _ => 6,
    }
}

/// Alignment of the paneled column count: `round_up(n, PANEL_N) * k` floats cover every backend.
pub(crate) const PANEL_N: usize = 12;

/// `w` (`n x k`, rows contiguous) into column panels of [`panel_cols`]: panel `p`, step `kk`,
/// lane `j` holds `w[min(p*nr + j, n - 1)][kk]`, so the packed product reads `w` as one stream.
pub(crate) fn pack_w(be: Kernels, w: &[f32], n: usize, k: usize, out: &mut [f32]) -> Result<(), Error> {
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
    be: Kernels,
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
    be: Kernels,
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

fn run_packed(be: Kernels, g: &Gemm) -> Result<(), Error> {
    match be.backend() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX-512F/AVX2/FMA present (the `Kernels` token); the callers checked that x holds whole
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

// Entry points. Safety (all of them): the caller has checked that the CPU has the enabled
// features and that the arguments satisfy the bounds the generic body documents.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::kernels::simd::x86::{Avx2, Avx512};

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn linear_packed_avx512(g: &Gemm) {
        if g.w_panels {
            super::linear_packed_body::<Avx512, 2, 12, 32, true>(g)
        } else {
            super::linear_packed_body::<Avx512, 2, 12, 32, false>(g)
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn linear_packed_avx2(g: &Gemm) {
        if g.w_panels {
            super::linear_packed_body::<Avx2, 2, 6, 16, true>(g)
        } else {
            super::linear_packed_body::<Avx2, 2, 6, 16, false>(g)
        }
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use crate::kernels::simd::neon::Neon;

    #[target_feature(enable = "neon")]
    pub(super) unsafe fn linear_packed_neon(g: &Gemm) {
        if g.w_panels {
            super::linear_packed_body::<Neon, 4, 6, 16, true>(g)
        } else {
            super::linear_packed_body::<Neon, 4, 6, 16, false>(g)
        }
    }
}
