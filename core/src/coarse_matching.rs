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
use crate::kernels::gemm::linear;
use crate::kernels::softmax::exp;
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
    /// `SIM_ROWS x L1`, twice that with a head (second half: the q similarities).
    pub tile: &'b mut [f32],
    /// `3 x L0`: row max of S, 1/sum, best confidence.
    pub rows: &'b mut [f32],
    /// `2 x L0`: first argmax of the confidence, tie flag.
    pub row_ids: &'b mut [u32],
    /// `3 x L1`: column max of S, sum, best confidence.
    pub cols: &'b mut [f32],
}

/// Rows `[i0, i1)` of S into `tile` (`(i1 - i0) x L1`).
fn sim_block(be: Backend, s: &SimInputs, i0: usize, i1: usize, tile: &mut [f32]) -> Result<(), Error> {
    let nb = i1 - i0;
    let (main, extra) = tile.split_at_mut(nb * s.l1);
    let f0 = s.f0.get(i0 * s.c..i1 * s.c).ok_or(internal("sim rows"))?;
    linear(be, f0, nb, s.c, s.f1, s.l1, None, Act::None, main, s.l1)?;
    match s.q {
        Some((q0, q1, qd, lam2)) => {
            let qt = extra.get_mut(..nb * s.l1).ok_or(internal("sim q tile"))?;
            let q0 = q0.get(i0 * qd..i1 * qd).ok_or(internal("sim q rows"))?;
            linear(be, q0, nb, qd, q1, s.l1, None, Act::None, qt, s.l1)?;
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

/// Full-mode confidence of one entry.
#[inline(always)]
fn conf_full(be: Backend, v: f32, rmax: f32, rinv: f32, cmax: f32, csum: f32) -> f32 {
    (exp(be, v - cmax) / csum) * (exp(be, v - rmax) * rinv)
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
    let tile = &mut *sc.tile;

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
                sim_block(be, s, i0, i1, tile)?;
                for (r, row) in tile.chunks_exact(l1).take(i1 - i0).enumerate() {
                    let (b, a, t) = row_best(row);
                    let i = i0 + r;
                    if let (Some(x), Some(y), Some(z)) = (rbest.get_mut(i), rarg.get_mut(i), rtie.get_mut(i)) {
                        *x = b;
                        *y = a;
                        *z = t;
                    }
                    for (c, &v) in cbest.iter_mut().zip(row) {
                        if v > *c {
                            *c = v;
                        }
                    }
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
                sim_block(be, s, i0, i1, tile)?;
                for (r, row) in tile.chunks_exact(l1).take(i1 - i0).enumerate() {
                    let m = crate::kernels::softmax::max(row);
                    let mut sum = 0.0f32;
                    for &v in row {
                        sum += exp(be, v - m);
                    }
                    if let (Some(a), Some(b)) = (rmax.get_mut(i0 + r), rinv.get_mut(i0 + r)) {
                        *a = m;
                        *b = 1.0 / sum;
                    }
                    for (c, &v) in cmax.iter_mut().zip(row) {
                        if v > *c {
                            *c = v;
                        }
                    }
                }
                i0 = i1;
            }
            // Pass B.
            csum.iter_mut().for_each(|v| *v = 0.0);
            let mut i0 = 0;
            while i0 < l0 {
                let i1 = (i0 + SIM_ROWS).min(l0);
                sim_block(be, s, i0, i1, tile)?;
                for row in tile.chunks_exact(l1).take(i1 - i0) {
                    for ((c, &m), &v) in csum.iter_mut().zip(cmax.iter()).zip(row) {
                        *c += exp(be, v - m);
                    }
                }
                i0 = i1;
            }
            // Pass C.
            cbest.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
            let mut i0 = 0;
            while i0 < l0 {
                let i1 = (i0 + SIM_ROWS).min(l0);
                sim_block(be, s, i0, i1, tile)?;
                for (r, row) in tile.chunks_exact_mut(l1).take(i1 - i0).enumerate() {
                    let i = i0 + r;
                    let (m, inv) = (rmax.get(i).copied().unwrap_or(0.0), rinv.get(i).copied().unwrap_or(0.0));
                    for ((v, &cm), &cs) in row.iter_mut().zip(cmax.iter()).zip(csum.iter()) {
                        *v = conf_full(be, *v, m, inv, cm, cs);
                    }
                    let (b, a, t) = row_best(row);
                    if let (Some(x), Some(y), Some(z)) = (rbest.get_mut(i), rarg.get_mut(i), rtie.get_mut(i)) {
                        *x = b;
                        *y = a;
                        *z = t;
                    }
                    for (c, &v) in cbest.iter_mut().zip(row.iter()) {
                        if v > *c {
                            *c = v;
                        }
                    }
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
            sim_block(be, s, i, i + 1, tile)?;
            let row = tile.get_mut(..l1).ok_or(internal("tie row"))?;
            if setup.mode == MatchMode::Full {
                let (m, inv) = (rmax.get(i).copied().unwrap_or(0.0), rinv.get(i).copied().unwrap_or(0.0));
                for ((v, &cm), &cs) in row.iter_mut().zip(cmax.iter()).zip(csum.iter()) {
                    *v = conf_full(be, *v, m, inv, cm, cs);
                }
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
