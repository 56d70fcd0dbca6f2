//! The original LoFTR ([`Arch::Loftr`](matchgs_weights::Arch::Loftr)): ResNet-FPN 8/2
//! ([`backbone`]), sine position encoding and linear-attention transformers ([`transformer`]),
//! the same dual-softmax coarse matching as EfficientLoFTR's "full" mode
//! ([`crate::coarse_matching`]), and one-stage expectation fine matching ([`fine`]).
//! `docs/research/loftr-reference.md` has the upstream facts.
//!
//! Workspace (one buffer, [`Plan`]): persistent fine maps `[width.1][h/2][w/2]`, coarse tokens
//! `[L, d]`, their fine projections `[L, width.1]` (with `concat_coarse`), the coarse match list
//! and the dequantisation region; one scratch region reused by the backbone (per image), the
//! transformer layers, coarse matching and the fine stage.

pub mod backbone;
pub mod fine;
pub mod transformer;

use matchgs_weights::{ModelConfig, WeightsFile};

use crate::arena::{mul, region_bytes, sum, Arena, ALIGN};
use crate::coarse_matching::{self, MatchSetup, SimInputs};
use crate::error::{internal, Error};
use crate::geometry::{check_size, ImageDims};
use crate::interface::{CoarseMatch, GrayImage, Inspector, Match, MatchMode, MatchOptions, MatchStats, Phase};
use crate::kernels::activation::Act;
use crate::kernels::gemm::linear;
use crate::kernels::Kernels;
use crate::parallel::Parallel;
use crate::weights::{name, Loader};

/// Element counts of every region for one pair of sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    pub dims: [ImageDims; 2],
    pub tasks: usize,
    pub fine_maps: [usize; 2],
    pub tokens: [usize; 2],
    pub proj: [usize; 2],
    /// Coarse match list capacity.
    pub matches: usize,
    pub dequant: usize,
    pub backbone: backbone::ScratchSizes,
    /// The transformer layers' scratch (f32).
    pub transformer: usize,
    pub coarse: coarse_matching::ScratchSizes,
    /// The fine stage's scratch (f32).
    pub fine: usize,
}

impl Plan {
    pub fn new(config: &ModelConfig, sizes: [(usize, usize); 2], tasks: usize) -> Result<Plan, Error> {
        let tasks = tasks.clamp(1, crate::parallel::MAX_TASKS);
        let dims = sizes.map(|(h, w)| ImageDims::new(h, w, config.agg_size0 as usize));
        let c1 = config.backbone_widths[1] as usize;
        let d = config.d_model as usize;
        let per = |f: &dyn Fn(&ImageDims) -> Result<usize, Error>| -> Result<[usize; 2], Error> {
            Ok([f(&dims[0])?, f(&dims[1])?])
        };
        let lmax = dims[0].l.max(dims[1].l);
        let dequant = backbone::dequant_len(config).max(transformer::layer_len(d)).max(fine::dequant_len(config));
        Ok(Plan {
            dims,
            tasks,
            fine_maps: per(&|x| mul(c1, mul(x.h2, x.w2)?))?,
            tokens: per(&|x| mul(d, x.l))?,
            proj: if config.loftr.concat_coarse { per(&|x| mul(c1, x.l))? } else { [0, 0] },
            matches: dims[0].l,
            dequant,
            backbone: backbone::plan(config, &dims, tasks)?,
            transformer: transformer::scratch_len(lmax, d, config.nhead as usize, tasks) + transformer::wpack_len(d),
            coarse: coarse_matching::plan(dims[0].l, dims[1].l, d, None, tasks)?,
            fine: fine::scratch_len(config, tasks),
        })
    }

    fn persistent_bytes(&self) -> Result<usize, Error> {
        let f = region_bytes::<f32>;
        sum(&[
            f(self.fine_maps[0])?,
            f(self.fine_maps[1])?,
            f(self.tokens[0])?,
            f(self.tokens[1])?,
            f(self.proj[0])?,
            f(self.proj[1])?,
            region_bytes::<CoarseMatch>(self.matches)?,
            f(self.dequant)?,
        ])
    }

    /// Bytes of each phase's scratch.
    pub fn scratch_bytes(&self) -> Result<[(&'static str, usize); 4], Error> {
        Ok([
            ("backbone + FPN", self.backbone.bytes()?),
            ("transformer", region_bytes::<f32>(self.transformer)?),
            ("coarse matching", self.coarse.bytes()?),
            ("fine", region_bytes::<f32>(self.fine)?),
        ])
    }

    /// Total bytes, alignment slack included.
    pub fn total_bytes(&self) -> Result<usize, Error> {
        let scratch = self.scratch_bytes()?.iter().map(|p| p.1).max().unwrap_or(0);
        sum(&[ALIGN, self.persistent_bytes()?, scratch])
    }
}

/// Checks every tensor a LoFTR config implies.
pub fn validate(file: &WeightsFile, config: &ModelConfig) -> Result<(), Error> {
    backbone::validate(file, config)?;
    let mut ld = Loader::check(file);
    for i in 0..config.layer_count as usize {
        transformer::load_layer(&mut ld, "loftr_coarse", i, config.d_model as usize)?;
    }
    fine::validate(file, config)
}

/// Matches two images with a LoFTR model (see [`crate::Model::match_pair_with`]).
#[allow(clippy::too_many_arguments)]
pub fn match_pair(
    be: Kernels,
    par: &dyn Parallel,
    file: &WeightsFile,
    cfg: &ModelConfig,
    images: [&GrayImage; 2],
    opts: &MatchOptions,
    workspace: &mut [u8],
    out: &mut [Match],
    inspector: &mut dyn Inspector,
) -> Result<MatchStats, Error> {
    if opts.mode != MatchMode::Full {
        return Err(Error::UnsupportedConfig { reason: "LoFTR has only the dual-softmax (full) coarse mode" });
    }
    for (k, im) in images.into_iter().enumerate() {
        check_size(cfg, k as u8, im.width, im.height)?;
        im.check_buffer(k as u8)?;
    }
    let plan = Plan::new(cfg, images.map(|im| (im.height, im.width)), par.tasks())?;
    let needed = plan.total_bytes()?;
    if workspace.len() < needed {
        return Err(Error::WorkspaceTooSmall { needed, found: workspace.len() });
    }
    let mut a = Arena::new(workspace);
    let mut maps = [a.f32s(plan.fine_maps[0])?, a.f32s(plan.fine_maps[1])?];
    let mut tokens = [a.f32s(plan.tokens[0])?, a.f32s(plan.tokens[1])?];
    let mut proj = [a.f32s(plan.proj[0])?, a.f32s(plan.proj[1])?];
    let matches: &mut [CoarseMatch] = a.take(plan.matches)?;
    let dequant = a.f32s(plan.dequant)?;
    let scratch = a.rest();
    let dims = plan.dims;
    let d = cfg.d_model as usize;
    let c1 = cfg.backbone_widths[1] as usize;

    for (((t, m), dk), im) in tokens.iter_mut().zip(maps.iter_mut()).zip(&dims).zip(images) {
        let o = backbone::Outputs { tokens: t, fine: m };
        backbone::run(be, par, file, cfg, dk, im, o, &plan.backbone, &mut *scratch)?;
    }
    inspector.phase_done(Phase::Backbone);

    {
        let s = Arena::new(&mut *scratch).f32s(plan.transformer)?;
        let (wpack, s) = s.split_at_mut_checked(transformer::wpack_len(d)).ok_or(internal("loftr layer packing"))?;
        for i in 0..cfg.layer_count as usize {
            let mut ld = Loader::new(file, &mut *dequant).int8_kernels(transformer::int8_pays(be));
            let lw = transformer::load_layer(&mut ld, "loftr_coarse", i, d)?;
            let mats = transformer::pack_layer(be, &lw, d, &mut *wpack)?;
            let [t0, t1] = &mut tokens;
            transformer::layer_pair(
                be,
                par,
                &mats,
                cfg.layer_kind(i),
                t0,
                dims[0].l,
                t1,
                dims[1].l,
                d,
                cfg.nhead as usize,
                s,
            )?;
        }
    }
    inspector.coarse_features(0, tokens[0], dims[0].l, d);
    inspector.coarse_features(1, tokens[1], dims[1].l, d);
    inspector.phase_done(Phase::Transformer);

    if cfg.loftr.concat_coarse {
        let mut ld = Loader::new(file, &mut *dequant);
        let w = ld.get(&name!("fine_preprocess.down_proj.weight"), &[c1, d])?;
        let b = ld.get(&name!("fine_preprocess.down_proj.bias"), &[c1])?;
        for ((t, p), dk) in tokens.iter().zip(proj.iter_mut()).zip(&dims) {
            linear(be, t, dk.l, d, w, c1, Some(b), Act::None, p, c1)?;
        }
    }
    let sqrt_c = libm::sqrt(d as f64) as f32;
    tokens.iter_mut().flat_map(|f| f.iter_mut()).for_each(|v| *v /= sqrt_c);
    let sc = plan.coarse.carve(&mut Arena::new(&mut *scratch))?;
    let inputs = SimInputs {
        f0: tokens[0],
        f1: tokens[1],
        c: d,
        l0: dims[0].l,
        l1: dims[1].l,
        q: None,
        temperature: cfg.dsmax_temperature,
    };
    let setup = MatchSetup {
        grid0: (dims[0].hc, dims[0].wc),
        grid1: (dims[1].hc, dims[1].wc),
        mode: MatchMode::Full,
        threshold: opts.threshold,
        border: opts.border_rm as usize,
    };
    let total = coarse_matching::find_matches(be, par, &inputs, &setup, sc, &mut *matches, inspector)?;
    let coarse = matches.get(..total).ok_or(internal("coarse list"))?;
    inspector.coarse_matches(coarse, dims[0].wc, dims[1].wc);
    inspector.phase_done(Phase::CoarseMatching);
    let written = total.min(out.len());
    let stats = MatchStats { total, written, grid0: (dims[0].hc, dims[0].wc), grid1: (dims[1].hc, dims[1].wc) };
    if written == 0 {
        return Ok(stats);
    }
    let fi = fine::FineInputs { maps: [&*maps[0], &*maps[1]], proj: [&*proj[0], &*proj[1]], dims };
    let s = Arena::new(&mut *scratch).f32s(plan.fine)?;
    let out = out.get_mut(..written).ok_or(internal("match output"))?;
    let coarse = coarse.get(..written).ok_or(internal("coarse list"))?;
    fine::refine(be, par, file, cfg, &fi, coarse, s, dequant, out, inspector)?;
    crate::refine::finish_matches(cfg, images, opts, out, inspector, par)?;
    Ok(stats)
}
