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
//!
//! Each stage owns its scratch: it plans the element counts (`backbone::plan`,
//! `transformer::plan`, ...) and declares the regions once (`arena::scratch_layout!`, from which
//! the byte count and the carving both follow); [`Plan`] only composes them with the persistent
//! regions.

use matchgs_weights::ModelConfig;

use crate::arena::{mul, region_bytes, sum, Arena, ALIGN};
use crate::error::Error;
use crate::geometry::check_size;
pub use crate::geometry::{ImageDims, ATTENTION_ROWS, BAND, MLP_TILE, SIM_ROWS};
use crate::interface::CoarseMatch;
use crate::{backbone, coarse_matching, fine_matching, fine_preprocess, head, transformer};

/// Element counts (f32 unless noted) of every region, for one pair of sizes: the persistent
/// regions here, each phase's scratch as its stage plans it.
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
    /// f16 and int8 weights widened to f32, one phase's at a time (the largest phase after the
    /// backbone, which has its own: a transformer layer, the patch head or the FPN); reserved
    /// for f32 files too, since the size depends on the config alone.
    pub dequant: usize,
    /// One image's backbone scratch.
    pub backbone: backbone::ScratchSizes,
    pub transformer: transformer::ScratchSizes,
    /// The patch embeddings `q0`, `q1` (kept from the head through coarse matching; 0 without a
    /// head).
    pub q: [usize; 2],
    /// One image's head scratch (0 without a head).
    pub head: head::ScratchSizes,
    pub coarse: coarse_matching::ScratchSizes,
    /// One image's FPN scratch.
    pub fpn: fine_preprocess::ScratchSizes,
    pub fine: fine_matching::ScratchSizes,
}

/// The persistent regions, carved by [`Plan::carve`].
pub(crate) struct Persistent<'a> {
    pub x1: [&'a mut [f32]; 2],
    pub x2: [&'a mut [f32]; 2],
    pub feat: [&'a mut [f32]; 2],
    pub matches: &'a mut [CoarseMatch],
    pub dequant: &'a mut [f32],
}

impl Plan {
    /// The plan for images of sizes `(h0, w0)` and `(h1, w1)` (already validated) and up to
    /// `tasks` parallel tasks per region (clamped to 1 ..= `MAX_TASKS`).
    pub fn new(config: &ModelConfig, sizes: [(usize, usize); 2], tasks: usize) -> Result<Plan, Error> {
        let tasks = tasks.clamp(1, crate::parallel::MAX_TASKS);
        // With two tasks the images' backbones and FPNs run side by side, each image on one
        // task ([`Plan::side_by_side`]): each image's scratch is one task's.
        let image_tasks = if tasks == 2 { 1 } else { tasks };
        let wd = config.backbone_widths.map(|v| v as usize);
        let (c1, c2, d) = (wd[1], wd[2], wd[3]);
        let agg = config.agg_size0 as usize;
        let dims = sizes.map(|(h, w)| ImageDims::new(h, w, agg));
        let per_image = |f: &dyn Fn(&ImageDims) -> Result<usize, Error>| -> Result<[usize; 2], Error> {
            Ok([f(&dims[0])?, f(&dims[1])?])
        };
        let hidden = config.mlp_hidden as usize;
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
        Ok(Plan {
            dims,
            tasks,
            x1: per_image(&|x| mul(c1, mul(x.h2, x.w2)?))?,
            x2: per_image(&|x| mul(c2, mul(x.h4, x.w4)?))?,
            feat: per_image(&|x| mul(d, x.l))?,
            matches: dims[0].l,
            dequant,
            backbone: backbone::plan(config, &dims, image_tasks)?,
            transformer: transformer::plan(config, &dims, tasks)?,
            q: config.head.map_or(Ok([0, 0]), |hc| head::embeddings_len(&hc, &dims))?,
            head: config.head.map_or(Ok(head::ScratchSizes::default()), |hc| head::plan(&hc, &dims, tasks))?,
            coarse: coarse_matching::plan(dims[0].l, dims[1].l, d, config.head.map(|h| h.embed_dim as usize), tasks)?,
            fpn: fine_preprocess::plan(config, &dims, image_tasks)?,
            fine: fine_matching::plan(dims[0].l, config.fine_window as usize, c1, tasks)?,
        })
    }

    fn persistent_bytes(&self) -> Result<usize, Error> {
        sum(&self.persistent_split()?.map(|p| p.1))
    }

    /// Splits an aligned workspace into the persistent regions and the scratch shared by the
    /// phases in turn.
    pub(crate) fn carve<'a>(&self, workspace: &'a mut [u8]) -> Result<(Persistent<'a>, &'a mut [u8]), Error> {
        let mut a = Arena::new(workspace);
        let p = Persistent {
            x1: [a.take(self.x1[0])?, a.take(self.x1[1])?],
            x2: [a.take(self.x2[0])?, a.take(self.x2[1])?],
            feat: [a.take(self.feat[0])?, a.take(self.feat[1])?],
            matches: a.take(self.matches)?,
            dequant: a.take(self.dequant)?,
        };
        Ok((p, a.rest()))
    }

    /// With exactly two tasks, the backbone and the FPN run the two images side by side (one
    /// task each, no synchronisation inside), each with its own scratch.
    pub fn side_by_side(&self) -> bool {
        self.tasks == 2
    }

    /// Bytes of one image's backbone scratch.
    pub fn backbone_image_bytes(&self) -> Result<usize, Error> {
        self.backbone.bytes()
    }

    /// Bytes of one image's FPN scratch.
    pub fn fpn_image_bytes(&self) -> Result<usize, Error> {
        self.fpn.bytes()
    }

    /// Bytes of the patch embeddings of both images.
    fn q_bytes(&self) -> Result<usize, Error> {
        sum(&[region_bytes::<f32>(self.q[0])?, region_bytes::<f32>(self.q[1])?])
    }

    /// Bytes of each phase's scratch.
    pub fn scratch_bytes(&self) -> Result<[(&'static str, usize); 6], Error> {
        let images = if self.side_by_side() { 2 } else { 1 };
        let q = self.q_bytes()?;
        Ok([
            ("backbone", mul(self.backbone.bytes()?, images)?),
            ("transformer", self.transformer.bytes()?),
            ("head", sum(&[q, self.head.bytes()?])?),
            ("coarse matching", sum(&[q, self.coarse.bytes()?])?),
            ("fine FPN", mul(self.fpn.bytes()?, images)?),
            ("fine matching", self.fine.bytes()?),
        ])
    }

    /// Total bytes, alignment slack included.
    pub fn total_bytes(&self) -> Result<usize, Error> {
        let scratch = self.scratch_bytes()?.iter().map(|p| p.1).max().unwrap_or(0);
        sum(&[ALIGN, self.persistent_bytes()?, scratch])
    }

    /// Bytes of the persistent part and of each persistent region, for reports.
    pub fn persistent_split(&self) -> Result<[(&'static str, usize); 5], Error> {
        let f = region_bytes::<f32>;
        Ok([
            ("1/2 maps (x1, then fine maps)", sum(&[f(self.x1[0])?, f(self.x1[1])?])?),
            ("1/4 maps (x2, then FPN 1/4 output)", sum(&[f(self.x2[0])?, f(self.x2[1])?])?),
            ("coarse tokens", sum(&[f(self.feat[0])?, f(self.feat[1])?])?),
            ("coarse match list", region_bytes::<CoarseMatch>(self.matches)?),
            ("weights widened to f32 (f16, int8 files)", f(self.dequant)?),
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
    if config.arch == matchgs_weights::Arch::Loftr {
        return crate::loftr::Plan::new(config, [size0, size1], tasks)?.total_bytes();
    }
    Plan::new(config, [size0, size1], tasks)?.total_bytes()
}
