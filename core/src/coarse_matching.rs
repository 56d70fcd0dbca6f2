//! Coarse matching without materialising the `L0 x L1` score matrix.
//!
//! Reference semantics (`CoarseMatching` upstream): `S = (f0 . f1) / temperature` on features
//! already divided by `sqrt(C)` (plus `lambda^2 * q0 . q1` with the patch head);
//! "full" mode `conf = softmax(S, dim 0) * softmax(S, dim 1)`, "opt" mode `conf = S`;
//! `mask = conf > thr` (strict), minus border cells of either image, and mutual nearest:
//! `conf == max over the row` and `conf == max over the column`, both maxima over **all** cells;
//! for each row the first such column; matches in ascending row order.
//!
//! The matrix is produced in blocks of [`SIM_ROWS`] rows (every entry is the same deterministic
//! dot product whenever it is recomputed, so values agree bit for bit across passes and the
//! exact-equality tests keep their meaning).
//!
//! Full mode takes **one pass** over the matrix in the usual case:
//!
//! * rows are complete inside a block: each row's max and `1/sum exp`, and its *candidates*, the
//!   columns whose logit reaches the row's [`floor`]: only they can have a confidence above a
//!   non-negative threshold (both softmax factors are at most 1, so each must exceed it). The
//!   row factors sum to 1, so a row has at most about `1 / threshold` candidates; up to
//!   [`CANDIDATES`] are kept (any threshold above about 0.126 always fits, upstream's is 0.2);
//! * column max and `sum exp` as online softmax statistics of fixed row groups (a group's sum is
//!   rescaled whenever its running max grows), merged in group order. The groups depend only on
//!   `L0`, never on the task count, so the sums are the same for any number of threads;
//! * then the candidates' confidences (the backend's [`dual_softmax_row`] on the gathered
//!   candidates, which gives each element exactly its full-row value), their row best and the
//!   column maxima. A value above the threshold is always a candidate, so these maxima decide
//!   every possible match exactly as maxima over the whole matrix would.
//!
//! When a row has more candidates than fit (a threshold near 0), a second pass computes every
//! confidence (skipping the exponentials below the floors, which then hold 0), their row maxima
//! with the first index and a tie flag, and the column maxima; a tied row is recomputed alone at
//! the end and scanned in order, so ties resolve as upstream does. Opt mode is one pass for the row
//! and column maxima of `S`, decided the same way.

use crate::arena::{mul, region_bytes, sum, Arena};
use crate::error::{internal, Error};
use crate::geometry::SIM_ROWS;
use crate::interface::{CoarseMatch, Inspector, MatchMode};
use crate::kernels::activation::Act;
use crate::kernels::gemm::{linear, linear_with, scratch_len};
use crate::kernels::softmax::{
    add_exp_cols, dual_softmax_row, dual_softmax_row_above, exp, exp_inplace, max_into, row_max, sum_exp,
};
use crate::kernels::Kernels;
use crate::parallel::{run_chunks2, run_chunks3, task_count, Parallel, MAX_TASKS};

/// Candidate columns kept per row in the one-pass full mode (see the module docs).
pub const CANDIDATES: usize = 8;

/// Most row groups of the column statistics (they cap the tasks of the full-mode pass).
pub const COLUMN_GROUPS: usize = 32;

/// f32 entries per row in [`Scratch::rows`]: max logit, `1/sum`, best confidence, then the
/// candidates' values (logits, then confidences).
pub const ROW_F32: usize = 3 + CANDIDATES;

/// u32 entries per row in [`Scratch::row_ids`]: the candidate count (or `RECOMPUTE`), then the
/// candidates' columns in ascending order.
pub const ROW_U32: usize = 1 + CANDIDATES;

/// Candidate count of a row that must be recomputed and scanned (a tied best, or too many
/// candidates before the second pass).
const RECOMPUTE: u32 = u32::MAX;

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

/// Scratch ([`plan`] sizes it); the `*_len` functions give each length.
pub struct Scratch<'b> {
    /// Task scratch: up to [`MAX_TASKS`] chunks of [`task_len`]`(L0, L1, heads, pack)` (the
    /// number of chunks that fit is the most tasks used).
    pub tasks: &'b mut [f32],
    /// Packing scratch per task for the SIMD products, at least
    /// [`gemm::scratch_len`](crate::kernels::gemm::scratch_len)`(SIM_ROWS, max(C, Q))` (which
    /// [`workspace_len`](crate::workspace_len) includes), or 0: the SIMD backends then use their
    /// unpacked product.
    pub pack: usize,
    /// `[L0][ROW_F32]` ([`rows_len`]).
    pub rows: &'b mut [f32],
    /// `[L0][ROW_U32]` ([`row_ids_len`]).
    pub row_ids: &'b mut [u32],
    /// `4 x L1` ([`cols_len`]): column max of S, sum, best confidence, floor.
    pub cols: &'b mut [f32],
    /// `[groups][2][L1]` ([`groups_len`]): the row groups' column max and sum.
    pub groups: &'b mut [f32],
}

/// Element counts of [`Scratch`] for one pair of sizes ([`plan`]; the stage's one layout).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct ScratchSizes {
    /// Every task's scratch ([`task_len`] per task).
    pub tasks: usize,
    /// [`Scratch::pack`].
    pub pack: usize,
    pub rows: usize,
    /// u32 elements.
    pub row_ids: usize,
    pub cols: usize,
    pub groups: usize,
}

/// The scratch for `l0 x l1` cells, `c` channels, the head's `embed` channels (if any) and
/// `tasks` tasks, with the packed SIMD products.
pub fn plan(l0: usize, l1: usize, c: usize, embed: Option<usize>, tasks: usize) -> Result<ScratchSizes, Error> {
    let heads = 1 + embed.is_some() as usize;
    let pack = scratch_len(SIM_ROWS, c.max(embed.unwrap_or(0)));
    Ok(ScratchSizes {
        tasks: mul(task_len(l0, l1, heads, pack), tasks)?,
        pack,
        rows: mul(ROW_F32, l0)?,
        row_ids: mul(ROW_U32, l0)?,
        cols: mul(4, l1)?,
        groups: groups_len(l0, l1),
    })
}

impl ScratchSizes {
    /// Bytes of the regions, each rounded up to the workspace alignment.
    pub fn bytes(&self) -> Result<usize, Error> {
        sum(&[
            region_bytes::<f32>(self.tasks)?,
            region_bytes::<f32>(self.rows)?,
            region_bytes::<u32>(self.row_ids)?,
            region_bytes::<f32>(self.cols)?,
            region_bytes::<f32>(self.groups)?,
        ])
    }

    /// Cuts the regions off the front of `a`.
    pub(crate) fn carve<'a>(&self, a: &mut Arena<'a>) -> Result<Scratch<'a>, Error> {
        Ok(Scratch {
            tasks: a.take(self.tasks)?,
            pack: self.pack,
            rows: a.take(self.rows)?,
            row_ids: a.take(self.row_ids)?,
            cols: a.take(self.cols)?,
            groups: a.take(self.groups)?,
        })
    }
}

/// f32 scratch of one task: a block of similarity rows (`heads` = 2 with the patch head), the
/// packing scratch and one partial column statistic.
pub fn task_len(l0: usize, l1: usize, heads: usize, pack: usize) -> usize {
    SIM_ROWS.min(l0.max(1)) * heads * l1 + pack + l1
}

/// Length of [`Scratch::rows`].
pub fn rows_len(l0: usize) -> usize {
    ROW_F32 * l0
}

/// Length of [`Scratch::row_ids`].
pub fn row_ids_len(l0: usize) -> usize {
    ROW_U32 * l0
}

/// Length of [`Scratch::cols`].
pub fn cols_len(l1: usize) -> usize {
    4 * l1
}

/// Length of [`Scratch::groups`].
pub fn groups_len(l0: usize, l1: usize) -> usize {
    l0.div_ceil(group_rows(l0)) * 2 * l1
}

/// Rows per group of the column statistics: whole blocks, at most [`COLUMN_GROUPS`] groups.
fn group_rows(l0: usize) -> usize {
    l0.div_ceil(SIM_ROWS).div_ceil(COLUMN_GROUPS).max(1) * SIM_ROWS
}

/// `y = a b^T` with the packed SIMD product when `pack` is large enough, else the unpacked one
/// (the choice depends only on the scratch size, so it is the same in every pass).
#[allow(clippy::too_many_arguments)]
fn product(
    be: Kernels,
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
    be: Kernels,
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
    be: Kernels,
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
/// The full-mode pass splits the fixed row groups into tasks; the other row passes split rows
/// into tasks, each keeping partial column maxima merged in task order (a maximum does not depend
/// on the order). So the result is the same for any task count.
#[allow(clippy::too_many_arguments)]
pub fn find_matches(
    be: Kernels,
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
    let rows = sc.rows.get_mut(..rows_len(l0)).ok_or(internal("coarse row statistics"))?;
    let ids = sc.row_ids.get_mut(..row_ids_len(l0)).ok_or(internal("coarse row ids"))?;
    let groups = sc.groups.get_mut(..groups_len(l0, l1)).ok_or(internal("coarse column groups"))?;
    let (cmax, rest) = sc.cols.get_mut(..cols_len(l1)).ok_or(internal("coarse column statistics"))?.split_at_mut(l1);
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

    // A row pass over all confidences (opt mode: S; full mode: the dual softmax, skipping the
    // exponentials below the floors): each row's best with its first index (tied: RECOMPUTE), and
    // the column maxima into `cbest`.
    let all_confidences = |rows: &mut [f32],
                           ids: &mut [u32],
                           (cm, cs, cf): (&[f32], &[f32], &[f32]),
                           cbest: &mut [f32],
                           tasks: &mut [f32]| {
        run_chunks2(par, nrow, rows, ROW_F32, ids, ROW_U32, l0, tasks, slot, &|first, rws, ids, slot| {
            let (tile, rest) = slot.split_at_mut(tile_len);
            let (pack, partial) = rest.split_at_mut(sc.pack);
            partial.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
            let end = first + ids.len() / ROW_U32;
            let mut i0 = first;
            while i0 < end {
                let i1 = (i0 + SIM_ROWS).min(end);
                sim_block(be, s, pack, i0, i1, tile)?;
                for (i, row) in (i0..i1).zip(tile.chunks_exact_mut(l1)) {
                    let k = i - first;
                    let st = rws.get_mut(ROW_F32 * k..ROW_F32 * (k + 1)).ok_or(internal("coarse row slot"))?;
                    let id = ids.get_mut(ROW_U32 * k..ROW_U32 * (k + 1)).ok_or(internal("coarse id slot"))?;
                    if setup.mode == MatchMode::Full {
                        let floor_row = floor(st[0], 1.0 / st[1], threshold);
                        dual_softmax_row_above(be, row, st[0], st[1], cm, cs, cf, floor_row)?;
                    }
                    let (best, arg, tie) = row_best(be, row, threshold);
                    (st[2], st[3]) = (best, best);
                    id[0] = if tie { RECOMPUTE } else { 1 };
                    id[1] = arg;
                    max_into(be, partial, row)?;
                }
                i0 = i1;
            }
            Ok(())
        })?;
        cbest.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
        for t in 0..nrow {
            let partial = tasks.get(t * slot + tile_len + sc.pack..(t + 1) * slot).ok_or(internal("partial"))?;
            max_into(be, cbest, partial)?;
        }
        Ok::<(), Error>(())
    };

    match setup.mode {
        MatchMode::Opt => all_confidences(rows, ids, (&[], &[], &[]), cbest, sc.tasks)?,
        MatchMode::Full => {
            // The one pass: row statistics and candidates, the groups' column statistics.
            let grows = group_rows(l0);
            let ngroups = l0.div_ceil(grows);
            let ntask = task_count(par, ngroups).min(fit);
            let parts = ((&mut *rows, ROW_F32 * grows), (&mut *ids, ROW_U32 * grows), (&mut *groups, 2 * l1));
            run_chunks3(par, ntask, ngroups, parts.0, parts.1, parts.2, sc.tasks, slot, &|g0, rws, ids, gs, slot| {
                let (tile, rest) = slot.split_at_mut(tile_len);
                let (pack, grown) = rest.split_at_mut(sc.pack);
                let first = g0 * grows;
                for (g, part) in gs.chunks_exact_mut(2 * l1).enumerate() {
                    let (gmax, gsum) = part.split_at_mut(l1);
                    gmax.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
                    gsum.iter_mut().for_each(|v| *v = 0.0);
                    let end = (first + (g + 1) * grows).min(l0);
                    let mut i0 = first + g * grows;
                    while i0 < end {
                        let i1 = (i0 + SIM_ROWS).min(end);
                        sim_block(be, s, pack, i0, i1, tile)?;
                        let block = tile.get(..(i1 - i0) * l1).ok_or(internal("coarse block"))?;
                        for (i, row) in (i0..i1).zip(block.chunks_exact(l1)) {
                            let k = i - first;
                            let st = rws.get_mut(ROW_F32 * k..ROW_F32 * (k + 1)).ok_or(internal("coarse row slot"))?;
                            let id = ids.get_mut(ROW_U32 * k..ROW_U32 * (k + 1)).ok_or(internal("coarse id slot"))?;
                            row_candidates(be, row, threshold, st, id);
                        }
                        // Online column softmax statistics: grow the max, rescale the sum to it.
                        grown.copy_from_slice(gmax);
                        for row in block.chunks_exact(l1) {
                            max_into(be, grown, row)?;
                        }
                        for ((sum, m), &g) in gsum.iter_mut().zip(gmax.iter_mut()).zip(grown.iter()) {
                            if g != *m {
                                *sum *= exp(be, *m - g);
                                *m = g;
                            }
                        }
                        for row in block.chunks_exact(l1) {
                            add_exp_cols(be, gsum, row, gmax)?;
                        }
                        i0 = i1;
                    }
                }
                Ok(())
            })?;
            // Merge the groups in order.
            cmax.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
            csum.iter_mut().for_each(|v| *v = 0.0);
            for part in groups.chunks_exact(2 * l1) {
                max_into(be, cmax, &part[..l1])?;
            }
            let scale = sc.tasks.get_mut(..l1).ok_or(internal("coarse merge scratch"))?;
            for part in groups.chunks_exact(2 * l1) {
                let (gmax, gsum) = part.split_at(l1);
                for ((e, &g), &m) in scale.iter_mut().zip(gmax).zip(cmax.iter()) {
                    *e = g - m;
                }
                exp_inplace(be, scale);
                for (((c, &e), &g), (&m, &sum)) in
                    csum.iter_mut().zip(scale.iter()).zip(gmax).zip(cmax.iter().zip(gsum))
                {
                    *c += if g == m { sum } else { sum * e };
                }
            }
            let overflow = ids.chunks_exact(ROW_U32).any(|id| id[0] == RECOMPUTE);
            if overflow {
                // Too many candidates somewhere: every confidence, in a second pass.
                for ((f, &m), &s) in cfloor.iter_mut().zip(cmax.iter()).zip(csum.iter()) {
                    *f = floor(m, s, threshold);
                }
                all_confidences(rows, ids, (cmax, csum, cfloor), cbest, sc.tasks)?;
            } else {
                candidate_confidences(be, rows, ids, cmax, csum, cbest)?;
            }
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
            if setup.mode == MatchMode::Full {
                for (i, row) in (i0..i1).zip(tile.chunks_exact_mut(l1)) {
                    let st = rows.get(ROW_F32 * i..ROW_F32 * i + 2).ok_or(internal("row stats"))?;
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
        let st = rows.get(ROW_F32 * i..ROW_F32 * (i + 1)).ok_or(internal("row stats"))?;
        let id = ids.get(ROW_U32 * i..ROW_U32 * (i + 1)).ok_or(internal("row ids"))?;
        let best = st[2];
        // Strictly above (a NaN confidence is never above).
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(best > setup.threshold) {
            continue;
        }
        let mutual =
            |j: usize, v: f32| v == best && cbest.get(j) == Some(&v) && !is_border(j, setup.grid1, setup.border);
        let found = if id[0] == RECOMPUTE {
            // Recompute this row alone and take the first column meeting every condition.
            sim_block(be, s, pack, i, i + 1, tile)?;
            let row = tile.get_mut(..l1).ok_or(internal("tie row"))?;
            if setup.mode == MatchMode::Full {
                dual_softmax_row(be, row, st[0], st[1], cmax, csum)?;
            }
            row.iter().enumerate().position(|(j, &v)| mutual(j, v))
        } else {
            let count = (id[0] as usize).min(CANDIDATES);
            let (cols, vals) = (&id[1..1 + count], &st[3..3 + count]);
            cols.iter().zip(vals).find(|&(&j, &v)| mutual(j as usize, v)).map(|(&j, _)| j as usize)
        };
        if let Some(j) = found {
            let slot = out.get_mut(n).ok_or(internal("coarse match capacity"))?;
            *slot = CoarseMatch { i: i as u32, j: j as u32, conf: best };
            n += 1;
        }
    }
    Ok(n)
}

/// One row's max and `1/sum exp` into `st[0..2]`, and its candidates: the columns (ascending)
/// whose logit reaches the row's [`floor`], into `id[1..]` with their logits in `st[3..]`, and
/// their count into `id[0]` ([`RECOMPUTE`] when more than [`CANDIDATES`]).
fn row_candidates(be: Kernels, row: &[f32], threshold: f32, st: &mut [f32], id: &mut [u32]) {
    let m = row_max(be, row, true);
    let inv = 1.0 / sum_exp(be, row, m);
    (st[0], st[1]) = (m, inv);
    let floor_row = floor(m, 1.0 / inv, threshold);
    const CHUNK: usize = 32;
    let mut count = 0usize;
    'scan: for (c, chunk) in row.chunks(CHUNK).enumerate() {
        // Branch-free test first (it vectorises); most chunks hold no candidate.
        if !chunk.iter().fold(false, |any, &v| any | (v >= floor_row)) {
            continue;
        }
        for (k, &v) in chunk.iter().enumerate() {
            if v >= floor_row {
                if count == CANDIDATES {
                    count = usize::MAX;
                    break 'scan;
                }
                id[1 + count] = (c * CHUNK + k) as u32;
                st[3 + count] = v;
                count += 1;
            }
        }
    }
    id[0] = if count == usize::MAX { RECOMPUTE } else { count as u32 };
}

/// Turns every row's candidate logits into their confidences, sets the row best (`-inf` without
/// candidates) and the column maxima `cbest` over all candidates.
fn candidate_confidences(
    be: Kernels,
    rows: &mut [f32],
    ids: &[u32],
    cmax: &[f32],
    csum: &[f32],
    cbest: &mut [f32],
) -> Result<(), Error> {
    cbest.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
    let (mut cm, mut cs) = ([0.0f32; CANDIDATES], [0.0f32; CANDIDATES]);
    for (st, id) in rows.chunks_exact_mut(ROW_F32).zip(ids.chunks_exact(ROW_U32)) {
        let count = (id[0] as usize).min(CANDIDATES);
        for (k, &j) in id[1..1 + count].iter().enumerate() {
            cm[k] = *cmax.get(j as usize).ok_or(internal("candidate column"))?;
            cs[k] = *csum.get(j as usize).ok_or(internal("candidate column"))?;
        }
        let (m, inv) = (st[0], st[1]);
        let vals = &mut st[3..3 + count];
        dual_softmax_row(be, vals, m, inv, &cm[..count], &cs[..count])?;
        let mut best = f32::NEG_INFINITY;
        for (&v, &j) in vals.iter().zip(&id[1..1 + count]) {
            best = if v > best { v } else { best };
            let c = cbest.get_mut(j as usize).ok_or(internal("candidate column"))?;
            *c = if v > *c { v } else { *c };
        }
        st[2] = best;
    }
    Ok(())
}

/// Row maximum (NaN never replacing), and where it is above `threshold` (only such rows can
/// match) its first index and whether it occurs again; `(best, 0, false)` otherwise.
fn row_best(be: Kernels, row: &[f32], threshold: f32) -> (f32, u32, bool) {
    let best = row_max(be, row, false);
    // Strictly above (a NaN threshold admits nothing).
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !(best > threshold) {
        return (best, 0, false);
    }
    let arg = row.iter().position(|&v| v == best).unwrap_or(0);
    let tie = row.get(arg + 1..).is_some_and(|rest| rest.contains(&best));
    (best, arg as u32, tie)
}
