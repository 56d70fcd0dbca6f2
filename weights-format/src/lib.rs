//! `matchgs-weights`: the `.mgw` weights container of MatchGS.
//!
//! * `#![no_std]`, no `alloc` by default: [`WeightsFile::parse`] validates a `&[u8]` (flash, mmap,
//!   `include_bytes!` through [`include_weights!`]) and hands out `&[f32]`, `&[f16]`, or `&[i8]`
//!   with per-channel `&[f32]` scales, without copying. It never panics and never allocates.
//! * With `std`: the [`writer`] and [`AlignedVec`] (owned, 64-byte aligned file bytes).
//!
//! Converting upstream checkpoints into `.mgw` files is the `matchgs-convert` crate's job.
//!
//! The byte layout is specified in `FORMAT.md` next to this crate.
#![cfg_attr(not(feature = "std"), no_std)]
#![forbid(unsafe_op_in_unsafe_fn)]

mod aligned;
pub mod config;
pub mod crc32c;
pub mod error;
pub mod format;
pub mod loftr_config;
mod reader;

#[cfg(feature = "std")]
pub mod writer;

pub use aligned::AlignedBytes;
#[cfg(feature = "std")]
pub use aligned::AlignedVec;
pub use config::{Arch, HeadConfig, LayerKind, LoftrConfig, LoftrMatchType, ModelConfig};
pub use error::{Error, NameBuf, TensorFault};
pub use format::Dtype;
pub use half::f16;
pub use reader::{Header, Shape, Tensor, TensorData, WeightsFile};
