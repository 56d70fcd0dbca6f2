//! 3x3 convolution with int8 weights and dynamically quantized 8-bit activations.
//!
//! Weights are symmetric int8 per output channel (`w = q * s_w[co]`, as stored in `.mgw` files).
//! Activations are quantized per call from the input rows it reads, asymmetrically: the range
//! `[min(0, min x), max(0, max x)]` onto 0..=255, `u = round(x / s_x) + z` with `s_x = (max -
//! min) / 255` and the zero point `z = round(-min / s_x)` (0 for non-negative inputs such as
//! images and ReLU outputs; `z` is also the value of the zero padding, so every tap reads a
//! quantized value). Then, exactly in integers,
//!
//! `acc[co][y][x] = sum over used kernel rows ky, kx, ci of q[co][ci][ky][kx] * u[ci][y*s+ky-1][x*s+kx-1]`
//!
//! and `out = act((acc - z * sum_{used ky, kx, ci} q) as f32 * (s_x * s_w[co]) + bias[co])`
//! (multiply, then add, unfused). The integer sums are exact (|acc| < 2^31 for cin <= 1024), so
//! every backend gives the same bits: the scalar twin here, AVX-512 VNNI (`vpdpbusd`, 64
//! multiply-adds per instruction), AVX-VNNI (the 256-bit form), plain AVX2 and NEON with the
//! dot-product extension (`sdot` by element, on the activations offset by -128) in
//! `int8::x86`, `int8::neon`. Plain AVX2 multiplies with `vpmaddubsw`, which adds two u8 x s8 products in
//! a saturating 16-bit lane, so there each weight is split as `w = 2 * (w >> 1) + (w & 1)` and
//! the two halves multiply apart (no pair sum saturates): the same exact sums, twice the
//! multiplies. The staging, activation range and epilogue loops are compiled per backend
//! (`int8::quantize`).
//!
//! The input rows are staged per channel quad, `[ci / 4][column][ci % 4]` bytes, in the column
//! geometry of the f32 kernel (stride 2: even and odd columns apart), so a vector of 16 columns x
//! 4 channels is 64 contiguous bytes and one broadcast 32-bit weight group multiplies it.
//!
//! A backend without an integer kernel (NEON without the dot-product extension, e.g. Cortex-A53
//! or A72) does not come here: the model runs such files with their weights widened to f32
//! ([`supported`]); a widening multiply would be no faster than the f32 kernel there.

use super::quantize::{self, asymmetric};
pub use super::row::supported;
use super::row::{run_row, Conv3RowI8};
use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::Kernels;
use crate::kernels::conv3x3::layer::{check_rows, stage_geometry, Conv3x3, StageRing};
use crate::kernels::conv3x3::{self as conv_f32};
use crate::kernels::simd::{LANES_MAX, PK};
use crate::parallel::{run_row_bands, run_tasks, split, task_count, Band, Parallel, SharedRows, MAX_TASKS};
use crate::tensor::{Slab, SlabMut};

/// A 3x3 convolution with int8 weights `[cout][cin][3][3]` and per-output-channel scales.
#[derive(Clone, Copy, Debug)]
pub struct QuantConv3x3<'w> {
    /// Shape, stride and bias (its `weight` is not read).
    pub conv: Conv3x3<'w>,
    pub values: &'w [i8],
    pub scales: &'w [f32],
    /// `[cout]` (square convolutions): `out[co] += diag[co] * x[co]` at the centre tap, in f32,
    /// for diagonal centre taps kept out of `values` (see `matchgs_weights::convert::to_mgw`).
    pub diag: Option<&'w [f32]>,
}

/// Runs the int8 convolution `q` when given and `be` has an integer kernel ([`supported`]), else
/// the f32 convolution `conv` ([`conv3x3_rows_with`](conv_f32::conv3x3_rows_with)); `scratch`
/// must fit both ([`scratch_len`] and the f32 one).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3_any(
    be: Kernels,
    par: &dyn Parallel,
    conv: &Conv3x3,
    q: Option<&QuantConv3x3>,
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    match q {
        Some(q) if supported(be) => conv3x3_int8_rows(be, par, q, input, out, act, a, b, scratch),
        _ => conv_f32::conv3x3_rows_with(be, par, conv, input, out, act, a, b, scratch),
    }
}

/// A convolution's weights packed once for whichever kernel [`conv3x3_any`] would run, so that a
/// caller running many row ranges (the streamed FPN bands) packs once.
pub(crate) enum PackedAny<'s> {
    F32(conv_f32::Packed<'s>),
    Int8(PackedI8<'s>),
}

/// Packs `conv` (or `q`, as [`conv3x3_any`] chooses) into the front of `scratch`; returns the
/// packing and the rest. A caller packing several convolutions into one scratch needs the sum
/// of their [`scratch_len`]s (and the f32 ones), each with its tasks.
pub(crate) fn pack_any<'s>(
    be: Kernels,
    conv: &Conv3x3,
    q: Option<&QuantConv3x3>,
    scratch: &'s mut [f32],
) -> Result<(PackedAny<'s>, &'s mut [f32]), Error> {
    pack_any_algo(be, conv_f32::Algo::Auto, conv, q, scratch)
}

/// [`pack_any`] with the f32 algorithm `algo` (its scratch: `conv3x3::scratch_len_algo`).
pub(crate) fn pack_any_algo<'s>(
    be: Kernels,
    algo: conv_f32::Algo,
    conv: &Conv3x3,
    q: Option<&QuantConv3x3>,
    scratch: &'s mut [f32],
) -> Result<(PackedAny<'s>, &'s mut [f32]), Error> {
    match q {
        Some(q) if supported(be) => pack(q, scratch).map(|(p, rest)| (PackedAny::Int8(p), rest)),
        _ => conv_f32::pack(be, algo, conv, scratch).map(|(p, rest)| (PackedAny::F32(p), rest)),
    }
}

/// Scratch for [`pack_any`]-ing every convolution `(cin, cout, in_w, stride)` of `convs` into one
/// buffer and then running them one at a time with up to `tasks` tasks: every packing (for
/// either kernel) plus the largest task scratch.
pub(crate) fn scratch_len_packed_together(convs: &[(usize, usize, usize, usize)], tasks: usize) -> usize {
    scratch_len_packed_together_algo(conv_f32::Algo::Auto, convs, tasks)
}

/// [`scratch_len_packed_together`] for [`pack_any_algo`] with `algo`.
pub(crate) fn scratch_len_packed_together_algo(
    algo: conv_f32::Algo,
    convs: &[(usize, usize, usize, usize)],
    tasks: usize,
) -> usize {
    use conv_f32::{packed_len_algo, task_len_algo};
    let packs: usize =
        convs.iter().map(|&(ci, co, _, s)| packed_len_algo(algo, ci, co, s).max(shared_len(ci, co))).sum();
    let task = convs.iter().map(|&(ci, co, w, s)| task_len_algo(algo, ci, co, w, s).max(task_len(ci, co, w, s))).max();
    packs + tasks.clamp(1, MAX_TASKS) * task.unwrap_or(0)
}

/// [`conv3x3_any`] with weights from [`pack_any`] (for the same `conv`, `q` and `be`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3_any_packed(
    be: Kernels,
    par: &dyn Parallel,
    conv: &Conv3x3,
    q: Option<&QuantConv3x3>,
    packed: &PackedAny,
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    match (packed, q) {
        (PackedAny::Int8(p), Some(q)) => conv3x3_int8_rows_packed(be, par, q, p, input, out, act, a, b, scratch),
        (PackedAny::F32(p), _) => conv_f32::conv3x3_rows_packed(be, par, conv, p, input, out, act, a, b, scratch),
        (PackedAny::Int8(_), None) => Err(internal("int8 packing without int8 weights")),
    }
}

/// The int8 data of a loaded tensor, if it is stored as int8.
pub(crate) fn quant_of<'w>(
    conv: Conv3x3<'w>,
    data: matchgs_weights::TensorData<'w>,
    diag: Option<&'w [f32]>,
) -> Option<QuantConv3x3<'w>> {
    match data {
        matchgs_weights::TensorData::I8 { values, scales } => Some(QuantConv3x3 { conv, values, scales, diag }),
        _ => None,
    }
}

/// Output columns per row buffer, rounded up so that the vector kernels store whole vectors.
fn padded_width(ow: usize) -> usize {
    ow.div_ceil(LANES_MAX) * LANES_MAX
}

fn shared_len(cin: usize, cout: usize) -> usize {
    let cq = cin.div_ceil(4);
    let blocks = cout.div_ceil(PK);
    // Packed weights (bytes, as f32 words), then per padded channel: 3 row sums (i32) and the
    // combined scale.
    blocks * 9 * cq * PK + blocks * PK * 4
}

fn task_len(cin: usize, cout: usize, in_w: usize, stride: usize) -> usize {
    let ow = if in_w == 0 { 0 } else { (in_w - 1) / stride.max(1) + 1 };
    // Staged rows (bytes, as f32 words), the row buffer, the combined scales.
    3 * cin.div_ceil(4) * stage_geometry(in_w, stride).0 + cout * padded_width(ow) + cout.div_ceil(PK) * PK
}

/// f32 elements of scratch [`conv3x3_int8_rows`] needs for up to `tasks` tasks.
pub fn scratch_len(cin: usize, cout: usize, in_w: usize, stride: usize, tasks: usize) -> usize {
    shared_len(cin, cout) + tasks.clamp(1, MAX_TASKS) * task_len(cin, cout, in_w, stride)
}

/// Minimum and maximum (both starting at 0) of channels `[c0, c1)` of `input` rows `[lo, hi)`.
fn min_max(be: Kernels, input: &Slab, c0: usize, c1: usize, lo: usize, hi: usize) -> Result<(f32, f32), Error> {
    // 16 running minima and maxima (vectorisable; the order does not matter for min and max).
    let (mut mins, mut maxs) = ([0.0f32; 16], [0.0f32; 16]);
    for ch in c0..c1 {
        for y in lo..hi {
            let row = input.row(ch, y).ok_or(internal("int8 conv input row"))?;
            quantize::min_max(be, row, &mut mins, &mut maxs);
        }
    }
    let min = mins.iter().fold(0.0f32, |m, &v| if v < m { v } else { m });
    let max = maxs.iter().fold(0.0f32, |m, &v| if v > m { v } else { m });
    Ok((min, max))
}

/// Zero point and scale of the activations in `input` rows `[lo, hi)`, the channels split into
/// `n` tasks (each leaves its minimum and maximum at the start of its scratch slot; merged in
/// task order, which cannot change a minimum or a maximum).
#[allow(clippy::too_many_arguments)]
fn activation_quant(
    be: Kernels,
    par: &dyn Parallel,
    n: usize,
    input: &Slab,
    lo: usize,
    hi: usize,
    scratch: &mut [f32],
    slot: usize,
) -> Result<(u8, f32), Error> {
    if slot < 2 {
        return Err(internal("int8 conv slot"));
    }
    run_tasks(par, n, scratch, slot, &|i, s| {
        let (c0, c1) = split(input.c, n, i);
        let (mn, mx) = min_max(be, input, c0, c1, lo, hi)?;
        s[0] = mn;
        s[1] = mx;
        Ok(())
    })?;
    let (mut min, mut max) = (0.0f32, 0.0f32);
    for s in scratch.chunks_exact(slot).take(n) {
        min = if s[0] < min { s[0] } else { min };
        max = if s[1] > max { s[1] } else { max };
    }
    Ok(asymmetric(min, max).map_or((0, 1.0), |(s, z)| (z, s)))
}

/// Computes absolute output rows `[a, b)` of `q` on `input` into `out` with backend `be` (which
/// must be [`supported`]), the rows split into tasks run by `par`; `scratch` of [`scratch_len`].
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_int8_rows(
    be: Kernels,
    par: &dyn Parallel,
    q: &QuantConv3x3,
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    let (packed, rest) = pack(q, scratch)?;
    conv3x3_int8_rows_packed(be, par, q, &packed, input, out, act, a, b, rest)
}

/// Weights packed for the integer kernels: panels `[cb][tap][g][m][4]` (output channel
/// `cb * PK + m`, input channels `4g .. 4g + 4`, zero padded), per padded output channel the
/// sums of each kernel row's weights, and the weight scales.
pub(crate) struct PackedI8<'s> {
    wq: &'s [i8],
    wsum: &'s [i32],
    scales: &'s [f32],
}

/// Packs `q` into the front of `scratch`; returns the packing and the rest (the tasks' scratch).
pub(crate) fn pack<'s>(q: &QuantConv3x3, scratch: &'s mut [f32]) -> Result<(PackedI8<'s>, &'s mut [f32]), Error> {
    let (cin, cout) = (q.conv.cin, q.conv.cout);
    if q.values.len() != cout * cin * 9
        || q.scales.len() != cout
        || q.diag.is_some_and(|d| d.len() != cout || cin != cout)
    {
        return Err(internal("int8 conv weights"));
    }
    let shared = shared_len(cin, cout);
    if scratch.len() < shared {
        return Err(internal("int8 conv scratch smaller than scratch_len"));
    }
    let (packed, rest) = scratch.split_at_mut(shared);
    let cq = cin.div_ceil(4);
    let blocks = cout.div_ceil(PK);
    let (wq, meta) = packed.split_at_mut(blocks * 9 * cq * PK);
    let (wsum, scales) = meta.split_at_mut(blocks * PK * 3);
    let wq: &mut [i8] = bytemuck::cast_slice_mut(wq);
    let wsum: &mut [i32] = bytemuck::cast_slice_mut(wsum);
    wq.iter_mut().for_each(|v| *v = 0);
    wsum.iter_mut().for_each(|v| *v = 0);
    scales.iter_mut().for_each(|v| *v = 0.0);
    for (co, (src, &s)) in q.values.chunks_exact(cin * 9).zip(q.scales).enumerate() {
        let (cb, m) = (co / PK, co % PK);
        for (ci, taps) in src.chunks_exact(9).enumerate() {
            let (g, l) = (ci / 4, ci % 4);
            for (tap, &v) in taps.iter().enumerate() {
                if let Some(d) = wq.get_mut((((cb * 9 + tap) * cq + g) * PK + m) * 4 + l) {
                    *d = v;
                }
                if let Some(w) = wsum.get_mut(co * 3 + tap / 3) {
                    *w += v as i32;
                }
            }
        }
        if let Some(d) = scales.get_mut(co) {
            *d = s;
        }
    }
    Ok((PackedI8 { wq, wsum, scales }, rest))
}

/// [`conv3x3_int8_rows`] with the weights already packed by [`pack`] and `scratch` its rest.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3_int8_rows_packed(
    be: Kernels,
    par: &dyn Parallel,
    q: &QuantConv3x3,
    packed: &PackedI8,
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    let conv = &q.conv;
    let (cin, cout, s) = (conv.cin, conv.cout, conv.stride);
    if !supported(be) {
        return Err(internal("int8 conv on a backend without an integer kernel"));
    }
    if !check_rows(conv, input, out, a, b)? {
        return Ok(());
    }
    let (lo, hi) = conv.input_rows(a, b, input.h);
    let n = task_count(par, b - a);
    let slot = task_len(cin, cout, input.w, s);
    if scratch.len() < n * slot {
        return Err(internal("int8 conv scratch smaller than scratch_len"));
    }
    let (z, sx) = activation_quant(be, par, n, input, lo, hi, scratch, slot)?;
    let cq = cin.div_ceil(4);
    let (rs, offs) = stage_geometry(input.w, s);
    let out_rows = SharedRows::new(out);
    run_row_bands(par, n, &out_rows, a, b, scratch, slot, &|slot, band| {
        let (stage, rest) = slot.split_at_mut(3 * cq * rs);
        let (cscale, row) = rest.split_at_mut(cout.div_ceil(PK) * PK);
        // s_x * s_w[co] (0 for the padding channels).
        for (c, &w) in cscale.iter_mut().zip(packed.scales) {
            *c = sx * w;
        }
        let stage: &mut [u8] = bytemuck::cast_slice_mut(stage);
        let ctx = Rows { be, q, input, packed, cscale, z, inv: 1.0 / sx, rs, offs };
        band_rows(be, &ctx, band, act, stage, row)
    })
}

struct Rows<'a> {
    be: Kernels,
    q: &'a QuantConv3x3<'a>,
    input: &'a Slab<'a>,
    packed: &'a PackedI8<'a>,
    cscale: &'a [f32],
    z: u8,
    inv: f32,
    rs: usize,
    offs: [usize; 3],
}

/// One task's band: per output row, stage (quantize) the input rows it needs into a ring of
/// three, run the row kernel into `row` (`[cout][padded ow]`, before the activation), then apply
/// the activation while copying out.
fn band_rows(be: Kernels, c: &Rows, band: &mut Band, act: Act, stage: &mut [u8], row: &mut [f32]) -> Result<(), Error> {
    let conv = &c.q.conv;
    let (cin, cout, s) = (conv.cin, conv.cout, conv.stride);
    let (ih, ow) = (c.input.h, conv.out_size(c.input.w));
    let owp = padded_width(ow);
    let cq = cin.div_ceil(4);
    let rlen = cq * c.rs * 4;
    let row = row.get_mut(..cout * owp).ok_or(internal("int8 conv row buffer"))?;
    let mut ring = StageRing::new();
    let (y0, y1) = band.range();
    for y in y0..y1 {
        let (rows, ky0, ky1) = ring.rows(y, s, ih, rlen, &mut |slot, iy| {
            let dst = stage.get_mut(slot * rlen..(slot + 1) * rlen).ok_or(internal("int8 conv stage"))?;
            stage_row(c, iy, dst)
        })?;
        let args = Conv3RowI8 {
            packed: c.packed.wq,
            stage,
            cq,
            cout,
            owp,
            cs: c.rs * 4,
            offs: c.offs,
            rows,
            ky0,
            ky1,
            z: c.z as i32,
            wsum: c.packed.wsum,
            cscale: c.cscale,
            bias: conv.bias,
        };
        run_row(be, &args, row)?;
        for (co, src) in row.chunks_exact(owp.max(1)).enumerate().take(cout) {
            let dst = band.row_mut(co, y).ok_or(internal("int8 conv output row"))?;
            match c.q.diag {
                Some(diag) => {
                    // The diagonal centre tap, in f32: input (co, y*s, x*s).
                    let d = diag.get(co).copied().ok_or(internal("int8 conv diag"))?;
                    let x = c.input.row(co, y * s).ok_or(internal("int8 conv centre row"))?;
                    if s == 1 {
                        quantize::epilogue(be, src, Some((d, x)), act, dst);
                    } else {
                        for ((o, &v), &xv) in dst.iter_mut().zip(src).zip(x.iter().step_by(s)) {
                            *o = act.apply(v + d * xv);
                        }
                    }
                }
                None => quantize::epilogue(be, src, None, act, dst),
            }
        }
    }
    Ok(())
}

/// Quantizes input row `iy` into the quad layout, padding (columns and channels) at the zero point.
fn stage_row(c: &Rows, iy: usize, dst: &mut [u8]) -> Result<(), Error> {
    dst.iter_mut().for_each(|v| *v = c.z);
    let (z, inv) = (c.z as f32, c.inv);
    let quant = |x: f32| quantize::quantize(x, inv, z);
    let conv = &c.q.conv;
    let w = c.input.w;
    let words: &mut [u32] = bytemuck::try_cast_slice_mut(dst).map_err(|_| internal("int8 stage alignment"))?;
    for (g, quad) in words.chunks_exact_mut(c.rs).enumerate().take(conv.cin.div_ceil(4)) {
        // The quad's channel rows; a missing channel (past cin) quantizes 0, the zero point.
        let mut src = [[].as_slice(); 4];
        for (l, s) in src.iter_mut().enumerate() {
            if 4 * g + l < conv.cin {
                *s = c.input.row(4 * g + l, iy).ok_or(internal("int8 conv input row"))?;
            }
        }
        let word = |k: usize| {
            let q = |l: usize| src[l].get(k).map_or(c.z as u32, |&v| quant(v));
            q(0) | q(1) << 8 | q(2) << 16 | q(3) << 24
        };
        let full = src.iter().all(|r| r.len() == w);
        if conv.stride == 2 && full {
            // Even columns first, then the odd ones after a zero-point column (see the f32 staging).
            let (even, odd) = quad.split_at_mut(c.offs[0]);
            for (parity, d) in [(0, even), (1, odd.get_mut(1..).unwrap_or(&mut []))] {
                let it = |l: usize| src[l].iter().skip(parity).step_by(2);
                for ((((d, &a), &b), &e), &f) in d.iter_mut().zip(it(0)).zip(it(1)).zip(it(2)).zip(it(3)) {
                    *d = quant(a) | quant(b) << 8 | quant(e) << 16 | quant(f) << 24;
                }
            }
        } else if conv.stride == 2 {
            let (even, odd) = quad.split_at_mut(c.offs[0]);
            for (k, d) in even.iter_mut().take(w.div_ceil(2)).enumerate() {
                *d = word(2 * k);
            }
            for (k, d) in odd.iter_mut().skip(1).take(w / 2).enumerate() {
                *d = word(2 * k + 1);
            }
        } else if full {
            // The hot case, written so that it vectorises.
            let d = quad.get_mut(1..1 + w).ok_or(internal("int8 stage row"))?;
            quantize::quantize_quads(c.be, src, inv, z, d);
        } else {
            for (k, d) in quad.iter_mut().skip(1).take(w).enumerate() {
                *d = word(k);
            }
        }
    }
    Ok(())
}
