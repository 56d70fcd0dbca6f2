//! `matchgs-splat`, the splat data generator: trained 3D Gaussian Splatting scenes in, matcher
//! training data out (docs/architecture.md §8, paper §III-B).
//!
//! * [`ply`]: the INRIA PLY layout (reader, validated, never panics; writer).
//! * [`camera`]: pinhole cameras and the 3DGS `cameras.json` / COLMAP `cameras`+`images` readers.
//! * [`scene`]: a loaded scene prepared for rendering (activated opacity, covariance, plane normal).
//! * [`render`]: the tiled, multithreaded CPU renderer with INRIA forward semantics, plus
//!   [`render::reference`], the scalar per-pixel renderer kept as the test reference.
//! * [`views`]: novel-view sampling and the pre-rendering check.
//! * [`corr`]: ground-truth correspondences by back-projection, reprojection and depth check; the
//!   Table I metrics.
//! * [`features`]: the 59-d Gaussian feature export with multi-scale voxel indices.
//! * [`synth`]: procedural scenes on analytic surfaces with exact geometry.
//! * [`appearance`]: per-view lighting, shadows and camera response (`datagen run --appearance`).
//! * [`dataset`]: the dataset writer (resumable, atomic, shardable) and its reader for `eval`.
//! * [`npy`] and [`atomic_file`]: `.npy` arrays and atomic file writes (the `matchgs` CLI uses
//!   them too).
//!
//! ## Pixel convention (used everywhere in this module)
//!
//! Pixel `(row i, column j)` is evaluated at the *index* coordinate `(u, v) = (j, i)`, and a camera
//! point `X` projects to `u = fx·X/Z + cx`, `v = fy·Y/Z + cy` in the same index coordinates. This is
//! the INRIA rasterizer's convention (`ndc2Pix`: the image centre is at `cx = W/2 − 0.5`) and the one
//! LoFTR's `warp_kpts` assumes, so the `intrinsics.npy` written by [`dataset`] is directly usable.
//! The PGSR plane-depth ray uses the same `cx`, `cy` (PGSR itself is 0.5 px off here; we are not).

// Comparisons are written `!(x > 0.0)` on purpose throughout: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod appearance;
pub mod atomic_file;
pub mod camera;
pub mod compose;
pub mod corr;
pub mod dataset;
pub mod draw;
pub mod features;
pub mod image_io;
pub mod mesh;
pub mod npy;
pub mod ply;
pub mod render;
pub mod rng;
pub mod scene;
pub mod synth;
pub mod views;

pub use camera::Camera;
pub use ply::Gaussians;
pub use render::{DepthMode, Frame, RenderOptions, Renderer};
pub use scene::Scene;

/// A one-line error from the splat module: what was wrong and where.
#[derive(Debug, Clone, PartialEq)]
pub struct SplatError(pub String);

impl std::fmt::Display for SplatError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SplatError {}

/// Builds a [`SplatError`] from a format string.
macro_rules! serr {
    ($($t:tt)*) => { $crate::SplatError(format!($($t)*)) };
}
pub(crate) use serr;

pub type Result<T> = std::result::Result<T, SplatError>;

/// The number of worker threads to use when the caller says 0.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
