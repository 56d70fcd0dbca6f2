//! The RepVGG backbone in deploy form: every block is `ReLU(conv3x3(x; W', b'))`.
//!
//! Stage 0 is one stride-2 block (1 -> c0 channels); stages 1, 2, 3 (`backbone.layer1..3`) have
//! `config.backbone_blocks[s]` blocks, the first of stage 1 with stride 1 and the first of stages
//! 2 and 3 with stride 2. Outputs: the 1/2 map (end of stage 1), the 1/4 map (end of stage 2) and
//! the 1/8 map (end of stage 3), which becomes the coarse tokens `[L, C]`.
//!
//! Stride-1 blocks with equal input and output widths run in place, streamed in bands of
//! [`BAND`] rows through a line buffer that keeps the two input rows the next band still needs
//! (see [`conv3x3_in_place`]). Results are bit-identical to a separate output buffer.

use matchgs_weights::{ModelConfig, WeightsFile};

use crate::arena::{mul, scratch_layout};
use crate::error::{internal, Error};
use crate::geometry::{max_of, ImageDims, BAND};
use crate::interface::GrayImage;
use crate::kernels::activation::Act;
use crate::kernels::conv3x3::{self, conv3x3_rows_packed, pack, Algo, Conv3x3};
use crate::kernels::conv3x3_int8::{self as int8, conv3x3_any, quant_of, QuantConv3x3};
use crate::kernels::Kernels;
use crate::parallel::{Parallel, Sequential};
use crate::tensor::{Slab, SlabMut};
use crate::weights::{name, Loader};

/// One backbone block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockSpec {
    pub stage: usize,
    pub index: usize,
    pub cin: usize,
    pub cout: usize,
    pub stride: usize,
}

/// Blocks in execution order.
pub fn blocks(config: &ModelConfig) -> impl Iterator<Item = BlockSpec> + '_ {
    let wd = config.backbone_widths.map(|v| v as usize);
    (0..4usize).flat_map(move |stage| {
        let n = config.backbone_blocks[stage] as usize;
        (0..n).map(move |index| {
            let (cin, stride) = match (stage, index) {
                (0, _) => (1, 2),
                (1, 0) => (wd[0], 1),
                (s, 0) => (wd[s - 1], 2),
                (s, _) => (wd[s], 1),
            };
            BlockSpec { stage, index, cin, cout: wd[stage], stride }
        })
    })
}

/// Loads (and checks) the fused weights of one block.
/// Loads (and checks) one block: its convolution with f32 weights (widened when stored in
/// reduced precision), and the int8 weights when stored as int8.
pub(crate) fn load_block<'s>(
    ld: &mut Loader<'s>,
    b: &BlockSpec,
) -> Result<(Conv3x3<'s>, Option<QuantConv3x3<'s>>), Error> {
    let (wn, bn) = if b.stage == 0 {
        (name!("backbone.layer0.rbr_reparam.weight"), name!("backbone.layer0.rbr_reparam.bias"))
    } else {
        (
            name!("backbone.layer{}.{}.rbr_reparam.weight", b.stage, b.index),
            name!("backbone.layer{}.{}.rbr_reparam.bias", b.stage, b.index),
        )
    };
    let (weight, diag) = ld.conv3x3(&wn, &[b.cout, b.cin, 3, 3])?;
    let bias = ld.get(&bn, &[b.cout])?;
    let conv = Conv3x3 { weight, bias: Some(bias), cin: b.cin, cout: b.cout, stride: b.stride };
    Ok((conv, quant_of(conv, ld.raw(&wn)?, diag)))
}

/// Checks every backbone tensor.
pub fn validate(file: &WeightsFile, config: &ModelConfig) -> Result<(), Error> {
    for b in blocks(config) {
        load_block(&mut Loader::check(file), &b)?;
    }
    Ok(())
}

scratch_layout! {
    /// Element counts of one image's backbone scratch ([`plan`]).
    pub struct ScratchSizes;
    /// One image's backbone scratch.
    struct Scratch {
        /// f32 input plane `h x w`.
        image: f32,
        /// 1/8 map `c3 x h/8 x w/8`, channel-major.
        c3: f32,
        /// Line buffer for in-place blocks.
        line: f32,
        /// Stage-0 output when its width differs from stage 1's (else empty).
        stem: f32,
        /// Scratch of the SIMD convolutions: the largest block's
        /// [`conv3x3::scratch_len`] (or the int8 kernel's).
        conv: f32,
        /// Room for one block's weights widened to f32 (f16 and int8 files).
        dequant: f32,
    }
}

/// The scratch of one image's pass, for the larger of the two images and `tasks` tasks.
pub fn plan(config: &ModelConfig, dims: &[ImageDims; 2], tasks: usize) -> Result<ScratchSizes, Error> {
    let wd = config.backbone_widths.map(|v| v as usize);
    let (c0, c1, c2, d) = (wd[0], wd[1], wd[2], wd[3]);
    let most = |f: fn(&ImageDims) -> usize| max_of(dims, f);
    // Lines for the in-place stride-1 blocks of stages 1..3.
    let mut line_row = 0usize;
    for (s, (c, w)) in [(c1, most(|x| x.w2)), (c2, most(|x| x.w4)), (d, most(|x| x.wc))].into_iter().enumerate() {
        let blocks = config.backbone_blocks[s + 1] as usize;
        if blocks > 1 || (s == 0 && c0 == c1) {
            line_row = line_row.max(mul(c, w)?);
        }
    }
    // Either kernel may run a convolution (int8 files on backends with an integer kernel).
    let conv = blocks(config)
        .map(|b| {
            let in_w = match (b.stage, b.index) {
                (0, _) => most(|x| x.w),
                (1, _) | (2, 0) => most(|x| x.w2),
                (2, _) | (3, 0) => most(|x| x.w4),
                _ => most(|x| x.wc),
            };
            conv3x3::scratch_len(b.cin, b.cout, in_w, b.stride, tasks)
                .max(int8::scratch_len(b.cin, b.cout, in_w, b.stride, tasks))
        })
        .max()
        .unwrap_or(0);
    Ok(ScratchSizes {
        image: most(|x| x.h * x.w),
        c3: mul(d, most(|x| x.l))?,
        line: mul(line_row, BAND + 2)?,
        stem: if c0 != c1 { mul(c0, most(|x| x.h2 * x.w2))? } else { 0 },
        conv,
        dequant: blocks(config).map(|b| b.cout * b.cin * 9).max().unwrap_or(0),
    })
}

/// One image's backbone outputs (persistent: the later phases read them).
pub struct Outputs<'b> {
    /// 1/2 map `c1 x h/2 x w/2`.
    pub x1: &'b mut [f32],
    /// 1/4 map `c2 x h/4 x w/4`.
    pub x2: &'b mut [f32],
    /// Coarse tokens `[h/8 * w/8][c3]`.
    pub tokens: &'b mut [f32],
}

/// Runs the backbone on `image` (its pixels over 255, no other normalisation).
#[allow(clippy::too_many_arguments)]
pub fn run(
    be: Kernels,
    par: &dyn Parallel,
    file: &WeightsFile,
    config: &ModelConfig,
    dims: &ImageDims,
    image: &GrayImage,
    out: Outputs,
    s: Scratch,
) -> Result<(), Error> {
    let Scratch { image: plane, c3, line, stem, conv: cs, dequant } = s;
    image.write_plane(plane)?;
    let image = plane;
    let Outputs { x1, x2, tokens } = out;
    let wd = config.backbone_widths.map(|v| v as usize);
    let (c0, c1, c2, d) = (wd[0], wd[1], wd[2], wd[3]);
    for b in blocks(config) {
        let (conv, q) = load_block(&mut Loader::new(file, &mut *dequant).int8_kernels(int8::supported(be)), &b)?;
        let q = q.as_ref();
        match (b.stage, b.index) {
            (0, _) => {
                let input = Slab::full(image, 1, dims.h, dims.w)?;
                let dst: &mut [f32] = if c0 == c1 { &mut *x1 } else { &mut *stem };
                let mut out = SlabMut::full(dst, c0, dims.h2, dims.w2)?;
                conv3x3_any(be, par, &conv, q, &input, &mut out, Act::Relu, 0, dims.h2, cs)?;
            }
            (1, 0) if c0 != c1 => {
                let input = Slab::full(stem, c0, dims.h2, dims.w2)?;
                let mut out = SlabMut::full(x1, c1, dims.h2, dims.w2)?;
                conv3x3_any(be, par, &conv, q, &input, &mut out, Act::Relu, 0, dims.h2, cs)?;
            }
            (1, _) => in_place(be, par, &conv, q, x1, c1, dims.h2, dims.w2, line, cs, Act::Relu)?,
            (2, 0) => {
                let input = Slab::full(x1, c1, dims.h2, dims.w2)?;
                let mut out = SlabMut::full(x2, c2, dims.h4, dims.w4)?;
                conv3x3_any(be, par, &conv, q, &input, &mut out, Act::Relu, 0, dims.h4, cs)?;
            }
            (2, _) => in_place(be, par, &conv, q, x2, c2, dims.h4, dims.w4, line, cs, Act::Relu)?,
            (3, 0) => {
                let input = Slab::full(x2, c2, dims.h4, dims.w4)?;
                let mut out = SlabMut::full(c3, d, dims.hc, dims.wc)?;
                conv3x3_any(be, par, &conv, q, &input, &mut out, Act::Relu, 0, dims.hc, cs)?;
            }
            (3, _) => in_place(be, par, &conv, q, c3, d, dims.hc, dims.wc, line, cs, Act::Relu)?,
            _ => return Err(internal("backbone stage")),
        }
    }
    // [C][L] -> [L][C].
    let l = dims.l;
    let src = c3.get(..d * l).ok_or(internal("backbone c3"))?;
    let dst = tokens.get_mut(..d * l).ok_or(internal("backbone tokens"))?;
    for (p, tok) in dst.chunks_exact_mut(d).enumerate() {
        for (ch, v) in tok.iter_mut().enumerate() {
            *v = src.get(ch * l + p).copied().unwrap_or(0.0);
        }
    }
    Ok(())
}

/// A `[c][cap][w]` row window over a map of height `h`, holding rows `[lo, hi)`.
pub(crate) struct LineBuffer<'b> {
    pub data: &'b mut [f32],
    pub c: usize,
    pub cap: usize,
    pub h: usize,
    pub w: usize,
    pub lo: usize,
    pub hi: usize,
}

impl<'b> LineBuffer<'b> {
    pub(crate) fn new(data: &'b mut [f32], c: usize, cap: usize, h: usize, w: usize) -> Result<LineBuffer<'b>, Error> {
        let need = c.checked_mul(cap).and_then(|v| v.checked_mul(w)).ok_or(Error::SizeOverflow)?;
        let data = data.get_mut(..need).ok_or(internal("line buffer too small"))?;
        Ok(LineBuffer { data, c, cap, h, w, lo: 0, hi: 0 })
    }

    /// Moves the window to start at `new_lo`, keeping held rows `>= new_lo`. Returns the first row
    /// that is not held (the caller fills `[that, new_hi)`).
    pub(crate) fn advance(&mut self, new_lo: usize, new_hi: usize) -> Result<usize, Error> {
        if new_hi < new_lo || new_hi - new_lo > self.cap || new_lo < self.lo {
            return Err(internal("line buffer window"));
        }
        let keep_from = new_lo.max(self.lo);
        let keep_to = self.hi.max(keep_from);
        let shift = new_lo - self.lo;
        if shift > 0 && keep_to > keep_from {
            let (a, b) = ((keep_from - self.lo) * self.w, (keep_to - self.lo) * self.w);
            for plane in self.data.chunks_exact_mut(self.cap * self.w) {
                plane.copy_within(a..b, a - shift * self.w);
            }
        }
        self.lo = new_lo;
        self.hi = keep_to.min(new_hi).max(new_lo);
        let first_missing = self.hi;
        self.hi = new_hi;
        Ok(first_missing)
    }

    pub(crate) fn slab(&self) -> Slab<'_> {
        Slab { data: self.data, c: self.c, h: self.h, w: self.w, row0: self.lo, rows: self.cap }
    }

    pub(crate) fn slab_mut(&mut self) -> SlabMut<'_> {
        SlabMut { data: self.data, c: self.c, h: self.h, w: self.w, row0: self.lo, rows: self.cap }
    }
}

/// A stride-1 convolution with `cin == cout` applied in place to the `c x h x w` map `x`.
///
/// Bands of output rows `[r0, r1)` are computed from a line buffer holding input rows
/// `[r0 - 1, r1 + 1)`; the rows shared with the previous band are carried over (they were
/// already overwritten in `x`), the others are copied from `x`, which still holds them.
///
/// This entry point has no convolution scratch, so it runs the portable kernel whatever `be`;
/// [`conv3x3_in_place_with`] runs the SIMD kernels.
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_in_place(
    be: Kernels,
    conv: &Conv3x3,
    x: &mut [f32],
    c: usize,
    h: usize,
    w: usize,
    line: &mut [f32],
    act: Act,
) -> Result<(), Error> {
    let _ = be;
    conv3x3_in_place_with(Kernels::SCALAR, &Sequential, conv, x, c, h, w, line, &mut [], act)
}

/// [`conv3x3_in_place`] with backend `be`, each band's rows split into tasks run by `par`, and
/// the convolution scratch (see [`conv3x3_rows_with`](crate::kernels::conv3x3::conv3x3_rows_with); the weights are packed once).
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_in_place_with(
    be: Kernels,
    par: &dyn Parallel,
    conv: &Conv3x3,
    x: &mut [f32],
    c: usize,
    h: usize,
    w: usize,
    line: &mut [f32],
    scratch: &mut [f32],
    act: Act,
) -> Result<(), Error> {
    let (packed, scratch) = pack(be, Algo::Auto, conv, scratch)?;
    bands_in_place(conv, x, c, h, w, line, &mut |input, out, r0, r1| {
        conv3x3_rows_packed(be, par, conv, &packed, input, out, act, r0, r1, &mut *scratch)
    })
}

/// [`conv3x3_in_place_with`] with the int8 weights `q` when given (and `be` has an integer
/// kernel; each band's activations are quantized from the band's input rows).
#[allow(clippy::too_many_arguments)]
fn in_place(
    be: Kernels,
    par: &dyn Parallel,
    conv: &Conv3x3,
    q: Option<&QuantConv3x3>,
    x: &mut [f32],
    c: usize,
    h: usize,
    w: usize,
    line: &mut [f32],
    scratch: &mut [f32],
    act: Act,
) -> Result<(), Error> {
    match q {
        Some(q) if int8::supported(be) => {
            let (packed, scratch) = int8::pack(q, scratch)?;
            bands_in_place(conv, x, c, h, w, line, &mut |input, out, r0, r1| {
                int8::conv3x3_int8_rows_packed(be, par, q, &packed, input, out, act, r0, r1, &mut *scratch)
            })
        }
        _ => conv3x3_in_place_with(be, par, conv, x, c, h, w, line, scratch, act),
    }
}

/// Computes output rows `[r0, r1)` (last two arguments) from the input rows a line buffer holds.
type BandRows<'a> = dyn FnMut(&Slab, &mut SlabMut, usize, usize) -> Result<(), Error> + 'a;

/// The band loop of the in-place convolutions: `rows(input, out, r0, r1)` computes output rows
/// `[r0, r1)` from the line buffer.
fn bands_in_place(
    conv: &Conv3x3,
    x: &mut [f32],
    c: usize,
    h: usize,
    w: usize,
    line: &mut [f32],
    rows: &mut BandRows,
) -> Result<(), Error> {
    if conv.stride != 1 || conv.cin != c || conv.cout != c {
        return Err(internal("in-place conv needs stride 1 and equal widths"));
    }
    let mut lb = LineBuffer::new(line, c, BAND + 2, h, w)?;
    let mut r0 = 0;
    while r0 < h {
        let r1 = (r0 + BAND).min(h);
        let (lo, hi) = (r0.saturating_sub(1), (r1 + 1).min(h));
        let fresh = lb.advance(lo, hi)?;
        {
            let src = Slab::full(x, c, h, w)?;
            let mut dst = lb.slab_mut();
            for ch in 0..c {
                for y in fresh..hi {
                    let s = src.row(ch, y).ok_or(internal("in-place conv source row"))?;
                    let d = dst.row_mut(ch, y).ok_or(internal("in-place conv line row"))?;
                    d.copy_from_slice(s);
                }
            }
        }
        let mut out = SlabMut::full(x, c, h, w)?;
        rows(&lb.slab(), &mut out, r0, r1)?;
        r0 = r1;
    }
    Ok(())
}
