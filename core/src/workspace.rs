//! Sizing and carving the caller's workspace.
//!
//! [`workspace_len`] (same-size pair) and [`workspace_len_pair`] return the exact number of bytes
//! [`Model::match_pair`](crate::Model::match_pair) needs for a pair of image sizes; the matcher
//! checks the length before doing any work and answers [`Error::WorkspaceTooSmall`] otherwise.
//!
//! Layout (every region starts 64-byte aligned; the first up-to-63 bytes of the caller's buffer
//! are skipped to align it, which is why the length includes 64 bytes of slack):
//!
//! * **persistent** regions, alive for the whole call:
//!   `x1[k]` (1/2-resolution backbone map of image k, later overwritten in place by its fine FPN
//!   output), `x2[k]` (1/4 map, later the FPN's 1/4 output), `feat[k]` (coarse tokens `[L, C]`),
//!   and the coarse match list;
//! * one **scratch** region reused by the phases in turn: backbone (f32 input plane, the 1/8 map
//!   before it becomes tokens, one line buffer for the in-place stride-1 convolutions, and a
//!   1/2-resolution buffer only when `width0 != width1`), transformer (aggregated tokens,
//!   projections, one MLP tile), patch head, tiled coarse matching (one block of similarity rows
//!   plus per-row and per-column statistics), fine FPN (the 1/8 lateral map and two line buffers)
//!   and fine matching (the windows of one match). The patch embeddings `q0`, `q1`, when the model
//!   has a head, sit at the start of the scratch region from the head phase to the end of coarse
//!   matching.

use matchgs_weights::ModelConfig;

use crate::error::{internal, Error};
use crate::geometry::check_size;
pub use crate::geometry::{ImageDims, ATTENTION_ROWS, BAND, MLP_TILE, SIM_ROWS};

const ALIGN: usize = 64;

/// Element counts (f32 unless noted) of every region, for one pair of sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    pub dims: [ImageDims; 2],
    /// Parallel tasks the scratch is sized for (1 ..= [`MAX_TASKS`](crate::parallel::MAX_TASKS)).
    pub tasks: usize,
    pub x1: [usize; 2],
    pub x2: [usize; 2],
    pub feat: [usize; 2],
    /// Coarse match list capacity (entries of 12 bytes).
    pub matches: usize,
    /// f16 and int8 weights widened to f32, one phase's at a time (the largest phase: a backbone
    /// block, a transformer layer, the patch head or the FPN); reserved for f32 files too, since
    /// the size depends on the config alone.
    pub dequant: usize,
    pub backbone: BackboneScratch,
    pub transformer: TransformerScratch,
    pub head: HeadScratch,
    pub coarse: CoarseScratch,
    pub fpn: FpnScratch,
    pub fine: FineScratch,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct BackboneScratch {
    pub image: usize,
    pub c3: usize,
    pub line: usize,
    pub stem: usize,
    /// SIMD 3x3 convolution scratch (packed weights, staged rows): the largest block's
    /// [`conv3x3::scratch_len`](crate::kernels::conv3x3::scratch_len).
    pub conv: usize,
    /// One block's weights widened to f32 (f16 and int8 files).
    pub dequant: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct TransformerScratch {
    pub qa: usize,
    pub ka: usize,
    pub q: usize,
    pub k: usize,
    pub v: usize,
    pub o: usize,
    /// Attention scores, [`ATTENTION_ROWS`] rows per task.
    pub scores: usize,
    pub freqs: usize,
    /// MLP tiles (and the projections' packing scratch), one
    /// [`tile_scratch_len`](crate::transformer::tile_scratch_len) per task.
    pub tiles: usize,
    /// The two MLP matrices of the current layer, packed for the product (shared by the tasks).
    pub wpack: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct HeadScratch {
    /// `q0`, `q1` (kept through coarse matching).
    pub q: [usize; 2],
    pub transformed: usize,
    pub conv: usize,
    pub tokens: usize,
    /// The 3x3 convolution's packed weights and per-task staging.
    pub conv_scratch: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct CoarseScratch {
    /// Task scratch ([`coarse_matching::task_len`](crate::coarse_matching::task_len) per task):
    /// one block of similarity rows, packing scratch, one partial column statistic.
    pub tasks: usize,
    /// Per-row statistics of image 0 (f32): max logit, 1/sum, best confidence, candidates.
    pub rows: usize,
    /// Per-row candidate count and columns (u32).
    pub row_ids: usize,
    /// Per-column statistics of image 1 (f32): max logit, sum, best confidence, floor.
    pub cols: usize,
    /// Per-row-group column max and sum (f32).
    pub groups: usize,
    /// Packing scratch of the SIMD similarity products per task (inside `tasks`).
    pub pack: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct FpnScratch {
    pub lateral: usize,
    pub line_in: usize,
    pub line_mid: usize,
    /// SIMD 3x3 convolution scratch of the larger FPN level (both its convolutions).
    pub conv: usize,
    /// Packing scratch of the SIMD lateral product on the tokens.
    pub pack: usize,
    /// The int8 laterals' packing and tile.
    pub int8: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct FineScratch {
    /// Per task (the matches are refined in parallel, one slot of the four per task).
    pub win0: usize,
    pub win1: usize,
    pub sim: usize,
    pub stats: usize,
    /// Tasks the slots are made for.
    pub tasks: usize,
    /// Stage-1 indices of every match (u32, two per image-0 token), for the inspector.
    pub stage1: usize,
}

impl FineScratch {
    /// f32 elements of one task's slot.
    pub fn slot(&self) -> usize {
        self.win0 + self.win1 + self.sim + self.stats
    }
}

fn mul(a: usize, b: usize) -> Result<usize, Error> {
    a.checked_mul(b).ok_or(Error::SizeOverflow)
}

fn mul3(a: usize, b: usize, c: usize) -> Result<usize, Error> {
    mul(mul(a, b)?, c)
}

/// Bytes of a region of `n` elements of `size` bytes, rounded up to the alignment.
fn bytes(n: usize, size: usize) -> Result<usize, Error> {
    let b = mul(n, size)?;
    b.checked_add(ALIGN - 1).map(|v| v / ALIGN * ALIGN).ok_or(Error::SizeOverflow)
}

fn sum(parts: &[usize]) -> Result<usize, Error> {
    parts.iter().try_fold(0usize, |acc, &p| acc.checked_add(p).ok_or(Error::SizeOverflow))
}

impl Plan {
    /// The plan for images of sizes `(h0, w0)` and `(h1, w1)` (already validated) and up to
    /// `tasks` parallel tasks per region (clamped to 1 ..= `MAX_TASKS`).
    pub fn new(config: &ModelConfig, sizes: [(usize, usize); 2], tasks: usize) -> Result<Plan, Error> {
        let tasks = tasks.clamp(1, crate::parallel::MAX_TASKS);
        let wd = config.backbone_widths.map(|v| v as usize);
        let (c0, c1, c2, d) = (wd[0], wd[1], wd[2], wd[3]);
        let agg = config.agg_size0 as usize;
        let dims = [ImageDims::new(sizes[0].0, sizes[0].1, agg), ImageDims::new(sizes[1].0, sizes[1].1, agg)];
        let hw2 = |k: usize| mul(dims[k].h2, dims[k].w2);
        let hw4 = |k: usize| mul(dims[k].h4, dims[k].w4);
        let x1 = [mul(c1, hw2(0)?)?, mul(c1, hw2(1)?)?];
        let x2 = [mul(c2, hw4(0)?)?, mul(c2, hw4(1)?)?];
        let feat = [mul(d, dims[0].l)?, mul(d, dims[1].l)?];
        let matches = dims[0].l;
        let maxd = |f: &dyn Fn(&ImageDims) -> usize| dims.iter().map(f).max().unwrap_or(0);

        // Backbone: lines for the in-place stride-1 blocks of stages 1..3.
        let mut line_row = 0usize;
        for (s, &(c, w)) in [(c1, maxd(&|x| x.w2)), (c2, maxd(&|x| x.w4)), (d, maxd(&|x| x.wc))].iter().enumerate() {
            let blocks = config.backbone_blocks[s + 1] as usize;
            let first_in_place = s == 0 && c0 == c1;
            if blocks > 1 || first_in_place {
                line_row = line_row.max(mul(c, w)?);
            }
        }
        // Either kernel may run a convolution (int8 files on backends with an integer kernel).
        let cs = |cin, cout, in_w, stride| {
            crate::kernels::conv3x3::scratch_len(cin, cout, in_w, stride, tasks)
                .max(crate::kernels::conv3x3_int8::scratch_len(cin, cout, in_w, stride, tasks))
        };
        let bconv = crate::backbone::blocks(config)
            .map(|b| {
                let in_w = match (b.stage, b.index) {
                    (0, _) => maxd(&|x| x.w),
                    (1, _) | (2, 0) => maxd(&|x| x.w2),
                    (2, _) | (3, 0) => maxd(&|x| x.w4),
                    _ => maxd(&|x| x.wc),
                };
                cs(b.cin, b.cout, in_w, b.stride)
            })
            .max()
            .unwrap_or(0);
        let backbone = BackboneScratch {
            image: maxd(&|x| x.h * x.w),
            c3: mul(d, maxd(&|x| x.l))?,
            line: mul(line_row, BAND + 2)?,
            stem: if c0 != c1 { mul(c0, maxd(&|x| x.h2 * x.w2))? } else { 0 },
            conv: bconv,
            dequant: crate::backbone::blocks(config).map(|b| b.cout * b.cin * 9).max().unwrap_or(0),
        };

        let gs = crate::kernels::gemm::scratch_len;
        let la = maxd(&|x| x.la());
        let lmax = maxd(&|x| x.l);
        let hidden = config.mlp_hidden as usize;
        let transformer = TransformerScratch {
            qa: mul(la, d)?,
            ka: mul(la, d)?,
            q: mul(la, d)?,
            k: mul(la, d)?,
            v: mul(la, d)?,
            o: mul(la, d)?,
            scores: mul(mul(la, ATTENTION_ROWS)?, tasks)?,
            freqs: d / 4 + 1,
            tiles: mul(crate::transformer::tile_scratch_len(d, hidden), tasks)?,
            wpack: crate::transformer::wpack_len(d, hidden),
        };

        let head = match config.head {
            Some(hc) => HeadScratch {
                q: [mul(dims[0].l, hc.embed_dim as usize)?, mul(dims[1].l, hc.embed_dim as usize)?],
                transformed: mul(lmax, hc.transformed_dim as usize)?,
                conv: mul(lmax, hc.hidden_dim as usize)?,
                tokens: mul(lmax, hc.hidden_dim as usize)?,
                conv_scratch: crate::kernels::conv3x3::scratch_len(
                    hc.transformed_dim as usize,
                    hc.hidden_dim as usize,
                    maxd(&|x| x.wc),
                    1,
                    tasks,
                ),
            },
            None => HeadScratch::default(),
        };

        let heads = 1 + config.head.is_some() as usize;
        let sim_pack = gs(SIM_ROWS, d.max(config.head.map_or(0, |h| h.embed_dim as usize)));
        let coarse = CoarseScratch {
            tasks: mul(crate::coarse_matching::task_len(dims[0].l, dims[1].l, heads, sim_pack), tasks)?,
            pack: sim_pack,
            rows: mul(crate::coarse_matching::ROW_F32, dims[0].l)?,
            row_ids: mul(crate::coarse_matching::ROW_U32, dims[0].l)?,
            cols: mul(4, dims[1].l)?,
            groups: crate::coarse_matching::groups_len(dims[0].l, dims[1].l),
        };

        // FPN: the 1/4 level mixes d channels at width w4, the 1/2 level c2 channels at width w2.
        let mid_row = mul(d, maxd(&|x| x.w4))?.max(mul(c2, maxd(&|x| x.w2))?);
        let (w4, w2) = (maxd(&|x| x.w4), maxd(&|x| x.w2));
        // Each level packs both its convolutions once, then runs them with the rest.
        let together = crate::kernels::conv3x3_int8::scratch_len_packed_together;
        let fconv =
            [together(&[(d, d, w4, 1), (d, c2, w4, 1)], tasks), together(&[(c2, c2, w2, 1), (c2, c1, w2, 1)], tasks)];
        let fpn = FpnScratch {
            lateral: mul(d, lmax)?,
            line_in: mul(mid_row, BAND + 4)?,
            line_mid: mul(mid_row, BAND + 2)?,
            conv: fconv.into_iter().max().unwrap_or(0),
            pack: gs(d, d),
            int8: crate::fine_preprocess::int8_len(config, w4, w2),
        };

        // Weights of the largest phase after the backbone (which has its own), as f32.
        let (t, e, qd) = config
            .head
            .map_or((0, 0, 0), |h| (h.transformed_dim as usize, h.hidden_dim as usize, h.embed_dim as usize));
        let dequant = [
            d * agg * agg + 4 * d * d + 3 * hidden * d,
            t * d + e * t * 9 + qd * e,
            d * d + (d * c2 + d * d * 9 + c2 * d * 9) + (c2 * c1 + c2 * c2 * 9 + c1 * c2 * 9),
        ]
        .into_iter()
        .max()
        .unwrap_or(0);

        let fw = config.fine_window as usize;
        let fine = FineScratch {
            win0: mul3(fw, fw, c1)?,
            win1: mul3(fw + 2, fw + 2, c1)?,
            sim: mul3(fw, fw, (fw + 2) * (fw + 2))?,
            stats: crate::fine_matching::stats_len(fw),
            tasks,
            stage1: mul(2, dims[0].l)?,
        };

        Ok(Plan { dims, tasks, x1, x2, feat, matches, dequant, backbone, transformer, head, coarse, fpn, fine })
    }

    fn persistent_bytes(&self) -> Result<usize, Error> {
        sum(&[
            bytes(self.x1[0], 4)?,
            bytes(self.x1[1], 4)?,
            bytes(self.x2[0], 4)?,
            bytes(self.x2[1], 4)?,
            bytes(self.feat[0], 4)?,
            bytes(self.feat[1], 4)?,
            bytes(self.matches, 12)?,
            bytes(self.dequant, 4)?,
        ])
    }

    /// With exactly two tasks, the backbone and the FPN run the two images side by side (one
    /// task each, no synchronisation inside), each with its own scratch.
    pub fn side_by_side(&self) -> bool {
        self.tasks == 2
    }

    /// Bytes of one image's backbone scratch.
    pub fn backbone_image_bytes(&self) -> Result<usize, Error> {
        let b = &self.backbone;
        sum(&[
            bytes(b.image, 4)?,
            bytes(b.c3, 4)?,
            bytes(b.line, 4)?,
            bytes(b.stem, 4)?,
            bytes(b.conv, 4)?,
            bytes(b.dequant, 4)?,
        ])
    }

    /// Bytes of one image's FPN scratch.
    pub fn fpn_image_bytes(&self) -> Result<usize, Error> {
        let f = &self.fpn;
        sum(&[
            bytes(f.lateral, 4)?,
            bytes(f.line_in, 4)?,
            bytes(f.line_mid, 4)?,
            bytes(f.conv, 4)?,
            bytes(f.pack, 4)?,
            bytes(f.int8, 4)?,
        ])
    }

    /// Bytes of each phase's scratch.
    pub fn scratch_bytes(&self) -> Result<[(&'static str, usize); 6], Error> {
        let images = if self.side_by_side() { 2 } else { 1 };
        let t = &self.transformer;
        let h = &self.head;
        let c = &self.coarse;
        let fi = &self.fine;
        let q = sum(&[bytes(h.q[0], 4)?, bytes(h.q[1], 4)?])?;
        Ok([
            ("backbone", mul(self.backbone_image_bytes()?, images)?),
            (
                "transformer",
                sum(&[
                    bytes(t.qa, 4)?,
                    bytes(t.ka, 4)?,
                    bytes(t.q, 4)?,
                    bytes(t.k, 4)?,
                    bytes(t.v, 4)?,
                    bytes(t.o, 4)?,
                    bytes(t.scores, 4)?,
                    bytes(t.freqs, 4)?,
                    bytes(t.tiles, 4)?,
                    bytes(t.wpack, 4)?,
                ])?,
            ),
            (
                "head",
                sum(&[q, bytes(h.transformed, 4)?, bytes(h.conv, 4)?, bytes(h.tokens, 4)?, bytes(h.conv_scratch, 4)?])?,
            ),
            (
                "coarse matching",
                sum(&[
                    q,
                    bytes(c.tasks, 4)?,
                    bytes(c.rows, 4)?,
                    bytes(c.row_ids, 4)?,
                    bytes(c.cols, 4)?,
                    bytes(c.groups, 4)?,
                ])?,
            ),
            ("fine FPN", mul(self.fpn_image_bytes()?, images)?),
            ("fine matching", sum(&[bytes(mul(fi.slot(), fi.tasks)?, 4)?, bytes(fi.stage1, 4)?])?),
        ])
    }

    /// Total bytes, alignment slack included.
    pub fn total_bytes(&self) -> Result<usize, Error> {
        let scratch = self.scratch_bytes()?.iter().map(|p| p.1).max().unwrap_or(0);
        sum(&[ALIGN, self.persistent_bytes()?, scratch])
    }

    /// Bytes of the persistent part and of each persistent region, for reports.
    pub fn persistent_split(&self) -> Result<[(&'static str, usize); 5], Error> {
        Ok([
            ("1/2 maps (x1, then fine maps)", sum(&[bytes(self.x1[0], 4)?, bytes(self.x1[1], 4)?])?),
            ("1/4 maps (x2, then FPN 1/4 output)", sum(&[bytes(self.x2[0], 4)?, bytes(self.x2[1], 4)?])?),
            ("coarse tokens", sum(&[bytes(self.feat[0], 4)?, bytes(self.feat[1], 4)?])?),
            ("coarse match list", bytes(self.matches, 12)?),
            ("weights widened to f32 (f16, int8 files)", bytes(self.dequant, 4)?),
        ])
    }
}

/// Exact workspace bytes for matching two `h x w` images with `config`.
pub fn workspace_len(config: &ModelConfig, h: usize, w: usize) -> Result<usize, Error> {
    workspace_len_pair(config, (h, w), (h, w))
}

/// Exact workspace bytes for matching an `h0 x w0` image with an `h1 x w1` image on one thread
/// ([`Model::match_pair`](crate::Model::match_pair)).
pub fn workspace_len_pair(config: &ModelConfig, size0: (usize, usize), size1: (usize, usize)) -> Result<usize, Error> {
    workspace_len_tasks(config, size0, size1, 1)
}

/// Exact workspace bytes for [`Model::match_pair_with`](crate::Model::match_pair_with) with an
/// executor whose [`Parallel::tasks`](crate::Parallel::tasks) is `tasks` (each task has its own
/// small scratch: packed weights are shared, staged rows and MLP tiles are not).
pub fn workspace_len_tasks(
    config: &ModelConfig,
    size0: (usize, usize),
    size1: (usize, usize),
    tasks: usize,
) -> Result<usize, Error> {
    check_size(config, 0, size0.1, size0.0)?;
    check_size(config, 1, size1.1, size1.0)?;
    Plan::new(config, [size0, size1], tasks)?.total_bytes()
}

/// Cuts 64-byte aligned typed regions off the front of a byte buffer.
pub(crate) struct Arena<'a> {
    rest: &'a mut [u8],
}

impl<'a> Arena<'a> {
    /// Aligns the start of `buf`.
    pub(crate) fn new(buf: &'a mut [u8]) -> Arena<'a> {
        let skip = buf.as_ptr().align_offset(ALIGN).min(buf.len());
        let (_, rest) = buf.split_at_mut(skip);
        Arena { rest }
    }

    fn take_bytes(&mut self, n: usize, size: usize) -> Result<&'a mut [u8], Error> {
        let len = bytes(n, size)?;
        if self.rest.len() < len {
            return Err(internal("workspace region does not fit"));
        }
        let (head, tail) = core::mem::take(&mut self.rest).split_at_mut(len);
        self.rest = tail;
        let used = mul(n, size)?;
        head.get_mut(..used).ok_or(internal("workspace region"))
    }

    pub(crate) fn f32s(&mut self, n: usize) -> Result<&'a mut [f32], Error> {
        bytemuck::try_cast_slice_mut(self.take_bytes(n, 4)?).map_err(|_| internal("workspace alignment"))
    }

    pub(crate) fn u32s(&mut self, n: usize) -> Result<&'a mut [u32], Error> {
        bytemuck::try_cast_slice_mut(self.take_bytes(n, 4)?).map_err(|_| internal("workspace alignment"))
    }

    pub(crate) fn matches(&mut self, n: usize) -> Result<&'a mut [crate::CoarseMatch], Error> {
        bytemuck::try_cast_slice_mut(self.take_bytes(n, 12)?).map_err(|_| internal("workspace alignment"))
    }

    /// Everything left.
    pub(crate) fn rest(self) -> &'a mut [u8] {
        self.rest
    }
}
