//! Coarse matching without materialising the `L0 x L1` score matrix.
//!
//! Reference semantics (`CoarseMatching` upstream): `S = (f0 . f1) / temperature` on features
//! already divided by `sqrt(C)` (plus `lambda^2 * q0 . q1` with the patch head);
//! "full" mode `conf = softmax(S, dim 0) * softmax(S, dim 1)`, "opt" mode `conf = S`;
//! `mask = conf > thr` (strict), minus border cells of either image, and mutual nearest:
//! `conf == max over the row` and `conf == max over the column`, both maxima over **all** cells;
//! for each row the first such column; matches in ascending row order.
//!
//! The matrix is produced in blocks of [`SIM_ROWS`] rows, recomputed in each pass (every entry is
//! the same deterministic dot product each time, so values agree bit for bit across passes and the
//! exact-equality tests keep their meaning):
//!
//! * full mode, pass A: row max and `1/sum exp` (rows are complete inside a block), column max;
//!   pass B: column `sum exp`; pass C: the confidences, their row maximum with its first index and
//!   a tie flag, and the column maxima;
//! * opt mode: one pass for the row and column maxima of `S`.
//!
//! A row whose maximum is not tied has only one candidate column; a tied row (rare: duplicated
//! features) is recomputed alone and scanned in order, so ties resolve as upstream does.

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::gemm::{linear, linear_with, scratch_len};
use crate::kernels::softmax::{add_exp_cols, dual_softmax_row, max_into, sum_exp};
use crate::kernels::Backend;
use crate::workspace::SIM_ROWS;
use crate::{CoarseMatch, Inspector, MatchMode};

/// What the similarity is computed from.
#[derive(Clone, Copy, Debug)]
pub struct SimInputs<'a> {
    /// Image-0 tokens `[L0, C]`, already divided by `sqrt(C)`.
    pub f0: &'a [f32],
    pub f1: &'a [f32],
    pub c: usize,
    pub l0: usize,
    pub l1: usize,
    /// Patch embeddings `q0 [L0, Q]`, `q1 [L1, Q]`, `Q`, and `lambda^2`.
    pub q: Option<(&'a [f32], &'a [f32], usize, f32)>,
    pub temperature: f32,
}

/// Coarse grids and matching settings.
#[derive(Clone, Copy, Debug)]
pub struct MatchSetup {
    pub grid0: (usize, usize),
    pub grid1: (usize, usize),
    pub mode: MatchMode,
    pub threshold: f32,
    pub border: usize,
}

/// Scratch (see `workspace::CoarseScratch`).
pub struct Scratch<'b> {
    /// `SIM_ROWS x L1`, twice that with a head (second half: the q similarities), optionally
    /// followed by packing scratch for the SIMD products
    /// ([`gemm::scratch_len`](crate::kernels::gemm::scratch_len)`(SIM_ROWS, max(C, Q))`, which
    /// [`workspace_len`](crate::workspace_len) includes); without it the SIMD backends use their
    /// unpacked product.
    pub tile: &'b mut [f32],
    /// `3 x L0`: row max of S, 1/sum, best confidence.
    pub rows: &'b mut [f32],
    /// `2 x L0`: first argmax of the confidence, tie flag.
    pub row_ids: &'b mut [u32],
    /// `3 x L1`: column max of S, sum, best confidence.
    pub cols: &'b mut [f32],
}

/// `y = a b^T` with the packed SIMD product when `pack` is large enough, else the unpacked one
/// (the choice depends only on the scratch size, so it is the same in every pass).
#[allow(clippy::too_many_arguments)]
fn product(
    be: Backend,
    a: &[f32],
    m: usize,
    k: usize,
    b: &[f32],
    n: usize,
    y: &mut [f32],
    pack: &mut [f32],
) -> Result<(), Error> {
    if pack.len() >= scratch_len(SIM_ROWS, k) {
        linear_with(be, a, m, k, b, n, None, Act::None, y, n, pack)
    } else {
        linear(be, a, m, k, b, n, None, Act::None, y, n)
    }
}

/// Rows `[i0, i1)` of S into `tile` (`(i1 - i0) x L1`).
fn sim_block(
    be: Backend,
    s: &SimInputs,
    pack: &mut [f32],
    i0: usize,
    i1: usize,
    tile: &mut [f32],
) -> Result<(), Error> {
    let nb = i1 - i0;
    let (main, extra) = tile.split_at_mut(nb * s.l1);
    let f0 = s.f0.get(i0 * s.c..i1 * s.c).ok_or(internal("sim rows"))?;
    product(be, f0, nb, s.c, s.f1, s.l1, main, pack)?;
    match s.q {
        Some((q0, q1, qd, lam2)) => {
            let qt = extra.get_mut(..nb * s.l1).ok_or(internal("sim q tile"))?;
            let q0 = q0.get(i0 * qd..i1 * qd).ok_or(internal("sim q rows"))?;
            product(be, q0, nb, qd, q1, s.l1, qt, pack)?;
            for (v, &qv) in main.iter_mut().zip(qt.iter()) {
                *v = (*v + lam2 * qv) / s.temperature;
            }
        }
        None => main.iter_mut().for_each(|v| *v /= s.temperature),
    }
    Ok(())
}

fn is_border(cell: usize, grid: (usize, usize), b: usize) -> bool {
    if b == 0 {
        return false;
    }
    let (h, w) = grid;
    let (y, x) = (cell / w.max(1), cell % w.max(1));
    y < b || y + b >= h || x < b || x + b >= w
}

/// Finds the coarse matches. Writes them (ascending `i`) to `out` and returns how many there are;
/// `out` must hold `L0` entries (at most one match per row).
pub fn find_matches(
    be: Backend,
    s: &SimInputs,
    setup: &MatchSetup,
    sc: Scratch,
    out: &mut [CoarseMatch],
    inspector: &mut dyn Inspector,
) -> Result<usize, Error> {
    let (l0, l1) = (s.l0, s.l1);
    if s.f0.len() < l0 * s.c || s.f1.len() < l1 * s.c || out.len() < l0 {
        return Err(internal("coarse matching sizes"));
    }
    let want_conf = inspector.wants_conf_matrix();
    let (rmax, rest) = sc.rows.split_at_mut(l0);
    let (rinv, rbest) = rest.split_at_mut(l0);
    let (rarg, rtie) = sc.row_ids.split_at_mut(l0);
    let (cmax, rest) = sc.cols.split_at_mut(l1);
    let (csum, cbest) = rest.split_at_mut(l1);
    let tile_len = SIM_ROWS.min(l0.max(1)) * (1 + s.q.is_some() as usize) * l1;
    let (tile, pack) = sc.tile.split_at_mut(tile_len.min(sc.tile.len()));

    // Row maximum, first argmax and tie flag of one row of confidences.
    fn row_best(row: &[f32]) -> (f32, u32, u32) {
        let mut best = f32::NEG_INFINITY;
        let mut arg = 0u32;
        for (j, &v) in row.iter().enumerate() {
            if v > best {
                best = v;
                arg = j as u32;
            }
        }
        let ties = row.iter().filter(|&&v| v == best).count();
        (best, arg, (ties > 1) as u32)
    }

    match setup.mode {
        MatchMode::Opt => {
            cbest.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
            let mut i0 = 0;
            while i0 < l0 {
                let i1 = (i0 + SIM_ROWS).min(l0);
                sim_block(be, s, pack, i0, i1, tile)?;
                for (r, row) in tile.chunks_exact(l1).take(i1 - i0).enumerate() {
                    let (b, a, t) = row_best(row);
                    let i = i0 + r;
                    if let (Some(x), Some(y), Some(z)) = (rbest.get_mut(i), rarg.get_mut(i), rtie.get_mut(i)) {
                        *x = b;
                        *y = a;
                        *z = t;
                    }
                    max_into(be, cbest, row)?;
                }
                if want_conf {
                    inspector.conf_rows(i0, tile.get(..(i1 - i0) * l1).unwrap_or(&[]), l1);
                }
                i0 = i1;
            }
        }
        MatchMode::Full => {
            // Pass A.
            cmax.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
            let mut i0 = 0;
            while i0 < l0 {
                let i1 = (i0 + SIM_ROWS).min(l0);
                sim_block(be, s, pack, i0, i1, tile)?;
                for (r, row) in tile.chunks_exact(l1).take(i1 - i0).enumerate() {
                    let m = crate::kernels::softmax::max(row);
                    let sum = sum_exp(be, row, m);
                    if let (Some(a), Some(b)) = (rmax.get_mut(i0 + r), rinv.get_mut(i0 + r)) {
                        *a = m;
                        *b = 1.0 / sum;
                    }
                    max_into(be, cmax, row)?;
                }
                i0 = i1;
            }
            // Pass B.
            csum.iter_mut().for_each(|v| *v = 0.0);
            let mut i0 = 0;
            while i0 < l0 {
                let i1 = (i0 + SIM_ROWS).min(l0);
                sim_block(be, s, pack, i0, i1, tile)?;
                for row in tile.chunks_exact(l1).take(i1 - i0) {
                    add_exp_cols(be, csum, row, cmax)?;
                }
                i0 = i1;
            }
            // Pass C.
            cbest.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
            let mut i0 = 0;
            while i0 < l0 {
                let i1 = (i0 + SIM_ROWS).min(l0);
                sim_block(be, s, pack, i0, i1, tile)?;
                for (r, row) in tile.chunks_exact_mut(l1).take(i1 - i0).enumerate() {
                    let i = i0 + r;
                    let (m, inv) = (rmax.get(i).copied().unwrap_or(0.0), rinv.get(i).copied().unwrap_or(0.0));
                    dual_softmax_row(be, row, m, inv, cmax, csum)?;
                    let (b, a, t) = row_best(row);
                    if let (Some(x), Some(y), Some(z)) = (rbest.get_mut(i), rarg.get_mut(i), rtie.get_mut(i)) {
                        *x = b;
                        *y = a;
                        *z = t;
                    }
                    max_into(be, cbest, row)?;
                }
                if want_conf {
                    inspector.conf_rows(i0, tile.get(..(i1 - i0) * l1).unwrap_or(&[]), l1);
                }
                i0 = i1;
            }
        }
    }

    // Decide, in ascending row order.
    let mut n = 0usize;
    for i in 0..l0 {
        if is_border(i, setup.grid0, setup.border) {
            continue;
        }
        let best = rbest.get(i).copied().unwrap_or(f32::NEG_INFINITY);
        // Strictly above (a NaN confidence is never above).
        let above = best > setup.threshold;
        if !above {
            continue;
        }
        let found = if rtie.get(i).copied().unwrap_or(0) == 0 {
            let j = rarg.get(i).copied().unwrap_or(0) as usize;
            let ok = !is_border(j, setup.grid1, setup.border) && cbest.get(j).is_some_and(|&c| c == best);
            ok.then_some(j)
        } else {
            // Recompute this row alone and take the first column meeting every condition.
            sim_block(be, s, pack, i, i + 1, tile)?;
            let row = tile.get_mut(..l1).ok_or(internal("tie row"))?;
            if setup.mode == MatchMode::Full {
                let (m, inv) = (rmax.get(i).copied().unwrap_or(0.0), rinv.get(i).copied().unwrap_or(0.0));
                dual_softmax_row(be, row, m, inv, cmax, csum)?;
            }
            row.iter()
                .zip(cbest.iter())
                .enumerate()
                .position(|(j, (&v, &c))| v == best && v == c && !is_border(j, setup.grid1, setup.border))
        };
        if let Some(j) = found {
            let slot = out.get_mut(n).ok_or(internal("coarse match capacity"))?;
            *slot = CoarseMatch { i: i as u32, j: j as u32, conf: best };
            n += 1;
        }
    }
    Ok(n)
}
