//! 3x3 convolution, zero padding 1, stride 1 or 2, optional bias, fused activation.
//!
//! Works on row windows ([`Slab`]) so that callers can stream a map through a chain of
//! convolutions with small line buffers. Output row `y` reads input rows `y*s - 1 ..= y*s + 1`;
//! rows outside the map are zero. Every output value is
//! `bias + sum over (ci, ky, kx) in that order of w[co][ci][ky][kx] * x[ci][y*s+ky-1][x*s+kx-1]`.
//!
//! SIMD backends compute the same sum with fused multiply-adds in the order bias, (ky, ci, kx)
//! (kernel rows outermost), vectorised along output columns, from a register tile of output
//! channels and columns (AVX-512: 8 channels x 3 vectors of 16; `direct`). They
//! need caller scratch of [`scratch_len`] f32s ([`conv3x3_rows_with`]): the weights packed into
//! panels of 8 output channels (`[cout/PK][cin][9][PK]`, once per call, shared by the tasks) and,
//! per task, a ring of three staged input rows per channel, zero padded at both ends (stride 2:
//! split into even and odd columns), so that every tap of every column reads contiguous, in-bounds
//! lanes, plus one output row of every channel. Each output row is computed from its three input
//! rows alone, so results do not depend on how rows are banded or split into tasks
//! ([`crate::parallel`]). `kernels::int8::conv3x3` is the int8 variant.
//!
//! Stride-1 convolutions run by Winograd F(2x2, 3x3) (`conv3x3::winograd`) or F(4x4, 3x3)
//! (`conv3x3::winograd4`, 1.78x fewer multiplications again) where that is faster on the
//! backend ([`auto_algo`]; [`Algo`] forces any), each with its own packing and scratch (within
//! [`scratch_len`] for what `Auto` may choose, else [`scratch_len_algo`]). F(4x4)'s output rows
//! `4t .. 4t + 4` read input rows `4t - 1 ..= 4t + 4`: callers that stream a map in bands cut
//! them at multiples of 4 rows, else the partial tile rows at a slab's edge fall back to the
//! scalar kernel.

#[allow(unsafe_code)]
mod direct;
pub(crate) mod layer;
mod winograd;
mod winograd4;
#[allow(unsafe_code)]
mod winograd4_simd;
#[allow(unsafe_code)]
mod winograd_simd;

use self::direct::{conv3x3_row, Conv3Row};
pub use self::layer::Conv3x3;
use self::layer::{check_rows, stage_geometry, StageRing};
use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::{Backend, Kernels};
use crate::kernels::simd::PK;
use crate::parallel::{run_row_bands, task_count, Band, Parallel, Sequential, SharedRows, MAX_TASKS};
use crate::tensor::{Slab, SlabMut};

/// Computes output rows `[out.row0, out.row0 + out.rows)` of `conv` applied to `input`, with the
/// portable kernel (see [`conv3x3_rows`]).
pub fn conv3x3(conv: &Conv3x3, input: &Slab, out: &mut SlabMut, act: Act) -> Result<(), Error> {
    let (a, b) = (out.row0, out.row0 + out.rows);
    conv3x3_rows(conv, input, out, act, a, b)
}

/// f32 elements of scratch [`conv3x3_rows_with`] needs for a SIMD backend and up to `tasks`
/// parallel tasks: `cin` input channels of width `in_w`, `cout` output channels, stride 1 or 2
/// (the same for every backend): the packed weights, then per task a ring of three staged input
/// rows and one output row of every channel.
pub fn scratch_len(cin: usize, cout: usize, in_w: usize, stride: usize, tasks: usize) -> usize {
    packed_len_any(cin, cout, stride) + tasks.clamp(1, MAX_TASKS) * task_len_any(cin, cout, in_w, stride)
}

/// f32 elements of scratch [`conv3x3_rows_algo`] needs with `algo` (else as [`scratch_len`]):
/// [`scratch_len`] for [`Algo::Auto`], [`Algo::Direct`] and [`Algo::Winograd`], and at least
/// that for [`Algo::Winograd4`] (whose transformed weights and tiles take more room).
pub fn scratch_len_algo(algo: Algo, cin: usize, cout: usize, in_w: usize, stride: usize, tasks: usize) -> usize {
    packed_len_algo(algo, cin, cout, stride) + tasks.clamp(1, MAX_TASKS) * task_len_algo(algo, cin, cout, in_w, stride)
}

/// Floats [`pack`] takes off the front of the scratch for `algo` (any backend).
pub(crate) fn packed_len_algo(algo: Algo, cin: usize, cout: usize, stride: usize) -> usize {
    let any = packed_len_any(cin, cout, stride);
    if algo == Algo::Winograd4 && stride == 1 {
        any.max(winograd4::packed_len(cin, cout))
    } else {
        any
    }
}

/// Floats of one task's scratch for `algo` (any backend).
pub(crate) fn task_len_algo(algo: Algo, cin: usize, cout: usize, in_w: usize, stride: usize) -> usize {
    let any = task_len_any(cin, cout, in_w, stride);
    if algo == Algo::Winograd4 && stride == 1 {
        any.max(winograd4::task_len(cin, cout, in_w))
    } else {
        any
    }
}

/// Whether [`Algo::Auto`] may run a stride-1 `cin -> cout` convolution by F(4x4) on some backend
/// ([`auto_algo`]): [`scratch_len`] makes room for it only then, the same on every host.
fn auto_may_run_winograd4(cin: usize, cout: usize) -> bool {
    cin.saturating_mul(cout) < cin.saturating_add(cout).saturating_mul(80)
}

/// Floats [`pack`] takes off the front of the scratch, for the algorithms of [`scratch_len`].
pub(crate) fn packed_len_any(cin: usize, cout: usize, stride: usize) -> usize {
    let direct = packed_len(cin, cout);
    match (stride == 1, auto_may_run_winograd4(cin, cout)) {
        (true, true) => direct.max(winograd::packed_len(cin, cout)).max(winograd4::packed_len(cin, cout)),
        (true, false) => direct.max(winograd::packed_len(cin, cout)),
        _ => direct,
    }
}

/// Floats of one task's scratch, for either algorithm.
pub(crate) fn task_len_any(cin: usize, cout: usize, in_w: usize, stride: usize) -> usize {
    let direct = task_len(cin, cout, in_w, stride);
    match (stride == 1, auto_may_run_winograd4(cin, cout)) {
        (true, true) => direct.max(winograd::task_len(cin, cout, in_w)).max(winograd4::task_len(cin, cout, in_w)),
        (true, false) => direct.max(winograd::task_len(cin, cout, in_w)),
        _ => direct,
    }
}

/// How the SIMD backends compute a convolution (the scalar backend always runs the reference
/// order of [`reference()`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Algo {
    /// The fastest measured algorithm for the backend and shape ([`auto_algo`]).
    Auto,
    /// The direct kernel for both strides (to compare the two; benches and tests).
    Direct,
    /// Winograd for every stride-1 convolution (tests), the direct kernel for stride 2.
    Winograd,
    /// Winograd F(4x4, 3x3) (`conv3x3::winograd4`) for every stride-1 convolution, the direct
    /// kernel for stride 2. [`Algo::Auto`]'s choice on AVX2+FMA below a width ([`auto_algo`]);
    /// its scratch is [`scratch_len_algo`] (within [`scratch_len`] where `Auto` may choose it).
    /// Output rows `4t .. 4t + 4` (tile row `t`) all read input rows `4t - 1 ..= 4t + 4`: the bits do not depend on bands, tasks or
    /// the rows `[a, b)` asked for when the input slab holds those rows for every tile row
    /// touched; rows of tile rows it does not hold come from the scalar kernel (the slab must
    /// still hold the rows `[a, b)` read, [`Conv3x3::input_rows`]).
    Winograd4,
}

/// The kernel a SIMD backend runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Direct,
    Winograd2,
    Winograd4,
}

/// The algorithm [`Algo::Auto`] runs `conv` with on backend `be` ([`Algo::Direct`],
/// [`Algo::Winograd`] or [`Algo::Winograd4`]): the direct kernel for stride 2 and on the scalar
/// backend; on AVX2+FMA, Winograd F(4x4) for the stride-1 convolutions with `cin * cout / (cin +
/// cout) < 80` (its direct kernel reaches 63-80 % of the FMA peak, F(4x4) an effective 1.6-2.6x
/// the peak down to 32->32) and F(2x2) for wider ones (within 10-30 % of F(4x4)'s speed there,
/// with 16 transformed filters per pair of channels instead of 36; `docs/decisions.md`);
/// elsewhere F(2x2) where `cin * cout / (cin + cout) >= 40`, where the 16 products outweigh the
/// per-tile transforms (measured on AVX-512: 64->64 is 25 % slower than direct, 128->64 13 %
/// faster, 256->256 1.9x), else the direct kernel.
pub fn auto_algo(be: Kernels, conv: &Conv3x3) -> Algo {
    match kind_for(be, Algo::Auto, conv) {
        Kind::Direct => Algo::Direct,
        Kind::Winograd2 => Algo::Winograd,
        Kind::Winograd4 => Algo::Winograd4,
    }
}

fn kind_for(be: Kernels, algo: Algo, conv: &Conv3x3) -> Kind {
    if conv.stride != 1 || be.backend() == Backend::Scalar {
        return Kind::Direct;
    }
    match algo {
        Algo::Auto if be.backend() == Backend::Avx2Fma && auto_may_run_winograd4(conv.cin, conv.cout) => {
            Kind::Winograd4
        }
        Algo::Auto if conv.cin * conv.cout >= 40 * (conv.cin + conv.cout) => Kind::Winograd2,
        Algo::Auto | Algo::Direct => Kind::Direct,
        Algo::Winograd => Kind::Winograd2,
        Algo::Winograd4 => Kind::Winograd4,
    }
}

/// Weights packed by [`pack`] for one backend and algorithm.
pub(crate) struct Packed<'s> {
    w: &'s [f32],
    kind: Kind,
}

fn packed_len(cin: usize, cout: usize) -> usize {
    cout.div_ceil(PK) * PK * cin * 9
}

fn task_len(cin: usize, cout: usize, in_w: usize, stride: usize) -> usize {
    let out_w = if in_w == 0 { 0 } else { (in_w - 1) / stride.max(1) + 1 };
    3 * cin * stage_geometry(in_w, stride).0 + cout * out_w
}

/// Computes absolute output rows `[a, b)` (which `out` must hold) with the portable (scalar)
/// kernel on the calling thread. [`conv3x3_rows_with`] runs the SIMD kernels and tasks.
pub fn conv3x3_rows(
    conv: &Conv3x3,
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
) -> Result<(), Error> {
    conv3x3_rows_with(Kernels::SCALAR, &Sequential, conv, input, out, act, a, b, &mut [])
}

/// Computes absolute output rows `[a, b)` with backend `be`, the rows split into tasks run by
/// `par`. SIMD backends need `scratch` of at least [`scratch_len`] elements for `par.tasks()`
/// tasks (an error otherwise); the scalar one ignores it.
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_rows_with(
    be: Kernels,
    par: &dyn Parallel,
    conv: &Conv3x3,
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    conv3x3_rows_algo(be, Algo::Auto, par, conv, input, out, act, a, b, scratch)
}

/// [`conv3x3_rows_with`] with the SIMD algorithm chosen by `algo`.
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_rows_algo(
    be: Kernels,
    algo: Algo,
    par: &dyn Parallel,
    conv: &Conv3x3,
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    let (packed, rest) = pack(be, algo, conv, scratch)?;
    conv3x3_rows_packed(be, par, conv, &packed, input, out, act, a, b, rest)
}

/// Splits `scratch` into the weights packed for backend `be` (nothing for the scalar one) and the
/// rest (the tasks' scratch), so that a caller running many row ranges of one convolution packs
/// once.
pub(crate) fn pack<'s>(
    be: Kernels,
    algo: Algo,
    conv: &Conv3x3,
    scratch: &'s mut [f32],
) -> Result<(Packed<'s>, &'s mut [f32]), Error> {
    if be.backend() == Backend::Scalar {
        return Ok((Packed { w: &[], kind: Kind::Direct }, scratch));
    }
    if conv.weight.len() != conv.cout * conv.cin * 9 {
        return Err(internal("conv3x3 weight length"));
    }
    let kind = kind_for(be, algo, conv);
    if kind != Kind::Direct {
        let plen = match kind {
            Kind::Winograd4 => winograd4::packed_len(conv.cin, conv.cout),
            _ => winograd::packed_len(conv.cin, conv.cout),
        };
        if scratch.len() < plen {
            return Err(internal("conv3x3 scratch smaller than scratch_len_algo"));
        }
        let (packed, rest) = scratch.split_at_mut(plen);
        match kind {
            Kind::Winograd4 => winograd4::pack(be, conv, packed)?,
            _ => winograd::pack(be, conv, packed)?,
        }
        return Ok((Packed { w: packed, kind }, rest));
    }
    let plen = packed_len(conv.cin, conv.cout);
    if scratch.len() < plen {
        return Err(internal("conv3x3 scratch smaller than scratch_len"));
    }
    let (packed, rest) = scratch.split_at_mut(plen);
    let cin = conv.cin;
    // Panels [cb][ci][tap][m], zero past cout.
    for (cb, panel) in packed.chunks_exact_mut(cin * 9 * PK).enumerate() {
        for (ci, taps) in panel.chunks_exact_mut(9 * PK).enumerate() {
            for (tap, lanes) in taps.chunks_exact_mut(PK).enumerate() {
                for (m, v) in lanes.iter_mut().enumerate() {
                    *v = conv.weight.get(((cb * PK + m) * cin + ci) * 9 + tap).copied().unwrap_or(0.0);
                }
            }
        }
    }
    Ok((Packed { w: packed, kind: Kind::Direct }, rest))
}

/// [`conv3x3_rows_with`] with the weights already packed by [`pack`] and `scratch` its rest.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3_rows_packed(
    be: Kernels,
    par: &dyn Parallel,
    conv: &Conv3x3,
    packed: &Packed,
    input: &Slab,
    out: &mut SlabMut,
    act: Act,
    a: usize,
    b: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    if conv.weight.len() != conv.cout * conv.cin * 9 {
        return Err(internal("conv3x3 weight length"));
    }
    if !check_rows(conv, input, out, a, b)? {
        return Ok(());
    }
    match packed.kind {
        Kind::Winograd2 => return winograd::rows_packed(be, par, conv, packed.w, input, out, act, a, b, scratch),
        Kind::Winograd4 => return winograd4::rows_packed(be, par, conv, packed.w, input, out, act, a, b, scratch),
        Kind::Direct => {}
    }
    let packed = packed.w;
    let n = task_count(par, b - a);
    let shared = SharedRows::new(out);
    match be.backend() {
        Backend::Scalar => run_row_bands(par, n, &shared, a, b, &mut [], 0, &|_, band| scalar(conv, input, band, act)),
        _ => {
            if packed.len() < packed_len(conv.cin, conv.cout) {
                return Err(internal("conv3x3 packed weights"));
            }
            let (rs, _) = stage_geometry(input.w, conv.stride);
            let slot = task_len(conv.cin, conv.cout, input.w, conv.stride);
            if scratch.len() < n * slot {
                return Err(internal("conv3x3 scratch smaller than scratch_len"));
            }
            run_row_bands(par, n, &shared, a, b, scratch, slot, &|slot, band| {
                let (stage, row) = slot.split_at_mut(3 * conv.cin * rs);
                simd_rows(be, conv, packed, input, band, act, stage, row)
            })
        }
    }
}

/// The SIMD driver of one band: per output row, stages the input rows it needs (each input row
/// once, into a ring of three), runs the register-tiled row kernel into `row` and copies it out.
#[allow(clippy::too_many_arguments)]
fn simd_rows(
    be: Kernels,
    conv: &Conv3x3,
    packed: &[f32],
    input: &Slab,
    band: &mut Band,
    act: Act,
    stage: &mut [f32],
    row: &mut [f32],
) -> Result<(), Error> {
    let (cin, cout, s) = (conv.cin, conv.cout, conv.stride);
    let (iw, ih) = (input.w, input.h);
    let ow = conv.out_size(iw);
    let (rs, offs) = stage_geometry(iw, s);
    let row = row.get_mut(..cout * ow).ok_or(internal("conv3x3 row buffer"))?;
    let mut ring = StageRing::new();
    let (y0, y1) = band.range();
    let slot_len = cin * rs;
    for y in y0..y1 {
        let (rows, ky0, ky1) = ring.rows(y, s, ih, slot_len, &mut |slot, iy| {
            let dst = stage.get_mut(slot * slot_len..(slot + 1) * slot_len).ok_or(internal("conv3x3 slot"))?;
            for (ci, d) in dst.chunks_exact_mut(rs).enumerate() {
                let src = input.row(ci, iy).ok_or(internal("conv3x3 input row"))?;
                stage_row(src, d, s, offs[0]);
            }
            Ok(())
        })?;
        let args = Conv3Row { packed, stage, cin, cout, ow, cs: rs, offs, rows, ky0, ky1, bias: conv.bias, act };
        conv3x3_row(be, &args, row, 0, ow)?;
        for (co, src) in row.chunks_exact(ow.max(1)).enumerate().take(cout) {
            band.row_mut(co, y).ok_or(internal("conv3x3 output row"))?.copy_from_slice(src);
        }
    }
    Ok(())
}

/// Writes one staged row: stride 1 `[0, src..., 0...]`; stride 2 `[src[0], src[2], ..., 0... |
/// 0, src[1], src[3], ..., 0...]` with the odd half starting at `odd`.
fn stage_row(src: &[f32], d: &mut [f32], stride: usize, odd: usize) {
    d.iter_mut().for_each(|v| *v = 0.0);
    if stride == 2 {
        let (even, rest) = d.split_at_mut(odd.min(d.len()));
        for (e, &v) in even.iter_mut().zip(src.iter().step_by(2)) {
            *e = v;
        }
        for (o, &v) in rest.iter_mut().skip(1).zip(src.iter().skip(1).step_by(2)) {
            *o = v;
        }
    } else if let Some(dst) = d.get_mut(1..1 + src.len()) {
        dst.copy_from_slice(src);
    }
}

/// Output channels computed together (interleaved accumulators).
const NB: usize = 4;
/// Output pixels per accumulator chunk.
const CHUNK: usize = 64;

fn scalar(conv: &Conv3x3, input: &Slab, out: &mut Band, act: Act) -> Result<(), Error> {
    let (cin, cout, s) = (conv.cin, conv.cout, conv.stride);
    let (iw, ow, ih) = (input.w, conv.out_size(input.w), input.h);
    let (a, b) = out.range();
    let mut acc = [0.0f32; NB * CHUNK];
    for y in a..b {
        let mut co0 = 0;
        while co0 < cout {
            let nb = NB.min(cout - co0);
            let mut x0 = 0;
            while x0 < ow {
                let x1 = (x0 + CHUNK).min(ow);
                let n = x1 - x0;
                // Bias.
                let mut b4 = [0.0f32; NB];
                if let Some(bias) = conv.bias {
                    for (k, v) in b4.iter_mut().enumerate().take(nb) {
                        *v = bias.get(co0 + k).copied().unwrap_or(0.0);
                    }
                }
                for px in acc.chunks_exact_mut(NB).take(n) {
                    px.copy_from_slice(&b4);
                }
                for ci in 0..cin {
                    for ky in 0..3usize {
                        let iy = (y * s + ky) as isize - 1;
                        if iy < 0 || iy as usize >= ih {
                            continue;
                        }
                        let row = input.row(ci, iy as usize).ok_or(internal("conv3x3 input row"))?;
                        for kx in 0..3usize {
                            let mut w4 = [0.0f32; NB];
                            for (k, v) in w4.iter_mut().enumerate().take(nb) {
                                let idx = (((co0 + k) * cin + ci) * 3 + ky) * 3 + kx;
                                *v = conv.weight.get(idx).copied().unwrap_or(0.0);
                            }
                            // Output x reads input x*s + kx - 1; keep it inside [0, iw).
                            let xs = if kx == 0 { x0.max(1) } else { x0 };
                            let mut xe = x1;
                            while xe > xs && (xe - 1) * s + kx > iw {
                                xe -= 1;
                            }
                            if xs >= xe {
                                continue;
                            }
                            let start = xs * s + kx - 1;
                            let accs = acc.chunks_exact_mut(NB).skip(xs - x0).take(xe - xs);
                            if s == 1 {
                                let src = row.get(start..start + (xe - xs)).ok_or(internal("conv3x3 row"))?;
                                for (px, &v) in accs.zip(src) {
                                    px[0] += w4[0] * v;
                                    px[1] += w4[1] * v;
                                    px[2] += w4[2] * v;
                                    px[3] += w4[3] * v;
                                }
                            } else {
                                let src = row.get(start..).ok_or(internal("conv3x3 row"))?;
                                for (px, &v) in accs.zip(src.iter().step_by(2)) {
                                    px[0] += w4[0] * v;
                                    px[1] += w4[1] * v;
                                    px[2] += w4[2] * v;
                                    px[3] += w4[3] * v;
                                }
                            }
                        }
                    }
                }
                for k in 0..nb {
                    let orow = out.row_mut(co0 + k, y).ok_or(internal("conv3x3 output row"))?;
                    let dst = orow.get_mut(x0..x1).ok_or(internal("conv3x3 output row"))?;
                    for (d, px) in dst.iter_mut().zip(acc.chunks_exact(NB)) {
                        *d = act.apply(px[k]);
                    }
                }
                x0 = x1;
            }
            co0 += nb;
        }
    }
    Ok(())
}

/// Direct, unoptimised reference used by tests: whole map in, whole map out.
pub fn reference(conv: &Conv3x3, input: &[f32], h: usize, w: usize, out: &mut [f32], act: Act) -> Result<(), Error> {
    let (oh, ow) = (conv.out_size(h), conv.out_size(w));
    if input.len() < conv.cin * h * w || out.len() < conv.cout * oh * ow {
        return Err(internal("reference conv sizes"));
    }
    for co in 0..conv.cout {
        for y in 0..oh {
            for x in 0..ow {
                let mut v = conv.bias.and_then(|b| b.get(co).copied()).unwrap_or(0.0);
                for ci in 0..conv.cin {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let iy = (y * conv.stride + ky) as isize - 1;
                            let ix = (x * conv.stride + kx) as isize - 1;
                            if iy < 0 || ix < 0 || iy as usize >= h || ix as usize >= w {
                                continue;
                            }
                            let wv = conv.weight.get(((co * conv.cin + ci) * 3 + ky) * 3 + kx).copied().unwrap_or(0.0);
                            let xv = input.get((ci * h + iy as usize) * w + ix as usize).copied().unwrap_or(0.0);
                            v += wv * xv;
                        }
                    }
                }
                if let Some(o) = out.get_mut((co * oh + y) * ow + x) {
                    *o = act.apply(v);
                }
            }
        }
    }
    Ok(())
}
