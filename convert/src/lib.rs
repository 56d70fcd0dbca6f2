//! `matchgs-convert`: from upstream PyTorch checkpoints to `.mgw` weights files (std).
//!
//! * [`safetensors_import`]: a safetensors state dict (and its string metadata) as f32 tensors.
//! * [`eloftr`]: the EfficientLoFTR converter: architecture inference from tensor shapes, RepVGG
//!   and BatchNorm fusion exactly as upstream's `reparameter()`, the f16 / int8 storage policy.
//! * [`loftr`]: the LoFTR converter: shape inference, BatchNorm folding, the PE variant.
//! * [`quantize`]: the f16 and symmetric per-channel int8 quantizers the policy uses.
//! * [`random`]: seeded random checkpoints of any architecture, for tests and benchmarks.
//!
//! The container itself (reader, writer, config schema) is `matchgs-weights`.

pub mod eloftr;
pub mod loftr;
pub mod quantize;
pub mod random;
pub mod safetensors_import;

pub use eloftr::{
    convert_eloftr, fuse_repvgg_block, to_mgw, ConvertError, ConvertOptions, Converted, Form, TargetDtype, BN_EPS,
    INT8_MIN_FAN_IN,
};
pub use loftr::{convert_loftr, is_loftr, LoftrOptions};
