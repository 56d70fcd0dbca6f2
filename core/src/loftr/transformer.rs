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
use crate::kernels::gemm::linear;
use crate::kernels::layernorm::layernorm;
use crate::kernels::Kernels;
use crate::weights::{name, Loader};

/// Upstream's `LinearAttention` eps.
pub const EPS: f32 = 1e-6;

/// One layer's weights (PyTorch `nn.Linear` layout).
pub struct LayerWeights<'a> {
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub merge: &'a [f32],
    pub mlp0: &'a [f32],
    pub mlp2: &'a [f32],
    pub norm1: (&'a [f32], &'a [f32]),
    pub norm2: (&'a [f32], &'a [f32]),
}

/// Floats of one layer's weights of width `d` (what a dequantisation region must hold).
pub fn layer_len(d: usize) -> usize {
    4 * d * d + 4 * d * d + 2 * d * d
}

/// Loads layer `i` of `loftr_coarse` or `loftr_fine` (`which`), width `d`.
pub(crate) fn load_layer<'s>(ld: &mut Loader<'s>, which: &str, i: usize, d: usize) -> Result<LayerWeights<'s>, Error> {
    let p = |m: &str| name!("{which}.layers.{i}.{m}");
    Ok(LayerWeights {
        q: ld.get(&p("q_proj.weight"), &[d, d])?,
        k: ld.get(&p("k_proj.weight"), &[d, d])?,
        v: ld.get(&p("v_proj.weight"), &[d, d])?,
        merge: ld.get(&p("merge.weight"), &[d, d])?,
        mlp0: ld.get(&p("mlp.0.weight"), &[2 * d, 2 * d])?,
        mlp2: ld.get(&p("mlp.2.weight"), &[d, 2 * d])?,
        norm1: (ld.get(&p("norm1.weight"), &[d])?, ld.get(&p("norm1.bias"), &[d])?),
        norm2: (ld.get(&p("norm2.weight"), &[d])?, ld.get(&p("norm2.bias"), &[d])?),
    })
}

/// Element counts of a layer's scratch for up to `l` tokens of width `d`, `nh` heads.
pub fn scratch_len(l: usize, d: usize, nh: usize) -> usize {
    let hd = d / nh.max(1);
    // q, k, v, msg [l, d]; cat, hidden [l, 2d]; KV [nh, D, D]; ksum [d].
    4 * l * d + 4 * l * d + nh * hd * hd + d
}

/// A layer's scratch, carved from a slice of [`scratch_len`].
struct Bufs<'b> {
    q: &'b mut [f32],
    k: &'b mut [f32],
    v: &'b mut [f32],
    msg: &'b mut [f32],
    cat: &'b mut [f32],
    hidden: &'b mut [f32],
    kv: &'b mut [f32],
    ksum: &'b mut [f32],
}

fn carve(s: &mut [f32], l: usize, d: usize, nh: usize) -> Result<Bufs<'_>, Error> {
    let hd = d / nh.max(1);
    let need = scratch_len(l, d, nh);
    let s = s.get_mut(..need).ok_or(internal("loftr layer scratch"))?;
    let (q, s) = cut(s, l * d)?;
    let (k, s) = cut(s, l * d)?;
    let (v, s) = cut(s, l * d)?;
    let (msg, s) = cut(s, l * d)?;
    let (cat, s) = cut(s, 2 * l * d)?;
    let (hidden, s) = cut(s, 2 * l * d)?;
    let (kv, ksum) = cut(s, nh * hd * hd)?;
    Ok(Bufs { q, k, v, msg, cat, hidden, kv, ksum })
}

/// `s` cut at `n`, or an error naming the layer scratch.
fn cut(s: &mut [f32], n: usize) -> Result<(&mut [f32], &mut [f32]), Error> {
    s.split_at_mut_checked(n).ok_or(internal("loftr layer scratch"))
}

/// `elu(x) + 1` in place.
fn elu1(x: &mut [f32]) {
    for v in x {
        *v = if *v > 0.0 { *v } else { libm::expm1f(*v) } + 1.0;
    }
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

/// The message of `x` (`lx` tokens) attending to `src` (`ls` tokens), into `b.q` (before the
/// MLP): everything up to and including `norm1`.
#[allow(clippy::too_many_arguments)]
fn attend(
    be: Kernels,
    w: &LayerWeights,
    x: &[f32],
    lx: usize,
    src: &[f32],
    ls: usize,
    d: usize,
    nh: usize,
    b: &mut Bufs,
) -> Result<(), Error> {
    let hd = head_dim(d, nh)?;
    linear(be, x, lx, d, w.q, d, None, Act::None, b.q, d)?;
    linear(be, src, ls, d, w.k, d, None, Act::None, b.k, d)?;
    linear(be, src, ls, d, w.v, d, None, Act::None, b.v, d)?;
    let q = b.q.get_mut(..lx * d).ok_or(internal("loftr attention q"))?;
    let k = b.k.get_mut(..ls * d).ok_or(internal("loftr attention k"))?;
    let v = b.v.get_mut(..ls * d).ok_or(internal("loftr attention v"))?;
    let kv = b.kv.get_mut(..nh * hd * hd).ok_or(internal("loftr attention kv"))?;
    let ksum = b.ksum.get_mut(..d).ok_or(internal("loftr attention ksum"))?;
    elu1(q);
    elu1(k);
    let sl = ls as f32;
    v.iter_mut().for_each(|x| *x /= sl);
    // KV[h][i][j] = sum_s K[s][h*D+i] * V[s][h*D+j]; ksum[h*D+i] = sum_s K[s][h*D+i].
    kv.iter_mut().for_each(|x| *x = 0.0);
    ksum.iter_mut().for_each(|x| *x = 0.0);
    for (kr, vr) in k.chunks_exact(d).zip(v.chunks_exact(d)) {
        for ((kh, vh), kvh) in kr.chunks_exact(hd).zip(vr.chunks_exact(hd)).zip(kv.chunks_exact_mut(hd * hd)) {
            for (&ki, row) in kh.iter().zip(kvh.chunks_exact_mut(hd)) {
                for (o, &vj) in row.iter_mut().zip(vh) {
                    *o += ki * vj;
                }
            }
        }
        for (o, &ki) in ksum.iter_mut().zip(kr) {
            *o += ki;
        }
    }
    // out[l][h*D+j] = (sum_i Q[l][h*D+i] KV[h][i][j]) * Z[l][h] * S, into msg.
    let msg = b.msg.get_mut(..lx * d).ok_or(internal("loftr attention message"))?;
    for (qr, out) in q.chunks_exact(d).zip(msg.chunks_exact_mut(d)) {
        let heads = qr.chunks_exact(hd).zip(out.chunks_exact_mut(hd)).zip(ksum.chunks_exact(hd));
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
    // merge, norm1 (the merged message goes to q, free now).
    linear(be, msg, lx, d, w.merge, d, None, Act::None, b.q, d)?;
    layernorm(be, b.q.get_mut(..lx * d).ok_or(internal("loftr merged message"))?, d, w.norm1.0, w.norm1.1)?;
    Ok(())
}

/// `x += norm2(mlp(cat[x, msg]))` with the message in `b.q`.
fn finish(be: Kernels, w: &LayerWeights, x: &mut [f32], lx: usize, d: usize, b: &mut Bufs) -> Result<(), Error> {
    if d == 0 {
        return Err(internal("loftr layer width"));
    }
    let x = x.get_mut(..lx * d).ok_or(internal("loftr layer tokens"))?;
    let m = b.q.get(..lx * d).ok_or(internal("loftr merged message"))?;
    let cat = b.cat.get_mut(..2 * lx * d).ok_or(internal("loftr layer concatenation"))?;
    for ((c, xr), mr) in cat.chunks_exact_mut(2 * d).zip(x.chunks_exact(d)).zip(m.chunks_exact(d)) {
        let (c0, c1) = c.split_at_mut(d);
        c0.copy_from_slice(xr);
        c1.copy_from_slice(mr);
    }
    let hidden = b.hidden.get_mut(..2 * lx * d).ok_or(internal("loftr layer hidden"))?;
    linear(be, cat, lx, 2 * d, w.mlp0, 2 * d, None, Act::Relu, hidden, 2 * d)?;
    linear(be, hidden, lx, 2 * d, w.mlp2, d, None, Act::None, b.msg, d)?;
    let msg = b.msg.get_mut(..lx * d).ok_or(internal("loftr layer message"))?;
    layernorm(be, msg, d, w.norm2.0, w.norm2.1)?;
    for (a, &m) in x.iter_mut().zip(&*msg) {
        *a += m;
    }
    Ok(())
}

/// Runs one layer on the pair: self (each on itself) or cross (0 from 1, then 1 from the new 0).
#[allow(clippy::too_many_arguments)]
pub fn layer_pair(
    be: Kernels,
    w: &LayerWeights,
    kind: LayerKind,
    f0: &mut [f32],
    l0: usize,
    f1: &mut [f32],
    l1: usize,
    d: usize,
    nh: usize,
    scratch: &mut [f32],
) -> Result<(), Error> {
    let mut b = carve(scratch, l0.max(l1), d, nh)?;
    match kind {
        LayerKind::SelfAttention => {
            attend(be, w, f0, l0, f0, l0, d, nh, &mut b)?;
            finish(be, w, f0, l0, d, &mut b)?;
            attend(be, w, f1, l1, f1, l1, d, nh, &mut b)?;
            finish(be, w, f1, l1, d, &mut b)
        }
        LayerKind::CrossAttention => {
            attend(be, w, f0, l0, f1, l1, d, nh, &mut b)?;
            finish(be, w, f0, l0, d, &mut b)?;
            attend(be, w, f1, l1, f0, l0, d, nh, &mut b)?;
            finish(be, w, f1, l1, d, &mut b)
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
    let wc1 = wc.max(1);
    for c in 0..d {
        let k = c / 4;
        let div = libm::expf((2 * k) as f32 * f);
        let plane = map.get(c * l..(c + 1) * l).ok_or(internal("pe map"))?;
        // Token `at` of channel c is tokens[at * d + c].
        let column = tokens.get_mut(c..).ok_or(internal("pe tokens"))?.iter_mut().step_by(d);
        for (at, (t, &m)) in column.zip(plane).enumerate() {
            let (y, x) = (at / wc1, at % wc1);
            let pos = if c % 4 < 2 { (x + 1) as f32 } else { (y + 1) as f32 };
            let a = pos * div;
            let pe = if c % 2 == 0 { libm::sinf(a) } else { libm::cosf(a) };
            *t = m + pe;
        }
    }
    Ok(())
}
