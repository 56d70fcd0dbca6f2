//! The fine feature-fusion FPN (`FinePreprocess.inter_fpn` upstream), per image:
//!
//! ```text
//! c  = up2(layer3_outconv(F / sqrt(C)))                              1/4 res, d channels
//! x2 = layer2_outconv2(layer2_outconv(x2) + c)                       conv3x3, BN, LeakyReLU, conv3x3 -> c2
//! x1 = layer1_outconv2(layer1_outconv(x1) + up2(x2))                 conv3x3, BN, LeakyReLU, conv3x3 -> c1
//! fine = up2(x1)                                                     full resolution, c1 channels
//! ```
//!
//! All convolutions are bias-free, every `up2` is bilinear with `align_corners=False`, the
//! BatchNorms are eval BatchNorms (not fused). The two levels are streamed in bands of [`BAND`]
//! output rows: the level input (lateral 1x1 conv plus upsampled coarser map) and the first conv's
//! output live in line buffers that carry the rows shared with the next band, and the level output
//! overwrites the backbone map in place (`x2`, then `x1`), which is safe because a band only reads
//! rows the output has not reached. The final `up2` to full resolution is never materialised:
//! [`fine_pixel`] evaluates it at the window pixels fine matching needs, with the same formula.

use matchgs_weights::ModelConfig;

use crate::arena::{mul, scratch_layout};
use crate::backbone::LineBuffer;
use crate::error::{internal, Error};
use crate::geometry::{max_of, ImageDims, BAND, MLP_TILE};
use crate::kernels::activation::{Act, LEAKY_SLOPE};
use crate::kernels::batchnorm::{batchnorm_rows, BatchNorm};
use crate::kernels::conv1x1::conv1x1_rows;
use crate::kernels::conv3x3::Conv3x3;
use crate::kernels::conv3x3_int8::{
    conv3x3_any_packed, pack_any, quant_of, scratch_len_packed_together, supported, QuantConv3x3,
};
use crate::kernels::gemm::{self, linear_with};
use crate::kernels::linear_int8::{self, PackedLinear, QuantLinear, Tokens};
use crate::kernels::upsample::{row_nested, taps, Taps};
use crate::kernels::Kernels;
use crate::parallel::Parallel;
use crate::tensor::{Slab, SlabMut};
use crate::weights::{name, Loader};

/// One FPN level: lateral 1x1 conv, then conv3x3 -> BN -> LeakyReLU -> conv3x3.
#[derive(Clone, Copy, Debug)]
pub struct Level<'a> {
    pub lateral: &'a [f32],
    /// `lateral` as stored when int8 (run by the integer kernel where the backend has one).
    pub lateral_q: Option<QuantLinear<'a>>,
    pub conv_a: Conv3x3<'a>,
    /// `conv_a` as stored when int8 (run by the integer kernel where the backend has one).
    pub conv_a_q: Option<QuantConv3x3<'a>>,
    pub bn: BatchNorm<'a>,
    pub conv_b: Conv3x3<'a>,
    pub conv_b_q: Option<QuantConv3x3<'a>>,
}

/// Weights of the FPN.
#[derive(Clone, Copy, Debug)]
pub struct FpnWeights<'a> {
    pub layer3_outconv: &'a [f32],
    pub layer3_outconv_q: Option<QuantLinear<'a>>,
    pub level2: Level<'a>,
    pub level1: Level<'a>,
}

fn load_level<'s>(ld: &mut Loader<'s>, k: usize, cskip: usize, cmid: usize) -> Result<Level<'s>, Error> {
    let p = "fine_preprocess";
    let lname = name!("{p}.layer{k}_outconv.weight");
    let lateral = ld.get_unless_int8(&lname, &[cmid, cskip, 1, 1])?;
    let lateral_q = QuantLinear::of(ld.raw(&lname)?, cmid, cskip);
    let (wa, diag_a) = ld.conv3x3(&name!("{p}.layer{k}_outconv2.0.weight"), &[cmid, cmid, 3, 3])?;
    let mut bn = |field: &str| ld.get(&name!("{p}.layer{k}_outconv2.1.{field}"), &[cmid]);
    let bn = BatchNorm { weight: bn("weight")?, bias: bn("bias")?, mean: bn("running_mean")?, var: bn("running_var")? };
    let (wb, diag_b) = ld.conv3x3(&name!("{p}.layer{k}_outconv2.3.weight"), &[cskip, cmid, 3, 3])?;
    let conv_a = Conv3x3 { weight: wa, bias: None, cin: cmid, cout: cmid, stride: 1 };
    let conv_b = Conv3x3 { weight: wb, bias: None, cin: cmid, cout: cskip, stride: 1 };
    Ok(Level {
        lateral,
        lateral_q,
        conv_a,
        conv_a_q: quant_of(conv_a, ld.raw(&name!("{p}.layer{k}_outconv2.0.weight"))?, diag_a),
        bn,
        conv_b,
        conv_b_q: quant_of(conv_b, ld.raw(&name!("{p}.layer{k}_outconv2.3.weight"))?, diag_b),
    })
}

/// Loads (and checks) the FPN weights.
pub(crate) fn load<'s>(ld: &mut Loader<'s>, config: &ModelConfig) -> Result<FpnWeights<'s>, Error> {
    let wd = config.backbone_widths.map(|v| v as usize);
    let (c1, c2, d) = (wd[1], wd[2], wd[3]);
    let name3 = name!("fine_preprocess.layer3_outconv.weight");
    Ok(FpnWeights {
        layer3_outconv: ld.get_unless_int8(&name3, &[d, d, 1, 1])?,
        layer3_outconv_q: QuantLinear::of(ld.raw(&name3)?, d, d),
        level2: load_level(ld, 2, c2, d)?,
        level1: load_level(ld, 1, c1, c2)?,
    })
}

scratch_layout! {
    /// Element counts of one image's FPN scratch ([`plan`]).
    pub struct ScratchSizes;
    /// Scratch of one image's FPN pass.
    struct FpnScratch {
        /// `d x h/8 x w/8`.
        lateral: f32,
        line_in: f32,
        line_mid: f32,
        /// Scratch of the SIMD convolutions of the larger level (both its convolutions).
        conv: f32,
        /// Packing scratch of the SIMD product of the lateral 1x1 convolution on the tokens.
        pack: f32,
        /// The int8 lateral convolutions' packed weights and tile ([`int8_len`]).
        int8: f32,
    }
}

/// The scratch of one image's pass (the larger image) with `tasks` tasks.
pub fn plan(config: &ModelConfig, dims: &[ImageDims; 2], tasks: usize) -> Result<ScratchSizes, Error> {
    let wd = config.backbone_widths.map(|v| v as usize);
    let (c1, c2, d) = (wd[1], wd[2], wd[3]);
    let (w4, w2) = (max_of(dims, |x| x.w4), max_of(dims, |x| x.w2));
    // The 1/4 level mixes d channels at width w4, the 1/2 level c2 channels at width w2.
    let mid_row = mul(d, w4)?.max(mul(c2, w2)?);
    // Each level packs both its convolutions once, then runs them with the rest.
    let level = [(&[(d, d, w4, 1), (d, c2, w4, 1)]), (&[(c2, c2, w2, 1), (c2, c1, w2, 1)])];
    Ok(ScratchSizes {
        lateral: mul(d, max_of(dims, |x| x.l))?,
        line_in: mul(mid_row, BAND + 4)?,
        line_mid: mul(mid_row, BAND + 2)?,
        conv: level.into_iter().map(|convs| scratch_len_packed_together(convs, tasks)).max().unwrap_or(0),
        pack: gemm::scratch_len(d, d),
        int8: int8_len(config, w4, w2),
    })
}

/// f32 words of [`FpnScratch::int8`]: the largest lateral's packing and tile (the token lateral
/// in tiles of [`MLP_TILE`] tokens, the level laterals one row at a time).
pub fn int8_len(config: &ModelConfig, w4: usize, w2: usize) -> usize {
    let wd = config.backbone_widths.map(|v| v as usize);
    let (c1, c2, d) = (wd[1], wd[2], wd[3]);
    let one = |n: usize, k: usize, nt: usize| linear_int8::packed_len(n, k) + linear_int8::tile_len(n, k, nt);
    one(d, d, MLP_TILE).max(one(d, c2, w4)).max(one(c2, c1, w2))
}

/// Runs the FPN of one image. `tokens` are the coarse tokens already divided by `sqrt(C)`;
/// `x2` and `x1` (the backbone maps) are overwritten with the level outputs, `x1` ending as the
/// 1/2-resolution map whose x2 upsampling is the fine feature map.
#[allow(clippy::too_many_arguments)]
pub fn run(
    be: Kernels,
    par: &dyn Parallel,
    fw: &FpnWeights,
    config: &ModelConfig,
    dims: &ImageDims,
    tokens: &[f32],
    x2: &mut [f32],
    x1: &mut [f32],
    s: FpnScratch,
) -> Result<(), Error> {
    let wd = config.backbone_widths.map(|v| v as usize);
    let (c1, c2, d) = (wd[1], wd[2], wd[3]);
    let l = dims.l;
    // layer3_outconv on tokens, channel-major out: y[co][l] = dot(W[co], t_l).
    let lat = s.lateral.get_mut(..d * l).ok_or(internal("fpn lateral"))?;
    match fw.layer3_outconv_q.filter(|_| supported(be)) {
        Some(q) => {
            let (packed, tile) = pack_lateral(&q, &mut *s.int8)?;
            for t0 in (0..l).step_by(MLP_TILE) {
                let nt = MLP_TILE.min(l - t0);
                let x = tokens.get(t0 * d..(t0 + nt) * d).ok_or(internal("fpn tokens"))?;
                let (o, ld) = linear_int8::tile(be, &packed, Tokens::Rows(x), nt, None, Act::None, &mut *tile)?;
                for (dst, src) in lat.chunks_exact_mut(l).zip(o.chunks_exact(ld)) {
                    dst.get_mut(t0..t0 + nt).ok_or(internal("fpn lateral"))?.copy_from_slice(&src[..nt]);
                }
            }
        }
        None => linear_with(be, fw.layer3_outconv, d, d, tokens, l, None, Act::None, lat, l, &mut *s.pack)?,
    }
    let coarse = Slab::full(lat, d, dims.hc, dims.wc)?;
    let lines = (&mut *s.line_in, &mut *s.line_mid, &mut *s.conv);
    level(be, par, &fw.level2, &coarse, x2, c2, dims.h4, dims.w4, d, lines, &mut *s.int8)?;
    let coarse = Slab::full(x2, c2, dims.h4, dims.w4)?;
    level(be, par, &fw.level1, &coarse, x1, c1, dims.h2, dims.w2, c2, (s.line_in, s.line_mid, s.conv), s.int8)
}

/// Packs an int8 lateral into the front of `scratch`; returns it and the rest (the tile scratch).
fn pack_lateral<'s>(q: &QuantLinear, scratch: &'s mut [f32]) -> Result<(PackedLinear<'s>, &'s mut [f32]), Error> {
    let len = linear_int8::packed_len(q.n, q.k);
    if scratch.len() < len {
        return Err(internal("fpn int8 scratch"));
    }
    let (words, rest) = scratch.split_at_mut(len);
    linear_int8::pack(q, words)?;
    Ok((PackedLinear::view(words, q.n, q.k)?, rest))
}

/// One streamed level: `skip` (`cskip x h x w`) becomes
/// `conv_b(LReLU(BN(conv_a(lateral(skip) + up2(coarse)))))`.
#[allow(clippy::too_many_arguments)]
fn level(
    be: Kernels,
    par: &dyn Parallel,
    lv: &Level,
    coarse: &Slab,
    skip: &mut [f32],
    cskip: usize,
    h: usize,
    w: usize,
    cmid: usize,
    (line_in, line_mid, scratch): (&mut [f32], &mut [f32], &mut [f32]),
    int8: &mut [f32],
) -> Result<(), Error> {
    if coarse.c != cmid || coarse.h * 2 != h || coarse.w * 2 != w {
        return Err(internal("fpn level sizes"));
    }
    let mut lateral_q = match lv.lateral_q.filter(|_| supported(be)) {
        Some(q) => Some(pack_lateral(&q, int8)?),
        None => None,
    };
    let mut lin = LineBuffer::new(line_in, cmid, BAND + 4, h, w)?;
    let mut lmid = LineBuffer::new(line_mid, cmid, BAND + 2, h, w)?;
    // Both convolutions packed once for the whole level (not once per band).
    let (conv_a_q, conv_b_q) = (lv.conv_a_q.as_ref(), lv.conv_b_q.as_ref());
    let (packed_a, scratch) = pack_any(be, &lv.conv_a, conv_a_q, scratch)?;
    let (packed_b, scratch) = pack_any(be, &lv.conv_b, conv_b_q, scratch)?;
    let mut r0 = 0;
    while r0 < h {
        let r1 = (r0 + BAND).min(h);
        // Level input rows [r0 - 2, r1 + 2).
        let (ilo, ihi) = (r0.saturating_sub(2), (r1 + 2).min(h));
        let fresh = lin.advance(ilo, ihi)?;
        if fresh < ihi {
            let mut dst = lin.slab_mut();
            for ch in 0..cmid {
                let plane = coarse
                    .data
                    .get(ch * coarse.h * coarse.w..(ch + 1) * coarse.h * coarse.w)
                    .ok_or(internal("fpn coarse plane"))?;
                for y in fresh..ihi {
                    let t: Taps = taps(y, coarse.h, 2);
                    let a = plane.get(t.i0 * coarse.w..(t.i0 + 1) * coarse.w).ok_or(internal("fpn coarse row"))?;
                    let b = plane.get(t.i1 * coarse.w..(t.i1 + 1) * coarse.w).ok_or(internal("fpn coarse row"))?;
                    let out = dst.row_mut(ch, y).ok_or(internal("fpn line row"))?;
                    row_nested(be, a, b, t.l0, t.l1, 2, out)?;
                }
            }
            match &mut lateral_q {
                // One row of pixels per tile: input channel c of pixel x at skip[c * h * w + y * w + x].
                Some((packed, tile)) => {
                    for y in fresh..ihi {
                        let x = skip.get(y * w..).ok_or(internal("fpn skip row"))?;
                        let (o, ld) =
                            linear_int8::tile(be, packed, Tokens::Columns(x, h * w), w, None, Act::None, tile)?;
                        for (ch, src) in o.chunks_exact(ld).enumerate().take(cmid) {
                            let d = dst.row_mut(ch, y).ok_or(internal("fpn line row"))?;
                            d.iter_mut().zip(src).for_each(|(d, &v)| *d += v);
                        }
                    }
                }
                None => conv1x1_rows(be, lv.lateral, &Slab::full(skip, cskip, h, w)?, &mut dst, fresh, ihi, true)?,
            }
        }
        // First conv, BN, LeakyReLU: rows [r0 - 1, r1 + 1).
        let (mlo, mhi) = (r0.saturating_sub(1), (r1 + 1).min(h));
        let fresh = lmid.advance(mlo, mhi)?;
        if fresh < mhi {
            let mut dst = lmid.slab_mut();
            conv3x3_any_packed(
                be,
                par,
                &lv.conv_a,
                conv_a_q,
                &packed_a,
                &lin.slab(),
                &mut dst,
                Act::None,
                fresh,
                mhi,
                &mut *scratch,
            )?;
            batchnorm_rows(be, &lv.bn, Act::LeakyRelu(LEAKY_SLOPE), &mut dst, fresh, mhi)?;
        }
        // Second conv into the level output, in place over rows [r0, r1).
        let mut out = SlabMut::full(skip, cskip, h, w)?;
        conv3x3_any_packed(
            be,
            par,
            &lv.conv_b,
            conv_b_q,
            &packed_b,
            &lmid.slab(),
            &mut out,
            Act::None,
            r0,
            r1,
            &mut *scratch,
        )?;
        r0 = r1;
    }
    Ok(())
}

/// Taps of the x2 upsampling from the 1/2 map to full resolution along one axis.
#[inline]
pub fn fine_taps(full_index: usize, half_len: usize) -> Taps {
    taps(full_index, half_len, 2)
}

/// The full-resolution fine feature at `(y, x)` (inside the image) for every channel, from the
/// 1/2-resolution FPN output `half` (`c x hh x wh`), written to `out[..c]`.
pub fn fine_pixel(
    half: &[f32],
    c: usize,
    hh: usize,
    wh: usize,
    y: usize,
    x: usize,
    out: &mut [f32],
) -> Result<(), Error> {
    let ty = fine_taps(y, hh);
    let tx = fine_taps(x, wh);
    let plane_len = hh * wh;
    for (ch, o) in out.iter_mut().take(c).enumerate() {
        let plane = half.get(ch * plane_len..(ch + 1) * plane_len).ok_or(internal("fine plane"))?;
        *o = crate::kernels::upsample::pixel_nested(plane, wh, ty, tx);
    }
    Ok(())
}
