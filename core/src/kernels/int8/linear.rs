//! Linear products `y[t] = act(W x[t] + b)` with int8 weights and 8-bit activations quantized
//! per token, for the coarse transformer's MLP.
//!
//! Weights are symmetric int8 per output channel (`W[o][c] = q[o][c] * s_w[o]`, as stored in
//! `.mgw` files). Each token `t` (one input row) is quantized on its own, asymmetrically as in
//! [`int8::conv3x3`](super::conv3x3): the range `[min(0, min x_t), max(0, max x_t)]` onto
//! 0..=255, `u = round(x / s_t) + z_t`. Per-token scales follow each token's own range, so one
//! large token does not coarsen the others, and no result depends on how tokens are tiled or split
//! into tasks. The integer sums `acc[o][t] = sum_c q[o][c] * u[t][c]` are exact, then
//!
//! `y[t][o] = act((acc - z_t * sum_c q[o][c]) * (s_t * s_w[o]) + b[o])` (in f32, in that order;
//! `acc` and `z_t * sum q` are exact in f32 up to `k = 516`, rounded the same way on every backend
//! beyond).
//!
//! The integer sums run on the int8 3x3 row kernel of every backend (and its scalar twin), used as
//! a 1x3 "convolution" over three segments of the input: with `cq = ceil(k / 12)` channel quads
//! per segment, tap `kx` and quad `g` multiply input channels `4 (kx cq + g) .. + 4` (zero weights
//! past `k`). The staged tokens are words `[3 cq][owp]` (quad `j` of token `t` at `j * owp + t`),
//! so tap `kx` reads columns `kx * cq * owp + t`: one kernel row, three taps, the kernel unchanged.
//! Its weight panels keep room for nine taps, of which this uses three.

use super::quantize::{self, asymmetric, ChannelScale};
use super::row::{run_row, Conv3RowI8};
use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::backend::Kernels;
use crate::kernels::simd::{LANES_MAX, PK};

/// A linear layer `[n][k]` with int8 weights and per-output-channel scales.
#[derive(Clone, Copy, Debug)]
pub struct QuantLinear<'w> {
    pub values: &'w [i8],
    pub scales: &'w [f32],
    pub n: usize,
    pub k: usize,
}

impl<'w> QuantLinear<'w> {
    /// The `[n][k]` int8 weights of a stored tensor, if it is stored as int8.
    pub fn of(data: matchgs_weights::TensorData<'w>, n: usize, k: usize) -> Option<QuantLinear<'w>> {
        match data {
            matchgs_weights::TensorData::I8 { values, scales } => Some(QuantLinear { values, scales, n, k }),
            _ => None,
        }
    }
}

/// Channel quads per segment (three segments cover `k`).
fn quads(k: usize) -> usize {
    k.div_ceil(12)
}

/// Tokens computed per tile for `nt` tokens: whole vectors of the widest backend.
fn padded_tokens(nt: usize) -> usize {
    nt.div_ceil(LANES_MAX) * LANES_MAX
}

/// f32 words [`pack`] writes for an `n x k` layer: the weight panels (bytes), then per padded
/// output channel three row sums (i32), the weight scale and a unit scale.
pub fn packed_len(n: usize, k: usize) -> usize {
    let blocks = n.div_ceil(PK);
    blocks * 9 * quads(k) * PK + blocks * PK * 5
}

/// f32 words of scratch [`tile`] needs for up to `nt` tokens of an `n x k` layer: the staged
/// tokens, the `[n][owp]` output and three per-token parameters.
pub fn tile_len(n: usize, k: usize, nt: usize) -> usize {
    let owp = padded_tokens(nt);
    3 * quads(k) * (owp + 1) + n * owp + 3 * owp
}

/// Packs `q` into `out` ([`packed_len`] words).
pub fn pack(q: &QuantLinear, out: &mut [f32]) -> Result<(), Error> {
    let (n, k) = (q.n, q.k);
    if q.values.len() != n * k || q.scales.len() != n || n == 0 || k == 0 {
        return Err(internal("int8 linear weights"));
    }
    let out = out.get_mut(..packed_len(n, k)).ok_or(internal("int8 linear packing smaller than packed_len"))?;
    let cq = quads(k);
    let blocks = n.div_ceil(PK);
    let (wq, meta) = out.split_at_mut(blocks * 9 * cq * PK);
    let (wsum, meta) = meta.split_at_mut(blocks * PK * 3);
    let (scales, ones) = meta.split_at_mut(blocks * PK);
    let wq: &mut [i8] = bytemuck::cast_slice_mut(wq);
    let wsum: &mut [i32] = bytemuck::cast_slice_mut(wsum);
    wq.iter_mut().for_each(|v| *v = 0);
    wsum.iter_mut().for_each(|v| *v = 0);
    scales.iter_mut().for_each(|v| *v = 0.0);
    ones.iter_mut().for_each(|v| *v = 1.0);
    for (o, (row, &s)) in q.values.chunks_exact(k).zip(q.scales).enumerate() {
        let (cb, m) = (o / PK, o % PK);
        let mut sum = 0i32;
        // Quad j = kx * cq + g (channels 4j..4j+4) is quad g of segment kx (tap 3 + kx of kernel
        // row 1).
        for (j, quad) in row.chunks(4).enumerate() {
            let (kx, g) = (j / cq, j % cq);
            let at = (((cb * 9 + 3 + kx) * cq + g) * PK + m) * 4;
            let dst = wq.get_mut(at..at + quad.len()).ok_or(internal("int8 linear pack"))?;
            for (d, &v) in dst.iter_mut().zip(quad) {
                *d = v;
                sum += *d as i32;
            }
        }
        *wsum.get_mut(o * 3 + 1).ok_or(internal("int8 linear pack"))? = sum;
        *scales.get_mut(o).ok_or(internal("int8 linear pack"))? = s;
    }
    Ok(())
}

/// A packing read back from [`pack`]'s words.
#[derive(Clone, Copy)]
pub struct PackedLinear<'p> {
    wq: &'p [i8],
    wsum: &'p [i32],
    scales: &'p [f32],
    ones: &'p [f32],
    n: usize,
    k: usize,
}

impl<'p> PackedLinear<'p> {
    /// Views `words` written by [`pack`] for an `n x k` layer.
    pub fn view(words: &'p [f32], n: usize, k: usize) -> Result<PackedLinear<'p>, Error> {
        let words = words.get(..packed_len(n, k)).ok_or(internal("int8 linear packing smaller than packed_len"))?;
        let blocks = n.div_ceil(PK);
        let (wq, meta) = words.split_at(blocks * 9 * quads(k) * PK);
        let (wsum, meta) = meta.split_at(blocks * PK * 3);
        let (scales, ones) = meta.split_at(blocks * PK);
        Ok(PackedLinear { wq: bytemuck::cast_slice(wq), wsum: bytemuck::cast_slice(wsum), scales, ones, n, k })
    }
}

/// Where a tile's `nt` input tokens (of `k` channels) are.
#[derive(Clone, Copy)]
pub enum Tokens<'a> {
    /// `x[t * k + c]`.
    Rows(&'a [f32]),
    /// `x[c * ld + t]` (a previous [`tile`]'s output, `ld` its `owp`).
    Columns(&'a [f32], usize),
}

/// The product for `nt` tokens: returns `(out, owp)`, the output channel-major in `scratch`
/// (`out[o * owp + t]`; the padding tokens `nt..owp` hold `act(b[o])`); `scratch` of [`tile_len`].
/// `be` must have an integer kernel ([`supported`](super::row::supported)).
pub fn tile<'s>(
    be: Kernels,
    p: &PackedLinear,
    x: Tokens,
    nt: usize,
    bias: Option<&[f32]>,
    act: Act,
    scratch: &'s mut [f32],
) -> Result<(&'s mut [f32], usize), Error> {
    let (n, k) = (p.n, p.k);
    if bias.is_some_and(|b| b.len() < n) {
        return Err(internal("int8 linear bias shorter than the output"));
    }
    let owp = padded_tokens(nt);
    let cq = quads(k);
    let scratch = scratch.get_mut(..tile_len(n, k, nt)).ok_or(internal("int8 linear scratch smaller than tile_len"))?;
    let (stage, rest) = scratch.split_at_mut(3 * cq * owp);
    let (token, rest) = rest.split_at_mut(3 * cq);
    let (out, params) = rest.split_at_mut(n * owp);
    let (scale, rest) = params.split_at_mut(owp);
    let (zero, inv) = rest.split_at_mut(owp);
    let words: &mut [u32] = bytemuck::cast_slice_mut(stage);
    let token: &mut [u32] = bytemuck::cast_slice_mut(token);
    quantize_tokens(be, x, nt, k, owp, [scale, zero, inv], token, words)?;
    let args = Conv3RowI8 {
        packed: p.wq,
        stage: bytemuck::cast_slice(words),
        cq,
        cout: n,
        owp,
        cs: owp * 4,
        offs: [0, cq * owp, 2 * cq * owp],
        rows: [0; 3],
        ky0: 1,
        ky1: 2,
        z: 0,
        wsum: p.wsum,
        cscale: p.ones,
        bias: None,
    };
    run_row(be, &args, out)?;
    for (o, row) in out.chunks_exact_mut(owp).enumerate() {
        let ws = p.wsum.get(o * 3 + 1).copied().ok_or(internal("int8 linear sums"))? as f32;
        let sw = p.scales.get(o).copied().ok_or(internal("int8 linear scales"))?;
        let b = bias.and_then(|b| b.get(o).copied()).unwrap_or(0.0);
        quantize::token_epilogue(be, row, ChannelScale { ws, sw, b }, scale, zero, act);
    }
    Ok((out, owp))
}

/// Each token's scale, zero point and inverse scale (`params` = `[scale, zero, inv]`, `[owp]`
/// each; all 0 for tokens past `nt` and for all-zero tokens, whose quads are then 0) and its
/// quantized quads into `words` (`[3 cq][owp]`, padding bytes 0: their weights are 0); `token`
/// holds one token's `3 cq` quads.
#[allow(clippy::too_many_arguments)]
fn quantize_tokens(
    be: Kernels,
    x: Tokens,
    nt: usize,
    k: usize,
    owp: usize,
    params: [&mut [f32]; 3],
    token: &mut [u32],
    words: &mut [u32],
) -> Result<(), Error> {
    let [scale, zero, inv] = params;
    let (mins, maxs) = (&mut *scale, &mut *zero);
    mins.iter_mut().for_each(|v| *v = 0.0);
    maxs.iter_mut().for_each(|v| *v = 0.0);
    match x {
        Tokens::Rows(xs) => {
            let xs = xs.get(..nt * k).ok_or(internal("int8 linear input"))?;
            for ((row, mn), mx) in xs.chunks_exact(k).zip(mins.iter_mut()).zip(maxs.iter_mut()) {
                let (mut m16, mut x16) = ([0.0f32; 16], [0.0f32; 16]);
                quantize::min_max(be, row, &mut m16, &mut x16);
                *mn = m16.iter().fold(0.0f32, |m, &v| if v < m { v } else { m });
                *mx = x16.iter().fold(0.0f32, |m, &v| if v > m { v } else { m });
            }
        }
        Tokens::Columns(xs, ld) => {
            if ld < nt || xs.len() < (k - 1) * ld + nt {
                return Err(internal("int8 linear input"));
            }
            for row in xs.chunks(ld).take(k) {
                quantize::min_max_columns(be, row.get(..nt).unwrap_or(&[]), mins, maxs);
            }
        }
    }
    // (min, max) -> (s, z, 1 / s) in place, as the int8 convolution quantizes.
    for ((mn, mx), iv) in scale.iter_mut().zip(zero.iter_mut()).zip(inv.iter_mut()) {
        (*mn, *mx, *iv) = asymmetric(*mn, *mx).map_or((0.0, 0.0, 0.0), |(s, z)| (s, z as f32, 1.0 / s));
    }
    words.iter_mut().for_each(|w| *w = 0);
    let (zero, inv) = (&*zero, &*inv);
    match x {
        Tokens::Rows(xs) => {
            let whole = k / 4;
            for (t, row) in xs.chunks_exact(k).take(nt).enumerate() {
                let (iv, z) = (inv[t], zero[t]);
                token.iter_mut().for_each(|w| *w = 0);
                quantize::quantize_words(be, row, iv, z, token);
                // The last partial quad.
                let tail = row.get(4 * whole..).unwrap_or(&[]);
                if let (Some(d), false) = (token.get_mut(whole), tail.is_empty()) {
                    *d = tail.iter().enumerate().fold(0, |w, (l, &v)| w | quantize::quantize(v, iv, z) << (8 * l));
                }
                for (j, &w) in token.iter().enumerate().take(k.div_ceil(4)) {
                    *words.get_mut(j * owp + t).ok_or(internal("int8 linear stage"))? = w;
                }
            }
        }
        Tokens::Columns(xs, ld) => {
            for (c, row) in xs.chunks(ld).take(k).enumerate() {
                let (j, l) = (c / 4, c % 4);
                let dst = words.get_mut(j * owp..j * owp + nt).ok_or(internal("int8 linear stage"))?;
                let src = row.get(..nt).unwrap_or(&[]);
                quantize::quantize_columns(be, src, inv, zero, 8 * l as u32, dst);
            }
        }
    }
    Ok(())
}
