//! `matchgs-core`: EfficientLoFTR coarse-to-fine matching, with the optional MatchGS
//! patch-embedding head, in `no_std` Rust without heap.
//!
//! ```text
//! gray u8 images ─► backbone (RepVGG deploy convs) ─► 1/2, 1/4, 1/8 maps
//!   1/8 tokens of both images ─► coarse transformer ─► [patch head] ─► tiled coarse matching
//!   1/8 + 1/4 + 1/2 maps ─► fine FPN ─► windows at the matches ─► two-stage fine matching
//! ```
//!
//! Usage: parse a `.mgw` file with [`matchgs_weights::WeightsFile::parse`], build a [`Model`]
//! (every tensor is checked once), size a workspace with [`workspace_len`], then call
//! [`Model::match_pair`] for each pair of frames; to use several cores, give
//! [`Model::match_pair_with`] an executor ([`Parallel`]) and size the workspace with
//! [`workspace_len_tasks`]. f32, f16 and int8 weight files all run. The numerics follow the upstream PyTorch
//! reference (`efficientloftr-inference` 0.1.1, CPU fp32) operation by operation; see the module
//! docs for the exact formulas.
//!
//! Module map: [`tensor`] (map views), [`kernels`] (one module per kernel family, dispatched on a
//! [`Kernels`] token resolved once per model), the stages [`backbone`], [`transformer`] +
//! [`rope`], [`head`], [`coarse_matching`], [`fine_preprocess`], [`fine_matching`] (each plans and
//! declares its own scratch), [`refine`] (the photometric sub-pixel step after the network), [`model`] (the entry point, the phases in order), [`stream`] (frames stored once, pairs matched from their features), [`workspace`]
//! (the stages' plans composed with the persistent regions), [`parallel`] (the seam to the
//! caller's threads), [`interface`] and [`geometry`] (shared vocabulary), [`error`].
#![cfg_attr(not(feature = "std"), no_std)]
#![deny(unsafe_code)]

pub(crate) mod arena;
pub mod backbone;
pub mod coarse_matching;
pub mod error;
pub mod fine_matching;
pub mod fine_preprocess;
pub mod geometry;
pub mod head;
pub mod interface;
pub mod kernels;
pub mod loftr;
pub mod model;
pub mod parallel;
pub mod refine;
pub mod rope;
pub mod stream;
pub mod tensor;
pub mod transformer;
pub(crate) mod weights;
pub mod workspace;

pub use error::{Error, ShapeBuf};
pub use kernels::{Backend, Kernels};
pub use model::{
    CoarseMatch, FineStage, GrayImage, Inspector, Match, MatchMode, MatchOptions, MatchStats, Model, NoInspector,
    Phase, Refinement,
};
pub use parallel::{Parallel, Sequential};
pub use stream::{stream_workspace_len, Stream};
pub use workspace::{workspace_len, workspace_len_pair, workspace_len_tasks, Plan};
