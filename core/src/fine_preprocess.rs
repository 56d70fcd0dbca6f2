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
//!
//! **Sparse pass** ([`FineStage::Sparse`]): fine matching reads the 1/2 output only in the rows
//! of its windows, which the caller marks in [`FpnScratch::need1`] ([`mark_rows`]). A band then
//! runs its second convolution only when it holds a marked row, and its first convolution only
//! when it or the next band does (the next band's second convolution reads its last rows); the
//! 1/4 level's marked rows are those the 1/2 level's inputs read ([`mark_level_inputs`]). Every
//! call the sparse pass makes covers exactly the rows the dense pass gives that call (the first
//! convolution's call starts where the dense one does, even after a skipped band), and the level
//! input is computed row by row, so each row that is computed has the dense bits; this matters
//! for int8, whose activation scale is taken over the rows of a call. Rows that are skipped keep
//! the backbone's values and are never read.

use matchgs_weights::ModelConfig;

use crate::arena::{mul, scratch_layout};
use crate::backbone::LineBuffer;
use crate::error::{internal, Error};
use crate::geometry::{max_of, ImageDims, BAND, MLP_TILE};
use crate::interface::FineStage;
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
        /// A sparse pass's marks on the 1/2-resolution output rows (non-zero: computed), one
        /// byte per row, filled by the caller ([`mark_rows`]).
        need1: u8,
        /// The same for the 1/4 level, derived from `need1` ([`mark_level_inputs`]).
        need2: u8,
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
        line_in: mul(mid_row, BAND + AHEAD + 1)?,
        line_mid: mul(mid_row, BAND + AHEAD + 1)?,
        conv: level.into_iter().map(|convs| scratch_len_packed_together(convs, tasks)).max().unwrap_or(0),
        pack: gemm::scratch_len(d, d),
        int8: int8_len(config, w4, w2),
        need1: max_of(dims, |x| x.h2),
        need2: max_of(dims, |x| x.h4),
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

/// Multiply-adds of one FPN pass: what it `computed`, and what the `dense` pass computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Work {
    pub computed: u64,
    pub dense: u64,
}

impl Work {
    fn add(&mut self, rows: usize, all_rows: usize, per_row: usize) {
        self.computed += (rows * per_row) as u64;
        self.dense += (all_rows * per_row) as u64;
    }
}

/// Marks in `need1` (one byte per row of a 1/2-resolution map of `hh` rows) the rows that the
/// full-resolution rows `[lo, hi)` read through the final x2 upsampling ([`fine_pixel`]): both
/// taps of each row, even a tap of weight 0.
pub fn mark_rows(need1: &mut [u8], lo: usize, hi: usize, hh: usize) {
    for y in lo..hi {
        mark_taps(need1, fine_taps(y, hh));
    }
}

/// Marks both rows an upsampled row reads.
fn mark_taps(need: &mut [u8], t: Taps) {
    for i in [t.i0, t.i1] {
        if let Some(v) = need.get_mut(i) {
            *v = 1;
        }
    }
}

/// Rows past its band that a band's first convolution computes: band `[r0, r1)` computes the
/// first convolution's rows `[r0 + AHEAD, r1 + AHEAD)` (the first band from row 0), so that with
/// `BAND` a multiple of 4 every call covers whole tile rows of Winograd F(4x4) (whose partial
/// tile rows at a slab's edge would fall back to the scalar kernel); the second convolution of
/// the band reads rows `[r0 - 1, r1 + 1)`, which this band and the one before computed.
const AHEAD: usize = 4;
const _: () = assert!(BAND.is_multiple_of(AHEAD));

/// The first convolution's rows that band `[r0, r1)` of a level of `h` rows computes in the
/// dense pass ([`AHEAD`]).
fn mid_rows(r0: usize, r1: usize, h: usize) -> (usize, usize) {
    let start = if r0 == 0 { 0 } else { (r0 + AHEAD).min(h) };
    (start, (r1 + AHEAD).min(h))
}

/// Level input rows (clipped) that the first convolution of band `[r0, r1)` reads: one row
/// beyond [`mid_rows`] on each side.
fn input_rows(r0: usize, r1: usize, h: usize) -> (usize, usize) {
    let (a, b) = mid_rows(r0, r1, h);
    (a.saturating_sub(1), (b + 1).min(h))
}

/// What band `j` (output rows `[j * BAND, (j + 1) * BAND)`) of a level of `h` rows computes in a
/// sparse pass with marks `need` (`None`: dense): `(its first convolution, its second)`.
fn band_work(need: Option<&[u8]>, j: usize, h: usize) -> (bool, bool) {
    let Some(need) = need else { return (true, true) };
    let marked = |k: usize| {
        let (r0, r1) = (k * BAND, ((k + 1) * BAND).min(h));
        r0 < r1 && need.get(r0..r1).is_some_and(|rows| rows.iter().any(|&v| v != 0))
    };
    let out = marked(j);
    (out || marked(j + 1), out)
}

/// Marks in `need2` (the 1/4 level, `h4` rows) the rows that a sparse pass of the 1/2 level with
/// marks `need1` (`h2` rows) reads through the upsampling of its input.
pub fn mark_level_inputs(need1: &[u8], h2: usize, need2: &mut [u8], h4: usize) {
    need2.iter_mut().take(h4).for_each(|v| *v = 0);
    for j in 0..h2.div_ceil(BAND) {
        if band_work(Some(need1), j, h2).0 {
            let (lo, hi) = input_rows(j * BAND, ((j + 1) * BAND).min(h2), h2);
            for y in lo..hi {
                mark_taps(need2, taps(y, h4, 2));
            }
        }
    }
}

/// Runs the FPN of one image. `tokens` are the coarse tokens already divided by `sqrt(C)`;
/// `x2` and `x1` (the backbone maps) are overwritten with the level outputs, `x1` ending as the
/// 1/2-resolution map whose x2 upsampling is the fine feature map. With [`FineStage::Sparse`],
/// only the rows that `s.need1` marks (and the rows they depend on) are computed (module docs).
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
    stage: FineStage,
    s: FpnScratch,
) -> Result<Work, Error> {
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
    let mut work = Work::default();
    work.add(l, l, d * d);
    let (need1, need2) = match stage {
        FineStage::Dense => (None, None),
        FineStage::Sparse => {
            let need1 = s.need1.get(..dims.h2).ok_or(internal("fpn row marks"))?;
            let need2 = s.need2.get_mut(..dims.h4).ok_or(internal("fpn row marks"))?;
            mark_level_inputs(need1, dims.h2, need2, dims.h4);
            (Some(need1), Some(&*need2))
        }
    };
    let coarse = Slab::full(lat, d, dims.hc, dims.wc)?;
    let lines = (&mut *s.line_in, &mut *s.line_mid, &mut *s.conv);
    let shape = (c2, dims.h4, dims.w4, d);
    level(be, par, &fw.level2, &coarse, x2, shape, need2, lines, &mut *s.int8, &mut work)?;
    let coarse = Slab::full(x2, c2, dims.h4, dims.w4)?;
    let lines = (s.line_in, s.line_mid, s.conv);
    level(be, par, &fw.level1, &coarse, x1, (c1, dims.h2, dims.w2, c2), need1, lines, s.int8, &mut work)?;
    Ok(work)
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

/// One streamed level: `skip` (`cskip x h x w`, `shape = (cskip, h, w, cmid)`) becomes
/// `conv_b(LReLU(BN(conv_a(lateral(skip) + up2(coarse)))))`, in the bands [`band_work`] gives
/// for the marks `need` (`None`: every band); the multiply-adds are added to `work`.
#[allow(clippy::too_many_arguments)]
fn level(
    be: Kernels,
    par: &dyn Parallel,
    lv: &Level,
    coarse: &Slab,
    skip: &mut [f32],
    (cskip, h, w, cmid): (usize, usize, usize, usize),
    need: Option<&[u8]>,
    (line_in, line_mid, scratch): (&mut [f32], &mut [f32], &mut [f32]),
    int8: &mut [f32],
    work: &mut Work,
) -> Result<(), Error> {
    if coarse.c != cmid || coarse.h * 2 != h || coarse.w * 2 != w {
        return Err(internal("fpn level sizes"));
    }
    let mut lateral_q = match lv.lateral_q.filter(|_| supported(be)) {
        Some(q) => Some(pack_lateral(&q, int8)?),
        None => None,
    };
    let mut lin = LineBuffer::new(line_in, cmid, BAND + AHEAD + 1, h, w)?;
    let mut lmid = LineBuffer::new(line_mid, cmid, BAND + AHEAD + 1, h, w)?;
    // Both convolutions packed once for the whole level (not once per band).
    let (conv_a_q, conv_b_q) = (lv.conv_a_q.as_ref(), lv.conv_b_q.as_ref());
    let (packed_a, scratch) = pack_any(be, &lv.conv_a, conv_a_q, scratch)?;
    let (packed_b, scratch) = pack_any(be, &lv.conv_b, conv_b_q, scratch)?;
    // Rows computed by the level input, the first and the second convolution.
    let mut rows = [0usize; 3];
    for band in 0..h.div_ceil(BAND) {
        let (r0, r1) = (band * BAND, ((band + 1) * BAND).min(h));
        let (first, second) = band_work(need, band, h);
        if !first {
            continue;
        }
        let (ilo, ihi) = input_rows(r0, r1, h);
        let fresh = lin.advance(ilo, ihi)?;
        rows[0] += ihi.saturating_sub(fresh);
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
        // First conv, BN, LeakyReLU: rows `mid_rows` (the second conv reads [r0 - 1, r1 + 1)),
        // in the call the dense pass makes, even after a skipped band (module docs).
        let (dense_start, mhi) = mid_rows(r0, r1, h);
        let fresh = lmid.advance(r0.saturating_sub(1), mhi)?.max(dense_start);
        rows[1] += mhi.saturating_sub(fresh);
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
        if !second {
            continue;
        }
        // Second conv into the level output, in place over rows [r0, r1).
        rows[2] += r1 - r0;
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
    }
    work.add(rows[0], h, cskip * cmid * w);
    work.add(rows[1], h, 9 * cmid * cmid * w);
    work.add(rows[2], h, 9 * cmid * cskip * w);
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
