//! The coarse transformer: `layer_count` aggregated-attention encoder layers
//! (`AG_RoPE_EncoderLayer` upstream), self or cross, with RoPE in the self layers when
//! `config.rope` is set.
//!
//! One update `x <- layer(x, source)` on token grids (`[H][W][C]`):
//! 1. `qa = depthwise_agg(x)`, `ka = maxpool(source)` (both `a x a`, stride `a`), each normalised by
//!    the same `norm1`;
//! 2. `q = qa Wq^T`, `k = ka Wk^T`, `v = ka Wv^T`; RoPE on `q` and `k` in self layers;
//! 3. per-head softmax attention with scale `1/sqrt(C/nhead)`, then `m = o Wmerge^T`;
//! 4. per token: `m` bilinearly upsampled by `a` (channels-last order), `h = LeakyReLU([x, m] W1^T)`,
//!    `x += norm2(h W2^T)`.
//!
//! In int8 files whose backend has an integer kernel, the two MLP products run on int8 weights
//! with activations quantized per token ([`linear_int8`]); everything else stays f32.
//!
//! A self layer updates both images with the same weights; a cross layer updates image 0 from
//! image 1 and then image 1 from the **already updated** image 0 (the reference's sequential
//! order). Updates run in place: everything a token's new value depends on besides the token
//! itself is computed from the aggregated grids before any token changes.

use matchgs_weights::{LayerKind, ModelConfig, WeightsFile};

use crate::arena::{mul, scratch_layout};
use crate::error::{internal, Error};
use crate::geometry::{max_of, ImageDims, ATTENTION_ROWS, MLP_TILE};
use crate::kernels::activation::{Act, LEAKY_SLOPE};
use crate::kernels::conv3x3_int8::supported;
use crate::kernels::depthwise::aggregate;
use crate::kernels::gemm::{linear, linear_prepacked, linear_with, pack_weights, packed_weights_len};
use crate::kernels::layernorm::layernorm;
use crate::kernels::linear_int8::{self, PackedLinear, QuantLinear, Tokens};
use crate::kernels::maxpool::maxpool;
use crate::kernels::softmax;
use crate::kernels::upsample::{taps, token_channels_last};
use crate::kernels::Kernels;
use crate::parallel::{run_chunks, task_count, Parallel};
use crate::rope;
use crate::weights::{name, Loader};

/// Weights of one encoder layer.
#[derive(Clone, Copy, Debug)]
pub struct LayerWeights<'a> {
    pub aggregate: &'a [f32],
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub merge: &'a [f32],
    pub mlp0: &'a [f32],
    pub mlp2: &'a [f32],
    /// `mlp0` and `mlp2` as stored when int8 (run by the integer kernel where the backend has one).
    pub mlp0_q: Option<QuantLinear<'a>>,
    pub mlp2_q: Option<QuantLinear<'a>>,
    pub norm1_w: &'a [f32],
    pub norm1_b: &'a [f32],
    pub norm2_w: &'a [f32],
    pub norm2_b: &'a [f32],
}

/// Loads (and checks) layer `i`.
pub(crate) fn load_layer<'s>(ld: &mut Loader<'s>, config: &ModelConfig, i: usize) -> Result<LayerWeights<'s>, Error> {
    let d = config.d_model as usize;
    let a = config.agg_size0 as usize;
    let hd = config.mlp_hidden as usize;
    let p = "loftr_coarse.layers";
    let (mlp0_name, mlp2_name) = (name!("{p}.{i}.mlp.0.weight"), name!("{p}.{i}.mlp.2.weight"));
    let (mlp0_q, mlp2_q) =
        (QuantLinear::of(ld.raw(&mlp0_name)?, hd, 2 * d), QuantLinear::of(ld.raw(&mlp2_name)?, d, hd));
    // The f32 MLP matrices are needed unless both run on the integer kernel.
    let (mlp0, mlp2) = ld.get_pair_unless_int8((&mlp0_name, &[hd, 2 * d]), (&mlp2_name, &[d, hd]))?;
    Ok(LayerWeights {
        mlp0_q,
        mlp2_q,
        aggregate: ld.get(&name!("{p}.{i}.aggregate.weight"), &[d, 1, a, a])?,
        q: ld.get(&name!("{p}.{i}.q_proj.weight"), &[d, d])?,
        k: ld.get(&name!("{p}.{i}.k_proj.weight"), &[d, d])?,
        v: ld.get(&name!("{p}.{i}.v_proj.weight"), &[d, d])?,
        merge: ld.get(&name!("{p}.{i}.merge.weight"), &[d, d])?,
        mlp0,
        mlp2,
        norm1_w: ld.get(&name!("{p}.{i}.norm1.weight"), &[d])?,
        norm1_b: ld.get(&name!("{p}.{i}.norm1.bias"), &[d])?,
        norm2_w: ld.get(&name!("{p}.{i}.norm2.weight"), &[d])?,
        norm2_b: ld.get(&name!("{p}.{i}.norm2.bias"), &[d])?,
    })
}

/// Checks every transformer tensor.
pub fn validate(file: &WeightsFile, config: &ModelConfig) -> Result<(), Error> {
    if config.agg_size0 != config.agg_size1 {
        return Err(Error::UnsupportedConfig { reason: "query and key aggregation sizes differ" });
    }
    for i in 0..config.layer_count as usize {
        load_layer(&mut Loader::check(file), config, i)?;
    }
    Ok(())
}

scratch_layout! {
    /// Element counts of the transformer's scratch ([`plan`]).
    pub struct ScratchSizes;
    /// Scratch of one layer update.
    struct Scratch {
        qa: f32,
        ka: f32,
        q: f32,
        k: f32,
        v: f32,
        o: f32,
        /// Attention scores, [`ATTENTION_ROWS`] query rows of `la` per task.
        scores: f32,
        freqs: f32,
        /// MLP tiles (and the projections' packing scratch), [`tile_scratch_len`] per task.
        tiles: f32,
        /// [`wpack_len`]: the layer's two MLP matrices packed once for all tiles.
        wpack: f32,
    }
}

/// The scratch for the pair's aggregated grids and `tasks` tasks.
pub fn plan(config: &ModelConfig, dims: &[ImageDims; 2], tasks: usize) -> Result<ScratchSizes, Error> {
    let d = config.backbone_widths[3] as usize;
    let hidden = config.mlp_hidden as usize;
    let la = max_of(dims, |x| x.la());
    let tokens = mul(la, d)?;
    Ok(ScratchSizes {
        qa: tokens,
        ka: tokens,
        q: tokens,
        k: tokens,
        v: tokens,
        o: tokens,
        scores: mul(mul(la, ATTENTION_ROWS)?, tasks)?,
        freqs: d / 4 + 1,
        tiles: mul(tile_scratch_len(d, hidden), tasks)?,
        wpack: wpack_len(d, hidden),
    })
}

/// f32 scratch of the packed MLP matrices (`hidden x 2d` and `d x hidden`), f32 or int8.
pub fn wpack_len(d: usize, hidden: usize) -> usize {
    let f32_len = packed_weights_len(hidden, 2 * d) + packed_weights_len(d, hidden);
    f32_len.max(linear_int8::packed_len(hidden, 2 * d) + linear_int8::packed_len(d, hidden))
}

/// f32 scratch of one task's MLP tiles: the concatenated input, the hidden layer, the output and
/// the packing scratch of the two products (f32), or the two int8 tiles' scratch.
pub fn tile_scratch_len(d: usize, hidden: usize) -> usize {
    let gs = crate::kernels::gemm::scratch_len;
    let f32_len = MLP_TILE * (2 * d + hidden + d) + gs(MLP_TILE, 2 * d).max(gs(MLP_TILE, hidden));
    let int8_len = MLP_TILE * (2 * d + d)
        + linear_int8::tile_len(hidden, 2 * d, MLP_TILE)
        + linear_int8::tile_len(d, hidden, MLP_TILE);
    f32_len.max(int8_len)
}

/// Whether the layer's MLP runs in integers: both matrices stored as int8 and an integer kernel.
fn int8_mlp(be: Kernels, lw: &LayerWeights) -> bool {
    lw.mlp0_q.is_some() && lw.mlp2_q.is_some() && supported(be)
}

/// `y[m][d] = x[m][k] w^T` (bias-free), rows split into tasks, each computing its rows in blocks
/// of [`MLP_TILE`] with a task slot of `slots` as packing scratch (every entry is one product in
/// a fixed order, so the split does not change any bit).
#[allow(clippy::too_many_arguments)]
fn linear_rows(
    be: Kernels,
    par: &dyn Parallel,
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    y: &mut [f32],
    slots: &mut [f32],
    slot_len: usize,
) -> Result<(), Error> {
    let n = w.len() / k.max(1);
    let tasks = task_count(par, m.div_ceil(MLP_TILE));
    run_chunks(par, tasks, y, m, n, slots, slot_len, &|r0, ys, slot| {
        for (c, yc) in ys.chunks_mut(MLP_TILE * n.max(1)).enumerate() {
            let (i0, rows) = (r0 + c * MLP_TILE, yc.len() / n.max(1));
            let xr = x.get(i0 * k..(i0 + rows) * k).ok_or(internal("linear rows"))?;
            linear_with(be, xr, rows, k, w, n, None, Act::None, yc, n, slot)?;
        }
        Ok(())
    })
}

/// A token grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    pub h: usize,
    pub w: usize,
}

impl Grid {
    pub fn len(&self) -> usize {
        self.h * self.w
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Runs all layers on the two token grids in place.
#[allow(clippy::too_many_arguments)]
pub fn run(
    be: Kernels,
    par: &dyn Parallel,
    file: &WeightsFile,
    config: &ModelConfig,
    feat0: &mut [f32],
    g0: Grid,
    feat1: &mut [f32],
    g1: Grid,
    s: &mut Scratch,
    dequant: &mut [f32],
) -> Result<(), Error> {
    for i in 0..config.layer_count as usize {
        let mut ld = Loader::new(file, &mut *dequant).int8_kernels(supported(be));
        let lw = load_layer(&mut ld, config, i)?;
        pack_mlp(be, config, &lw, s.wpack)?;
        match config.layer_kind(i) {
            LayerKind::SelfAttention => {
                let rope = config.rope;
                update(be, par, config, &lw, feat0, g0, None, rope, s)?;
                update(be, par, config, &lw, feat1, g1, None, rope, s)?;
            }
            LayerKind::CrossAttention => {
                update(be, par, config, &lw, feat0, g0, Some((&*feat1, g1)), false, s)?;
                update(be, par, config, &lw, feat1, g1, Some((&*feat0, g0)), false, s)?;
            }
        }
    }
    Ok(())
}

/// Packs `lw`'s two MLP matrices into `wpack` ([`wpack_len`]) for [`update`], once per layer.
pub fn pack_mlp(be: Kernels, config: &ModelConfig, lw: &LayerWeights, wpack: &mut [f32]) -> Result<(), Error> {
    let (d, hd) = (config.d_model as usize, config.mlp_hidden as usize);
    if let (Some(q0), Some(q2), true) = (&lw.mlp0_q, &lw.mlp2_q, int8_mlp(be, lw)) {
        let (w0p, w2p) = wpack.split_at_mut(linear_int8::packed_len(hd, 2 * d).min(wpack.len()));
        linear_int8::pack(q0, w0p)?;
        return linear_int8::pack(q2, w2p);
    }
    let (w0p, w2p) = wpack.split_at_mut(packed_weights_len(hd, 2 * d).min(wpack.len()));
    pack_weights(be, lw.mlp0, hd, 2 * d, w0p)?;
    pack_weights(be, lw.mlp2, d, hd, w2p)
}

/// `x <- layer(x, source)`; `source = None` means `x` itself. `s.wpack` holds `lw`'s MLP
/// matrices as [`pack_mlp`] wrote them.
#[allow(clippy::too_many_arguments)]
pub fn update(
    be: Kernels,
    par: &dyn Parallel,
    config: &ModelConfig,
    lw: &LayerWeights,
    x: &mut [f32],
    gx: Grid,
    source: Option<(&[f32], Grid)>,
    rope_on: bool,
    s: &mut Scratch,
) -> Result<(), Error> {
    let d = config.d_model as usize;
    let a = config.agg_size0 as usize;
    let nhead = config.nhead as usize;
    let hd = config.mlp_hidden as usize;
    if nhead == 0 || !d.is_multiple_of(nhead) || a == 0 {
        return Err(internal("transformer dims"));
    }
    let dh = d / nhead;
    let qg = Grid { h: gx.h / a, w: gx.w / a };
    let lq = qg.len();
    let lx = gx.len();

    // 1. Aggregation and norm1.
    {
        let xs: &[f32] = x;
        let (src, sg) = match source {
            Some((sv, sg)) => (sv, sg),
            None => (xs, gx),
        };
        let kg = Grid { h: sg.h / a, w: sg.w / a };
        let lk = kg.len();
        let qa = s.qa.get_mut(..lq * d).ok_or(internal("qa"))?;
        let ka = s.ka.get_mut(..lk * d).ok_or(internal("ka"))?;
        // Strips of aggregated rows, one per task (each output row reads `a` input rows only).
        let n = task_count(par, qg.h);
        run_chunks(par, n, qa, qg.h, qg.w * d, &mut [], 0, &|r0, out, _| {
            let rows = out.len() / (qg.w * d).max(1);
            let x = xs.get(r0 * a * gx.w * d..(r0 + rows) * a * gx.w * d).ok_or(internal("aggregate strip"))?;
            aggregate(be, x, rows * a, gx.w, d, lw.aggregate, a, out)
        })?;
        let n = task_count(par, kg.h);
        run_chunks(par, n, ka, kg.h, kg.w * d, &mut [], 0, &|r0, out, _| {
            let rows = out.len() / (kg.w * d).max(1);
            let x = src.get(r0 * a * sg.w * d..(r0 + rows) * a * sg.w * d).ok_or(internal("maxpool strip"))?;
            maxpool(be, x, rows * a, sg.w, d, a, out)
        })?;
        layernorm(be, qa, d, lw.norm1_w, lw.norm1_b)?;
        layernorm(be, ka, d, lw.norm1_w, lw.norm1_b)?;

        // 2. Projections and RoPE.
        let q = s.q.get_mut(..lq * d).ok_or(internal("q"))?;
        let k = s.k.get_mut(..lk * d).ok_or(internal("k"))?;
        let v = s.v.get_mut(..lk * d).ok_or(internal("v"))?;
        let tl = tile_scratch_len(d, hd);
        linear_rows(be, par, qa, lq, d, lw.q, q, &mut *s.tiles, tl)?;
        linear_rows(be, par, ka, lk, d, lw.k, k, &mut *s.tiles, tl)?;
        linear_rows(be, par, ka, lk, d, lw.v, v, &mut *s.tiles, tl)?;
        if rope_on {
            rope::apply(q, qg.h, qg.w, d, config.npe, s.freqs)?;
            rope::apply(k, kg.h, kg.w, d, config.npe, s.freqs)?;
        }

        // 3. Attention per head (query rows split into tasks), then merge (into qa, now free).
        // Heads are made contiguous first: k_h and q_h `[nhead][l][dh]` (into ka and k), v_h
        // transposed `[nhead][dh][lk]` (into qa), so that both products are `gemm::linear`s.
        let (q, v) = (&*q, &*v);
        let kh = ka;
        let vt = s.qa.get_mut(..lk * d).ok_or(internal("v heads"))?;
        split_heads(k, lk, dh, kh)?;
        // v [lk][d] transposed: vt[c][j] = v[j][c] (channel c = h * dh + ...).
        transpose(v, d, lk, d, vt)?;
        let qh = s.k.get_mut(..lq * d).ok_or(internal("q heads"))?;
        split_heads(q, lq, dh, qh)?;
        let o = s.o.get_mut(..lq * d).ok_or(internal("o"))?;
        let scale = 1.0 / libm::sqrtf(dh as f32);
        let (qh, kh, vt) = (&*qh, &*kh, &*vt);
        let n = task_count(par, lq.div_ceil(ATTENTION_ROWS));
        run_chunks(par, n, o, lq, d, s.scores, lk * ATTENTION_ROWS, &|first, orows, scores| {
            let rows = orows.len() / d;
            for r0 in (0..rows).step_by(ATTENTION_ROWS) {
                let m = ATTENTION_ROWS.min(rows - r0);
                let sc = scores.get_mut(..m * lk).ok_or(internal("attention scores"))?;
                for h in 0..nhead {
                    let qb = qh.get((h * lq + first + r0) * dh..).ok_or(internal("q head"))?;
                    let kb = kh.get(h * lk * dh..(h + 1) * lk * dh).ok_or(internal("k head"))?;
                    linear(be, qb, m, dh, kb, lk, None, Act::None, sc, lk)?;
                    for row in sc.chunks_exact_mut(lk.max(1)) {
                        row.iter_mut().for_each(|v| *v *= scale);
                        softmax::softmax_inplace(be, row);
                    }
                    let vb = vt.get(h * dh * lk..(h + 1) * dh * lk).ok_or(internal("v head"))?;
                    let ob = orows.get_mut(r0 * d + h * dh..).ok_or(internal("o head"))?;
                    linear(be, sc, m, lk, vb, dh, None, Act::None, ob, d)?;
                }
            }
            Ok(())
        })?;
        let merged = s.qa.get_mut(..lq * d).ok_or(internal("qa"))?;
        linear_rows(be, par, o, lq, d, lw.merge, merged, &mut *s.tiles, tile_scratch_len(d, hd))?;
    }

    // 4. Upsample, MLP, norm2, residual, in tiles of tokens (token ranges split into tasks).
    let merged: &[f32] = s.qa.get(..lq * d).ok_or(internal("merged"))?;
    let int8 = int8_mlp(be, lw);
    let split = if int8 { linear_int8::packed_len(hd, 2 * d) } else { packed_weights_len(hd, 2 * d) };
    let (w0p, w2p) = s.wpack.split_at(split.min(s.wpack.len()));
    let packed_int8 =
        if int8 { Some((PackedLinear::view(w0p, hd, 2 * d)?, PackedLinear::view(w2p, d, hd)?)) } else { None };
    let n = task_count(par, lx.div_ceil(MLP_TILE));
    run_chunks(par, n, x, lx, d, s.tiles, tile_scratch_len(d, hd), &|first, xs, slot| {
        let (cat, rest) = slot.split_at_mut(MLP_TILE * 2 * d);
        let (out, rest) = rest.split_at_mut(MLP_TILE * d);
        for (c, xt) in xs.chunks_mut(MLP_TILE * d).enumerate() {
            let t0 = first + c * MLP_TILE;
            let nt = xt.len() / d;
            let cat = cat.get_mut(..nt * 2 * d).ok_or(internal("cat"))?;
            for ((t, row), xv) in (t0..).zip(cat.chunks_exact_mut(2 * d)).zip(xt.chunks_exact(d)) {
                let (left, right) = row.split_at_mut(d);
                left.copy_from_slice(xv);
                let (yy, xx) = (t / gx.w, t % gx.w);
                let ty = taps(yy, qg.h, a);
                let tx = taps(xx, qg.w, a);
                token_channels_last(be, merged, qg.w, d, ty, tx, right)?;
            }
            let out = out.get_mut(..nt * d).ok_or(internal("mlp out"))?;
            match &packed_int8 {
                Some((p0, p2)) => {
                    let (s0, s2) = rest.split_at_mut(linear_int8::tile_len(hd, 2 * d, MLP_TILE).min(rest.len()));
                    let act = Act::LeakyRelu(LEAKY_SLOPE);
                    let (hidden, ld) = linear_int8::tile(be, p0, Tokens::Rows(cat), nt, None, act, s0)?;
                    let (o, ld2) = linear_int8::tile(be, p2, Tokens::Columns(hidden, ld), nt, None, Act::None, s2)?;
                    // Channel-major [d][ld2] to token-major [nt][d].
                    transpose(o, ld2, d, nt, out)?;
                }
                None => {
                    let (hidden, pack) = rest.split_at_mut(MLP_TILE * hd);
                    let hidden = hidden.get_mut(..nt * hd).ok_or(internal("hidden"))?;
                    let act = Act::LeakyRelu(LEAKY_SLOPE);
                    linear_prepacked(be, cat, nt, 2 * d, w0p, hd, None, act, hidden, hd, pack)?;
                    linear_prepacked(be, hidden, nt, hd, w2p, d, None, Act::None, out, d, pack)?;
                }
            }
            layernorm(be, out, d, lw.norm2_w, lw.norm2_b)?;
            for (xv, &ov) in xt.iter_mut().zip(out.iter()) {
                *xv += ov;
            }
        }
        Ok(())
    })?;
    Ok(())
}

/// Token rows `src` (`[l][nhead * dh]`) to heads `dst` (`[nhead][l][dh]`).
fn split_heads(src: &[f32], l: usize, dh: usize, dst: &mut [f32]) -> Result<(), Error> {
    let d = src.len() / l.max(1);
    for (j, row) in src.chunks_exact(d.max(1)).take(l).enumerate() {
        for (h, head) in row.chunks_exact(dh.max(1)).enumerate() {
            let at = (h * l + j) * dh;
            dst.get_mut(at..at + dh).ok_or(internal("attention heads"))?.copy_from_slice(head);
        }
    }
    Ok(())
}

/// `dst[c][r] = src[r * ld + c]` for `rows` rows of `src` (stride `ld`) and its first `cols`
/// columns (`dst` is `[cols][rows]`), in blocks of 16 output rows: a block's source rows (one
/// cache line each) stay in cache while its output rows are written in order.
fn transpose(src: &[f32], ld: usize, rows: usize, cols: usize, dst: &mut [f32]) -> Result<(), Error> {
    const BLOCK: usize = 16;
    let dst = dst.get_mut(..cols * rows).ok_or(internal("transpose output"))?;
    if ld < cols || src.len() < rows * ld {
        return Err(internal("transpose input"));
    }
    for (b, block) in dst.chunks_mut(BLOCK * rows.max(1)).enumerate() {
        for (k, out) in block.chunks_exact_mut(rows).enumerate() {
            let c = b * BLOCK + k;
            for (v, row) in out.iter_mut().zip(src.chunks_exact(ld)) {
                *v = row[c];
            }
        }
    }
    Ok(())
}
