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
//! Whole maps are kept (no row streaming yet); the scratch is planned by [`plan`].

use matchgs_weights::{ModelConfig, WeightsFile};

use crate::arena::{mul, scratch_layout};
use crate::error::{internal, Error};
use crate::geometry::ImageDims;
use crate::interface::GrayImage;
use crate::kernels::activation::{Act, LEAKY_SLOPE};
use crate::kernels::conv1x1::conv1x1_rows;
use crate::kernels::conv3x3::{conv3x3_rows_with, scratch_len, Conv3x3};
use crate::kernels::conv7x7::conv7x7_s2;
use crate::kernels::resize::up2_align_corners;
use crate::kernels::Kernels;
use crate::parallel::Parallel;
use crate::tensor::{Slab, SlabMut};
use crate::weights::{name, Loader, Name};

scratch_layout! {
    /// Element counts of one image's backbone and FPN scratch.
    pub struct ScratchSizes;
    /// The regions, carved from the scratch.
    struct Scratch {
        /// The image as f32 (`/255`).
        plane: f32,
        /// 1/2 maps: x1, then two temporaries (width.2 channels, the widest at 1/2).
        s0: f32,
        t: f32,
        u: f32,
        /// 1/4 maps (max(width.2, width.3) channels).
        a4: f32,
        b4: f32,
        c4: f32,
        /// 1/8 maps.
        a8: f32,
        b8: f32,
        c8: f32,
        /// A strided 1x1 downsample's subsampled input.
        sub: f32,
        /// The 3x3 convolutions' packing and staging scratch.
        conv: f32,
        /// Weights widened to f32 (f16, int8 files): one convolution at a time.
        dequant: f32,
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
        let (p2, p4, p8) = (mul(d.h2, d.w2)?, mul(d.h4, d.w4)?, mul(d.hc, d.wc)?);
        let wide2 = w1.max(w2).max(w0);
        let wide4 = w2.max(w3);
        let conv = convs(config, d).iter().map(|&(ci, co, iw, st)| scratch_len(ci, co, iw, st, tasks)).max();
        let cand = ScratchSizes {
            plane: mul(d.h, d.w)?,
            s0: mul(wide2, p2)?,
            t: mul(wide2, p2)?,
            u: mul(wide2, p2)?,
            a4: mul(wide4, p4)?,
            b4: mul(wide4, p4)?,
            c4: mul(wide4, p4)?,
            a8: mul(w3, p8)?,
            b8: mul(w3, p8)?,
            c8: mul(w3, p8)?,
            sub: mul(w1, p4)?.max(mul(w2, p8)?),
            conv: conv.unwrap_or(0),
            dequant: dequant_len(config),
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

fn max_sizes(a: ScratchSizes, b: ScratchSizes) -> ScratchSizes {
    ScratchSizes {
        plane: a.plane.max(b.plane),
        s0: a.s0.max(b.s0),
        t: a.t.max(b.t),
        u: a.u.max(b.u),
        a4: a.a4.max(b.a4),
        b4: a.b4.max(b.b4),
        c4: a.c4.max(b.c4),
        a8: a.a8.max(b.a8),
        b8: a.b8.max(b.b8),
        c8: a.c8.max(b.c8),
        sub: a.sub.max(b.sub),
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

impl Ctx<'_, '_> {
    /// `out = act(conv3x3(x) + b)` on whole maps.
    #[allow(clippy::too_many_arguments)]
    fn conv3(
        &self,
        wname: &Name,
        bias: bool,
        x: &[f32],
        (cin, h, w): (usize, usize, usize),
        cout: usize,
        stride: usize,
        act: Act,
        out: &mut [f32],
        conv: &mut [f32],
        dequant: &mut [f32],
    ) -> Result<(), Error> {
        let mut ld = Loader::new(self.file, dequant);
        let (weight, _) = ld.conv3x3(wname, &[cout, cin, 3, 3])?;
        let b = if bias {
            let bn = Name::new(format_args!("{}.bias", wname.as_str().trim_end_matches(".weight")));
            Some(ld.get(&bn, &[cout])?)
        } else {
            None
        };
        let c = Conv3x3 { weight, bias: b, cin, cout, stride };
        let (oh, ow) = (c.out_size(h), c.out_size(w));
        let input = Slab::full(x, cin, h, w)?;
        let mut o = SlabMut::full(out, cout, oh, ow)?;
        conv3x3_rows_with(self.be, self.par, &c, &input, &mut o, act, 0, oh, conv)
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
        dequant: &mut [f32],
    ) -> Result<(), Error> {
        let mut ld = Loader::new(self.file, dequant);
        let weight = ld.get(wname, &[cout, cin, 1, 1])?;
        let input = Slab::full(x, cin, h, w)?;
        let mut o = SlabMut::full(out, cout, h, w)?;
        conv1x1_rows(self.be, weight, &input, &mut o, 0, h, accumulate)?;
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

/// `x = relu(x + y)` over the first `n` elements.
fn residual(x: &mut [f32], y: &[f32], n: usize) {
    for (a, &b) in x.iter_mut().zip(y).take(n) {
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
    let p2 = d.h2 * d.w2;
    image.write_plane(s.plane)?;
    {
        let mut ld = Loader::new(file, &mut *s.dequant);
        let w = ld.get(&name!("backbone.conv1.weight"), &[w0, 1, 7, 7])?;
        let b = ld.get(&name!("backbone.conv1.bias"), &[w0])?;
        conv7x7_s2(be, w, b, w0, s.plane, d.h, d.w, Act::Relu, s.s0)?;
    }
    // layer1 (stride 1, identity skips) on s0.
    for b in 0..2 {
        let (ci, sz) = (if b == 0 { w0 } else { w1 }, (d.h2, d.w2));
        cx.conv3(
            &name!("backbone.layer1.{b}.conv1.weight"),
            true,
            s.s0,
            (ci, sz.0, sz.1),
            w1,
            1,
            Act::Relu,
            s.t,
            s.conv,
            s.dequant,
        )?;
        cx.conv3(
            &name!("backbone.layer1.{b}.conv2.weight"),
            true,
            s.t,
            (w1, sz.0, sz.1),
            w1,
            1,
            Act::None,
            s.u,
            s.conv,
            s.dequant,
        )?;
        residual(s.s0, s.u, w1 * p2);
    }
    // layer2 (1/4) into c4, layer3 (1/8) into c8.
    down_stage(&cx, 2, s.s0, w1, (d.h2, d.w2), w2, s.a4, s.b4, s.c4, s.sub, s.conv, s.dequant)?;
    down_stage(&cx, 3, s.c4, w2, (d.h4, d.w4), w3, s.a8, s.b8, s.c8, s.sub, s.conv, s.dequant)?;
    // FPN.
    let full = |c: usize, (h, w): (usize, usize)| (c, h, w);
    cx.conv1(
        &name!("backbone.layer3_outconv.weight"),
        false,
        s.c8,
        full(w3, (d.hc, d.wc)),
        w3,
        false,
        s.a8,
        s.dequant,
    )?;
    super::transformer::tokens_with_pe(config, s.a8, d.hc, d.wc, out.tokens)?;
    up2_align_corners(be, s.a8, w3, d.hc, d.wc, s.a4)?;
    cx.conv1(&name!("backbone.layer2_outconv.weight"), false, s.c4, full(w2, (d.h4, d.w4)), w3, true, s.a4, s.dequant)?;
    let leaky = Act::LeakyRelu(LEAKY_SLOPE);
    cx.conv3(
        &name!("backbone.layer2_outconv2.0.weight"),
        true,
        s.a4,
        full(w3, (d.h4, d.w4)),
        w3,
        1,
        leaky,
        s.b4,
        s.conv,
        s.dequant,
    )?;
    cx.conv3(
        &name!("backbone.layer2_outconv2.3.weight"),
        false,
        s.b4,
        full(w3, (d.h4, d.w4)),
        w2,
        1,
        Act::None,
        s.a4,
        s.conv,
        s.dequant,
    )?;
    up2_align_corners(be, s.a4, w2, d.h4, d.w4, s.t)?;
    cx.conv1(&name!("backbone.layer1_outconv.weight"), false, s.s0, full(w1, (d.h2, d.w2)), w2, true, s.t, s.dequant)?;
    cx.conv3(
        &name!("backbone.layer1_outconv2.0.weight"),
        true,
        s.t,
        full(w2, (d.h2, d.w2)),
        w2,
        1,
        leaky,
        s.u,
        s.conv,
        s.dequant,
    )?;
    cx.conv3(
        &name!("backbone.layer1_outconv2.3.weight"),
        false,
        s.u,
        full(w2, (d.h2, d.w2)),
        w1,
        1,
        Act::None,
        out.fine,
        s.conv,
        s.dequant,
    )?;
    Ok(())
}

/// A strided stage of two BasicBlocks: `x` (`cin` x `hw`) to `out` (`cout` at half the size),
/// with `a`, `b` temporaries and `sub` for the subsampled downsample input.
#[allow(clippy::too_many_arguments)]
fn down_stage(
    cx: &Ctx,
    layer: usize,
    x: &[f32],
    cin: usize,
    (h, w): (usize, usize),
    cout: usize,
    a: &mut [f32],
    b: &mut [f32],
    out: &mut [f32],
    sub: &mut [f32],
    conv: &mut [f32],
    dequant: &mut [f32],
) -> Result<(), Error> {
    let (oh, ow) = (h / 2, w / 2);
    let n = cout * oh * ow;
    cx.conv3(
        &name!("backbone.layer{layer}.0.conv1.weight"),
        true,
        x,
        (cin, h, w),
        cout,
        2,
        Act::Relu,
        a,
        conv,
        dequant,
    )?;
    cx.conv3(
        &name!("backbone.layer{layer}.0.conv2.weight"),
        true,
        a,
        (cout, oh, ow),
        cout,
        1,
        Act::None,
        b,
        conv,
        dequant,
    )?;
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
    cx.conv1(
        &name!("backbone.layer{layer}.0.downsample.0.weight"),
        true,
        sub,
        (cin, oh, ow),
        cout,
        false,
        out,
        dequant,
    )?;
    residual(out, b, n);
    cx.conv3(
        &name!("backbone.layer{layer}.1.conv1.weight"),
        true,
        out,
        (cout, oh, ow),
        cout,
        1,
        Act::Relu,
        a,
        conv,
        dequant,
    )?;
    cx.conv3(
        &name!("backbone.layer{layer}.1.conv2.weight"),
        true,
        a,
        (cout, oh, ow),
        cout,
        1,
        Act::None,
        b,
        conv,
        dequant,
    )?;
    residual(out, b, n);
    Ok(())
}
