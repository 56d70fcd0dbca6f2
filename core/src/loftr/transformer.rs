//! LoFTR's transformer layers (upstream `LoFTREncoderLayer` with `LinearAttention`) and its sine
//! position encoding (`PositionEncodingSine`).
//!
//! One layer, for tokens `x [L, d]` attending to `src [S, d]`, `nh` heads of `D = d / nh`:
//!
//! ```text
//! Q = elu(x Wq^T) + 1,  K = elu(src Wk^T) + 1,  V = (src Wv^T) / S
//! KV[h] = sum_s K[s,h]^T V[s,h],  ksum[h] = sum_s K[s,h]
//! out[l,h] = (Q[l,h] KV[h]) * (1 / (Q[l,h] . ksum[h] + 1e-6)) * S
//! msg = norm1(out Wmerge^T);  x += norm2(relu(cat[x, msg] W0^T) W2^T)
//! ```
//!
//! Self layers attend to the image itself; a cross pair updates image 0 from image 1, then image
//! 1 from the *updated* image 0 (upstream's sequential order). The coarse and the fine
//! transformers are the same code (the fine one on the 25 tokens of a window pair).

use matchgs_weights::{LayerKind, ModelConfig};

use crate::error::{internal, Error};
use crate::kernels::activation::Act;
use crate::kernels::gemm::{self, linear, linear_prepacked, pack_weights, packed_weights_len};
use crate::kernels::layernorm::layernorm;
use crate::kernels::linear_int8::{self, PackedLinear, QuantLinear, Tokens};
use crate::kernels::softmax::elu_plus_one;
use crate::kernels::Kernels;
use crate::parallel::{run_chunks, run_chunks2, task_count, Parallel};
use crate::weights::{name, Loader};

/// Upstream's `LinearAttention` eps.
pub const EPS: f32 = 1e-6;

/// One layer's weights (PyTorch `nn.Linear` layout).
pub struct LayerWeights<'a> {
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub merge: &'a [f32],
    /// Empty when `mlp0_q` and `mlp2_q` are both set and the loader had int8 kernels (the
    /// integer kernel reads the stored bytes, nothing is widened).
    pub mlp0: &'a [f32],
    pub mlp2: &'a [f32],
    /// The MLP matrices as stored when int8.
    pub mlp0_q: Option<QuantLinear<'a>>,
    pub mlp2_q: Option<QuantLinear<'a>>,
    pub norm1: (&'a [f32], &'a [f32]),
    pub norm2: (&'a [f32], &'a [f32]),
}

/// A weight matrix `[n][k]` as a layer product reads it.
#[derive(Clone, Copy)]
pub enum Mat<'a> {
    /// The rows as stored: the dot-product kernel, no packing (the fine stage's 25-token windows,
    /// where packing once per window pair would cost as much as the product).
    Rows(&'a [f32]),
    /// Column panels from [`gemm::pack_weights`] (the coarse layers: packed once per layer).
    Packed(&'a [f32]),
    /// int8 weights packed by [`linear_int8::pack`], activations quantized per token.
    Int8(PackedLinear<'a>),
}

/// A layer's six products and its two norms, ready to run.
pub struct LayerMats<'a> {
    pub q: Mat<'a>,
    pub k: Mat<'a>,
    pub v: Mat<'a>,
    pub merge: Mat<'a>,
    pub mlp0: Mat<'a>,
    pub mlp2: Mat<'a>,
    pub norm1: (&'a [f32], &'a [f32]),
    pub norm2: (&'a [f32], &'a [f32]),
}

impl<'a> LayerWeights<'a> {
    /// The layer on its rows as stored (f32 only: for a loader without int8 kernels).
    pub fn rows(&self) -> LayerMats<'a> {
        LayerMats {
            q: Mat::Rows(self.q),
            k: Mat::Rows(self.k),
            v: Mat::Rows(self.v),
            merge: Mat::Rows(self.merge),
            mlp0: Mat::Rows(self.mlp0),
            mlp2: Mat::Rows(self.mlp2),
            norm1: self.norm1,
            norm2: self.norm2,
        }
    }
}

/// Whether the layer's MLP runs on the integer kernel: both matrices stored as int8 and `be` has
/// a dot-product one ([`int8_pays`]; the attention projections stay f32, as EfficientLoFTR's: the
/// linear attention's sums over all tokens are where quantization errors would add up).
fn int8_mlp(be: Kernels, lw: &LayerWeights) -> bool {
    lw.mlp0_q.is_some() && lw.mlp2_q.is_some() && int8_pays(be)
}

/// Whether LoFTR runs int8 weights on the integer kernels of `be` (else it widens them to f32):
/// only where those multiply with dot-product instructions ([`Kernels::has_dot_int8`]).
pub fn int8_pays(be: Kernels) -> bool {
    be.has_dot_int8()
}

/// f32 words of a layer of width `d` packed by [`pack_layer`] (f32 or int8 MLP).
pub fn wpack_len(d: usize) -> usize {
    let f32_mlp = packed_weights_len(2 * d, 2 * d) + packed_weights_len(d, 2 * d);
    let int8_mlp = linear_int8::packed_len(2 * d, 2 * d) + linear_int8::packed_len(d, 2 * d);
    4 * packed_weights_len(d, d) + f32_mlp.max(int8_mlp)
}

/// Packs layer `lw` (width `d`) into `wpack` ([`wpack_len`] words) once, for all its row tiles.
pub fn pack_layer<'p>(
    be: Kernels,
    lw: &LayerWeights<'p>,
    d: usize,
    wpack: &'p mut [f32],
) -> Result<LayerMats<'p>, Error> {
    let short = || internal("loftr layer packing smaller than wpack_len");
    let mut rest = wpack.get_mut(..wpack_len(d)).ok_or_else(short)?;
    let f32_mat = |w: &[f32], n: usize, k: usize, rest: &mut &'p mut [f32]| -> Result<&'p [f32], Error> {
        let (dst, r) = core::mem::take(rest).split_at_mut_checked(packed_weights_len(n, k)).ok_or_else(short)?;
        pack_weights(be, w, n, k, dst)?;
        *rest = r;
        Ok(&*dst)
    };
    let q = Mat::Packed(f32_mat(lw.q, d, d, &mut rest)?);
    let k = Mat::Packed(f32_mat(lw.k, d, d, &mut rest)?);
    let v = Mat::Packed(f32_mat(lw.v, d, d, &mut rest)?);
    let merge = Mat::Packed(f32_mat(lw.merge, d, d, &mut rest)?);
    let (mlp0, mlp2) = match (&lw.mlp0_q, &lw.mlp2_q, int8_mlp(be, lw)) {
        (Some(q0), Some(q2), true) => {
            let (w0, w2) = rest.split_at_mut_checked(linear_int8::packed_len(2 * d, 2 * d)).ok_or_else(short)?;
            linear_int8::pack(q0, w0)?;
            linear_int8::pack(q2, w2)?;
            let (w0, w2) = (&*w0, &*w2);
            (Mat::Int8(PackedLinear::view(w0, 2 * d, 2 * d)?), Mat::Int8(PackedLinear::view(w2, d, 2 * d)?))
        }
        _ => {
            let m0 = f32_mat(lw.mlp0, 2 * d, 2 * d, &mut rest)?;
            (Mat::Packed(m0), Mat::Packed(f32_mat(lw.mlp2, d, 2 * d, &mut rest)?))
        }
    };
    Ok(LayerMats { q, k, v, merge, mlp0, mlp2, norm1: lw.norm1, norm2: lw.norm2 })
}

/// f32 words a task needs for one product of up to [`TILE`] rows (packing or int8 staging).
fn product_len(d: usize) -> usize {
    gemm::scratch_len(TILE, 2 * d).max(linear_int8::tile_len(2 * d, 2 * d, TILE))
}

/// `y[rows][n] = act(x[rows][k] W^T)` for up to [`TILE`] rows, `scratch` of [`product_len`].
#[allow(clippy::too_many_arguments)]
fn product(
    be: Kernels,
    w: Mat,
    x: &[f32],
    rows: usize,
    k: usize,
    n: usize,
    act: Act,
    y: &mut [f32],
    scratch: &mut [f32],
) -> Result<(), Error> {
    match w {
        Mat::Rows(w) => linear(be, x, rows, k, w, n, None, act, y, n),
        Mat::Packed(w) => linear_prepacked(be, x, rows, k, w, n, None, act, y, n, scratch),
        Mat::Int8(p) => {
            let (out, owp) = linear_int8::tile(be, &p, Tokens::Rows(x), rows, None, act, scratch)?;
            let y = y.get_mut(..rows * n).ok_or(internal("int8 product output"))?;
            for (o, col) in out.chunks_exact(owp).take(n).enumerate() {
                for (t, &v) in col.iter().take(rows).enumerate() {
                    *y.get_mut(t * n + o).ok_or(internal("int8 product output"))? = v;
                }
            }
            Ok(())
        }
    }
}

/// Floats of one layer's weights of width `d` (what a dequantisation region must hold).
pub fn layer_len(d: usize) -> usize {
    4 * d * d + 4 * d * d + 2 * d * d
}

/// Loads layer `i` of `loftr_coarse` or `loftr_fine` (`which`), width `d`.
/// With a loader of [`Loader::int8_kernels`], int8 MLP matrices are not widened.
pub(crate) fn load_layer<'s>(ld: &mut Loader<'s>, which: &str, i: usize, d: usize) -> Result<LayerWeights<'s>, Error> {
    let p = |m: &str| name!("{which}.layers.{i}.{m}");
    let (n0, n2) = (p("mlp.0.weight"), p("mlp.2.weight"));
    let (mlp0_q, mlp2_q) = (QuantLinear::of(ld.raw(&n0)?, 2 * d, 2 * d), QuantLinear::of(ld.raw(&n2)?, d, 2 * d));
    let (mlp0, mlp2) = ld.get_pair_unless_int8((&n0, &[2 * d, 2 * d]), (&n2, &[d, 2 * d]))?;
    Ok(LayerWeights {
        q: ld.get(&p("q_proj.weight"), &[d, d])?,
        k: ld.get(&p("k_proj.weight"), &[d, d])?,
        v: ld.get(&p("v_proj.weight"), &[d, d])?,
        merge: ld.get(&p("merge.weight"), &[d, d])?,
        mlp0,
        mlp2,
        mlp0_q,
        mlp2_q,
        norm1: (ld.get(&p("norm1.weight"), &[d])?, ld.get(&p("norm1.bias"), &[d])?),
        norm2: (ld.get(&p("norm2.weight"), &[d])?, ld.get(&p("norm2.bias"), &[d])?),
    })
}

/// Rows of a task's per-row work (attention output, merge, MLP) computed together.
pub const TILE: usize = 32;

/// f32 elements of one task's slot: the attention output, the merged message, the
/// concatenation and the hidden layer of [`TILE`] rows, then one product's scratch.
fn slot_len(d: usize) -> usize {
    6 * TILE * d + product_len(d)
}

/// Element counts of a layer's scratch for up to `l` tokens of width `d`, `nh` heads, `tasks`
/// tasks.
pub fn scratch_len(l: usize, d: usize, nh: usize, tasks: usize) -> usize {
    let hd = d / nh.max(1);
    // q, k, v [l, d]; KV [nh, D, D]; ksum [d]; the task slots.
    3 * l * d + nh * hd * hd + d + tasks.max(1) * slot_len(d)
}

/// A layer's scratch, carved from a slice of [`scratch_len`].
struct Bufs<'b> {
    q: &'b mut [f32],
    k: &'b mut [f32],
    v: &'b mut [f32],
    kv: &'b mut [f32],
    ksum: &'b mut [f32],
    slots: &'b mut [f32],
}

fn carve(s: &mut [f32], l: usize, d: usize, nh: usize, tasks: usize) -> Result<Bufs<'_>, Error> {
    let hd = d / nh.max(1);
    let need = scratch_len(l, d, nh, tasks);
    let s = s.get_mut(..need).ok_or(internal("loftr layer scratch"))?;
    let (q, s) = cut(s, l * d)?;
    let (k, s) = cut(s, l * d)?;
    let (v, s) = cut(s, l * d)?;
    let (kv, s) = cut(s, nh * hd * hd)?;
    let (ksum, slots) = cut(s, d)?;
    Ok(Bufs { q, k, v, kv, ksum, slots })
}

/// `s` cut at `n`, or an error naming the layer scratch.
fn cut(s: &mut [f32], n: usize) -> Result<(&mut [f32], &mut [f32]), Error> {
    s.split_at_mut_checked(n).ok_or(internal("loftr layer scratch"))
}

/// A task slot cut into the attention output, the merged message (`rows x d` each), the
/// concatenation and the hidden layer (`rows x 2d` each) and the products' scratch.
#[allow(clippy::type_complexity)]
fn tile_slot(
    slot: &mut [f32],
    rows: usize,
    d: usize,
) -> Result<(&mut [f32], &mut [f32], &mut [f32], &mut [f32], &mut [f32]), Error> {
    let bad = || internal("loftr tile scratch");
    let (a, pk) = slot.split_at_mut_checked(6 * TILE * d).ok_or_else(bad)?;
    let (out, a) = a.split_at_mut(TILE * d);
    let (merged, a) = a.split_at_mut(TILE * d);
    let (cat, hidden) = a.split_at_mut(2 * TILE * d);
    let n = rows * d;
    Ok((
        out.get_mut(..n).ok_or_else(bad)?,
        merged.get_mut(..n).ok_or_else(bad)?,
        cat.get_mut(..2 * n).ok_or_else(bad)?,
        hidden.get_mut(..2 * n).ok_or_else(bad)?,
        pk,
    ))
}

/// Head width `d / nh`, refusing widths the loops below cannot cut (zero, or not divisible).
fn head_dim(d: usize, nh: usize) -> Result<usize, Error> {
    if nh == 0 || d == 0 || !d.is_multiple_of(nh) {
        return Err(Error::UnsupportedConfig {
            reason: "LoFTR attention width is not a positive multiple of its heads",
        });
    }
    Ok(d / nh)
}

/// `y = x w^T` for the `rows` rows of `x` (`[rows, d]`), cut into tasks by rows and computed in
/// tiles of [`TILE`] rows (every kernel computes each output row alone, in an order fixed by `d`,
/// so the cut changes no bit), then `post` on each tile.
#[allow(clippy::too_many_arguments)]
fn project(
    be: Kernels,
    par: &dyn Parallel,
    x: &[f32],
    rows: usize,
    d: usize,
    w: Mat,
    y: &mut [f32],
    slots: &mut [f32],
    post: &(dyn Fn(&mut [f32]) + Sync),
) -> Result<(), Error> {
    let n = task_count(par, rows.div_ceil(TILE));
    run_chunks(par, n, y, rows, d, slots, slot_len(d), &|first, ys, slot| {
        let pk = slot.get_mut(6 * TILE * d..).ok_or(internal("loftr projection scratch"))?;
        for (t, yt) in ys.chunks_mut(TILE * d.max(1)).enumerate() {
            let (r0, r) = (first + t * TILE, yt.len() / d.max(1));
            let xr = x.get(r0 * d..(r0 + r) * d).ok_or(internal("loftr projection rows"))?;
            product(be, w, xr, r, d, d, Act::None, yt, pk)?;
            post(yt);
        }
        Ok(())
    })
}

/// One layer's update of `x` (`lx` tokens) from `src` (`ls` tokens; `None`: `x` itself):
/// `x += norm2(mlp(cat[x, norm1(merge(attention))]))`. The projections and the per-row work are
/// cut into tasks by rows, the `K^T V` sums by heads (each sum runs over the source tokens in
/// order), so any task count gives the same bits.
#[allow(clippy::too_many_arguments)]
fn update(
    be: Kernels,
    par: &dyn Parallel,
    w: &LayerMats,
    x: &mut [f32],
    lx: usize,
    src: Option<&[f32]>,
    ls: usize,
    d: usize,
    nh: usize,
    b: &mut Bufs,
) -> Result<(), Error> {
    let hd = head_dim(d, nh)?;
    let x = x.get_mut(..lx * d).ok_or(internal("loftr layer tokens"))?;
    let q = b.q.get_mut(..lx * d).ok_or(internal("loftr attention q"))?;
    let k = b.k.get_mut(..ls * d).ok_or(internal("loftr attention k"))?;
    let v = b.v.get_mut(..ls * d).ok_or(internal("loftr attention v"))?;
    let kv = b.kv.get_mut(..nh * hd * hd).ok_or(internal("loftr attention kv"))?;
    let ksum = b.ksum.get_mut(..d).ok_or(internal("loftr attention ksum"))?;
    let sl = ls as f32;
    {
        let src: &[f32] = match src {
            Some(s) => s.get(..ls * d).ok_or(internal("loftr layer source"))?,
            None => &*x,
        };
        let slots = &mut *b.slots;
        project(be, par, x, lx, d, w.q, q, slots, &|r| elu_plus_one(be, r))?;
        project(be, par, src, ls, d, w.k, k, slots, &|r| elu_plus_one(be, r))?;
        project(be, par, src, ls, d, w.v, v, slots, &|r| r.iter_mut().for_each(|x| *x /= sl))?;
    }
    // KV[h][i][j] = sum_s K[s][h*D+i] * V[s][h*D+j]; ksum[h*D+i] = sum_s K[s][h*D+i], by heads.
    let (k, v) = (&*k, &*v);
    run_chunks2(par, task_count(par, nh), kv, hd * hd, ksum, hd, nh, &mut [], 0, &|h0, kvs, ks, _| {
        for ((h, kvh), kh) in (h0..).zip(kvs.chunks_exact_mut(hd * hd)).zip(ks.chunks_exact_mut(hd)) {
            kvh.iter_mut().for_each(|x| *x = 0.0);
            kh.iter_mut().for_each(|x| *x = 0.0);
            for (kr, vr) in k.chunks_exact(d).zip(v.chunks_exact(d)) {
                let ksh = kr.get(h * hd..(h + 1) * hd).ok_or(internal("loftr head keys"))?;
                let vsh = vr.get(h * hd..(h + 1) * hd).ok_or(internal("loftr head values"))?;
                for (&ki, row) in ksh.iter().zip(kvh.chunks_exact_mut(hd)) {
                    for (o, &vj) in row.iter_mut().zip(vsh) {
                        *o += ki * vj;
                    }
                }
                for (o, &ki) in kh.iter_mut().zip(ksh) {
                    *o += ki;
                }
            }
        }
        Ok(())
    })?;
    let (q, kv, ksum) = (&*q, &*kv, &*ksum);
    let n = task_count(par, lx.div_ceil(TILE));
    run_chunks(par, n, x, lx, d, b.slots, slot_len(d), &|first, xs, slot| {
        for (t, xt) in xs.chunks_mut(TILE * d).enumerate() {
            let rows = xt.len() / d;
            let r0 = first + t * TILE;
            let qt = q.get(r0 * d..(r0 + rows) * d).ok_or(internal("loftr tile queries"))?;
            let (out, merged, cat, hidden, pk) = tile_slot(&mut *slot, rows, d)?;
            // out[l][h*D+j] = (sum_i Q[l][h*D+i] KV[h][i][j]) * Z[l][h] * S.
            for (qr, orow) in qt.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
                let heads = qr.chunks_exact(hd).zip(orow.chunks_exact_mut(hd)).zip(ksum.chunks_exact(hd));
                for (((qh, oh), kh), kvh) in heads.zip(kv.chunks_exact(hd * hd)) {
                    let mut den = 0.0f32;
                    for (a, &c) in qh.iter().zip(kh) {
                        den += a * c;
                    }
                    let z = 1.0 / (den + EPS);
                    oh.iter_mut().for_each(|x| *x = 0.0);
                    for (&qi, kvr) in qh.iter().zip(kvh.chunks_exact(hd)) {
                        for (o, &kvv) in oh.iter_mut().zip(kvr) {
                            *o += qi * kvv;
                        }
                    }
                    oh.iter_mut().for_each(|x| *x = *x * z * sl);
                }
            }
            product(be, w.merge, out, rows, d, d, Act::None, merged, pk)?;
            layernorm(be, merged, d, w.norm1.0, w.norm1.1)?;
            for ((c, xr), mr) in cat.chunks_exact_mut(2 * d).zip(xt.chunks_exact(d)).zip(merged.chunks_exact(d)) {
                let (c0, c1) = c.split_at_mut(d);
                c0.copy_from_slice(xr);
                c1.copy_from_slice(mr);
            }
            product(be, w.mlp0, cat, rows, 2 * d, 2 * d, Act::Relu, hidden, pk)?;
            product(be, w.mlp2, hidden, rows, 2 * d, d, Act::None, out, pk)?;
            layernorm(be, out, d, w.norm2.0, w.norm2.1)?;
            for (a, &m) in xt.iter_mut().zip(&*out) {
                *a += m;
            }
        }
        Ok(())
    })
}

/// Runs one layer on the pair: self (each on itself) or cross (0 from 1, then 1 from the new 0),
/// cut into tasks of `par` (bit-identical for any task count); `scratch` holds [`scratch_len`]
/// for `max(l0, l1)` tokens and `par.tasks()` tasks.
#[allow(clippy::too_many_arguments)]
pub fn layer_pair(
    be: Kernels,
    par: &dyn Parallel,
    w: &LayerMats,
    kind: LayerKind,
    f0: &mut [f32],
    l0: usize,
    f1: &mut [f32],
    l1: usize,
    d: usize,
    nh: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    if d == 0 {
        return Err(internal("loftr layer width"));
    }
    let tasks = task_count(par, usize::MAX);
    let mut b = carve(scratch, l0.max(l1), d, nh, tasks)?;
    match kind {
        LayerKind::SelfAttention => {
            update(be, par, w, f0, l0, None, l0, d, nh, &mut b)?;
            update(be, par, w, f1, l1, None, l1, d, nh, &mut b)
        }
        LayerKind::CrossAttention => {
            update(be, par, w, f0, l0, Some(&*f1), l1, d, nh, &mut b)?;
            update(be, par, w, f1, l1, Some(&*f0), l0, d, nh, &mut b)
        }
    }
}

/// Writes the tokens `[hc * wc, d]` of the coarse map `map [d][hc][wc]` plus upstream's sine
/// position encoding: channel `4k + {0, 1, 2, 3}` holds `sin(x' div_k), cos(x' div_k),
/// sin(y' div_k), cos(y' div_k)` with 1-based positions `x' = x + 1`, `y' = y + 1` and
/// `div_k = exp(2k * f)`, `f = -ln(1e4) / (d/2)` (`temp_bug_fix`) or `-1` (the original), all in
/// f32 as upstream computes its table.
pub fn tokens_with_pe(
    config: &ModelConfig,
    map: &[f32],
    hc: usize,
    wc: usize,
    tokens: &mut [f32],
) -> Result<(), Error> {
    let d = config.d_model as usize;
    let l = hc * wc;
    if map.len() < d * l || tokens.len() < d * l {
        return Err(internal("pe shapes"));
    }
    let f = if config.loftr.pe_temp_bug_fix { (-libm::log(10000.0) / (d / 2) as f64) as f32 } else { -1.0 };
    let pe = |c: usize, pos: usize| {
        let a = (pos + 1) as f32 * libm::expf((2 * (c / 4)) as f32 * f);
        if c.is_multiple_of(2) {
            libm::sinf(a)
        } else {
            libm::cosf(a)
        }
    };
    // Each channel's encoding depends on the column (c % 4 < 2) or the row alone: computed once
    // per column (in chunks) or row, not per token.
    let mut cols = [0.0f32; 64];
    for c in 0..d {
        let plane = map.get(c * l..(c + 1) * l).ok_or(internal("pe map"))?;
        let mut put = |at: usize, v: f32| -> Result<(), Error> {
            let m = plane.get(at).ok_or(internal("pe map"))?;
            *tokens.get_mut(at * d + c).ok_or(internal("pe tokens"))? = m + v;
            Ok(())
        };
        if c % 4 < 2 {
            for x0 in (0..wc).step_by(cols.len()) {
                let n = cols.len().min(wc - x0);
                for (k, v) in cols.iter_mut().enumerate().take(n) {
                    *v = pe(c, x0 + k);
                }
                for y in 0..hc {
                    for (k, &v) in cols.iter().enumerate().take(n) {
                        put(y * wc + x0 + k, v)?;
                    }
                }
            }
        } else {
            for y in 0..hc {
                let v = pe(c, y);
                for x in 0..wc {
                    put(y * wc + x, v)?;
                }
            }
        }
    }
    Ok(())
}
