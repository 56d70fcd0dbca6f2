//! LoFTR's ResNet-FPN 8/2 backbone (upstream `ResNetFPN_8_2`), BatchNorms folded at conversion:
//!
//! ```text
//! x0 = relu(conv7x7_s2(img))                                  1/2, width.0
//! x1 = layer1(x0), x2 = layer2(x1), x3 = layer3(x2)           1/2, 1/4, 1/8
//!   BasicBlock: relu(skip + conv2(relu(conv1(x)))), skip = x or the strided 1x1 downsample
//! c  = layer3_outconv(x3)                                     the coarse map (1/8)
//! m2 = layer2_outconv2(layer2_outconv(x2) + up2(c))           1/4, width.2
//! f  = layer1_outconv2(layer1_outconv(x1) + up2(m2))          1/2, width.1: the fine map
//!   outconv2 = conv3x3 (+ folded BN), LeakyReLU, conv3x3; up2 = bilinear, align_corners=True
//! ```
//!
//! Memory, per image: whole maps only where a later layer reads all of them: `x1` and `half` at 1/2
//! and `quarter` at 1/4, plus two bands at 1/2. `half` holds layer1's temporary, then every 1/4
//! and 1/8 map of layer2 and layer3 (`HalfParts`). A block's second convolution is added to its
//! skip band by band, and the FPN at 1/2 (the sum and its two convolutions) runs band by band, the
//! halo rows recomputed per band (`FpnTail`). The scratch is planned by [`plan`].
//!
//! In int8 files, on a backend with a dot-product integer kernel
//! ([`int8_pays`](super::transformer::int8_pays)), the 3x3 convolutions run on the int8 weights
//! with activations quantized per call (per band where banded), as EfficientLoFTR's; elsewhere
//! the weights are widened to f32.

use matchgs_weights::{ModelConfig, WeightsFile};

use crate::arena::{mul, scratch_layout, sum};
use crate::error::{internal, Error};
use crate::geometry::ImageDims;
use crate::interface::GrayImage;
use crate::kernels::activation::{Act, LEAKY_SLOPE};
use crate::kernels::conv1x1::{self as conv1x1, conv1x1_rows_with};
use crate::kernels::conv3x3::{auto_algo, scratch_len_algo, Algo, Conv3x3};
use crate::kernels::conv3x3_int8::{self as int8, conv3x3_any_packed, pack_any_algo, quant_of, QuantConv3x3};
use crate::kernels::conv7x7::conv7x7_s2;
use crate::kernels::resize::{up2_align_corners, up2_align_corners_rows};
use crate::kernels::Kernels;
use crate::parallel::Parallel;
use crate::tensor::{Slab, SlabMut};
use crate::weights::{name, Loader, Name};

/// Output rows per band of the banded convolutions (a multiple of 4, so that Winograd tiles never
/// straddle two bands).
pub const BAND: usize = 32;

/// Rows beyond [`BAND`] of the FPN tail's two bands: the middle map holds a band's rows, its
/// halo row above and up to 4 rows below (whole tiles); the sum, the rows of the middle map's new
/// tiles and one beyond each side.
const TAIL_EXTRA: usize = 5;

scratch_layout! {
    /// Element counts of one image's backbone and FPN scratch.
    pub struct ScratchSizes;
    /// The regions, carved from the scratch.
    struct Scratch {
        /// The image as f32 (`/255`).
        plane: f32,
        /// `x0`, then `x1` (1/2), then the FPN's middle 1/2 map's source.
        x1: f32,
        /// 1/2: layer1's temporary, then layer2 and layer3 (`HalfParts`).
        half: f32,
        /// 1/4: layer2's first convolutions, then the FPN's 1/4 maps.
        quarter: f32,
        /// [`BAND`] + `TAIL_EXTRA` rows at 1/2 of the widest map (a block's second convolution,
        /// the FPN's middle map).
        band: f32,
        /// [`BAND`] + `TAIL_EXTRA` rows of the FPN's 1/2 sum.
        sum_band: f32,
        /// The 3x3 convolutions' packing and staging scratch (f32 or int8).
        conv: f32,
        /// Weights widened to f32 (f16, int8 files): one convolution at a time.
        dequant: f32,
    }
}

/// The maps `half` holds while layer2 and layer3 run: `x2` (later the FPN's 1/4 temporary), the
/// strided downsample's input, and the 1/8 temporary and `x3`.
#[derive(Clone, Copy)]
struct HalfParts {
    x2: usize,
    sub: usize,
    a8: usize,
    x3: usize,
}

impl HalfParts {
    fn new(config: &ModelConfig, d: &ImageDims) -> Result<HalfParts, Error> {
        let [_, w1, w2, w3] = widths(config);
        let (p4, p8) = (mul(d.h4, d.w4)?, mul(d.hc, d.wc)?);
        Ok(HalfParts {
            x2: mul(w2.max(w3), p4)?,
            sub: mul(w1, p4)?.max(mul(w2, p8)?),
            a8: mul(w3, p8)?,
            x3: mul(w3, p8)?,
        })
    }

    fn total(&self) -> Result<usize, Error> {
        sum(&[self.x2, self.sub, self.a8, self.x3])
    }

    /// `half` cut into the four maps.
    #[allow(clippy::type_complexity)]
    fn carve<'h>(
        &self,
        half: &'h mut [f32],
    ) -> Result<(&'h mut [f32], &'h mut [f32], &'h mut [f32], &'h mut [f32]), Error> {
        let bad = || internal("loftr backbone half-resolution scratch");
        let (x2, r) = half.split_at_mut_checked(self.x2).ok_or_else(bad)?;
        let (sub, r) = r.split_at_mut_checked(self.sub).ok_or_else(bad)?;
        let (a8, r) = r.split_at_mut_checked(self.a8).ok_or_else(bad)?;
        Ok((x2, sub, a8, r.get_mut(..self.x3).ok_or_else(bad)?))
    }
}

/// The widths `[w0, w1, w2, w3]`.
fn widths(config: &ModelConfig) -> [usize; 4] {
    config.backbone_widths.map(|v| v as usize)
}

/// The 3x3 convolutions as `(cin, cout, input width, stride)` for an image.
fn convs(config: &ModelConfig, d: &ImageDims) -> [(usize, usize, usize, usize); 16] {
    let [w0, w1, w2, w3] = widths(config);
    [
        (w0, w1, d.w2, 1),
        (w1, w1, d.w2, 1),
        (w1, w1, d.w2, 1),
        (w1, w1, d.w2, 1),
        (w1, w2, d.w2, 2),
        (w2, w2, d.w4, 1),
        (w2, w2, d.w4, 1),
        (w2, w2, d.w4, 1),
        (w2, w3, d.w4, 2),
        (w3, w3, d.wc, 1),
        (w3, w3, d.wc, 1),
        (w3, w3, d.wc, 1),
        (w3, w3, d.w4, 1),
        (w3, w2, d.w4, 1),
        (w2, w2, d.w2, 1),
        (w2, w1, d.w2, 1),
    ]
}

/// The scratch of one image (the larger of the two images' needs).
pub fn plan(config: &ModelConfig, dims: &[ImageDims; 2], tasks: usize) -> Result<ScratchSizes, Error> {
    let [w0, w1, w2, w3] = widths(config);
    let mut s = ScratchSizes::default();
    for d in dims {
        let (p2, p4) = (mul(d.h2, d.w2)?, mul(d.h4, d.w4)?);
        let one = convs(config, d)
            .iter()
            .map(|&(ci, co, iw, st)| {
                scratch_len_algo(Algo::Winograd4, ci, co, iw, st, tasks).max(int8::scratch_len(ci, co, iw, st, tasks))
            })
            .max();
        // The FPN tail packs its two convolutions together.
        let tail_convs = [(w2, w2, d.w2, 1), (w2, w1, d.w2, 1)];
        let tail = int8::scratch_len_packed_together_algo(Algo::Winograd4, &tail_convs, tasks)
            + conv1x1::scratch_len(w1, w2, tasks);
        let ones = [(w3, w3), (w2, w3), (w1, w2), (w1, w2), (w2, w3)];
        let ones = ones.iter().map(|&(ci, co)| conv1x1::scratch_len(ci, co, tasks)).max().unwrap_or(0);
        let cand = ScratchSizes {
            plane: mul(d.h, d.w)?,
            x1: mul(w0.max(w1), p2)?,
            half: mul(w1, p2)?.max(HalfParts::new(config, d)?.total()?),
            quarter: mul(w2.max(w3), p4)?,
            band: mul(mul(w0.max(w1).max(w2), BAND + TAIL_EXTRA)?, d.w2)?,
            sum_band: mul(mul(w2, BAND + TAIL_EXTRA)?, d.w2)?,
            conv: one.unwrap_or(0).max(tail).max(ones),
            dequant: dequant_len(config).max(tail_dequant(config)),
        };
        s = max_sizes(s, cand);
    }
    Ok(s)
}

/// Floats of the widest single convolution's weights (the dequantisation region).
pub fn dequant_len(config: &ModelConfig) -> usize {
    let [w0, w1, w2, w3] = widths(config);
    [49 * w0, 9 * w1 * w1, 9 * w2 * w2, 9 * w3 * w3, 9 * w1 * w2, 9 * w2 * w3].into_iter().max().unwrap_or(0)
}

/// Floats of the FPN tail's weights widened together (its lateral 1x1 and two 3x3 convolutions).
fn tail_dequant(config: &ModelConfig) -> usize {
    let [_, w1, w2, _] = widths(config);
    w2 * w1 + 9 * w2 * w2 + 9 * w2 * w1
}

fn max_sizes(a: ScratchSizes, b: ScratchSizes) -> ScratchSizes {
    ScratchSizes {
        plane: a.plane.max(b.plane),
        x1: a.x1.max(b.x1),
        half: a.half.max(b.half),
        quarter: a.quarter.max(b.quarter),
        band: a.band.max(b.band),
        sum_band: a.sum_band.max(b.sum_band),
        conv: a.conv.max(b.conv),
        dequant: a.dequant.max(b.dequant),
    }
}

/// Checks every backbone tensor (presence, shape).
pub fn validate(file: &WeightsFile, config: &ModelConfig) -> Result<(), Error> {
    let mut ld = Loader::check(file);
    let [w0, w1, w2, w3] = widths(config);
    ld.get(&name!("backbone.conv1.weight"), &[w0, 1, 7, 7])?;
    ld.get(&name!("backbone.conv1.bias"), &[w0])?;
    for (s, (ci, co)) in [(w0, w1), (w1, w2), (w2, w3)].into_iter().enumerate() {
        for b in 0..2 {
            let cin = if b == 0 { ci } else { co };
            ld.conv3x3(&name!("backbone.layer{}.{b}.conv1.weight", s + 1), &[co, cin, 3, 3])?;
            ld.get(&name!("backbone.layer{}.{b}.conv1.bias", s + 1), &[co])?;
            ld.conv3x3(&name!("backbone.layer{}.{b}.conv2.weight", s + 1), &[co, co, 3, 3])?;
            ld.get(&name!("backbone.layer{}.{b}.conv2.bias", s + 1), &[co])?;
            if b == 0 && s > 0 {
                ld.get(&name!("backbone.layer{}.0.downsample.0.weight", s + 1), &[co, cin, 1, 1])?;
                ld.get(&name!("backbone.layer{}.0.downsample.0.bias", s + 1), &[co])?;
            }
        }
    }
    ld.get(&name!("backbone.layer3_outconv.weight"), &[w3, w3, 1, 1])?;
    ld.get(&name!("backbone.layer2_outconv.weight"), &[w3, w2, 1, 1])?;
    ld.get(&name!("backbone.layer1_outconv.weight"), &[w2, w1, 1, 1])?;
    for (l, c, out) in [(2, w3, w2), (1, w2, w1)] {
        ld.conv3x3(&name!("backbone.layer{l}_outconv2.0.weight"), &[c, c, 3, 3])?;
        ld.get(&name!("backbone.layer{l}_outconv2.0.bias"), &[c])?;
        ld.conv3x3(&name!("backbone.layer{l}_outconv2.3.weight"), &[out, c, 3, 3])?;
    }
    Ok(())
}

/// What the backbone writes: the coarse tokens `[L, width.3]` (the 1/8 map plus the position
/// encoding) and the fine map `[width.1][h2][w2]`.
pub struct Outputs<'b> {
    pub tokens: &'b mut [f32],
    pub fine: &'b mut [f32],
}

struct Ctx<'c, 's> {
    be: Kernels,
    par: &'c dyn Parallel,
    file: &'c WeightsFile<'s>,
}

/// A 3x3 convolution's shape: `cin` channels of `h x w` in, `cout` out, `stride`.
#[derive(Clone, Copy)]
struct Shape {
    cin: usize,
    h: usize,
    w: usize,
    cout: usize,
    stride: usize,
}

impl Shape {
    fn out(&self) -> (usize, usize) {
        (self.h.div_ceil(self.stride), self.w.div_ceil(self.stride))
    }
}

/// A 3x3 convolution's weights: f32 (widened if need be) and, in int8 files with an integer
/// kernel, the stored int8 weights.
struct Loaded<'s> {
    conv: Conv3x3<'s>,
    q: Option<QuantConv3x3<'s>>,
}

impl Loaded<'_> {
    /// The f32 algorithm: Winograd F(4x4) wherever [`Algo::Auto`] would run a Winograd
    /// (LoFTR's layers are wide; every map and band here holds the rows its tiles read), else
    /// the direct kernel.
    fn algo(&self, be: Kernels) -> Algo {
        match auto_algo(be, &self.conv) {
            Algo::Winograd => Algo::Winograd4,
            other => other,
        }
    }

    /// Packs into the front of `scratch` for `be`.
    fn pack<'p>(&self, be: Kernels, scratch: &'p mut [f32]) -> Result<(int8::PackedAny<'p>, &'p mut [f32]), Error> {
        pack_any_algo(be, self.algo(be), &self.conv, self.q.as_ref(), scratch)
    }
}

impl<'s> Ctx<'_, 's> {
    /// Loads convolution `wname` (with its `.bias` when `bias`) of shape `sh`.
    fn load3(&self, wname: &Name, bias: bool, sh: Shape, dequant: &'s mut [f32]) -> Result<Loaded<'s>, Error> {
        let mut ld = Loader::new(self.file, dequant).int8_kernels(super::transformer::int8_pays(self.be));
        let (weight, diag) = ld.conv3x3(wname, &[sh.cout, sh.cin, 3, 3])?;
        let b = if bias {
            let bn = Name::new(format_args!("{}.bias", wname.as_str().trim_end_matches(".weight")));
            Some(ld.get(&bn, &[sh.cout])?)
        } else {
            None
        };
        let conv = Conv3x3 { weight, bias: b, cin: sh.cin, cout: sh.cout, stride: sh.stride };
        let q = if super::transformer::int8_pays(self.be) { quant_of(conv, ld.raw(wname)?, diag) } else { None };
        Ok(Loaded { conv, q })
    }

    /// `out = act(conv3x3(x) + b)` on whole maps.
    #[allow(clippy::too_many_arguments)]
    fn conv3(
        &self,
        wname: &Name,
        bias: bool,
        x: &[f32],
        sh: Shape,
        act: Act,
        out: &mut [f32],
        conv: &mut [f32],
        dequant: &mut [f32],
    ) -> Result<(), Error> {
        let l = self.load3(wname, bias, sh, dequant)?;
        let (oh, ow) = sh.out();
        let input = Slab::full(x, sh.cin, sh.h, sh.w)?;
        let mut o = SlabMut::full(out, sh.cout, oh, ow)?;
        let (packed, rest) = l.pack(self.be, conv)?;
        conv3x3_any_packed(self.be, self.par, &l.conv, l.q.as_ref(), &packed, &input, &mut o, act, 0, oh, rest)
    }

    /// `x = relu(x + conv3x3(t) + b)` (a BasicBlock's second convolution and its skip, stride 1),
    /// [`BAND`] rows at a time through `band`.
    #[allow(clippy::too_many_arguments)]
    fn conv3_residual(
        &self,
        wname: &Name,
        t: &[f32],
        sh: Shape,
        x: &mut [f32],
        band: &mut [f32],
        conv: &mut [f32],
        dequant: &mut [f32],
    ) -> Result<(), Error> {
        let l = self.load3(wname, true, sh, dequant)?;
        let (h, w) = (sh.h, sh.w);
        let input = Slab::full(t, sh.cin, h, w)?;
        let (packed, rest) = l.pack(self.be, conv)?;
        let x = x.get_mut(..sh.cout * h * w).ok_or(internal("loftr residual map"))?;
        for r0 in (0..h).step_by(BAND) {
            let rows = BAND.min(h - r0);
            let mut o = SlabMut::rows(&mut *band, sh.cout, h, w, r0, rows)?;
            let q = l.q.as_ref();
            conv3x3_any_packed(self.be, self.par, &l.conv, q, &packed, &input, &mut o, Act::None, r0, r0 + rows, rest)?;
            for (plane, ob) in x.chunks_exact_mut(h * w).zip(o.data.chunks_exact(rows * w)) {
                residual(&mut plane[r0 * w..(r0 + rows) * w], ob);
            }
        }
        Ok(())
    }

    /// `out = conv1x1(x) (+ out when accumulating) (+ bias)` on whole maps.
    #[allow(clippy::too_many_arguments)]
    fn conv1(
        &self,
        wname: &Name,
        bias: bool,
        x: &[f32],
        (cin, h, w): (usize, usize, usize),
        cout: usize,
        accumulate: bool,
        out: &mut [f32],
        conv: &mut [f32],
        dequant: &mut [f32],
    ) -> Result<(), Error> {
        let mut ld = Loader::new(self.file, dequant);
        let weight = ld.get(wname, &[cout, cin, 1, 1])?;
        let input = Slab::full(x, cin, h, w)?;
        let mut o = SlabMut::full(out, cout, h, w)?;
        conv1x1_rows_with(self.be, self.par, weight, &input, &mut o, 0, h, accumulate, conv)?;
        if bias {
            let bn = Name::new(format_args!("{}.bias", wname.as_str().trim_end_matches(".weight")));
            let b = ld.get(&bn, &[cout])?;
            if h * w == 0 {
                return Err(internal("conv1x1 empty map"));
            }
            for (plane, &bv) in out.chunks_exact_mut(h * w).zip(b) {
                plane.iter_mut().for_each(|v| *v += bv);
            }
        }
        Ok(())
    }
}

/// `x = relu(x + y)`.
fn residual(x: &mut [f32], y: &[f32]) {
    for (a, &b) in x.iter_mut().zip(y) {
        let s = *a + b;
        *a = if s > 0.0 { s } else { 0.0 };
    }
}

/// Runs the backbone and FPN on one image.
#[allow(clippy::too_many_arguments)]
pub fn run(
    be: Kernels,
    par: &dyn Parallel,
    file: &WeightsFile,
    config: &ModelConfig,
    dims: &ImageDims,
    image: &GrayImage,
    out: Outputs,
    sizes: &ScratchSizes,
    scratch: &mut [u8],
) -> Result<(), Error> {
    let s = sizes.carve(&mut crate::arena::Arena::new(scratch))?;
    let cx = Ctx { be, par, file };
    let [w0, w1, w2, w3] = widths(config);
    let d = dims;
    let (h2, wd2, h4, wd4, h8, wd8) = (d.h2, d.w2, d.h4, d.w4, d.hc, d.wc);
    let sh = |cin, (h, w): (usize, usize), cout, stride| Shape { cin, h, w, cout, stride };
    image.write_plane(s.plane)?;
    {
        let mut ld = Loader::new(file, &mut *s.dequant);
        let w = ld.get(&name!("backbone.conv1.weight"), &[w0, 1, 7, 7])?;
        let b = ld.get(&name!("backbone.conv1.bias"), &[w0])?;
        conv7x7_s2(be, par, w, b, w0, s.plane, d.h, d.w, Act::Relu, s.x1)?;
    }
    // layer1 (stride 1, identity skips) on x1.
    for b in 0..2 {
        let ci = if b == 0 { w0 } else { w1 };
        let c1 = name!("backbone.layer1.{b}.conv1.weight");
        cx.conv3(&c1, true, s.x1, sh(ci, (h2, wd2), w1, 1), Act::Relu, s.half, s.conv, s.dequant)?;
        let c2 = name!("backbone.layer1.{b}.conv2.weight");
        cx.conv3_residual(&c2, s.half, sh(w1, (h2, wd2), w1, 1), s.x1, s.band, s.conv, s.dequant)?;
    }
    // layer2 (1/4) into x2, layer3 (1/8) into x3, all inside `half`.
    let parts = HalfParts::new(config, d)?;
    let (x2, sub, a8, x3) = parts.carve(s.half)?;
    let st = Stage { x: &*s.x1, cin: w1, hw: (h2, wd2), cout: w2 };
    down_stage(&cx, 2, st, s.quarter, x2, sub, s.band, s.conv, s.dequant)?;
    let st = Stage { x: &*x2, cin: w2, hw: (h4, wd4), cout: w3 };
    down_stage(&cx, 3, st, a8, x3, sub, s.band, s.conv, s.dequant)?;
    // FPN at 1/8 and 1/4.
    let c1x1 = name!("backbone.layer3_outconv.weight");
    cx.conv1(&c1x1, false, x3, (w3, h8, wd8), w3, false, a8, s.conv, s.dequant)?;
    super::transformer::tokens_with_pe(config, a8, h8, wd8, out.tokens)?;
    up2_align_corners(be, par, a8, w3, h8, wd8, s.quarter)?;
    let c1x1 = name!("backbone.layer2_outconv.weight");
    cx.conv1(&c1x1, false, x2, (w2, h4, wd4), w3, true, s.quarter, s.conv, s.dequant)?;
    let leaky = Act::LeakyRelu(LEAKY_SLOPE);
    let (n0, n3) = (name!("backbone.layer2_outconv2.0.weight"), name!("backbone.layer2_outconv2.3.weight"));
    cx.conv3(&n0, true, s.quarter, sh(w3, (h4, wd4), w3, 1), leaky, x2, s.conv, s.dequant)?;
    cx.conv3(&n3, false, x2, sh(w3, (h4, wd4), w2, 1), Act::None, s.quarter, s.conv, s.dequant)?;
    // FPN at 1/2, band by band (x2 and the 1/8 maps are dead).
    let tail = FpnTail { up: &*s.quarter, x1: &*s.x1, c: w2, cin: w1, hw: (h2, wd2), cout: w1 };
    fpn_tail(&cx, &tail, out.fine, s.sum_band, s.band, s.conv, s.dequant)
}

/// The FPN at 1/2: `sum = layer1_outconv(x1) + up2(m2)`, `fine = conv3x3(leaky(conv3x3(sum) +
/// b))`, [`BAND`] output rows at a time, the sum and the middle map in bands (`sum_band`, `band`).
/// Every value is the one whole maps would give (each is computed alone, from inputs the bands
/// hold).
struct FpnTail<'a> {
    /// `m2` (`c` x `hw / 2`), upsampled.
    up: &'a [f32],
    /// `x1` (`cin` x `hw`), through the lateral 1x1 convolution.
    x1: &'a [f32],
    c: usize,
    cin: usize,
    hw: (usize, usize),
    cout: usize,
}

#[allow(clippy::too_many_arguments)]
fn fpn_tail(
    cx: &Ctx,
    t: &FpnTail,
    fine: &mut [f32],
    sum_band: &mut [f32],
    band: &mut [f32],
    conv: &mut [f32],
    dequant: &mut [f32],
) -> Result<(), Error> {
    let (h, w) = t.hw;
    let bad = || internal("loftr fpn dequantisation");
    let (d1, rest) = dequant.split_at_mut_checked(t.c * t.cin).ok_or_else(bad)?;
    let (d0, d3) = rest.split_at_mut_checked(9 * t.c * t.c).ok_or_else(bad)?;
    let lateral = Loader::new(cx.file, d1).get(&name!("backbone.layer1_outconv.weight"), &[t.c, t.cin, 1, 1])?;
    let (n0, n3) = (name!("backbone.layer1_outconv2.0.weight"), name!("backbone.layer1_outconv2.3.weight"));
    let l0 = cx.load3(&n0, true, Shape { cin: t.c, h, w, cout: t.c, stride: 1 }, d0)?;
    let l3 = cx.load3(&n3, false, Shape { cin: t.c, h, w, cout: t.cout, stride: 1 }, d3)?;
    let (p0, rest) = l0.pack(cx.be, conv)?;
    let (p3, rest) = l3.pack(cx.be, rest)?;
    let x1 = Slab::full(t.x1, t.cin, h, w)?;
    let mut out = SlabMut::full(fine, t.cout, h, w)?;
    let leaky = Act::LeakyRelu(LEAKY_SLOPE);
    let rows = BAND + TAIL_EXTRA;
    let plane = rows * w;
    // The middle map's rows [lo, done) are in `band` (row y of channel ch at (ch * rows + y - lo)
    // * w); each band computes the next rows in whole tiles of 4 (any algorithm's tiles divide 4),
    // so every row is computed once.
    let (mut lo, mut done) = (0usize, 0usize);
    for r0 in (0..h).step_by(BAND) {
        let r1 = (r0 + BAND).min(h);
        let keep = r0.saturating_sub(1);
        if keep > lo {
            let (from, n) = ((keep - lo) * w, (done - keep) * w);
            for ch in band.chunks_exact_mut(plane).take(t.c) {
                ch.copy_within(from..from + n, 0);
            }
            lo = keep;
        }
        let hi = ((r1 + 1).div_ceil(4) * 4).min(h);
        if hi > done {
            // The sum rows those tiles read: one beyond each side.
            let (s0, s1) = (done.saturating_sub(1), (hi + 1).min(h));
            let mut sum = SlabMut::rows(&mut *sum_band, t.c, h, w, s0, s1 - s0)?;
            up2_align_corners_rows(cx.be, cx.par, t.up, t.c, h / 2, w / 2, &mut sum, s0, s1)?;
            conv1x1_rows_with(cx.be, cx.par, lateral, &x1, &mut sum, s0, s1, true, &mut *rest)?;
            let sum = sum.as_slab();
            let mut mid = SlabMut::rows(&mut *band, t.c, h, w, lo, rows)?;
            let (p, q) = (&p0, l0.q.as_ref());
            conv3x3_any_packed(cx.be, cx.par, &l0.conv, q, p, &sum, &mut mid, leaky, done, hi, &mut *rest)?;
            done = hi;
        }
        let mid = Slab::rows(&*band, t.c, h, w, lo, rows)?;
        conv3x3_any_packed(cx.be, cx.par, &l3.conv, l3.q.as_ref(), &p3, &mid, &mut out, Act::None, r0, r1, &mut *rest)?;
    }
    Ok(())
}

/// A strided stage's input: `x` (`cin` x `hw`), `cout` channels out at half the size.
struct Stage<'a> {
    x: &'a [f32],
    cin: usize,
    hw: (usize, usize),
    cout: usize,
}

/// A strided stage of two BasicBlocks into `out`, with `a` for the first convolutions, `sub` for
/// the subsampled downsample input and `band` for the banded second convolutions.
#[allow(clippy::too_many_arguments)]
fn down_stage(
    cx: &Ctx,
    layer: usize,
    st: Stage,
    a: &mut [f32],
    out: &mut [f32],
    sub: &mut [f32],
    band: &mut [f32],
    conv: &mut [f32],
    dequant: &mut [f32],
) -> Result<(), Error> {
    let (x, cin, cout) = (st.x, st.cin, st.cout);
    let (h, w) = st.hw;
    let (oh, ow) = (h.div_ceil(2), w.div_ceil(2));
    let half = Shape { cin: cout, h: oh, w: ow, cout, stride: 1 };
    let c1 = name!("backbone.layer{layer}.0.conv1.weight");
    cx.conv3(&c1, true, x, Shape { cin, h, w, cout, stride: 2 }, Act::Relu, a, conv, dequant)?;
    // The 1x1 stride-2 downsample reads the even rows and columns.
    for c in 0..cin {
        for y in 0..oh {
            let src = x.get((c * h + 2 * y) * w..(c * h + 2 * y + 1) * w).ok_or(internal("downsample input"))?;
            let dst = sub.get_mut((c * oh + y) * ow..(c * oh + y + 1) * ow).ok_or(internal("downsample scratch"))?;
            for (o, &v) in dst.iter_mut().zip(src.iter().step_by(2)) {
                *o = v;
            }
        }
    }
    let ds = name!("backbone.layer{layer}.0.downsample.0.weight");
    cx.conv1(&ds, true, sub, (cin, oh, ow), cout, false, out, conv, dequant)?;
    cx.conv3_residual(&name!("backbone.layer{layer}.0.conv2.weight"), a, half, out, band, conv, dequant)?;
    cx.conv3(&name!("backbone.layer{layer}.1.conv1.weight"), true, out, half, Act::Relu, a, conv, dequant)?;
    cx.conv3_residual(&name!("backbone.layer{layer}.1.conv2.weight"), a, half, out, band, conv, dequant)
}
