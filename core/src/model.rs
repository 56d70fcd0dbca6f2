//! The matcher: building a [`Model`] from a weights file and running [`Model::match_pair`].

use matchgs_weights::{ModelConfig, WeightsFile};

use crate::backbone;
use crate::coarse_matching::{self, MatchSetup, SimInputs};
use crate::error::{internal, Error};
use crate::fine_matching::{self, FineInputs, FineScratch};
use crate::fine_preprocess::{self, FpnScratch};
use crate::geometry::check_size;
use crate::head::{self, HeadScratch};
pub use crate::interface::{CoarseMatch, Inspector, Match, MatchMode, MatchOptions, MatchStats, NoInspector, Phase};
use crate::kernels::{Backend, Kernels};
use crate::parallel::{run_chunks2, run_tasks, task_count, Parallel, Sequential};
use crate::transformer::{self, Grid};
use crate::weights::Loader;
use crate::workspace::{Arena, Plan};

/// Stage-1 index marking a match the mutual pick dropped.
const DROPPED: u32 = u32::MAX;

/// A grayscale 8-bit image: row `y` is `pixels[y * stride .. y * stride + width]`.
/// The network input is `pixel / 255` in f32, with no other normalisation.
#[derive(Clone, Copy, Debug)]
pub struct GrayImage<'a> {
    pub pixels: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
}

impl<'a> GrayImage<'a> {
    /// A tightly packed image (`stride == width`).
    pub fn new(pixels: &'a [u8], width: usize, height: usize) -> GrayImage<'a> {
        GrayImage { pixels, width, height, stride: width }
    }
}

/// One image's buffers in a phase that can run the two images side by side.
struct ImageJob<'j, 'p> {
    image: &'j GrayImage<'p>,
    x1: &'j mut [f32],
    x2: &'j mut [f32],
    feat: &'j mut [f32],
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
        let be = self.kernels;
        let cfg = &self.config;
        for (k, im) in [img0, img1].iter().enumerate() {
            check_size(cfg, k as u8, im.width, im.height)?;
            let needed = im
                .stride
                .checked_mul(im.height - 1)
                .and_then(|v| v.checked_add(im.width))
                .ok_or(Error::SizeOverflow)?;
            if im.stride < im.width || im.pixels.len() < needed {
                return Err(Error::BadImageBuffer { image: k as u8, needed, found: im.pixels.len() });
            }
        }
        let plan = Plan::new(cfg, [(img0.height, img0.width), (img1.height, img1.width)], par.tasks())?;
        let needed = plan.total_bytes()?;
        if workspace.len() < needed {
            return Err(Error::WorkspaceTooSmall { needed, found: workspace.len() });
        }
        let wd = cfg.backbone_widths.map(|v| v as usize);
        let d = wd[3];
        let dims = plan.dims;

        let mut arena = Arena::new(workspace);
        let x1_0 = arena.f32s(plan.x1[0])?;
        let x1_1 = arena.f32s(plan.x1[1])?;
        let x2_0 = arena.f32s(plan.x2[0])?;
        let x2_1 = arena.f32s(plan.x2[1])?;
        let feat0 = arena.f32s(plan.feat[0])?;
        let feat1 = arena.f32s(plan.feat[1])?;
        let coarse_list = arena.matches(plan.matches)?;
        let dequant = arena.f32s(plan.dequant)?;
        let scratch = arena.rest();

        // 1. Backbone: with exactly two tasks the two images run side by side, each on one task
        // (no synchronisation inside); otherwise one after the other, their rows split into tasks.
        let backbone_one = |k: usize, job: &mut ImageJob, scratch: &mut [u8], par: &dyn Parallel| {
            let mut a = Arena::new(scratch);
            let b = &plan.backbone;
            let image = a.f32s(b.image)?;
            let c3 = a.f32s(b.c3)?;
            let line = a.f32s(b.line)?;
            let stem = a.f32s(b.stem)?;
            let conv = a.f32s(b.conv)?;
            let dequant = a.f32s(b.dequant)?;
            let dk = dims.get(k).ok_or(internal("dims"))?;
            let im = job.image;
            for (y, row) in image.chunks_exact_mut(im.width).take(im.height).enumerate() {
                let src = im.pixels.get(y * im.stride..y * im.stride + im.width).ok_or(internal("image row"))?;
                for (d, &p) in row.iter_mut().zip(src) {
                    *d = p as f32 / 255.0;
                }
            }
            let (x1, x2, tokens) = (&mut *job.x1, &mut *job.x2, &mut *job.feat);
            let buffers = backbone::BackboneBuffers { image, stem, x1, x2, c3, line, conv, dequant, tokens };
            backbone::run(be, par, &self.file, cfg, dk, buffers)
        };
        let mut jobs = [
            ImageJob { image: img0, x1: &mut *x1_0, x2: &mut *x2_0, feat: &mut *feat0 },
            ImageJob { image: img1, x1: &mut *x1_1, x2: &mut *x2_1, feat: &mut *feat1 },
        ];
        let per_image = plan.side_by_side().then(|| plan.backbone_image_bytes()).transpose()?;
        both_images(par, per_image, &mut *scratch, &mut jobs, &backbone_one)?;
        inspector.phase_done(Phase::Backbone);

        // 2. Coarse transformer.
        let g0 = Grid { h: dims[0].hc, w: dims[0].wc };
        let g1 = Grid { h: dims[1].hc, w: dims[1].wc };
        {
            let mut a = Arena::new(&mut *scratch);
            let t = &plan.transformer;
            let mut s = transformer::Scratch {
                qa: a.f32s(t.qa)?,
                ka: a.f32s(t.ka)?,
                q: a.f32s(t.q)?,
                k: a.f32s(t.k)?,
                v: a.f32s(t.v)?,
                o: a.f32s(t.o)?,
                scores: a.f32s(t.scores)?,
                freqs: a.f32s(t.freqs)?,
                tiles: a.f32s(t.tiles)?,
                wpack: a.f32s(t.wpack)?,
            };
            transformer::run(be, par, &self.file, cfg, feat0, g0, feat1, g1, &mut s, &mut *dequant)?;
        }
        inspector.coarse_features(0, feat0, dims[0].l, d);
        inspector.coarse_features(1, feat1, dims[1].l, d);
        inspector.phase_done(Phase::Transformer);

        // 3. Patch head (q0, q1 stay at the start of the scratch through coarse matching).
        let mut a = Arena::new(&mut *scratch);
        let hs = &plan.head;
        let q0 = a.f32s(hs.q[0])?;
        let q1 = a.f32s(hs.q[1])?;
        let after_q = a.rest();
        let head_w = match cfg.head {
            Some(hc) => {
                let hw = head::load(&mut Loader::new(&self.file, &mut *dequant), cfg, &hc)?;
                for (k, (feat, q)) in [(&*feat0, &mut *q0), (&*feat1, &mut *q1)].into_iter().enumerate() {
                    let mut b = Arena::new(&mut *after_q);
                    let s = HeadScratch {
                        transformed: b.f32s(hs.transformed)?,
                        conv: b.f32s(hs.conv)?,
                        tokens: b.f32s(hs.tokens)?,
                        conv_scratch: b.f32s(hs.conv_scratch)?,
                    };
                    let dk = dims.get(k).ok_or(internal("dims"))?;
                    head::embed(be, par, &hw, &hc, d, feat, dk.hc, dk.wc, s, q)?;
                    inspector.patch_embeddings(k, q, dk.l, hc.embed_dim as usize);
                }
                inspector.phase_done(Phase::Head);
                Some((hw, hc))
            }
            None => None,
        };

        // 4. Scale the tokens once (coarse matching and the FPN use the same F / sqrt(C)).
        let sqrt_c = libm::sqrt(d as f64) as f32;
        feat0.iter_mut().chain(feat1.iter_mut()).for_each(|v| *v /= sqrt_c);

        // 5. Coarse matching.
        let total = {
            let mut b = Arena::new(&mut *after_q);
            let c = &plan.coarse;
            let sc = coarse_matching::Scratch {
                tasks: b.f32s(c.tasks)?,
                pack: c.pack,
                rows: b.f32s(c.rows)?,
                row_ids: b.u32s(c.row_ids)?,
                cols: b.f32s(c.cols)?,
                groups: b.f32s(c.groups)?,
            };
            let q = head_w.map(|(hw, hc)| (&*q0, &*q1, hc.embed_dim as usize, hw.lambda * hw.lambda));
            let inputs = SimInputs {
                f0: feat0,
                f1: feat1,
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
            coarse_matching::find_matches(be, par, &inputs, &setup, sc, coarse_list, inspector)?
        };
        let coarse = coarse_list.get(..total).ok_or(internal("coarse list"))?;
        inspector.coarse_matches(coarse, dims[0].wc, dims[1].wc);
        inspector.phase_done(Phase::CoarseMatching);

        let written = total.min(out.len());
        let stats = MatchStats { total, written, grid0: (dims[0].hc, dims[0].wc), grid1: (dims[1].hc, dims[1].wc) };
        // (With the mutual pick, a call without room still refines every match to count them.)
        if written == 0 && (total == 0 || !cfg.fine_mutual_pick) {
            return Ok(stats);
        }

        // 6. Fine FPN (x2 and x1 are overwritten in place), the images side by side or one after
        // the other as the backbone.
        let int8 = crate::kernels::conv3x3_int8::supported(be);
        let fpn_w = fine_preprocess::load(&mut Loader::new(&self.file, &mut *dequant).int8_kernels(int8), cfg)?;
        let fpn_one = |k: usize, job: &mut ImageJob, scratch: &mut [u8], par: &dyn Parallel| {
            let mut a = Arena::new(scratch);
            let f = &plan.fpn;
            let s = FpnScratch {
                lateral: a.f32s(f.lateral)?,
                line_in: a.f32s(f.line_in)?,
                line_mid: a.f32s(f.line_mid)?,
                conv: a.f32s(f.conv)?,
                pack: a.f32s(f.pack)?,
                int8: a.f32s(f.int8)?,
            };
            let dk = dims.get(k).ok_or(internal("dims"))?;
            fine_preprocess::run(be, par, &fpn_w, cfg, dk, job.feat, job.x2, job.x1, s)
        };
        let mut jobs = [
            ImageJob { image: img0, x1: &mut *x1_0, x2: &mut *x2_0, feat: &mut *feat0 },
            ImageJob { image: img1, x1: &mut *x1_1, x2: &mut *x2_1, feat: &mut *feat1 },
        ];
        let per_image = plan.side_by_side().then(|| plan.fpn_image_bytes()).transpose()?;
        both_images(par, per_image, &mut *scratch, &mut jobs, &fpn_one)?;
        inspector.phase_done(Phase::FineFpn);

        // 7. Fine matching of the first `written` coarse matches, split into tasks (each match
        // is refined on its own, so the split changes no bit).
        let mut a = Arena::new(&mut *scratch);
        let fs = &plan.fine;
        let slots = a.f32s(fs.slot() * fs.tasks)?;
        let stage1 = a.u32s(fs.stage1)?.get_mut(..2 * written).ok_or(internal("stage-1 indices"))?;
        let inputs = FineInputs {
            half0: x1_0,
            half1: x1_1,
            dims0: dims[0],
            dims1: dims[1],
            c: wd[1],
            slice: cfg.regress_slice_dim as usize,
            temperature: cfg.regress_temperature,
            window: cfg.fine_window as usize,
            centred: cfg.fine_centred_window,
            mutual: cfg.fine_mutual_pick,
        };
        let out = out.get_mut(..written).ok_or(internal("match output"))?;
        let n = task_count(par, written).min(fs.tasks);
        run_chunks2(par, n, out, 1, stage1, 2, written, slots, fs.slot(), &|first, outs, st1, slot| {
            let (win0, rest) = slot.split_at_mut(fs.win0);
            let (win1, rest) = rest.split_at_mut(fs.win1);
            let (sim, stats) = rest.split_at_mut(fs.sim);
            let mut s = FineScratch { win0, win1, sim, stats };
            for ((o, st), m) in outs.iter_mut().zip(st1.chunks_exact_mut(2)).zip(coarse.iter().skip(first)) {
                match fine_matching::refine(be, &inputs, m, &mut s)? {
                    Some((r, s1)) => {
                        *o = r;
                        (st[0], st[1]) = (s1.l as u32, s1.q as u32);
                    }
                    None => st[0] = DROPPED,
                }
            }
            Ok(())
        })?;
        if !inputs.mutual {
            for (k, st) in stage1.chunks_exact(2).enumerate() {
                inspector.fine_stage1(k, st[0] as usize, st[1] as usize);
            }
            to_pixel_frame(out, cfg.output_offset());
            inspector.phase_done(Phase::FineMatching);
            return Ok(stats);
        }
        // The mutual pick drops some: the kept ones move up (in order), the freed slots take the
        // next coarse matches that pass, and `total` counts every match that passes, so that
        // `written = min(total, out.len())` still holds.
        let slot = slots.get_mut(..fs.slot()).ok_or(internal("fine slot"))?;
        let (win0, rest) = slot.split_at_mut(fs.win0);
        let (win1, rest) = rest.split_at_mut(fs.win1);
        let (sim, stats_buf) = rest.split_at_mut(fs.sim);
        let mut s = FineScratch { win0, win1, sim, stats: stats_buf };
        let mut found = 0;
        for (k, m) in coarse.iter().enumerate() {
            let kept = if k < written {
                let (Some(&l), Some(&q)) = (stage1.get(2 * k), stage1.get(2 * k + 1)) else {
                    return Err(internal("stage-1 indices"));
                };
                let r = *out.get(k).ok_or(internal("match output"))?;
                (l != DROPPED).then_some((r, l, q))
            } else {
                fine_matching::refine(be, &inputs, m, &mut s)?.map(|(r, s1)| (r, s1.l as u32, s1.q as u32))
            };
            let Some((r, l, q)) = kept else { continue };
            // `found <= k`: the slot written was already read.
            if let Some(o) = out.get_mut(found) {
                *o = r;
                stage1.get_mut(2 * found..2 * found + 2).ok_or(internal("stage-1 indices"))?.copy_from_slice(&[l, q]);
            }
            found += 1;
        }
        let written = found.min(written);
        for (k, st) in stage1.chunks_exact(2).take(written).enumerate() {
            inspector.fine_stage1(k, st[0] as usize, st[1] as usize);
        }
        to_pixel_frame(out.get_mut(..written).ok_or(internal("match output"))?, cfg.output_offset());
        inspector.phase_done(Phase::FineMatching);
        Ok(MatchStats { total: found, written, ..stats })
    }
}

/// Moves matches from the network's raw fine frame to pixel positions: `raw + offset`
/// ([`ModelConfig::output_offset`]). Kept out of the fine stage so that its parity with the
/// reference stays in the reference's frame.
fn to_pixel_frame(out: &mut [Match], offset: f32) {
    if offset == 0.0 {
        return;
    }
    for m in out {
        m.x0 += offset;
        m.y0 += offset;
        m.x1 += offset;
        m.y1 += offset;
    }
}
