//! Two-stage fine matching (`FineMatching` upstream), one coarse match at a time.
//!
//! Windows on the full-resolution fine map (evaluated on demand from the 1/2-resolution FPN
//! output, see [`fine_pixel`]): image 0 `W x W` pixels starting at `(8*yc, 8*xc)` (no padding),
//! image 1 `(W+2) x (W+2)` pixels starting at `(8*yc - 1, 8*xc - 1)`, zero outside the image.
//! With `C` fine channels and `s = regress_slice_dim`:
//!
//! 1. `f = F[:, :C-s] / sqrt(C)`, `Cf = f0 . f1` (`W^2 x (W+2)^2`),
//!    `P = softmax(Cf, over image-0 pixels) * softmax(Cf, over image-1 pixels)`, the ring of the
//!    image-1 window is dropped **after** normalisation, and the first argmax over
//!    `(l, inner pixel q)` gives `l` and `q = (r, c)`;
//! 2. `Cff[l][(rr, cc)] = F0[l, C-s:] . (F1[(rr, cc), C-s:] / sqrt(s))` at the 3x3 positions
//!    `rr = r + dy`, `cc = c + dx` **in (W+2)x(W+2) coordinates** (one pixel up-left of the
//!    stage-1 pixel, which sits at `(r+1, c+1)`), with index -1 wrapping to `W+1` like PyTorch's
//!    negative indexing; `h = softmax(Cff / regress_temperature)` over the 9, and
//!    `E = sum h * (dx, dy)`. Upstream's own supervision regresses `E` to the sub-pixel residual
//!    about the stage-1 pixel, which this window cannot express (the features are shared by both
//!    images), so its stage 2 barely learns; models whose config sets `fine.centred_window` use
//!    `rr = r + 1 + dy`, `cc = c + 1 + dx` instead, the 3x3 around the stage-1 pixel.
//!
//! With `fine.mutual_pick` (models trained here that set it), stage 1 changes in three ways, all
//! free of thresholds: an image-0 pixel `l` whose row of `P` peaks on the dropped ring (first
//! argmax over all `(W+2)^2` pixels) is passed over, since its match most likely lies outside the
//! inner window; the image-1 pixel is re-picked as `l`'s nearest neighbour in `Cf` (first argmax
//! over the inner pixels), without the column softmax, which favours the window's edges because
//! the image-0 window has no ring; and the match is dropped unless `l` is in turn the nearest
//! neighbour of that pixel in `Cf` (first argmax over the image-0 pixels), or when every `l` was
//! passed over.
//!
//! Output in the reference's raw "pixel index - 3.5" frame (the model then adds the file's
//! `output.offset` to report pixel positions, see `Match`): `p0 = 8*(xc0, yc0) + (l%W, l/W) - W/2 + 0.5`,
//! `p1 = 8*(xc1, yc1) + (c, r) - W/2 + 0.5 + E`.

use crate::arena::{mul, region_bytes, sum, Arena};
use crate::error::{internal, Error};
use crate::fine_preprocess::fine_pixel;
use crate::geometry::ImageDims;
use crate::interface::{CoarseMatch, Inspector, Match};
use crate::kernels::activation::Act;
use crate::kernels::dot::dot;
use crate::kernels::gemm;
use crate::kernels::softmax::{self, exp, max};
use crate::kernels::Kernels;
use crate::parallel::{run_chunks2, task_count, Parallel};

/// The two fine maps and settings.
#[derive(Clone, Copy, Debug)]
pub struct FineInputs<'a> {
    /// 1/2-resolution FPN outputs (`c x h/2 x w/2`).
    pub half0: &'a [f32],
    pub half1: &'a [f32],
    pub dims0: ImageDims,
    pub dims1: ImageDims,
    /// Fine channels.
    pub c: usize,
    pub slice: usize,
    pub temperature: f32,
    /// Image-0 window side (8).
    pub window: usize,
    /// Stage-2 window centred on the stage-1 pixel (`fine.centred_window`), else upstream's.
    pub centred: bool,
    /// The mutual-nearest-neighbour stage-1 pick (`fine.mutual_pick`), else upstream's.
    pub mutual: bool,
}

/// The full-resolution rows `[lo, hi)` (clipped to the image) that the window of match `m` in
/// `image` (0 or 1, with `dims` its sizes) reads: the rows [`refine_all`] evaluates.
pub fn window_rows(m: &CoarseMatch, image: usize, dims: &ImageDims, window: usize) -> (usize, usize) {
    let (cell, pad) = match image {
        0 => (m.i as usize, 0),
        _ => (m.j as usize, 1),
    };
    let top = (STRIDE * (cell / dims.wc.max(1))).saturating_sub(pad);
    let bottom = (STRIDE * (cell / dims.wc.max(1)) + window + pad).min(dims.h);
    (top.min(bottom), bottom)
}

/// Full-resolution pixels per coarse cell.
const STRIDE: usize = 8;

/// Length of [`FineScratch::stats`] for an image-0 window side `window`: the image-1 window's
/// column max, sum and log-denominator.
pub fn stats_len(window: usize) -> usize {
    3 * (window + 2) * (window + 2)
}

/// Scratch of one match (one [`SlotSizes`] slot). Each window is planar: its pixels' matching
/// features (`C - s` each, contiguous, the operands of one matrix product), then their
/// regression slices (`s` each).
pub struct FineScratch<'b> {
    pub win0: &'b mut [f32],
    pub win1: &'b mut [f32],
    pub sim: &'b mut [f32],
    pub stats: &'b mut [f32],
    /// One pixel's `C` channels, as [`fine_pixel`] evaluates them.
    pub pixel: &'b mut [f32],
}

/// f32 elements of one task's [`FineScratch`]: the windows, similarities and statistics of one
/// match.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct SlotSizes {
    pub win0: usize,
    pub win1: usize,
    pub sim: usize,
    pub stats: usize,
    pub pixel: usize,
}

impl SlotSizes {
    /// For an image-0 window side `window` and `c` fine channels.
    pub fn new(window: usize, c: usize) -> Result<SlotSizes, Error> {
        let (n0, n1) = (mul(window, window)?, mul(window + 2, window + 2)?);
        Ok(SlotSizes { win0: mul(n0, c)?, win1: mul(n1, c)?, sim: mul(n0, n1)?, stats: stats_len(window), pixel: c })
    }

    /// f32 elements of one slot.
    pub fn elements(&self) -> usize {
        self.win0 + self.win1 + self.sim + self.stats + self.pixel
    }

    /// Splits one slot (at least [`SlotSizes::elements`] elements) into its regions.
    pub fn split<'a>(&self, slot: &'a mut [f32]) -> Result<FineScratch<'a>, Error> {
        let slot = slot.get_mut(..self.elements()).ok_or(internal("fine slot"))?;
        let (win0, rest) = slot.split_at_mut(self.win0);
        let (win1, rest) = rest.split_at_mut(self.win1);
        let (sim, rest) = rest.split_at_mut(self.sim);
        let (stats, pixel) = rest.split_at_mut(self.stats);
        Ok(FineScratch { win0, win1, sim, stats, pixel })
    }
}

/// Element counts of the fine phase's scratch ([`plan`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct ScratchSizes {
    /// One task's slot (the matches are refined in parallel, one slot per task).
    pub slot: SlotSizes,
    /// Tasks the slots are made for.
    pub tasks: usize,
    /// Stage-1 indices of every match (u32, two per image-0 token), for the inspector.
    pub stage1: usize,
}

/// The fine phase's regions.
pub struct Scratch<'a> {
    /// `tasks` slots.
    pub slots: &'a mut [f32],
    pub stage1: &'a mut [u32],
}

/// The scratch for `l0` image-0 cells, an image-0 window side `window`, `c` fine channels and
/// `tasks` tasks.
pub fn plan(l0: usize, window: usize, c: usize, tasks: usize) -> Result<ScratchSizes, Error> {
    Ok(ScratchSizes { slot: SlotSizes::new(window, c)?, tasks, stage1: mul(2, l0)? })
}

impl ScratchSizes {
    /// Bytes of the regions, each rounded up to the workspace alignment.
    pub fn bytes(&self) -> Result<usize, Error> {
        sum(&[region_bytes::<f32>(mul(self.slot.elements(), self.tasks)?)?, region_bytes::<u32>(self.stage1)?])
    }

    /// Cuts the regions off the front of `a`.
    pub(crate) fn carve<'a>(&self, a: &mut Arena<'a>) -> Result<Scratch<'a>, Error> {
        Ok(Scratch { slots: a.take(mul(self.slot.elements(), self.tasks)?)?, stage1: a.take(self.stage1)? })
    }
}

/// Stage-1 index marking a match the mutual pick dropped.
const DROPPED: u32 = u32::MAX;

/// Refines the first `out.len()` of the `coarse` matches into `out`, the matches split into
/// tasks that `par` runs (each match is refined on its own, so the split changes no bit), and
/// reports each match's stage-1 pick to `inspector`. Returns `(total, written)`: without the
/// mutual pick, `(coarse.len(), out.len())`; with it, the dropped matches leave `out` (the kept
/// ones move up, in order), the freed slots take the next coarse matches that pass, and `total`
/// counts every coarse match that passes, so that `written = min(total, out.len())` still holds.
#[allow(clippy::too_many_arguments)]
pub fn refine_all(
    be: Kernels,
    par: &dyn Parallel,
    inputs: &FineInputs,
    coarse: &[CoarseMatch],
    sizes: &ScratchSizes,
    s: Scratch,
    out: &mut [Match],
    inspector: &mut dyn Inspector,
) -> Result<(usize, usize), Error> {
    let written = out.len();
    let slot_len = sizes.slot.elements();
    let stage1 = s.stage1.get_mut(..2 * written).ok_or(internal("stage-1 indices"))?;
    let n = task_count(par, written).min(sizes.tasks);
    run_chunks2(par, n, out, 1, stage1, 2, written, s.slots, slot_len, &|first, outs, st1, slot| {
        let mut fs = sizes.slot.split(slot)?;
        for ((o, st), m) in outs.iter_mut().zip(st1.chunks_exact_mut(2)).zip(coarse.iter().skip(first)) {
            match refine(be, inputs, m, &mut fs)? {
                Some((r, s1)) => {
                    *o = r;
                    (st[0], st[1]) = (s1.l as u32, s1.q as u32);
                }
                None => st[0] = DROPPED,
            }
        }
        Ok(())
    })?;
    if !inputs.mutual {
        for (k, st) in stage1.chunks_exact(2).enumerate() {
            inspector.fine_stage1(k, st[0] as usize, st[1] as usize);
        }
        return Ok((coarse.len(), written));
    }
    let mut fs = sizes.slot.split(s.slots)?;
    let mut found = 0;
    for (k, m) in coarse.iter().enumerate() {
        let kept = if k < written {
            let (Some(&l), Some(&q)) = (stage1.get(2 * k), stage1.get(2 * k + 1)) else {
                return Err(internal("stage-1 indices"));
            };
            let r = *out.get(k).ok_or(internal("match output"))?;
            (l != DROPPED).then_some((r, l, q))
        } else {
            refine(be, inputs, m, &mut fs)?.map(|(r, s1)| (r, s1.l as u32, s1.q as u32))
        };
        let Some((r, l, q)) = kept else { continue };
        // `found <= k`: the slot written was already read.
        if let Some(o) = out.get_mut(found) {
            *o = r;
            stage1.get_mut(2 * found..2 * found + 2).ok_or(internal("stage-1 indices"))?.copy_from_slice(&[l, q]);
        }
        found += 1;
    }
    let written = found.min(written);
    for (k, st) in stage1.chunks_exact(2).take(written).enumerate() {
        inspector.fine_stage1(k, st[0] as usize, st[1] as usize);
    }
    Ok((found, written))
}

/// Stage-1 result, also useful to tests: image-0 window pixel and image-1 inner pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stage1 {
    pub l: usize,
    pub q: usize,
}

/// Refines one coarse match; `None` when the mutual pick (`FineInputs::mutual`) drops it.
pub fn refine(
    be: Kernels,
    inp: &FineInputs,
    m: &CoarseMatch,
    s: &mut FineScratch,
) -> Result<Option<(Match, Stage1)>, Error> {
    let (c, ww) = (inp.c, inp.window);
    let w1 = ww + 2;
    let (n0, n1) = (ww * ww, w1 * w1);
    if inp.slice == 0 || inp.slice >= c {
        return Err(internal("fine slice"));
    }
    let cf = c - inp.slice;
    let win0 = s.win0.get_mut(..n0 * c).ok_or(internal("fine win0"))?;
    let win1 = s.win1.get_mut(..n1 * c).ok_or(internal("fine win1"))?;
    let (i, j) = (m.i as usize, m.j as usize);
    let wc0 = inp.dims0.wc.max(1);
    let wc1 = inp.dims1.wc.max(1);
    let (yc0, xc0) = (i / wc0, i % wc0);
    let (yc1, xc1) = (j / wc1, j % wc1);
    let stride = STRIDE;

    // Windows, planar: the matching features of every pixel, then the regression slices.
    let pixel = s.pixel.get_mut(..c).ok_or(internal("fine pixel"))?;
    let (feat0, slice0) = win0.split_at_mut(n0 * cf);
    let (feat1, slice1) = win1.split_at_mut(n1 * cf);
    for (k, (f, r)) in feat0.chunks_exact_mut(cf).zip(slice0.chunks_exact_mut(inp.slice)).enumerate() {
        let (y, x) = (stride * yc0 + k / ww, stride * xc0 + k % ww);
        if y >= inp.dims0.h || x >= inp.dims0.w {
            return Err(internal("fine window 0 outside the image"));
        }
        fine_pixel(inp.half0, c, inp.dims0.h2, inp.dims0.w2, y, x, pixel)?;
        let (pf, pr) = pixel.split_at(cf);
        f.copy_from_slice(pf);
        r.copy_from_slice(pr);
    }
    for (k, (f, r)) in feat1.chunks_exact_mut(cf).zip(slice1.chunks_exact_mut(inp.slice)).enumerate() {
        let y = (stride * yc1 + k / w1) as isize - 1;
        let x = (stride * xc1 + k % w1) as isize - 1;
        if y < 0 || x < 0 || y as usize >= inp.dims1.h || x as usize >= inp.dims1.w {
            f.iter_mut().chain(r.iter_mut()).for_each(|v| *v = 0.0);
        } else {
            fine_pixel(inp.half1, c, inp.dims1.h2, inp.dims1.w2, y as usize, x as usize, pixel)?;
            let (pf, pr) = pixel.split_at(cf);
            f.copy_from_slice(pf);
            r.copy_from_slice(pr);
        }
    }

    // Stage 1: the similarities as one product on the backend's kernel (the scalar twin's dot
    // products are the ones the per-pair loop made before).
    let sqrt_c = libm::sqrt(c as f64) as f32;
    feat0.iter_mut().chain(feat1.iter_mut()).for_each(|v| *v /= sqrt_c);
    let sim = s.sim.get_mut(..n0 * n1).ok_or(internal("fine sim"))?;
    gemm::linear(be, feat0, n0, cf, feat1, n1, None, Act::None, sim, n1)?;
    let (cmax, rest) = s.stats.get_mut(..3 * n1).ok_or(internal("fine stats"))?.split_at_mut(n1);
    let (csum, clog) = rest.split_at_mut(n1);
    cmax.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
    csum.iter_mut().for_each(|v| *v = 0.0);
    for row in sim.chunks_exact(n1) {
        softmax::max_into(be, cmax, row)?;
    }
    for row in sim.chunks_exact(n1) {
        softmax::add_exp_cols(be, csum, row, cmax)?;
    }
    // log(column softmax denominator), for the skip test below.
    for ((lc, &m), &sum) in clog.iter_mut().zip(cmax.iter()).zip(csum.iter()) {
        *lc = m + libm::logf(sum);
    }
    // Row-major index in the image-1 window of inner pixel `q`.
    let inner = |q: usize| (q / ww + 1) * w1 + (q % ww + 1);
    let mut best = f32::NEG_INFINITY;
    let mut log_best = f32::NEG_INFINITY;
    let mut arg = Stage1 { l: 0, q: 0 };
    for (l, row) in sim.chunks_exact(n1).enumerate() {
        let rm = softmax::row_max(be, row, true);
        let rs = softmax::sum_exp(be, row, rm);
        let rinv = 1.0 / rs;
        let lr = rm + libm::logf(rs);
        if inp.mutual && peaks_on_ring(be, row, cmax, csum, clog, rm, rinv, lr, w1) {
            continue;
        }
        // `q = qy * ww + qx` and its image-1 index `r = inner(q)`, stepped without a division.
        let (mut qy, mut qx) = (0usize, 0usize);
        for q in 0..n0 {
            let r = (qy + 1) * w1 + qx + 1;
            qx += 1;
            if qx == ww {
                (qx, qy) = (0, qy + 1);
            }
            let v = row.get(r).copied().unwrap_or(f32::NEG_INFINITY);
            // Skip the exponentials where the confidence is certainly below the best so far
            // (its logarithm, 2v - lc - lr, is more than a rounding margin below log(best)):
            // such a value could not replace the best, so the result is exact.
            let lc = clog.get(r).copied().unwrap_or(f32::NAN);
            let margin = 1e-2 + 1e-5 * (2.0 * v.abs() + lc.abs() + lr.abs());
            if 2.0 * v - lc - lr < log_best - margin {
                continue;
            }
            let p = (exp(be, v - cmax.get(r).copied().unwrap_or(0.0)) / csum.get(r).copied().unwrap_or(1.0))
                * (exp(be, v - rm) * rinv);
            if p > best {
                best = p;
                arg = Stage1 { l, q };
                log_best = libm::logf(p);
            }
        }
    }

    if inp.mutual {
        if best == f32::NEG_INFINITY {
            return Ok(None); // every image-0 pixel peaked on the ring
        }
        let row = sim.get(arg.l * n1..(arg.l + 1) * n1).ok_or(internal("fine row"))?;
        let q = first_argmax((0..n0).map(|q| row.get(inner(q)).copied().unwrap_or(f32::NEG_INFINITY)));
        let r = inner(q);
        let l = first_argmax(sim.chunks_exact(n1).map(|row| row.get(r).copied().unwrap_or(f32::NEG_INFINITY)));
        if l != arg.l {
            return Ok(None);
        }
        arg.q = q;
    }

    // Stage 2: scale the regression channels of window 1, then the 3x3 logits.
    let sqrt_s = libm::sqrt(inp.slice as f64) as f32;
    slice1.iter_mut().for_each(|v| *v /= sqrt_s);
    let s_len = inp.slice;
    let ff0 = slice0.get(arg.l * s_len..(arg.l + 1) * s_len).ok_or(internal("fine ff0"))?;
    let centre = inp.centred as isize;
    let (r, cc) = ((arg.q / ww) as isize + centre, (arg.q % ww) as isize + centre);
    let wrap = |v: isize| if v < 0 { (v + w1 as isize) as usize } else { v as usize };
    let mut logits = [0.0f32; 9];
    for (k, lg) in logits.iter_mut().enumerate() {
        let (dy, dx) = (k as isize / 3 - 1, k as isize % 3 - 1);
        let p = wrap(r + dy) * w1 + wrap(cc + dx);
        let ff1 = slice1.get(p * s_len..(p + 1) * s_len).ok_or(internal("fine ff1"))?;
        *lg = dot(ff0, ff1) / inp.temperature;
    }
    let mx = max(&logits);
    let mut sum = 0.0f32;
    for v in logits.iter_mut() {
        *v = exp(be, *v - mx);
        sum += *v;
    }
    let inv = 1.0 / sum;
    let (mut ex, mut ey) = (0.0f32, 0.0f32);
    for (k, &v) in logits.iter().enumerate() {
        let h = v * inv;
        ex += ((k % 3) as f32 - 1.0) * h;
        ey += ((k / 3) as f32 - 1.0) * h;
    }
    let half = (ww / 2) as f32;
    let x0 = (xc0 as f32 * 8.0) + (((arg.l % ww) as f32 - half) + 0.5);
    let y0 = (yc0 as f32 * 8.0) + (((arg.l / ww) as f32 - half) + 0.5);
    let x1 = ((xc1 as f32 * 8.0) + (((arg.q % ww) as f32 - half) + 0.5)) + ex;
    let y1 = ((yc1 as f32 * 8.0) + (((arg.q / ww) as f32 - half) + 0.5)) + ey;
    Ok(Some((Match { x0, y0, x1, y1, confidence: m.conf, i: m.i, j: m.j }, arg)))
}

/// Index of the first maximum (NaN never wins; 0 for an empty or all-NaN sequence).
fn first_argmax(values: impl Iterator<Item = f32>) -> usize {
    let (mut best, mut arg) = (f32::NEG_INFINITY, 0);
    for (k, v) in values.enumerate() {
        if v > best {
            (best, arg) = (v, k);
        }
    }
    arg
}

/// Whether the first argmax of `P` over a whole image-1 window row (ring included, row-major)
/// lies on the ring. Decided in log space (`log P = 2v - lc - lr`) unless the ring's and the
/// inner pixels' best are within a rounding margin; then with `P` itself, as in the stage-1 loop.
#[allow(clippy::too_many_arguments)]
fn peaks_on_ring(
    be: Kernels,
    row: &[f32],
    cmax: &[f32],
    csum: &[f32],
    clog: &[f32],
    rm: f32,
    rinv: f32,
    lr: f32,
    w1: usize,
) -> bool {
    let on_ring = |r: usize| {
        let (y, x) = (r / w1, r % w1);
        y == 0 || x == 0 || y + 1 == w1 || x + 1 == w1
    };
    let (mut ring, mut inner) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
    // Row by row (no division per pixel): the first and last rows are ring, and the first and
    // last pixel of every other row.
    for (y, (vs, lcs)) in row.chunks_exact(w1).zip(clog.chunks_exact(w1)).enumerate() {
        let edge = y == 0 || y + 1 == w1;
        for (x, (&v, &lc)) in vs.iter().zip(lcs).enumerate() {
            let lp = 2.0 * v - lc - lr;
            if edge || x == 0 || x + 1 == w1 {
                ring = ring.max(lp);
            } else {
                inner = inner.max(lp);
            }
        }
    }
    let margin = 1e-2 + 1e-5 * (ring.abs() + inner.abs());
    if ring > inner + margin || inner > ring + margin {
        return ring > inner;
    }
    let p = row
        .iter()
        .zip(cmax.iter().zip(csum.iter()))
        .map(|(&v, (&cm, &cs))| (exp(be, v - cm) / cs) * (exp(be, v - rm) * rinv));
    on_ring(first_argmax(p))
}
