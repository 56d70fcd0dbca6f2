//! LoFTR's fine stage (upstream `FinePreprocess`, the fine `LocalFeatureTransformer`,
//! `FineMatching`), for the coarse matches in batches of [`BATCH`]:
//!
//! * windows: `W x W` pixels of the 1/2 fine map centred on 1/2-resolution pixel `4 * (x, y)` of
//!   the coarse cell (`F.unfold(kernel W, stride 4, padding W // 2)`, zero outside), token
//!   `ky * W + kx`, both images;
//! * with `concat_coarse`: each token becomes `merge_feat(cat[token, down_proj(coarse feature of
//!   its cell)])` (the projections are computed once per cell beforehand, [`super`]);
//! * the fine transformer layers on the window pair;
//! * the centre token of window 0 against the 25 of window 1: `softmax(f0c . f1 * (1/sqrt(C)))`
//!   as a `W x W` heatmap, its expectation `(ex, ey)` over the grid `linspace(-1, 1, W)` and
//!   `std = sqrt(max(var_x, 1e-10)) + sqrt(max(var_y, 1e-10))`;
//! * points: image 0 the coarse point `8 * (x, y)`, image 1 its coarse point
//!   `+ (ex, ey) * (W // 2) * 2`.

use matchgs_weights::{ModelConfig, WeightsFile};

use super::transformer::{layer_len, layer_pair, load_layer, scratch_len as layer_scratch_len};
use crate::error::{internal, Error};
use crate::geometry::ImageDims;
use crate::interface::{CoarseMatch, Inspector, Match};
use crate::kernels::activation::Act;
use crate::kernels::gemm::linear;
use crate::kernels::softmax::softmax_inplace;
use crate::kernels::Kernels;
use crate::parallel::{run_chunks, run_chunks2, task_count, Parallel, Sequential};
use crate::weights::{name, Loader};

/// Matches refined together (their windows are held at once, so that each fine layer's weights
/// are widened once per batch).
pub const BATCH: usize = 32;

/// f32 elements of one task's slot: the concatenation `[WW][2C]`, a fine layer's scratch and the
/// heatmap `[WW]`.
fn slot_len(config: &ModelConfig) -> usize {
    let (c, ww) = (config.backbone_widths[1] as usize, (config.fine_window * config.fine_window) as usize);
    2 * ww * c + layer_scratch_len(ww, c, config.loftr.fine_nhead as usize, 1) + ww
}

/// f32 elements of the fine stage's scratch for `tasks` tasks: a batch of window pairs, their
/// expectations `(ex, ey, std)` and one slot per task.
pub fn scratch_len(config: &ModelConfig, tasks: usize) -> usize {
    let (c, ww) = (config.backbone_widths[1] as usize, (config.fine_window * config.fine_window) as usize);
    BATCH * 2 * ww * c + BATCH * 3 + tasks.max(1) * slot_len(config)
}

/// f32 elements of the weights the stage widens at once (f16, int8 files).
pub fn dequant_len(config: &ModelConfig) -> usize {
    let (c, d) = (config.backbone_widths[1] as usize, config.d_model as usize);
    layer_len(c).max(2 * c * c + c).max(c * d + c)
}

/// Checks the fine tensors.
pub fn validate(file: &WeightsFile, config: &ModelConfig) -> Result<(), Error> {
    let mut ld = Loader::check(file);
    let (c, d) = (config.backbone_widths[1] as usize, config.d_model as usize);
    for i in 0..config.loftr.fine_layer_count as usize {
        load_layer(&mut ld, "loftr_fine", i, c)?;
    }
    if config.loftr.concat_coarse {
        ld.get(&name!("fine_preprocess.down_proj.weight"), &[c, d])?;
        ld.get(&name!("fine_preprocess.down_proj.bias"), &[c])?;
        ld.get(&name!("fine_preprocess.merge_feat.weight"), &[c, 2 * c])?;
        ld.get(&name!("fine_preprocess.merge_feat.bias"), &[c])?;
    }
    Ok(())
}

/// What the stage reads.
pub struct FineInputs<'a> {
    /// Fine maps `[C][h2][w2]`.
    pub maps: [&'a [f32]; 2],
    /// Projected coarse features `[L, C]` (empty without `concat_coarse`).
    pub proj: [&'a [f32]; 2],
    pub dims: [ImageDims; 2],
}

/// Copies the `W x W` window of cell `cell` (zero padded) into `out [WW][C]` (`c > 0`).
fn window(map: &[f32], d: &ImageDims, c: usize, wsz: usize, cell: usize, out: &mut [f32]) -> Result<(), Error> {
    let (cy, cx) = ((cell / d.wc.max(1)) as isize, (cell % d.wc.max(1)) as isize);
    let r = (wsz / 2) as isize;
    let plane = d.h2 * d.w2;
    let out = out.get_mut(..wsz * wsz * c).ok_or(internal("fine window"))?;
    for (t, kk) in out.chunks_exact_mut(c).zip(0..) {
        let (ky, kx) = (kk / wsz, kk % wsz);
        let (y, x) = (4 * cy - r + ky as isize, 4 * cx - r + kx as isize);
        if y < 0 || x < 0 || y >= d.h2 as isize || x >= d.w2 as isize {
            t.iter_mut().for_each(|v| *v = 0.0);
        } else {
            let at = y as usize * d.w2 + x as usize;
            for (ch, v) in t.iter_mut().enumerate() {
                *v = *map.get(ch * plane + at).ok_or(internal("fine map"))?;
            }
        }
    }
    Ok(())
}

/// Refines `coarse` into `out` (same length). Each step of a batch is cut into tasks by whole
/// matches (a match's windows, layers and heatmap are computed by one task, in the same order
/// whatever the task count), so the results are bit-identical for any executor.
#[allow(clippy::too_many_arguments)]
pub fn refine(
    be: Kernels,
    par: &dyn Parallel,
    file: &WeightsFile,
    config: &ModelConfig,
    inputs: &FineInputs,
    coarse: &[CoarseMatch],
    scratch: &mut [f32],
    dequant: &mut [f32],
    out: &mut [Match],
    inspector: &mut dyn Inspector,
) -> Result<(), Error> {
    let c = config.backbone_widths[1] as usize;
    let wsz = config.fine_window as usize;
    let ww = wsz * wsz;
    let nh = config.loftr.fine_nhead as usize;
    // linspace(-1, 1, W) as torch computes it.
    let mut grid = [0.0f32; 15];
    if c == 0 || wsz == 0 || wsz > grid.len() {
        return Err(Error::UnsupportedConfig {
            reason: "LoFTR fine stage needs a width > 0 and an odd window of 1 to 15",
        });
    }
    let tasks = task_count(par, BATCH.min(coarse.len()));
    let need = scratch_len(config, tasks);
    let s = scratch.get_mut(..need).ok_or(internal("loftr fine scratch"))?;
    let (wins, s) = s.split_at_mut_checked(BATCH * 2 * ww * c).ok_or(internal("loftr fine windows"))?;
    let (res, slots) = s.split_at_mut_checked(BATCH * 3).ok_or(internal("loftr fine expectations"))?;
    let slot = slot_len(config);
    let step = if wsz > 1 { 2.0 / (wsz as f32 - 1.0) } else { 0.0 };
    for (i, g) in grid.iter_mut().enumerate().take(wsz) {
        *g = if i < wsz / 2 { -1.0 + step * i as f32 } else { 1.0 - step * (wsz - 1 - i) as f32 };
    }
    let grid = grid.get(..wsz).ok_or(internal("fine grid"))?;
    let temp = (1.0 / libm::sqrt(c as f64)) as f32;
    let [w0c, w1c] = [inputs.dims[0].wc, inputs.dims[1].wc];
    let pair_len = 2 * ww * c;
    for (bi, (batch, outs)) in coarse.chunks(BATCH).zip(out.chunks_mut(BATCH)).enumerate() {
        let n = task_count(par, batch.len());
        // Windows, merged with the coarse projections.
        let mut ld = Loader::new(file, &mut *dequant);
        let merge = if config.loftr.concat_coarse {
            Some((
                ld.get(&name!("fine_preprocess.merge_feat.weight"), &[c, 2 * c])?,
                ld.get(&name!("fine_preprocess.merge_feat.bias"), &[c])?,
            ))
        } else {
            None
        };
        run_chunks(par, n, wins, batch.len(), pair_len, slots, slot, &|first, pairs, slot| {
            let cat = slot.get_mut(..2 * ww * c).ok_or(internal("fine concatenation"))?;
            for (m, pair) in batch.iter().skip(first).zip(pairs.chunks_exact_mut(pair_len)) {
                let (w0, w1) = pair.split_at_mut(ww * c);
                for (k, cell, w) in [(0usize, m.i as usize, w0), (1, m.j as usize, w1)] {
                    let (map, dims, proj) = match k {
                        0 => (inputs.maps[0], &inputs.dims[0], inputs.proj[0]),
                        _ => (inputs.maps[1], &inputs.dims[1], inputs.proj[1]),
                    };
                    window(map, dims, c, wsz, cell, w)?;
                    if let Some((mw, mb)) = merge {
                        let p = proj.get(cell * c..cell * c + c).ok_or(internal("coarse projection"))?;
                        for (ct, wt) in cat.chunks_exact_mut(2 * c).zip(w.chunks_exact(c)) {
                            let (c0, c1) = ct.split_at_mut(c);
                            c0.copy_from_slice(wt);
                            c1.copy_from_slice(p);
                        }
                        linear(be, cat, ww, 2 * c, mw, c, Some(mb), Act::None, w, c)?;
                    }
                }
            }
            Ok(())
        })?;
        for i in 0..config.loftr.fine_layer_count as usize {
            let mut ld = Loader::new(file, &mut *dequant);
            let lw = load_layer(&mut ld, "loftr_fine", i, c)?;
            let mats = lw.rows();
            let kind = config.loftr.fine_layer_kind(i);
            run_chunks(par, n, wins, batch.len(), pair_len, slots, slot, &|_, pairs, slot| {
                let lscr = slot.get_mut(2 * ww * c..slot.len() - ww).ok_or(internal("fine layer scratch"))?;
                for pair in pairs.chunks_exact_mut(pair_len) {
                    let (f0, f1) = pair.split_at_mut(ww * c);
                    layer_pair(be, &Sequential, &mats, kind, f0, ww, f1, ww, c, nh, lscr)?;
                }
                Ok(())
            })?;
        }
        // The heatmap of each match and its expectation, into `res`.
        run_chunks2(par, n, wins, pair_len, res, 3, batch.len(), slots, slot, &|_, pairs, rs, slot| {
            let heat = slot.get_mut(slot.len() - ww..).ok_or(internal("fine heatmap"))?;
            for (pair, r) in pairs.chunks_exact(pair_len).zip(rs.chunks_exact_mut(3)) {
                let (f0, f1) = pair.split_at(ww * c);
                let centre = f0.get((ww / 2) * c..(ww / 2 + 1) * c).ok_or(internal("fine centre token"))?;
                for (h, f1r) in heat.iter_mut().zip(f1.chunks_exact(c)) {
                    let mut acc = 0.0f32;
                    for (a, &v) in centre.iter().zip(f1r) {
                        acc += a * v;
                    }
                    *h = temp * acc;
                }
                softmax_inplace(be, heat);
                let (mut ex, mut ey, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
                for (&h, (gy, gx)) in heat.iter().zip(grid.iter().flat_map(|gy| grid.iter().map(move |gx| (gy, gx)))) {
                    ex += gx * h;
                    ey += gy * h;
                    sx += gx * gx * h;
                    sy += gy * gy * h;
                }
                let std = libm::sqrtf((sx - ex * ex).max(1e-10)) + libm::sqrtf((sy - ey * ey).max(1e-10));
                r.copy_from_slice(&[ex, ey, std]);
            }
            Ok(())
        })?;
        let half = (wsz / 2) as f32;
        for (b, ((m, o), r)) in batch.iter().zip(outs.iter_mut()).zip(res.chunks_exact(3)).enumerate() {
            let &[ex, ey, std] = r else { return Err(internal("fine expectation")) };
            let [x0, y0, x1, y1] = m.points(w0c, w1c);
            *o = Match {
                x0,
                y0,
                x1: x1 + ex * half * 2.0,
                y1: y1 + ey * half * 2.0,
                confidence: m.conf,
                i: m.i,
                j: m.j,
            };
            inspector.fine_expectation(bi * BATCH + b, [ex, ey], std);
        }
    }
    Ok(())
}
