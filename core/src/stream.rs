//! Streaming: each frame's backbone runs once, and any two stored frames are matched from their
//! features (a robot matching every new frame against the previous one and a few keyframes).
//!
//! A [`Stream`] holds `slots` frames of one size in the caller's workspace
//! ([`stream_workspace_len`]). [`Stream::put`] runs a frame's backbone into a slot and keeps its
//! pixels (the refinement reads them); [`Stream::match_frames`] copies two slots' 1/2 and 1/4
//! maps and coarse tokens into the pair's regions (every later phase overwrites them in place)
//! and runs the phases after the backbone exactly as [`Model::match_pair_with`] does, so the
//! matches are bit-identical to the pairwise call on the same two images. Which slot holds the
//! previous frame and which the keyframes is the caller's choice. Which slots hold a frame is
//! kept in the workspace itself, so [`Stream::open`] takes a stream up again between calls (as
//! the C ABI does). EfficientLoFTR files only (LoFTR computes its fine maps inside the backbone
//! and overwrites nothing, but is not wired here).
//!
//! Visual odometry, each frame against the one before (two slots, used in turn):
//!
//! ```no_run
//! use matchgs_core::{stream_workspace_len, Error, GrayImage, Match, MatchMode, MatchOptions};
//! use matchgs_core::{Model, NoInspector, Parallel, Stream};
//!
//! fn track(model: &Model, frames: &[&[u8]], (w, h): (usize, usize), par: &dyn Parallel) -> Result<(), Error> {
//!     let opts = MatchOptions::from_config(model.config(), MatchMode::Full);
//!     let mut workspace = vec![0u8; stream_workspace_len(model.config(), (h, w), 2, par.tasks())?];
//!     let mut stream = Stream::new(model, (h, w), 2, par.tasks(), &mut workspace)?;
//!     let mut out = vec![Match::default(); (h / 8) * (w / 8)];
//!     for (k, pixels) in frames.iter().enumerate() {
//!         stream.put(k % 2, &GrayImage::new(pixels, w, h), par)?; // the frame's backbone, once
//!         if k > 0 {
//!             let st = stream.match_frames((k + 1) % 2, k % 2, &opts, &mut out, &mut NoInspector, par)?;
//!             let _matches = &out[..st.written]; // frame k - 1 (x0, y0) to frame k (x1, y1)
//!         }
//!     }
//!     Ok(())
//! }
//! ```

use matchgs_weights::{Arch, ModelConfig};

use crate::arena::{region_bytes, sum, Arena, ALIGN};
use crate::backbone;
use crate::error::{internal, Error};
use crate::geometry::check_size;
use crate::interface::{GrayImage, Inspector, Match, MatchOptions, MatchStats};
use crate::model::Model;
use crate::parallel::Parallel;
use crate::workspace::Plan;

/// Most slots of one stream.
pub const MAX_SLOTS: usize = 16;

/// Bytes of the header at the start of a stream's workspace: a magic, the stream's shape, the
/// workspace's alignment and which slots hold a frame, so that [`Stream::open`] can take up a
/// stream between calls (the C ABI does, on every call).
const HEADER: usize = 64;
const MAGIC: [u8; 4] = *b"MGS1";

/// The header of a stream of `size`, `slots`, `tasks` over a workspace whose store starts at
/// `align` modulo [`ALIGN`] (flags cleared).
fn header(size: (usize, usize), slots: usize, tasks: usize, align: usize) -> [u8; HEADER] {
    let mut h = [0u8; HEADER];
    let fields = [size.0, size.1, slots, tasks, align].map(|v| u32::try_from(v).unwrap_or(u32::MAX));
    h[..4].copy_from_slice(&MAGIC);
    for (k, v) in fields.iter().enumerate() {
        h[4 + 4 * k..8 + 4 * k].copy_from_slice(&v.to_le_bytes());
    }
    h
}

/// Where the slot flags start in the header.
const FLAGS: usize = 32;

/// One slot's regions: the backbone outputs of a frame and its pixels.
struct Slot<'a> {
    x1: &'a mut [f32],
    x2: &'a mut [f32],
    feat: &'a mut [f32],
    pixels: &'a mut [u8],
}

/// Bytes of one slot (with its own alignment slack, so slots can be cut at fixed offsets).
fn slot_bytes(plan: &Plan) -> Result<usize, Error> {
    let f = region_bytes::<f32>;
    let px = region_bytes::<u8>(plan.dims[0].h * plan.dims[0].w)?;
    sum(&[ALIGN, f(plan.x1[0])?, f(plan.x2[0])?, f(plan.feat[0])?, px])
}

fn carve_slot<'a>(plan: &Plan, bytes: &'a mut [u8]) -> Result<Slot<'a>, Error> {
    let mut a = Arena::new(bytes);
    let d = &plan.dims[0];
    Ok(Slot {
        x1: a.f32s(plan.x1[0])?,
        x2: a.f32s(plan.x2[0])?,
        feat: a.f32s(plan.feat[0])?,
        pixels: a.take(d.h * d.w)?,
    })
}

/// Bytes of the pair part for executors of 1 ..= `tasks` tasks: the largest of a pairwise call's
/// workspace and one frame's backbone (not monotone in the task count: two tasks run the images
/// side by side, each with one task's scratch).
fn pair_bytes(config: &ModelConfig, size: (usize, usize), tasks: usize) -> Result<usize, Error> {
    let mut most = 0;
    for t in 1..=tasks.clamp(1, crate::parallel::MAX_TASKS) {
        let plan = stream_plan(config, size, t)?;
        let frame = backbone::plan(config, &plan.dims, t)?.bytes()?;
        most = most.max(plan.total_bytes()?).max(sum(&[ALIGN, frame])?);
    }
    Ok(most)
}

fn stream_plan(config: &ModelConfig, size: (usize, usize), tasks: usize) -> Result<Plan, Error> {
    if config.arch == Arch::Loftr {
        return Err(Error::UnsupportedConfig { reason: "streaming runs EfficientLoFTR files only" });
    }
    check_size(config, 0, size.1, size.0)?;
    Plan::new(config, [size, size], tasks)
}

/// Exact workspace bytes of a [`Stream`] of `slots` frames of `size = (h, w)` for executors of up
/// to `tasks` tasks: a header, the largest pairwise workspace (or one frame's backbone) of those
/// task counts, and the slots.
pub fn stream_workspace_len(
    config: &ModelConfig,
    size: (usize, usize),
    slots: usize,
    tasks: usize,
) -> Result<usize, Error> {
    if slots == 0 || slots > MAX_SLOTS {
        return Err(Error::Stream { reason: "a stream holds 1 ..= 16 frames" });
    }
    let plan = stream_plan(config, size, tasks)?;
    let slots_bytes = slot_bytes(&plan)?.checked_mul(slots).ok_or(Error::SizeOverflow)?;
    sum(&[HEADER, pair_bytes(config, size, tasks)?, slots_bytes])
}

/// A stream of frames of one size over the caller's workspace (module docs).
pub struct Stream<'m, 'w> {
    model: Model<'m>,
    size: (usize, usize),
    tasks: usize,
    slots: usize,
    header: &'w mut [u8],
    pair: &'w mut [u8],
    store: &'w mut [u8],
}

impl<'m, 'w> Stream<'m, 'w> {
    /// A stream of `slots` frames of `size = (h, w)` for executors of 1 ..= `tasks` tasks;
    /// `workspace` must have [`stream_workspace_len`] bytes (any alignment).
    pub fn new(
        model: &Model<'m>,
        size: (usize, usize),
        slots: usize,
        tasks: usize,
        workspace: &'w mut [u8],
    ) -> Result<Stream<'m, 'w>, Error> {
        let s = Self::cut(model, size, slots, tasks, workspace)?;
        let align = s.store.as_ptr() as usize % ALIGN;
        s.header.copy_from_slice(&header(size, slots, tasks, align));
        Ok(s)
    }

    /// Takes up the stream that [`Stream::new`] made in `workspace` with the same `size`,
    /// `slots` and `tasks`, its frames included. The workspace must not have moved (its slots'
    /// layout depends on its alignment); an error says what differs.
    pub fn open(
        model: &Model<'m>,
        size: (usize, usize),
        slots: usize,
        tasks: usize,
        workspace: &'w mut [u8],
    ) -> Result<Stream<'m, 'w>, Error> {
        let s = Self::cut(model, size, slots, tasks, workspace)?;
        let align = s.store.as_ptr() as usize % ALIGN;
        if s.header.get(..4) != Some(&MAGIC[..]) {
            return Err(Error::Stream { reason: "the workspace holds no stream (make one first)" });
        }
        if s.header.get(..FLAGS) != header(size, slots, tasks, align).get(..FLAGS) {
            return Err(Error::Stream {
                reason:
                    "the stream in the workspace has another size, slot count or task count, or the workspace moved",
            });
        }
        Ok(s)
    }

    fn cut(
        model: &Model<'m>,
        size: (usize, usize),
        slots: usize,
        tasks: usize,
        workspace: &'w mut [u8],
    ) -> Result<Stream<'m, 'w>, Error> {
        let needed = stream_workspace_len(model.config(), size, slots, tasks)?;
        if workspace.len() < needed {
            return Err(Error::WorkspaceTooSmall { needed, found: workspace.len() });
        }
        let (header, rest) = workspace.split_at_mut_checked(HEADER).ok_or(internal("stream header"))?;
        let (pair, store) = rest
            .split_at_mut_checked(pair_bytes(model.config(), size, tasks)?)
            .ok_or(internal("stream pair region"))?;
        Ok(Stream { model: *model, size, tasks, slots, header, pair, store })
    }

    /// Frames the stream holds at most.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Whether `slot` holds a frame.
    pub fn holds(&self, slot: usize) -> bool {
        slot < self.slots && self.header.get(FLAGS + slot).is_some_and(|&v| v == 1)
    }

    fn plan(&self, par: &dyn Parallel) -> Result<Plan, Error> {
        if par.tasks().clamp(1, crate::parallel::MAX_TASKS) > self.tasks.clamp(1, crate::parallel::MAX_TASKS) {
            return Err(Error::Stream { reason: "the executor has more tasks than the stream was sized for" });
        }
        stream_plan(self.model.config(), self.size, par.tasks())
    }

    fn slot_range(&self, plan: &Plan, slot: usize) -> Result<core::ops::Range<usize>, Error> {
        if slot >= self.slots {
            return Err(Error::Stream { reason: "slot index outside the stream" });
        }
        let n = slot_bytes(plan)?;
        Ok(slot * n..(slot + 1) * n)
    }

    /// Runs `image`'s backbone into `slot` (replacing what it held) and keeps its pixels.
    pub fn put(&mut self, slot: usize, image: &GrayImage, par: &dyn Parallel) -> Result<(), Error> {
        let plan = self.plan(par)?;
        check_size(self.model.config(), 0, image.width, image.height)?;
        if (image.height, image.width) != self.size {
            return Err(Error::Stream { reason: "every frame of a stream has the stream's size" });
        }
        image.check_buffer(0)?;
        let range = self.slot_range(&plan, slot)?;
        self.mark(slot, false);
        let s = carve_slot(&plan, self.store.get_mut(range).ok_or(internal("stream slot"))?)?;
        let w = image.width;
        for (y, dst) in s.pixels.chunks_exact_mut(w).enumerate() {
            dst.copy_from_slice(image.row(y).ok_or(internal("stream frame row"))?);
        }
        let sizes = backbone::plan(self.model.config(), &plan.dims, par.tasks())?;
        let out = backbone::Outputs { x1: s.x1, x2: s.x2, tokens: s.feat };
        self.model.frame_backbone(&plan.dims[0], image, out, &sizes, &mut *self.pair, par)?;
        self.mark(slot, true);
        Ok(())
    }

    /// Copies the frame in slot `from` into slot `to` (a frame kept as a keyframe without
    /// running its backbone again).
    pub fn copy_slot(&mut self, from: usize, to: usize, par: &dyn Parallel) -> Result<(), Error> {
        let plan = self.plan(par)?;
        if !self.holds(from) {
            return Err(Error::Stream { reason: "copying a slot that holds no frame" });
        }
        let (src, dst) = (self.slot_range(&plan, from)?, self.slot_range(&plan, to)?);
        if src.end > self.store.len() || dst.end > self.store.len() {
            return Err(internal("stream slot"));
        }
        self.store.copy_within(src, dst.start);
        self.mark(to, true);
        Ok(())
    }

    fn mark(&mut self, slot: usize, held: bool) {
        if let Some(h) = self.header.get_mut(FLAGS + slot).filter(|_| slot < MAX_SLOTS) {
            *h = u8::from(held);
        }
    }

    /// Matches the frames in slots `a` (image 0) and `b` (image 1), as
    /// [`Model::match_pair_with`] matches the two images (the same bits; no backbone phase is
    /// reported to `inspector`). The slots keep their frames.
    #[allow(clippy::too_many_arguments)]
    pub fn match_frames(
        &mut self,
        a: usize,
        b: usize,
        opts: &MatchOptions,
        out: &mut [Match],
        inspector: &mut dyn Inspector,
        par: &dyn Parallel,
    ) -> Result<MatchStats, Error> {
        let plan = self.plan(par)?;
        if !self.holds(a) || !self.holds(b) {
            return Err(Error::Stream { reason: "matching a slot that holds no frame" });
        }
        let (ra, rb) = (self.slot_range(&plan, a)?, self.slot_range(&plan, b)?);
        let (mut p, scratch) = plan.carve(&mut *self.pair)?;
        let store: &[u8] = self.store;
        let frames = [
            view_slot(&plan, store.get(ra).ok_or(internal("stream slot"))?)?,
            view_slot(&plan, store.get(rb).ok_or(internal("stream slot"))?)?,
        ];
        for (k, f) in frames.iter().enumerate() {
            p.x1[k].copy_from_slice(f.x1);
            p.x2[k].copy_from_slice(f.x2);
            p.feat[k].copy_from_slice(f.feat);
        }
        let (h, w) = self.size;
        let images = frames.map(|f| GrayImage::new(f.pixels, w, h));
        self.model.match_features(&plan, &mut p, scratch, [&images[0], &images[1]], opts, out, inspector, par)
    }
}

/// A slot read in place: the regions [`carve_slot`] cuts, at the same offsets.
struct SlotView<'a> {
    x1: &'a [f32],
    x2: &'a [f32],
    feat: &'a [f32],
    pixels: &'a [u8],
}

fn view_slot<'a>(plan: &Plan, bytes: &'a [u8]) -> Result<SlotView<'a>, Error> {
    let d = &plan.dims[0];
    let mut at = bytes.as_ptr().align_offset(ALIGN).min(bytes.len());
    let mut next = |len: usize, region: usize| -> Result<&'a [u8], Error> {
        let r = bytes.get(at..at + len).ok_or(internal("stream slot view"))?;
        at += region;
        Ok(r)
    };
    let f32s = |b: &'a [u8]| bytemuck::try_cast_slice::<u8, f32>(b).map_err(|_| internal("stream slot alignment"));
    let x1 = f32s(next(4 * plan.x1[0], region_bytes::<f32>(plan.x1[0])?)?)?;
    let x2 = f32s(next(4 * plan.x2[0], region_bytes::<f32>(plan.x2[0])?)?)?;
    let feat = f32s(next(4 * plan.feat[0], region_bytes::<f32>(plan.feat[0])?)?)?;
    let pixels = next(d.h * d.w, region_bytes::<u8>(d.h * d.w)?)?;
    Ok(SlotView { x1, x2, feat, pixels })
}
