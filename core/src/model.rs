//! The matcher: building a [`Model`] from a weights file and running [`Model::match_pair`].

use matchgs_weights::{Arch, ModelConfig, WeightsFile};

use crate::arena::Arena;
use crate::backbone;
use crate::coarse_matching::{self, MatchSetup, SimInputs};
use crate::error::{internal, Error};
use crate::fine_matching::{self, FineInputs};
use crate::fine_preprocess;
use crate::geometry::check_size;
use crate::head;
pub use crate::interface::{
    CoarseMatch, FineStage, GrayImage, Inspector, Match, MatchMode, MatchOptions, MatchStats, NoInspector, Phase,
    Refinement,
};
use crate::kernels::{Backend, Kernels};
use crate::parallel::{run_tasks, Parallel, Sequential};
use crate::transformer::{self, Grid};
use crate::weights::Loader;
use crate::workspace::{Persistent, Plan};

/// One image's buffers in a phase that can run the two images side by side.
struct ImageJob<'j> {
    x1: &'j mut [f32],
    x2: &'j mut [f32],
    feat: &'j mut [f32],
    /// The fine FPN's multiply-adds (set by that phase).
    work: fine_preprocess::Work,
}

/// One image's part of a phase: `(image index, its buffers, scratch, executor)`.
type OneImage<'f> = dyn Fn(usize, &mut ImageJob, &mut [u8], &dyn Parallel) -> Result<(), Error> + Sync + 'f;

/// Runs `one` for both images: side by side, one task each with [`Sequential`] inside, when
/// `per_image` (the scratch bytes of one image) is given; else one after the other on `par`.
fn both_images(
    par: &dyn Parallel,
    per_image: Option<usize>,
    scratch: &mut [u8],
    jobs: &mut [ImageJob; 2],
    one: &OneImage,
) -> Result<(), Error> {
    match per_image {
        Some(n) => {
            let (s0, rest) = scratch.split_at_mut(n.min(scratch.len()));
            let s1 = rest.get_mut(..n).ok_or(internal("side-by-side scratch"))?;
            let [j0, j1] = jobs;
            let mut tasks = [(0usize, j0, s0), (1, j1, s1)];
            run_tasks(par, 2, &mut tasks, 1, &|_, t| match t.first_mut() {
                Some((k, job, s)) => one(*k, job, s, &Sequential),
                None => Err(internal("image task")),
            })
        }
        None => {
            for (k, job) in jobs.iter_mut().enumerate() {
                one(k, job, &mut *scratch, par)?;
            }
            Ok(())
        }
    }
}

/// A validated model borrowing its weights.
#[derive(Clone, Copy, Debug)]
pub struct Model<'a> {
    file: WeightsFile<'a>,
    config: ModelConfig,
    kernels: Kernels,
}

impl<'a> Model<'a> {
    /// Checks every tensor the config implies (presence, f32 dtype, shape) and builds the model.
    pub fn from_weights(file: &WeightsFile<'a>) -> Result<Model<'a>, Error> {
        let config = *file.config();
        if config.arch == Arch::Loftr {
            crate::loftr::validate(file, &config)?;
            return Ok(Model { file: *file, config, kernels: Kernels::detect() });
        }
        if 8 * config.agg_size0 as usize != 32 {
            return Err(Error::UnsupportedConfig {
                reason: "the aggregation size must be 4 (images in multiples of 32)",
            });
        }
        backbone::validate(file, &config)?;
        transformer::validate(file, &config)?;
        fine_preprocess::load(&mut Loader::check(file), &config)?;
        if let Some(hc) = config.head {
            head::load(&mut Loader::check(file), &config, &hc)?;
        }
        Ok(Model { file: *file, config, kernels: Kernels::detect() })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Forces a kernel backend (tests compare variants on one host): the kernels become
    /// [`Kernels::new`]`(backend)`, so a backend this CPU cannot run executes the best supported
    /// one below it, never faulting; [`Backend::force`] turns that case into an error value first.
    /// The default is [`Kernels::detect`] (with `std`, `MATCHGS_KERNELS=scalar|avx2|avx512|neon`
    /// overrides it), resolved once when the model is built.
    pub fn set_backend(&mut self, backend: Backend) {
        self.kernels = Kernels::new(backend);
    }

    /// Runs exactly `kernels` (for example [`Kernels::with_plain_avx2_int8`]).
    pub fn set_kernels(&mut self, kernels: Kernels) {
        self.kernels = kernels;
    }

    /// The backend the model runs (after any fallback).
    pub fn backend(&self) -> Backend {
        self.kernels.backend()
    }

    /// The kernels the model runs.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Matches two images. See [`Model::match_pair_inspect`].
    pub fn match_pair(
        &self,
        img0: &GrayImage,
        img1: &GrayImage,
        opts: &MatchOptions,
        workspace: &mut [u8],
        out: &mut [Match],
    ) -> Result<MatchStats, Error> {
        self.match_pair_inspect(img0, img1, opts, workspace, out, &mut NoInspector)
    }

    /// Matches two grayscale images (sides multiples of 32, at least 32; sizes may differ).
    ///
    /// `workspace` must have at least [`workspace_len_pair`](crate::workspace_len_pair) bytes (any
    /// alignment). Matches go to `out` in ascending `i`; when there are more than `out.len()`, the
    /// first `out.len()` are refined and written, and [`MatchStats::total`] reports how many there
    /// were. Nothing is allocated and nothing panics.
    pub fn match_pair_inspect(
        &self,
        img0: &GrayImage,
        img1: &GrayImage,
        opts: &MatchOptions,
        workspace: &mut [u8],
        out: &mut [Match],
        inspector: &mut dyn Inspector,
    ) -> Result<MatchStats, Error> {
        self.match_pair_with(img0, img1, opts, workspace, out, inspector, &Sequential)
    }

    /// [`Model::match_pair_inspect`] with the work cut into tasks that `par` runs (for example on
    /// threads; see [`Parallel`]). `workspace` must have at least
    /// [`workspace_len_tasks`](crate::workspace_len_tasks)`(.., par.tasks())` bytes. The results
    /// are bit-identical whatever the executor and its task count.
    #[allow(clippy::too_many_arguments)]
    pub fn match_pair_with(
        &self,
        img0: &GrayImage,
        img1: &GrayImage,
        opts: &MatchOptions,
        workspace: &mut [u8],
        out: &mut [Match],
        inspector: &mut dyn Inspector,
        par: &dyn Parallel,
    ) -> Result<MatchStats, Error> {
        let cfg = &self.config;
        if cfg.arch == Arch::Loftr {
            let images = [img0, img1];
            return crate::loftr::match_pair(
                self.kernels,
                par,
                &self.file,
                cfg,
                images,
                opts,
                workspace,
                out,
                inspector,
            );
        }
        for (k, im) in [img0, img1].into_iter().enumerate() {
            check_size(cfg, k as u8, im.width, im.height)?;
            im.check_buffer(k as u8)?;
        }
        let plan = Plan::new(cfg, [(img0.height, img0.width), (img1.height, img1.width)], par.tasks())?;
        let needed = plan.total_bytes()?;
        if workspace.len() < needed {
            return Err(Error::WorkspaceTooSmall { needed, found: workspace.len() });
        }
        let (mut p, scratch) = plan.carve(workspace)?;
        self.backbone(&plan, [img0, img1], &mut p, scratch, par)?;
        inspector.phase_done(Phase::Backbone);
        self.match_features(&plan, &mut p, scratch, [img0, img1], opts, out, inspector, par)
    }

    /// Phases 2 to 8 on the backbone outputs in `p` (the pairwise call's, or two stored frames'
    /// copied there by [`crate::stream`]); `images` are the pair's pixels, for the refinement.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn match_features(
        &self,
        plan: &Plan,
        p: &mut Persistent,
        scratch: &mut [u8],
        [img0, img1]: [&GrayImage; 2],
        opts: &MatchOptions,
        out: &mut [Match],
        inspector: &mut dyn Inspector,
        par: &dyn Parallel,
    ) -> Result<MatchStats, Error> {
        let (cfg, dims) = (&self.config, plan.dims);
        self.transformer(plan, p, scratch, par)?;
        let d = cfg.backbone_widths[3] as usize;
        inspector.coarse_features(0, p.feat[0], dims[0].l, d);
        inspector.coarse_features(1, p.feat[1], dims[1].l, d);
        inspector.phase_done(Phase::Transformer);

        let total = self.head_and_coarse_matching(plan, p, scratch, opts, par, inspector)?;
        let written = total.min(out.len());
        let stats = MatchStats { total, written, grid0: (dims[0].hc, dims[0].wc), grid1: (dims[1].hc, dims[1].wc) };
        // (With the mutual pick, a call without room still refines every match to count them.)
        if written == 0 && (total == 0 || !cfg.fine_mutual_pick) {
            return Ok(stats);
        }

        // The matches whose windows fine matching reads (all of them with the mutual pick).
        let refined = if cfg.fine_mutual_pick { total } else { written };
        self.fine_fpn(plan, p, scratch, par, opts.fine, refined, inspector)?;
        inspector.phase_done(Phase::FineFpn);

        let out = out.get_mut(..written).ok_or(internal("match output"))?;
        let (total, written) = self.fine_matching(plan, p, total, scratch, out, par, inspector)?;
        let out = out.get_mut(..written).ok_or(internal("match output"))?;
        crate::refine::finish_matches(cfg, [img0, img1], opts, out, inspector, par)?;
        Ok(MatchStats { total, written, ..stats })
    }

    /// Phase 1 for one image (a stream's frame): its rows split into `par`'s tasks, with scratch
    /// `sizes` (planned for `par.tasks()`) at the start of `scratch`.
    pub(crate) fn frame_backbone(
        &self,
        dims: &crate::geometry::ImageDims,
        image: &GrayImage,
        out: backbone::Outputs,
        sizes: &backbone::ScratchSizes,
        scratch: &mut [u8],
        par: &dyn Parallel,
    ) -> Result<(), Error> {
        let s = sizes.carve(&mut Arena::new(scratch))?;
        backbone::run(self.kernels, par, &self.file, &self.config, dims, image, out, s)
    }

    /// Phase 1, the backbone: with exactly two tasks the two images run side by side, each on
    /// one task (no synchronisation inside); otherwise one after the other, their rows split
    /// into tasks.
    fn backbone(
        &self,
        plan: &Plan,
        images: [&GrayImage; 2],
        p: &mut Persistent,
        scratch: &mut [u8],
        par: &dyn Parallel,
    ) -> Result<(), Error> {
        let one = |k: usize, job: &mut ImageJob, scratch: &mut [u8], par: &dyn Parallel| {
            let s = plan.backbone.carve(&mut Arena::new(scratch))?;
            let dims = plan.dims.get(k).ok_or(internal("dims"))?;
            let out = backbone::Outputs { x1: &mut *job.x1, x2: &mut *job.x2, tokens: &mut *job.feat };
            let image = images.get(k).ok_or(internal("image"))?;
            backbone::run(self.kernels, par, &self.file, &self.config, dims, image, out, s)
        };
        let per_image = plan.side_by_side().then(|| plan.backbone.bytes()).transpose()?;
        both_images(par, per_image, scratch, &mut image_jobs(&mut p.x1, &mut p.x2, &mut p.feat), &one)
    }

    /// Phase 2, the coarse transformer on both images' tokens.
    fn transformer(
        &self,
        plan: &Plan,
        p: &mut Persistent,
        scratch: &mut [u8],
        par: &dyn Parallel,
    ) -> Result<(), Error> {
        let mut s = plan.transformer.carve(&mut Arena::new(scratch))?;
        let [g0, g1] = plan.dims.map(|x| Grid { h: x.hc, w: x.wc });
        let [f0, f1] = &mut p.feat;
        transformer::run(self.kernels, par, &self.file, &self.config, f0, g0, f1, g1, &mut s, &mut *p.dequant)
    }

    /// Phases 3 to 5: the patch head (its embeddings `q0`, `q1` stay at the start of the scratch
    /// through coarse matching), the tokens scaled once by `1 / sqrt(C)` (coarse matching and
    /// the FPN use the same `F / sqrt(C)`), and coarse matching into `p.matches`. Returns the
    /// number of coarse matches.
    fn head_and_coarse_matching(
        &self,
        plan: &Plan,
        p: &mut Persistent,
        scratch: &mut [u8],
        opts: &MatchOptions,
        par: &dyn Parallel,
        inspector: &mut dyn Inspector,
    ) -> Result<usize, Error> {
        let (be, cfg, dims) = (self.kernels, &self.config, plan.dims);
        let d = cfg.backbone_widths[3] as usize;
        let mut a = Arena::new(scratch);
        let q0 = a.f32s(plan.q[0])?;
        let q1 = a.f32s(plan.q[1])?;
        let after_q = a.rest();
        let head_w = match cfg.head {
            Some(hc) => {
                let hw = head::load(&mut Loader::new(&self.file, &mut *p.dequant), cfg, &hc)?;
                for (k, (feat, q)) in [(&*p.feat[0], &mut *q0), (&*p.feat[1], &mut *q1)].into_iter().enumerate() {
                    let s = plan.head.carve(&mut Arena::new(&mut *after_q))?;
                    let dk = dims.get(k).ok_or(internal("dims"))?;
                    head::embed(be, par, &hw, &hc, d, feat, dk.hc, dk.wc, s, q)?;
                    inspector.patch_embeddings(k, q, dk.l, hc.embed_dim as usize);
                }
                inspector.phase_done(Phase::Head);
                Some((hw, hc))
            }
            None => None,
        };

        let sqrt_c = libm::sqrt(d as f64) as f32;
        p.feat.iter_mut().flat_map(|f| f.iter_mut()).for_each(|v| *v /= sqrt_c);

        let sc = plan.coarse.carve(&mut Arena::new(after_q))?;
        let q = head_w.map(|(hw, hc)| (&*q0, &*q1, hc.embed_dim as usize, hw.lambda * hw.lambda));
        let inputs = SimInputs {
            f0: p.feat[0],
            f1: p.feat[1],
            c: d,
            l0: dims[0].l,
            l1: dims[1].l,
            q,
            temperature: cfg.dsmax_temperature,
        };
        let setup = MatchSetup {
            grid0: (dims[0].hc, dims[0].wc),
            grid1: (dims[1].hc, dims[1].wc),
            mode: opts.mode,
            threshold: opts.threshold,
            border: opts.border_rm as usize,
        };
        let total = coarse_matching::find_matches(be, par, &inputs, &setup, sc, &mut *p.matches, inspector)?;
        let coarse = p.matches.get(..total).ok_or(internal("coarse list"))?;
        inspector.coarse_matches(coarse, dims[0].wc, dims[1].wc);
        inspector.phase_done(Phase::CoarseMatching);
        Ok(total)
    }

    /// Phase 6, the fine FPN (x2 and x1 are overwritten in place), the images side by side or
    /// one after the other as the backbone; a sparse pass computes the rows that the windows of
    /// the first `refined` coarse matches read.
    #[allow(clippy::too_many_arguments)]
    fn fine_fpn(
        &self,
        plan: &Plan,
        p: &mut Persistent,
        scratch: &mut [u8],
        par: &dyn Parallel,
        stage: FineStage,
        refined: usize,
        inspector: &mut dyn Inspector,
    ) -> Result<(), Error> {
        let int8 = crate::kernels::conv3x3_int8::supported(self.kernels);
        let fpn_w =
            fine_preprocess::load(&mut Loader::new(&self.file, &mut *p.dequant).int8_kernels(int8), &self.config)?;
        let coarse = p.matches.get(..refined).ok_or(internal("coarse list"))?;
        let window = self.config.fine_window as usize;
        let one = |k: usize, job: &mut ImageJob, scratch: &mut [u8], par: &dyn Parallel| {
            let s = plan.fpn.carve(&mut Arena::new(scratch))?;
            let dk = plan.dims.get(k).ok_or(internal("dims"))?;
            if stage == FineStage::Sparse {
                let need1 = s.need1.get_mut(..dk.h2).ok_or(internal("fpn row marks"))?;
                need1.iter_mut().for_each(|v| *v = 0);
                for m in coarse {
                    let (lo, hi) = fine_matching::window_rows(m, k, dk, window);
                    fine_preprocess::mark_rows(need1, lo, hi, dk.h2);
                }
            }
            job.work =
                fine_preprocess::run(self.kernels, par, &fpn_w, &self.config, dk, job.feat, job.x2, job.x1, stage, s)?;
            Ok(())
        };
        let per_image = plan.side_by_side().then(|| plan.fpn.bytes()).transpose()?;
        let [x1, x2, feat] = [&mut p.x1, &mut p.x2, &mut p.feat];
        let mut jobs = image_jobs(x1, x2, feat);
        both_images(par, per_image, scratch, &mut jobs, &one)?;
        for (k, job) in jobs.iter().enumerate() {
            inspector.fine_fpn_work(k, job.work.computed, job.work.dense);
        }
        Ok(())
    }

    /// Phase 7, fine matching of the first `out.len()` of the `total` coarse matches. Returns
    /// `(total, written)` ([`fine_matching::refine_all`]).
    #[allow(clippy::too_many_arguments)]
    fn fine_matching(
        &self,
        plan: &Plan,
        p: &Persistent,
        total: usize,
        scratch: &mut [u8],
        out: &mut [Match],
        par: &dyn Parallel,
        inspector: &mut dyn Inspector,
    ) -> Result<(usize, usize), Error> {
        let cfg = &self.config;
        let coarse = p.matches.get(..total).ok_or(internal("coarse list"))?;
        let inputs = FineInputs {
            half0: p.x1[0],
            half1: p.x1[1],
            dims0: plan.dims[0],
            dims1: plan.dims[1],
            c: cfg.backbone_widths[1] as usize,
            slice: cfg.regress_slice_dim as usize,
            temperature: cfg.regress_temperature,
            window: cfg.fine_window as usize,
            centred: cfg.fine_centred_window,
            mutual: cfg.fine_mutual_pick,
        };
        let s = plan.fine.carve(&mut Arena::new(scratch))?;
        fine_matching::refine_all(self.kernels, par, &inputs, coarse, &plan.fine, s, out, inspector)
    }
}

/// Both images' jobs over the persistent maps (taken apart, leaving the rest of [`Persistent`]
/// free).
fn image_jobs<'j>(
    x1: &'j mut [&mut [f32]; 2],
    x2: &'j mut [&mut [f32]; 2],
    feat: &'j mut [&mut [f32]; 2],
) -> [ImageJob<'j>; 2] {
    let [x1_0, x1_1] = x1;
    let [x2_0, x2_1] = x2;
    let [f0, f1] = feat;
    let work = fine_preprocess::Work::default();
    [ImageJob { x1: x1_0, x2: x2_0, feat: f0, work }, ImageJob { x1: x1_1, x2: x2_1, feat: f1, work }]
}
