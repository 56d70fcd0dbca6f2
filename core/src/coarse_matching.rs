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
//!   a tie flag, and the column maxima. Pass C skips the exponentials where a confidence cannot
//!   exceed a non-negative threshold (both softmax factors are at most 1, so each must exceed it:
//!   [`floor`]) and writes 0 there; a skipped value lies at or below the threshold, so it can
//!   neither be a match nor hide one, and every value above the threshold is exact;
//! * opt mode: one pass for the row and column maxima of `S`.
//!
//! A row whose maximum is not tied has only one candidate column; a tied row (rare: duplicated
//! features) is recomputed alone and scanned in order, so ties resolve as upstream does.

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::gemm::{linear, linear_with, scratch_len};
use crate::kernels::softmax::{add_exp_cols, dual_softmax_row, dual_softmax_row_above, max_into, row_max, sum_exp};
use crate::kernels::Backend;
use crate::parallel::{run_chunks, run_chunks2, task_count, Parallel, MAX_TASKS};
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
    /// Task scratch: up to [`MAX_TASKS`] chunks of [`task_len`]`(L0, L1, heads, pack)` (the
    /// number of chunks that fit is the most tasks used).
    pub tasks: &'b mut [f32],
    /// Packing scratch per task for the SIMD products, at least
    /// [`gemm::scratch_len`](crate::kernels::gemm::scratch_len)`(SIM_ROWS, max(C, Q))` (which
    /// [`workspace_len`](crate::workspace_len) includes), or 0: the SIMD backends then use their
    /// unpacked product.
    pub pack: usize,
    /// `[L0][3]`: row max of S, 1/sum, best confidence.
    pub rows: &'b mut [f32],
    /// `[L0][2]`: first argmax of the confidence, tie flag.
    pub row_ids: &'b mut [u32],
    /// `4 x L1`: column max of S, sum, best confidence, floor.
    pub cols: &'b mut [f32],
}

/// f32 scratch of one task: a block of similarity rows (`heads` = 2 with the patch head), the
/// packing scratch and one partial column statistic.
pub fn task_len(l0: usize, l1: usize, heads: usize, pack: usize) -> usize {
    SIM_ROWS.min(l0.max(1)) * heads * l1 + pack + l1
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
    sim_block_cols(be, s, pack, i0, i1, 0, s.l1, tile)
}

/// Columns `[j0, j1)` of rows `[i0, i1)` of S into `tile` (`(i1 - i0) x (j1 - j0)`): the same
/// values as [`sim_block`] (every entry is one product in a fixed order).
#[allow(clippy::too_many_arguments)]
fn sim_block_cols(
    be: Backend,
    s: &SimInputs,
    pack: &mut [f32],
    i0: usize,
    i1: usize,
    j0: usize,
    j1: usize,
    tile: &mut [f32],
) -> Result<(), Error> {
    let (nb, nc) = (i1 - i0, j1 - j0);
    let (main, extra) = tile.split_at_mut((nb * nc).min(tile.len()));
    let f0 = s.f0.get(i0 * s.c..i1 * s.c).ok_or(internal("sim rows"))?;
    let f1 = s.f1.get(j0 * s.c..j1 * s.c).ok_or(internal("sim columns"))?;
    product(be, f0, nb, s.c, f1, nc, main, pack)?;
    match s.q {
        Some((q0, q1, qd, lam2)) => {
            let qt = extra.get_mut(..nb * nc).ok_or(internal("sim q tile"))?;
            let q0 = q0.get(i0 * qd..i1 * qd).ok_or(internal("sim q rows"))?;
            let q1 = q1.get(j0 * qd..j1 * qd).ok_or(internal("sim q columns"))?;
            product(be, q0, nb, qd, q1, nc, qt, pack)?;
            for (v, &qv) in main.iter_mut().zip(qt.iter()) {
                *v = (*v + lam2 * qv) / s.temperature;
            }
        }
        None => main.iter_mut().for_each(|v| *v /= s.temperature),
    }
    Ok(())
}

/// The logit below which the softmax factor `exp(S - max) / sum` is certainly at most
/// `threshold`, so the dual-softmax confidence is too: `max + ln(threshold * sum)` minus a margin
/// far above the rounding of the f32 arithmetic (including [`exp_poly`]'s 2 ulp). `-inf` (skip
/// nothing) unless the threshold is positive and finite; NaN statistics give NaN, which skips
/// everything (their confidences are NaN or 0, never above the threshold).
///
/// [`exp_poly`]: crate::kernels::softmax::exp_poly
pub fn floor(max: f32, sum: f32, threshold: f32) -> f32 {
    if !(threshold > 0.0 && threshold.is_finite()) {
        return f32::NEG_INFINITY;
    }
    let (m, s) = (max as f64, sum as f64);
    let margin = 1e-2 + 1e-5 * m.abs();
    (m + libm::log(threshold as f64 * s) - margin) as f32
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
///
/// Row passes split blocks of rows into tasks (each task keeps partial column maxima, merged in
/// task order: a maximum does not depend on the order); the column-sum pass splits columns, each
/// task summing its columns over all rows in order. So the result is the same for any task count.
#[allow(clippy::too_many_arguments)]
pub fn find_matches(
    be: Backend,
    par: &dyn Parallel,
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
    let rows = sc.rows.get_mut(..3 * l0).ok_or(internal("coarse row statistics"))?;
    let ids = sc.row_ids.get_mut(..2 * l0).ok_or(internal("coarse row ids"))?;
    let (cmax, rest) = sc.cols.get_mut(..4 * l1).ok_or(internal("coarse column statistics"))?.split_at_mut(l1);
    let (csum, rest) = rest.split_at_mut(l1);
    let (cbest, cfloor) = rest.split_at_mut(l1);
    let threshold = setup.threshold;
    let heads = 1 + s.q.is_some() as usize;
    let tile_len = SIM_ROWS.min(l0.max(1)) * heads * l1;
    let slot = task_len(l0, l1, heads, sc.pack);
    let fit = (sc.tasks.len() / slot).min(MAX_TASKS);
    if fit == 0 {
        return Err(internal("coarse task scratch"));
    }
    let nrow = task_count(par, l0.div_ceil(SIM_ROWS)).min(fit);
    let mode = setup.mode;

    // Row pass: `mode` Opt (S) or Full pass A / C (dual softmax), per-row statistics and partial
    // column maxima (of S in pass A, of the confidence otherwise), merged into `into`.
    #[derive(Clone, Copy, PartialEq)]
    enum RowPass {
        Opt,
        Stats,
        Conf,
    }
    let row_pass = |pass: RowPass,
                    rows: &mut [f32],
                    ids: &mut [u32],
                    cols: (&[f32], &[f32], &[f32]),
                    into: &mut [f32],
                    tasks: &mut [f32]|
     -> Result<(), Error> {
        let (cm, cs, cf) = cols;
        run_chunks2(par, nrow, rows, 3, ids, 2, l0, tasks, slot, &|first, rws, ids, slot| {
            let (tile, rest) = slot.split_at_mut(tile_len);
            let (pack, partial) = rest.split_at_mut(sc.pack);
            partial.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
            let end = first + ids.len() / 2;
            let mut i0 = first;
            while i0 < end {
                let i1 = (i0 + SIM_ROWS).min(end);
                sim_block(be, s, pack, i0, i1, tile)?;
                for (i, row) in (i0..i1).zip(tile.chunks_exact_mut(l1)) {
                    let k = i - first;
                    let st = rws.get_mut(3 * k..3 * k + 3).ok_or(internal("coarse row slot"))?;
                    let id = ids.get_mut(2 * k..2 * k + 2).ok_or(internal("coarse id slot"))?;
                    if pass == RowPass::Stats {
                        let m = row_max(be, row, true);
                        st[0] = m;
                        st[1] = 1.0 / sum_exp(be, row, m);
                    } else {
                        if pass == RowPass::Conf {
                            let floor_row = floor(st[0], 1.0 / st[1], threshold);
                            dual_softmax_row_above(be, row, st[0], st[1], cm, cs, cf, floor_row)?;
                        }
                        let (best, arg, tie) = row_best(be, row, threshold);
                        st[2] = best;
                        id[0] = arg;
                        id[1] = tie;
                    }
                    max_into(be, partial, row)?;
                }
                i0 = i1;
            }
            Ok(())
        })?;
        into.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
        for t in 0..nrow {
            let partial = tasks.get(t * slot + tile_len + sc.pack..(t + 1) * slot).ok_or(internal("partial"))?;
            max_into(be, into, partial)?;
        }
        Ok(())
    };

    match mode {
        MatchMode::Opt => row_pass(RowPass::Opt, rows, ids, (&[], &[], &[]), cbest, sc.tasks)?,
        MatchMode::Full => {
            // Pass A: row max and 1/sum, column max.
            row_pass(RowPass::Stats, rows, ids, (&[], &[], &[]), cmax, sc.tasks)?;
            // Pass B: column sums, columns split into tasks, rows in order.
            let ncol = task_count(par, l1.div_ceil(SIM_ROWS)).min(fit);
            let cm: &[f32] = cmax;
            csum.iter_mut().for_each(|v| *v = 0.0);
            run_chunks(par, ncol, csum, l1, 1, sc.tasks, slot, &|j0, sums, slot| {
                let (tile, rest) = slot.split_at_mut(tile_len);
                let pack = rest.get_mut(..sc.pack).ok_or(internal("pack"))?;
                let j1 = j0 + sums.len();
                let shift = cm.get(j0..j1).ok_or(internal("column max"))?;
                let mut i0 = 0;
                while i0 < l0 {
                    let i1 = (i0 + SIM_ROWS).min(l0);
                    sim_block_cols(be, s, pack, i0, i1, j0, j1, tile)?;
                    for row in tile.chunks_exact(j1 - j0).take(i1 - i0) {
                        add_exp_cols(be, sums, row, shift)?;
                    }
                    i0 = i1;
                }
                Ok(())
            })?;
            // Pass C: confidences, their row best and column maxima.
            for ((f, &m), &s) in cfloor.iter_mut().zip(cmax.iter()).zip(csum.iter()) {
                *f = floor(m, s, threshold);
            }
            row_pass(RowPass::Conf, rows, ids, (cmax, csum, cfloor), cbest, sc.tasks)?;
        }
    }

    // The first task slot serves the sequential steps below.
    let (tile, rest) = sc.tasks.split_at_mut(tile_len);
    let pack = rest.get_mut(..sc.pack).ok_or(internal("pack"))?;

    // The debug path: the confidence rows, in order, to the inspector.
    if inspector.wants_conf_matrix() {
        let mut i0 = 0;
        while i0 < l0 {
            let i1 = (i0 + SIM_ROWS).min(l0);
            sim_block(be, s, pack, i0, i1, tile)?;
            if mode == MatchMode::Full {
                for (r, row) in tile.chunks_exact_mut(l1).take(i1 - i0).enumerate() {
                    let st = rows.get(3 * (i0 + r)..3 * (i0 + r) + 2).ok_or(internal("row stats"))?;
                    dual_softmax_row(be, row, st[0], st[1], cmax, csum)?;
                }
            }
            inspector.conf_rows(i0, tile.get(..(i1 - i0) * l1).unwrap_or(&[]), l1);
            i0 = i1;
        }
    }

    // Decide, in ascending row order.
    let mut n = 0usize;
    for i in 0..l0 {
        if is_border(i, setup.grid0, setup.border) {
            continue;
        }
        let st = rows.get(3 * i..3 * i + 3).ok_or(internal("row stats"))?;
        let id = ids.get(2 * i..2 * i + 2).ok_or(internal("row ids"))?;
        let best = st[2];
        // Strictly above (a NaN confidence is never above).
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(best > setup.threshold) {
            continue;
        }
        let found = if id[1] == 0 {
            let j = id[0] as usize;
            let ok = !is_border(j, setup.grid1, setup.border) && cbest.get(j).is_some_and(|&c| c == best);
            ok.then_some(j)
        } else {
            // Recompute this row alone and take the first column meeting every condition.
            sim_block(be, s, pack, i, i + 1, tile)?;
            let row = tile.get_mut(..l1).ok_or(internal("tie row"))?;
            if mode == MatchMode::Full {
                dual_softmax_row(be, row, st[0], st[1], cmax, csum)?;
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

/// Row maximum (NaN never replacing), and where it is above `threshold` (only such rows can
/// match) its first index and whether it occurs again; `(best, 0, 0)` otherwise.
fn row_best(be: Backend, row: &[f32], threshold: f32) -> (f32, u32, u32) {
    let best = row_max(be, row, false);
    // Strictly above (a NaN threshold admits nothing).
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !(best > threshold) {
        return (best, 0, 0);
    }
    let arg = row.iter().position(|&v| v == best).unwrap_or(0);
    let tie = row.get(arg + 1..).is_some_and(|rest| rest.contains(&best));
    (best, arg as u32, tie as u32)
}
