//! The MatchGS patch-embedding head (docs/architecture.md §2; parity reference `python/matchgs_train/patch_head.py`).
//!
//! On the coarse transformer output `F` (`[L, C]`, before any `1/sqrt(C)` scaling):
//! `F' = F W_t^T + b_t` per cell, `E = LeakyReLU_0.01(conv3x3(F') + b_c)` with zero padding,
//! `q = E W_p^T + b_p` per cell, then `q / max(||q||_2, 1e-12)` over channels. The joint
//! similarity adds `lambda^2 * q0 . q1` to the feature similarity (see `coarse_matching`).

use matchgs_weights::{HeadConfig, ModelConfig};

use crate::arena::{mul, scratch_layout};
use crate::error::{internal, Error};
use crate::geometry::{max_of, ImageDims};
use crate::kernels::activation::{Act, LEAKY_SLOPE};
use crate::kernels::conv3x3::{self, conv3x3_rows_with, Conv3x3};
use crate::kernels::gemm::linear;
use crate::kernels::Kernels;
use crate::parallel::Parallel;
use crate::tensor::{Slab, SlabMut};
use crate::weights::{name, Loader};

/// Weights of the head.
#[derive(Clone, Copy, Debug)]
pub struct HeadWeights<'a> {
    pub transform_w: &'a [f32],
    pub transform_b: &'a [f32],
    pub conv_w: &'a [f32],
    pub conv_b: &'a [f32],
    pub proj_w: &'a [f32],
    pub proj_b: &'a [f32],
    pub lambda: f32,
}

/// Loads (and checks) the head of a config that has one.
pub(crate) fn load<'s>(ld: &mut Loader<'s>, config: &ModelConfig, hc: &HeadConfig) -> Result<HeadWeights<'s>, Error> {
    let d = config.d_model as usize;
    let (t, e, q) = (hc.transformed_dim as usize, hc.hidden_dim as usize, hc.embed_dim as usize);
    let lambda = ld.get(&name!("patch_head.lambda"), &[1])?;
    Ok(HeadWeights {
        transform_w: ld.get(&name!("patch_head.transform.weight"), &[t, d])?,
        transform_b: ld.get(&name!("patch_head.transform.bias"), &[t])?,
        conv_w: ld.conv3x3(&name!("patch_head.conv.weight"), &[e, t, 3, 3])?.0,
        conv_b: ld.get(&name!("patch_head.conv.bias"), &[e])?,
        proj_w: ld.get(&name!("patch_head.proj.weight"), &[q, e])?,
        proj_b: ld.get(&name!("patch_head.proj.bias"), &[q])?,
        lambda: lambda.first().copied().unwrap_or(0.0),
    })
}

scratch_layout! {
    /// Element counts of one image's head scratch ([`plan`]).
    pub struct ScratchSizes;
    /// Scratch of one image's head pass.
    struct HeadScratch {
        /// `F'` channel-major `[T][L]`.
        transformed: f32,
        /// Conv output channel-major `[E][L]`.
        conv: f32,
        /// Conv output as tokens `[L][E]`.
        tokens: f32,
        /// The convolution's packed weights and per-task staging.
        conv_scratch: f32,
    }
}

/// The scratch of one image's pass (the larger image) with `tasks` tasks.
pub fn plan(hc: &HeadConfig, dims: &[ImageDims; 2], tasks: usize) -> Result<ScratchSizes, Error> {
    let lmax = max_of(dims, |x| x.l);
    let (t, e) = (hc.transformed_dim as usize, hc.hidden_dim as usize);
    Ok(ScratchSizes {
        transformed: mul(lmax, t)?,
        conv: mul(lmax, e)?,
        tokens: mul(lmax, e)?,
        conv_scratch: conv3x3::scratch_len(t, e, max_of(dims, |x| x.wc), 1, tasks),
    })
}

/// f32 elements of each image's patch embeddings `q` (`[L, Q]`).
pub fn embeddings_len(hc: &HeadConfig, dims: &[ImageDims; 2]) -> Result<[usize; 2], Error> {
    Ok([mul(dims[0].l, hc.embed_dim as usize)?, mul(dims[1].l, hc.embed_dim as usize)?])
}

/// Computes `q` (`[L, Q]`, L2-normalised rows) of one image from its tokens `feat` (`[L, C]`).
#[allow(clippy::too_many_arguments)]
pub fn embed(
    be: Kernels,
    par: &dyn Parallel,
    hw: &HeadWeights,
    hc: &HeadConfig,
    d: usize,
    feat: &[f32],
    hcells: usize,
    wcells: usize,
    s: HeadScratch,
    q: &mut [f32],
) -> Result<(), Error> {
    let l = hcells * wcells;
    let (t, e, qd) = (hc.transformed_dim as usize, hc.hidden_dim as usize, hc.embed_dim as usize);
    // F' channel-major: row o is dot(W_t[o], F_l) + b_t[o] over l.
    let tr = s.transformed.get_mut(..t * l).ok_or(internal("head transformed"))?;
    linear(be, hw.transform_w, t, d, feat, l, None, Act::None, tr, l)?;
    for (row, &b) in tr.chunks_exact_mut(l).zip(hw.transform_b) {
        row.iter_mut().for_each(|v| *v += b);
    }
    let conv = Conv3x3 { weight: hw.conv_w, bias: Some(hw.conv_b), cin: t, cout: e, stride: 1 };
    let input = Slab::full(tr, t, hcells, wcells)?;
    let cv = s.conv.get_mut(..e * l).ok_or(internal("head conv"))?;
    let mut out = SlabMut::full(cv, e, hcells, wcells)?;
    let act = Act::LeakyRelu(LEAKY_SLOPE);
    conv3x3_rows_with(be, par, &conv, &input, &mut out, act, 0, hcells, s.conv_scratch)?;
    let tok = s.tokens.get_mut(..l * e).ok_or(internal("head tokens"))?;
    for (p, row) in tok.chunks_exact_mut(e).enumerate() {
        for (ch, v) in row.iter_mut().enumerate() {
            *v = cv.get(ch * l + p).copied().unwrap_or(0.0);
        }
    }
    let q = q.get_mut(..l * qd).ok_or(internal("head q"))?;
    linear(be, tok, l, e, hw.proj_w, qd, Some(hw.proj_b), Act::None, q, qd)?;
    for row in q.chunks_exact_mut(qd) {
        let n = libm::sqrtf(row.iter().map(|v| v * v).sum::<f32>());
        let n = if n > 1e-12 { n } else { 1e-12 };
        row.iter_mut().for_each(|v| *v /= n);
    }
    Ok(())
}
