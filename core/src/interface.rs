//! The matcher's vocabulary, shared by [`Model`](crate::Model) and its stages: options,
//! matches, statistics, phases and the [`Inspector`] hook.

use matchgs_weights::ModelConfig;

use crate::error::Error;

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

    /// Row `y` (`width` pixels), if the buffer holds it.
    pub fn row(&self, y: usize) -> Option<&'a [u8]> {
        let start = y.checked_mul(self.stride)?;
        self.pixels.get(start..start.checked_add(self.width)?)
    }

    /// Writes the network input, `pixel / 255` in f32, into the first `width * height` values
    /// of `plane` (row-major, tightly packed).
    pub(crate) fn write_plane(&self, plane: &mut [f32]) -> Result<(), crate::Error> {
        let n = self.width.checked_mul(self.height).ok_or(crate::Error::SizeOverflow)?;
        let plane = plane.get_mut(..n).ok_or(crate::error::internal("image plane"))?;
        for (y, row) in plane.chunks_exact_mut(self.width.max(1)).enumerate() {
            let src = self.row(y).ok_or(crate::error::internal("image row"))?;
            for (d, &p) in row.iter_mut().zip(src) {
                *d = p as f32 / 255.0;
            }
        }
        Ok(())
    }

    /// Checks that the buffer holds every row (image `image` of the pair, for the error).
    pub(crate) fn check_buffer(&self, image: u8) -> Result<(), crate::Error> {
        let needed = self
            .stride
            .checked_mul(self.height.saturating_sub(1))
            .and_then(|v| v.checked_add(self.width))
            .ok_or(crate::Error::SizeOverflow)?;
        if self.stride < self.width || self.pixels.len() < needed {
            return Err(crate::Error::BadImageBuffer { image, needed, found: self.pixels.len() });
        }
        Ok(())
    }
}

/// How coarse confidences are computed and thresholded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatchMode {
    /// Dual-softmax probability, `conf > threshold` (upstream "full" model, default 0.2).
    Full,
    /// Raw logit `S`, `S > threshold` (upstream "opt" model, default 25).
    Opt,
}

/// How the matches are refined after the network ([`crate::refine`] has the method).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Refinement {
    /// Patch radius `r` (the patch is `(2r + 1)^2` pixels), 1 ..= [`Refinement::MAX_RADIUS`].
    pub radius: u8,
    /// Gauss-Newton iterations at most.
    pub iterations: u8,
    /// Largest accepted move of the image-1 point, in pixels.
    pub max_shift: f32,
}

impl Refinement {
    /// The largest patch radius (a 17 x 17 patch: the refinement's stack arrays are sized for it).
    pub const MAX_RADIUS: u8 = 8;
    /// The default: a 15 x 15 patch, 8 iterations, moves under 2 px.
    pub const DEFAULT: Refinement = Refinement { radius: 7, iterations: 8, max_shift: 2.0 };

    /// Checks the settings: `radius` in 1 ..= [`Refinement::MAX_RADIUS`], `max_shift` positive and finite.
    pub fn check(&self) -> Result<(), Error> {
        if self.radius == 0 || self.radius > Self::MAX_RADIUS {
            return Err(Error::UnsupportedConfig { reason: "refinement radius must be 1 ..= 8" });
        }
        if !(self.max_shift.is_finite() && self.max_shift > 0.0) {
            return Err(Error::UnsupportedConfig { reason: "refinement max_shift must be a positive number" });
        }
        Ok(())
    }
}

impl Default for Refinement {
    fn default() -> Refinement {
        Refinement::DEFAULT
    }
}

/// Which pixels of the fine feature maps are computed ([`crate::fine_preprocess`]). LoFTR computes
/// its fine maps in the backbone, before the matches are known, so there both are dense.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum FineStage {
    /// Only the row bands that the fine windows of the matches read (and the bands they depend
    /// on); the matches are bit-identical to [`FineStage::Dense`].
    #[default]
    Sparse,
    /// Every row of both maps, as the reference computes them.
    Dense,
}

/// Matching settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchOptions {
    pub mode: MatchMode,
    /// Strict lower bound on the coarse confidence (`0` keeps every mutual nearest neighbour
    /// whose confidence is positive).
    pub threshold: f32,
    /// Coarse cells removed at each border of both images before mutual-nearest matching.
    pub border_rm: u32,
    /// The photometric sub-pixel refinement of the image-1 points after the network
    /// ([`crate::refine`]); `None` returns the network's own positions, as the PyTorch
    /// reference computes them.
    pub refine: Option<Refinement>,
    /// How much of the fine feature maps to compute; the matches do not depend on it.
    pub fine: FineStage,
}

impl MatchOptions {
    /// The defaults a weights file records for `mode`, with the default refinement
    /// ([`Refinement::DEFAULT`]).
    pub fn from_config(config: &ModelConfig, mode: MatchMode) -> MatchOptions {
        let threshold = match mode {
            MatchMode::Full => config.threshold,
            MatchMode::Opt => config.opt_threshold,
        };
        MatchOptions {
            mode,
            threshold,
            border_rm: config.border_rm,
            refine: Some(Refinement::DEFAULT),
            fine: FineStage::Sparse,
        }
    }

    /// The same options without the refinement: the network's output, for parity with the
    /// reference.
    pub fn unrefined(self) -> MatchOptions {
        MatchOptions { refine: None, ..self }
    }
}

/// One correspondence, as pixel positions of the two images given to the matcher, in the OpenCV
/// convention: `(x, y)` with x right and y down, the centre of pixel (row r, column c) at
/// `(c, r)`, so the top-left pixel covers `[-0.5, 0.5]^2`. This holds for every model: the core
/// adds the file's [`ModelConfig::output_offset`] to the network's raw fine frame (upstream's
/// "pixel index minus 3.5", which `--dump` and the parity fixtures keep). For an image resized from `W x H` to
/// `w x h` before matching, the original position is `(x + 0.5) * W / w - 0.5` (and likewise in
/// y): the inverse of a resize with half-pixel centres such as OpenCV's `INTER_LINEAR` and
/// `INTER_AREA` (`matchgs::image_io::to_original` does this).
/// `repr(C)`: the C ABI hands caller arrays of its identical `MatchgsMatch` to the core.
/// `Match::default()` is all zeros (to size output arrays).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
#[repr(C)]
pub struct Match {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
    /// Coarse confidence: the dual-softmax probability (full) or the logit (opt).
    pub confidence: f32,
    /// Coarse cell of image 0 (`y * w/8 + x`) and of image 1.
    pub i: u32,
    pub j: u32,
}

/// A coarse match before fine refinement. Its coarse points are `8 * (i % (w/8), i / (w/8))`.
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct CoarseMatch {
    pub i: u32,
    pub j: u32,
    pub conf: f32,
}

impl CoarseMatch {
    /// The coarse points `(x0, y0, x1, y1)` (`mkpts0_c`, `mkpts1_c` upstream) for coarse grid
    /// widths `w0c` and `w1c`: `8 * (i % w0c, i / w0c)` and `8 * (j % w1c, j / w1c)`.
    pub fn points(&self, w0c: usize, w1c: usize) -> [f32; 4] {
        let (w0, w1) = (w0c.max(1), w1c.max(1));
        let (i, j) = (self.i as usize, self.j as usize);
        [(i % w0) as f32 * 8.0, (i / w0) as f32 * 8.0, (j % w1) as f32 * 8.0, (j / w1) as f32 * 8.0]
    }
}

/// What a call found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MatchStats {
    /// Every match found (may exceed the output capacity); with `fine.mutual_pick`, those that
    /// pass its check (the matches past the capacity are then refined too, to count them).
    pub total: usize,
    /// Matches written (`min(total, out.len())`: the first ones in ascending `i`, refined).
    pub written: usize,
    /// Coarse grids `(rows, cols)` of both images.
    pub grid0: (usize, usize),
    pub grid1: (usize, usize),
}

/// Phases of one call, reported to [`Inspector::phase_done`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Backbone,
    Transformer,
    Head,
    CoarseMatching,
    FineFpn,
    FineMatching,
    /// The photometric refinement ([`MatchOptions::refine`]), when on.
    Refinement,
}

/// Observes intermediate results of [`Model::match_pair_inspect`](crate::Model::match_pair_inspect). Every method has a no-op
/// default; implement only what you need (debug dumps, timing, visualisation).
pub trait Inspector {
    /// Coarse transformer output of `image` (0 or 1), `[l, c]` row-major, before any scaling.
    fn coarse_features(&mut self, _image: usize, _feat: &[f32], _l: usize, _c: usize) {}
    /// Patch embeddings of `image`, `[l, dim]` (models with a head only).
    fn patch_embeddings(&mut self, _image: usize, _q: &[f32], _l: usize, _dim: usize) {}
    /// Return `true` to receive the confidence matrix through [`Inspector::conf_rows`]
    /// (the materialising debug path: the caller stores `L0 x L1` values).
    fn wants_conf_matrix(&self) -> bool {
        false
    }
    /// Rows `first_row ..` of the confidence matrix (`rows.len() / l1` rows of `l1` values), in
    /// order; in "opt" mode these are the logits.
    fn conf_rows(&mut self, _first_row: usize, _rows: &[f32], _l1: usize) {}
    /// All coarse matches (ascending `i`) before fine refinement, with both coarse grid widths.
    fn coarse_matches(&mut self, _matches: &[CoarseMatch], _w0c: usize, _w1c: usize) {}
    /// Stage-1 fine indices of match `k`: image-0 window pixel `l`, image-1 inner pixel `q`.
    fn fine_stage1(&mut self, _k: usize, _l: usize, _q: usize) {}
    /// LoFTR only: match `k`'s fine expectation `(ex, ey)` in the window's normalised [-1, 1]
    /// frame and its standard deviation (`sqrt(var_x) + sqrt(var_y)`, upstream's `expec_f`), a
    /// confidence of the sub-pixel offset (smaller is sharper).
    fn fine_expectation(&mut self, _k: usize, _coords: [f32; 2], _std: f32) {}
    /// The fine FPN of `image` computed `computed` of the `dense` multiply-adds a dense pass
    /// would ([`FineStage`]).
    fn fine_fpn_work(&mut self, _image: usize, _computed: u64, _dense: u64) {}
    /// A phase finished.
    fn phase_done(&mut self, _phase: Phase) {}
}

/// An inspector that observes nothing.
pub struct NoInspector;
impl Inspector for NoInspector {}
