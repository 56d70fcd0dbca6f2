//! The LoFTR-only part of the model config ([`Arch::Loftr`](crate::Arch::Loftr) files).

use crate::config::LayerKind;

/// How LoFTR's coarse confidence is computed (`match_coarse.match_type` upstream).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LoftrMatchType {
    /// `softmax(S, 0) * softmax(S, 1)` of `S = f0 . f1 / (C * temperature)`, the only one this
    /// format version defines (upstream's optimal-transport variant is not supported).
    DualSoftmax = 1,
}

/// What a LoFTR file ([`Arch::Loftr`](crate::Arch::Loftr)) adds to the shared keys. In an EfficientLoFTR file these
/// keys are absent and the struct holds [`LoftrConfig::UPSTREAM`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoftrConfig {
    /// Upstream's `coarse.temp_bug_fix`: `true` uses the intended frequencies
    /// `exp(-k ln(1e4) / (C/2))`, `false` the original (buggy) `exp(-k)` that the released
    /// `outdoor_ds`/`indoor_ds` checkpoints were trained with.
    pub pe_temp_bug_fix: bool,
    /// Heads of the fine transformer (its width is `backbone.width.1`).
    pub fine_nhead: u32,
    pub fine_layer_count: u32,
    /// Bit i set: fine layer i is a cross layer.
    pub fine_layer_kinds: u64,
    /// Upstream's `fine_concat_coarse_feat`: the fine windows are merged with the projected
    /// coarse feature of their cell (`down_proj`, `merge_feat`).
    pub concat_coarse: bool,
    pub match_type: LoftrMatchType,
}

impl LoftrConfig {
    /// Upstream's defaults (`outdoor_ds`): buggy PE, fine 8 heads, self + cross, concatenation.
    pub const UPSTREAM: LoftrConfig = LoftrConfig {
        pe_temp_bug_fix: false,
        fine_nhead: 8,
        fine_layer_count: 2,
        fine_layer_kinds: 0b10,
        concat_coarse: true,
        match_type: LoftrMatchType::DualSoftmax,
    };

    /// Kind of fine layer `i`.
    pub fn fine_layer_kind(&self, i: usize) -> LayerKind {
        if i < 64 && (self.fine_layer_kinds >> i) & 1 == 1 {
            LayerKind::CrossAttention
        } else {
            LayerKind::SelfAttention
        }
    }
}
