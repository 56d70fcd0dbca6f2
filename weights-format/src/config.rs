//! The typed model-config section: the architecture and matching parameters that the inference code
//! reads instead of hard-coding them.
//!
//! On disk the section is a list of 16-byte records `{key: u32, kind: u32, value: u64}` sorted by
//! strictly ascending key (see FORMAT.md). Keys with bit 31 set are *required-to-understand*: a
//! reader that meets one it does not know rejects the file. Keys without it are informational and
//! skipped when unknown.

use crate::error::Error;
pub use crate::loftr_config::{LoftrConfig, LoftrMatchType};

/// Most RepVGG stages a backbone may have (upstream: layer0..layer3).
pub const BACKBONE_STAGES: usize = 4;
/// Most coarse transformer layers a file may describe.
pub const MAX_COARSE_LAYERS: usize = 64;
/// Size of one config record in bytes.
pub const RECORD_LEN: usize = 16;

/// Value kinds of a config record.
pub(crate) const KIND_U32: u32 = 1;
pub(crate) const KIND_F32: u32 = 2;
pub(crate) const KIND_U64: u32 = 3;

const REQ: u32 = 0x8000_0000;

/// The config keys of format 1.0. The names are what `matchgs inspect` prints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Key {
    Arch = REQ | 0x01,
    BackboneBlocks0 = REQ | 0x10,
    BackboneBlocks1 = REQ | 0x11,
    BackboneBlocks2 = REQ | 0x12,
    BackboneBlocks3 = REQ | 0x13,
    BackboneWidth0 = REQ | 0x14,
    BackboneWidth1 = REQ | 0x15,
    BackboneWidth2 = REQ | 0x16,
    BackboneWidth3 = REQ | 0x17,
    DModel = REQ | 0x20,
    NHead = REQ | 0x21,
    LayerCount = REQ | 0x22,
    LayerKinds = REQ | 0x23,
    AggSize0 = REQ | 0x24,
    AggSize1 = REQ | 0x25,
    MlpHidden = REQ | 0x26,
    Rope = REQ | 0x27,
    Npe0 = REQ | 0x28,
    Npe1 = REQ | 0x29,
    Npe2 = REQ | 0x2a,
    Npe3 = REQ | 0x2b,
    FineWindow = REQ | 0x30,
    RegressSliceDim = REQ | 0x31,
    RegressTemperature = REQ | 0x32,
    FineCentredWindow = REQ | 0x33,
    FineMutualPick = REQ | 0x34,
    DsmaxTemperature = REQ | 0x40,
    Threshold = REQ | 0x41,
    BorderRm = REQ | 0x42,
    OptThreshold = 0x43,
    LoftrMatchType = REQ | 0x44,
    HeadPresent = REQ | 0x50,
    HeadTransformedDim = REQ | 0x51,
    HeadHiddenDim = REQ | 0x52,
    HeadEmbedDim = REQ | 0x53,
    HeadD2 = 0x54,
    LoftrPeTempBugFix = REQ | 0x70,
    LoftrFineNHead = REQ | 0x71,
    LoftrFineLayerCount = REQ | 0x72,
    LoftrFineLayerKinds = REQ | 0x73,
    LoftrFineConcatCoarse = REQ | 0x74,
    OutputOffset = 0x60,
    ConvertAssumed = 0x61,
}

impl Key {
    /// Every key of this format version, in ascending key order.
    pub const ALL: [Key; 43] = [
        Key::OptThreshold,
        Key::HeadD2,
        Key::OutputOffset,
        Key::ConvertAssumed,
        Key::Arch,
        Key::BackboneBlocks0,
        Key::BackboneBlocks1,
        Key::BackboneBlocks2,
        Key::BackboneBlocks3,
        Key::BackboneWidth0,
        Key::BackboneWidth1,
        Key::BackboneWidth2,
        Key::BackboneWidth3,
        Key::DModel,
        Key::NHead,
        Key::LayerCount,
        Key::LayerKinds,
        Key::AggSize0,
        Key::AggSize1,
        Key::MlpHidden,
        Key::Rope,
        Key::Npe0,
        Key::Npe1,
        Key::Npe2,
        Key::Npe3,
        Key::FineWindow,
        Key::RegressSliceDim,
        Key::RegressTemperature,
        Key::FineCentredWindow,
        Key::FineMutualPick,
        Key::DsmaxTemperature,
        Key::Threshold,
        Key::BorderRm,
        Key::LoftrMatchType,
        Key::HeadPresent,
        Key::HeadTransformedDim,
        Key::HeadHiddenDim,
        Key::HeadEmbedDim,
        Key::LoftrPeTempBugFix,
        Key::LoftrFineNHead,
        Key::LoftrFineLayerCount,
        Key::LoftrFineLayerKinds,
        Key::LoftrFineConcatCoarse,
    ];

    pub fn from_u32(raw: u32) -> Option<Key> {
        Key::ALL.iter().copied().find(|k| *k as u32 == raw)
    }

    pub fn name(self) -> &'static str {
        match self {
            Key::Arch => "arch",
            Key::BackboneBlocks0 => "backbone.blocks.0",
            Key::BackboneBlocks1 => "backbone.blocks.1",
            Key::BackboneBlocks2 => "backbone.blocks.2",
            Key::BackboneBlocks3 => "backbone.blocks.3",
            Key::BackboneWidth0 => "backbone.width.0",
            Key::BackboneWidth1 => "backbone.width.1",
            Key::BackboneWidth2 => "backbone.width.2",
            Key::BackboneWidth3 => "backbone.width.3",
            Key::DModel => "coarse.d_model",
            Key::NHead => "coarse.nhead",
            Key::LayerCount => "coarse.layer_count",
            Key::LayerKinds => "coarse.layer_kinds",
            Key::AggSize0 => "coarse.agg_size0",
            Key::AggSize1 => "coarse.agg_size1",
            Key::MlpHidden => "coarse.mlp_hidden",
            Key::Rope => "coarse.rope",
            Key::Npe0 => "coarse.npe.0",
            Key::Npe1 => "coarse.npe.1",
            Key::Npe2 => "coarse.npe.2",
            Key::Npe3 => "coarse.npe.3",
            Key::FineWindow => "fine.window",
            Key::RegressSliceDim => "fine.regress_slice_dim",
            Key::RegressTemperature => "fine.regress_temperature",
            Key::FineCentredWindow => "fine.centred_window",
            Key::FineMutualPick => "fine.mutual_pick",
            Key::DsmaxTemperature => "match.dsmax_temperature",
            Key::Threshold => "match.threshold",
            Key::BorderRm => "match.border_rm",
            Key::OptThreshold => "match.opt_threshold",
            Key::HeadPresent => "head.present",
            Key::HeadTransformedDim => "head.transformed_dim",
            Key::HeadHiddenDim => "head.hidden_dim",
            Key::HeadEmbedDim => "head.embed_dim",
            Key::HeadD2 => "head.d2",
            Key::OutputOffset => "output.offset",
            Key::ConvertAssumed => "convert.assumed",
            Key::LoftrMatchType => "loftr.match_type",
            Key::LoftrPeTempBugFix => "loftr.pe_temp_bug_fix",
            Key::LoftrFineNHead => "loftr.fine.nhead",
            Key::LoftrFineLayerCount => "loftr.fine.layer_count",
            Key::LoftrFineLayerKinds => "loftr.fine.layer_kinds",
            Key::LoftrFineConcatCoarse => "loftr.fine.concat_coarse",
        }
    }

    fn kind(self) -> u32 {
        match self {
            Key::LayerKinds | Key::ConvertAssumed | Key::LoftrFineLayerKinds => KIND_U64,
            Key::RegressTemperature
            | Key::DsmaxTemperature
            | Key::Threshold
            | Key::OptThreshold
            | Key::OutputOffset => KIND_F32,
            _ => KIND_U32,
        }
    }
}

/// Network families a file can describe.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arch {
    /// EfficientLoFTR (RepVGG backbone, aggregated-attention coarse transformer, two-stage fine).
    EfficientLoftr = 1,
    /// The original LoFTR (ResNet-FPN 8/2 backbone, additive sine position encoding, linear-
    /// attention coarse and fine transformers, one-stage expectation fine matching).
    Loftr = 2,
}

/// Kind of one coarse transformer layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayerKind {
    /// Each image attends to itself (RoPE applies here).
    SelfAttention,
    /// Image 0 attends to image 1, then image 1 to the *updated* image 0.
    CrossAttention,
}

/// The MatchGS patch-embedding head (docs/architecture.md §2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeadConfig {
    /// Channels of the transformed map F' (d2 + d3).
    pub transformed_dim: u32,
    /// Output channels of the head's 3x3 convolution.
    pub hidden_dim: u32,
    /// Dimension of the patch embedding q.
    pub embed_dim: u32,
    /// How many of the transformed channels are the "2D" part (informational; 0 when unknown).
    pub d2: u32,
}

/// Everything the inference path needs to know about a network besides its tensors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelConfig {
    pub arch: Arch,
    /// RepVGG blocks per stage (`backbone.layer0` .. `layer3`). Stage 0 has exactly one block.
    pub backbone_blocks: [u32; BACKBONE_STAGES],
    /// Output channels per stage. Stage 1 is the 1/2 map, stage 2 the 1/4 map, stage 3 the 1/8 map.
    pub backbone_widths: [u32; BACKBONE_STAGES],
    pub d_model: u32,
    pub nhead: u32,
    pub layer_count: u32,
    /// Bit i set means layer i is a cross layer.
    pub layer_kinds: u64,
    /// Query aggregation (depthwise conv kernel and stride).
    pub agg_size0: u32,
    /// Key/value aggregation (max-pool kernel and stride).
    pub agg_size1: u32,
    /// Hidden width of the transformer MLP (upstream: 2 * d_model).
    pub mlp_hidden: u32,
    pub rope: bool,
    /// RoPE rescaling `[train_h, train_w, test_h, test_w]`.
    pub npe: [u32; 4],
    /// Fine window side of image 0 (image 1 uses window + 2).
    pub fine_window: u32,
    /// Trailing fine channels used by the stage-2 regression.
    pub regress_slice_dim: u32,
    pub regress_temperature: f32,
    /// Stage-2 3x3 window centred on the stage-1 pixel (models trained by `python/matchgs_train`).
    /// `false` is upstream's window, which sits one pixel up-left of it (see `fine_matching`).
    /// Written only when true, so upstream files stay readable by readers that predate the key;
    /// it is required-to-understand because such a reader would refine wrongly.
    pub fine_centred_window: bool,
    /// Stage 1 keeps only a pixel pair that is a mutual nearest neighbour in the fine similarity,
    /// with its image-1 pixel off the window's ring (see `fine_matching`); models trained by
    /// `python/matchgs_train`. `false` is upstream's pick. Written only when true, like
    /// `fine_centred_window`.
    pub fine_mutual_pick: bool,
    pub dsmax_temperature: f32,
    /// Default threshold of the "full" mode (dual-softmax confidence).
    pub threshold: f32,
    /// Default threshold of the "opt" mode (raw logit).
    pub opt_threshold: f32,
    /// Border cells removed before mutual-nearest matching.
    pub border_rm: u32,
    pub head: Option<HeadConfig>,
    /// The model's output frame: what to add to the network's fine coordinates (both images, x
    /// and y) to get pixel positions in the OpenCV convention (pixel centres at integers). The
    /// fine-window arithmetic puts the raw outputs at "pixel index - 3.5"; models trained by
    /// upstream code are supervised in that frame as if it were the pixel frame (0), models
    /// trained here are supervised so that the raw output + 3.5 is the pixel (3.5). `None`: the
    /// file predates the key (treated as 0, see [`ModelConfig::output_offset`]).
    pub output_offset: Option<f32>,
    /// Which of [`ASSUMABLE`] the converter had to assume (bit i: `ASSUMABLE[i]`) because neither
    /// a flag nor the checkpoint's metadata gave it. Informational: `matchgs inspect` marks them.
    pub assumed: u64,
    /// The LoFTR-only settings (meaningful when `arch` is [`Arch::Loftr`]).
    pub loftr: LoftrConfig,
}

/// The config values that tensor shapes cannot show, which a converter may have to assume
/// (bit i of [`ModelConfig::assumed`] is entry i). The four `coarse.npe` entries count as one.
/// New entries go at the end (the bits of files already written keep their meaning); the last
/// four are LoFTR's.
pub const ASSUMABLE: [Key; 19] = [
    Key::NHead,
    Key::LayerKinds,
    Key::AggSize1,
    Key::Rope,
    Key::Npe0,
    Key::DsmaxTemperature,
    Key::RegressSliceDim,
    Key::RegressTemperature,
    Key::FineCentredWindow,
    Key::FineMutualPick,
    Key::Threshold,
    Key::OptThreshold,
    Key::BorderRm,
    Key::HeadD2,
    Key::OutputOffset,
    Key::FineWindow,
    Key::LoftrPeTempBugFix,
    Key::LoftrFineNHead,
    Key::LoftrFineLayerKinds,
];

impl ModelConfig {
    /// The released EfficientLoFTR architecture (`eloftr_outdoor.ckpt`) with its default thresholds.
    pub const fn released_eloftr() -> ModelConfig {
        ModelConfig {
            arch: Arch::EfficientLoftr,
            backbone_blocks: [1, 2, 4, 14],
            backbone_widths: [64, 64, 128, 256],
            d_model: 256,
            nhead: 8,
            layer_count: 8,
            layer_kinds: 0b1010_1010,
            agg_size0: 4,
            agg_size1: 4,
            mlp_hidden: 512,
            rope: true,
            npe: [832, 832, 832, 832],
            fine_window: 8,
            regress_slice_dim: 8,
            regress_temperature: 10.0,
            fine_centred_window: false,
            fine_mutual_pick: false,
            dsmax_temperature: 0.1,
            threshold: 0.2,
            opt_threshold: 25.0,
            border_rm: 2,
            head: None,
            output_offset: Some(0.0),
            assumed: 0,
            loftr: LoftrConfig::UPSTREAM,
        }
    }

    /// The released LoFTR architecture (`outdoor_ds.ckpt`, kornia `outdoor`): ResNet-FPN with
    /// `initial_dim` 128 and `block_dims` [128, 196, 256] (here `backbone.blocks` [1, 2, 2, 2]:
    /// the stem and two BasicBlocks per stage), d_model 256, 8 heads, self/cross x 4, fine width
    /// 128 with a self and a cross layer, window 5, upstream's thresholds. The keys LoFTR does not
    /// use (aggregation, RoPE, stage-2 regression) hold EfficientLoFTR's values and are not
    /// written.
    pub const fn released_loftr() -> ModelConfig {
        let e = ModelConfig::released_eloftr();
        ModelConfig {
            arch: Arch::Loftr,
            backbone_blocks: [1, 2, 2, 2],
            backbone_widths: [128, 128, 196, 256],
            rope: false,
            fine_window: 5,
            ..e
        }
    }

    /// Whether a key belongs to EfficientLoFTR only (absent from LoFTR files).
    fn eloftr_only(key: Key) -> bool {
        matches!(
            key,
            Key::AggSize0
                | Key::AggSize1
                | Key::Rope
                | Key::Npe0
                | Key::Npe1
                | Key::Npe2
                | Key::Npe3
                | Key::RegressSliceDim
                | Key::RegressTemperature
                | Key::FineCentredWindow
                | Key::FineMutualPick
                | Key::OptThreshold
        )
    }

    /// Whether a key belongs to LoFTR only (absent from EfficientLoFTR files).
    fn loftr_only(key: Key) -> bool {
        matches!(
            key,
            Key::LoftrMatchType
                | Key::LoftrPeTempBugFix
                | Key::LoftrFineNHead
                | Key::LoftrFineLayerCount
                | Key::LoftrFineLayerKinds
                | Key::LoftrFineConcatCoarse
        )
    }

    /// Whether the converter assumed `key` (see [`ModelConfig::assumed`]; `coarse.npe.1..3`
    /// follow `coarse.npe.0`).
    pub fn is_assumed(&self, key: Key) -> bool {
        let key = match key {
            Key::Npe1 | Key::Npe2 | Key::Npe3 => Key::Npe0,
            k => k,
        };
        ASSUMABLE.iter().position(|k| *k == key).is_some_and(|i| self.assumed >> i & 1 == 1)
    }

    /// The offset [`ModelConfig::output_offset`] records, or 0 (upstream's frame) for files that
    /// predate the key.
    pub fn output_offset(&self) -> f32 {
        self.output_offset.unwrap_or(0.0)
    }

    /// Kind of coarse layer `i` (layers past `layer_count` report self).
    pub fn layer_kind(&self, i: usize) -> LayerKind {
        if i < 64 && (self.layer_kinds >> i) & 1 == 1 {
            LayerKind::CrossAttention
        } else {
            LayerKind::SelfAttention
        }
    }

    /// Channels of the fine feature map (the 1/2-resolution backbone width).
    pub fn fine_dim(&self) -> u32 {
        self.backbone_widths[1]
    }

    /// Checks the relations the network relies on. Called by the reader; writers call it too.
    pub fn validate(&self) -> Result<(), Error> {
        match self.arch {
            Arch::EfficientLoftr => self.validate_eloftr(),
            Arch::Loftr => self.validate_loftr(),
        }
    }

    /// The relations of a LoFTR file (upstream `ResNetFPN_8_2`, `LocalFeatureTransformer`).
    fn validate_loftr(&self) -> Result<(), Error> {
        let bad = |reason: &'static str| Err(Error::InvalidConfig { reason });
        let l = &self.loftr;
        if self.backbone_blocks != [1, 2, 2, 2] {
            return bad("LoFTR: backbone.blocks must be [1, 2, 2, 2] (stem, two BasicBlocks per stage)");
        }
        if self.backbone_widths.iter().any(|&w| w == 0 || w > 8192) {
            return bad("backbone widths must be in 1..=8192");
        }
        if self.backbone_widths[0] != self.backbone_widths[1] {
            return bad("LoFTR: initial_dim (backbone.width.0) must equal block_dims[0] (backbone.width.1)");
        }
        if self.d_model != self.backbone_widths[3] {
            return bad("coarse.d_model must equal the 1/8 backbone width");
        }
        if !self.d_model.is_multiple_of(4) {
            return bad("LoFTR: the sine position encoding needs coarse.d_model divisible by 4");
        }
        if self.nhead == 0 || !self.d_model.is_multiple_of(self.nhead) {
            return bad("coarse.nhead must divide coarse.d_model");
        }
        if self.layer_count == 0 || self.layer_count as usize > MAX_COARSE_LAYERS {
            return bad("coarse.layer_count must be in 1..=64");
        }
        if self.layer_count < 64 && self.layer_kinds >> self.layer_count != 0 {
            return bad("coarse.layer_kinds has bits set beyond coarse.layer_count");
        }
        if self.mlp_hidden != 2 * self.d_model {
            return bad("LoFTR: coarse.mlp_hidden must be 2 * coarse.d_model");
        }
        if self.rope || self.head.is_some() {
            return bad("LoFTR: no RoPE and no patch head");
        }
        if self.fine_window.is_multiple_of(2) || self.fine_window > 15 {
            return bad("LoFTR: fine.window must be odd and at most 15");
        }
        let fd = self.backbone_widths[1];
        if l.fine_nhead == 0 || !fd.is_multiple_of(l.fine_nhead) {
            return bad("loftr.fine.nhead must divide the fine width (backbone.width.1)");
        }
        if l.fine_layer_count == 0 || l.fine_layer_count as usize > MAX_COARSE_LAYERS {
            return bad("loftr.fine.layer_count must be in 1..=64");
        }
        if l.fine_layer_count < 64 && l.fine_layer_kinds >> l.fine_layer_count != 0 {
            return bad("loftr.fine.layer_kinds has bits set beyond loftr.fine.layer_count");
        }
        if !(self.dsmax_temperature.is_finite() && self.dsmax_temperature > 0.0) {
            return bad("temperatures must be finite and positive");
        }
        if !self.threshold.is_finite() {
            return bad("thresholds must be finite");
        }
        if self.border_rm > 1024 {
            return bad("match.border_rm must be at most 1024");
        }
        self.validate_common()
    }

    /// The checks of the keys both architectures share the meaning of.
    fn validate_common(&self) -> Result<(), Error> {
        let bad = |reason: &'static str| Err(Error::InvalidConfig { reason });
        if self.assumed >> ASSUMABLE.len() != 0 {
            return bad("convert.assumed has bits set beyond the assumable keys");
        }
        if let Some(o) = self.output_offset {
            if !o.is_finite() || o.abs() > 64.0 {
                return bad("output.offset must be finite and at most 64 px in magnitude");
            }
        }
        Ok(())
    }

    /// The relations of an EfficientLoFTR file.
    fn validate_eloftr(&self) -> Result<(), Error> {
        let bad = |reason: &'static str| Err(Error::InvalidConfig { reason });
        if self.backbone_blocks[0] != 1 {
            return bad("backbone stage 0 must have exactly one block");
        }
        if self.backbone_blocks.iter().any(|&b| b == 0 || b > 256) {
            return bad("backbone stages need 1..=256 blocks");
        }
        if self.backbone_widths.iter().any(|&w| w == 0 || w > 8192) {
            return bad("backbone widths must be in 1..=8192");
        }
        if self.d_model != self.backbone_widths[3] {
            return bad("coarse.d_model must equal the 1/8 backbone width");
        }
        if self.nhead == 0 || !self.d_model.is_multiple_of(self.nhead) {
            return bad("coarse.nhead must divide coarse.d_model");
        }
        if self.layer_count == 0 || self.layer_count as usize > MAX_COARSE_LAYERS {
            return bad("coarse.layer_count must be in 1..=64");
        }
        if self.layer_count < 64 && self.layer_kinds >> self.layer_count != 0 {
            return bad("coarse.layer_kinds has bits set beyond coarse.layer_count");
        }
        if self.agg_size0 == 0 || self.agg_size1 == 0 || self.agg_size0 > 64 || self.agg_size1 > 64 {
            return bad("aggregation sizes must be in 1..=64");
        }
        if self.agg_size0 != self.agg_size1 {
            return bad("query and key aggregation sizes must be equal");
        }
        if self.mlp_hidden == 0 || self.mlp_hidden > 65536 {
            return bad("coarse.mlp_hidden must be in 1..=65536");
        }
        if self.rope && !(self.d_model / self.nhead).is_multiple_of(4) {
            return bad("RoPE needs a head dimension divisible by 4");
        }
        if self.rope && !self.d_model.is_multiple_of(4) {
            return bad("RoPE needs coarse.d_model divisible by 4");
        }
        if self.npe.contains(&0) {
            return bad("coarse.npe entries must be positive");
        }
        if self.fine_window != 8 {
            return bad("fine.window must be 8 (the 1/8 coarse grid at full resolution)");
        }
        if self.regress_slice_dim == 0 || self.regress_slice_dim >= self.fine_dim() {
            return bad("fine.regress_slice_dim must be in 1..fine channels");
        }
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !positive(self.regress_temperature) || !positive(self.dsmax_temperature) {
            return bad("temperatures must be finite and positive");
        }
        if !self.threshold.is_finite() || !self.opt_threshold.is_finite() {
            return bad("thresholds must be finite");
        }
        if self.border_rm > 1024 {
            return bad("match.border_rm must be at most 1024");
        }
        if let Some(h) = self.head {
            if h.transformed_dim == 0 || h.hidden_dim == 0 || h.embed_dim == 0 {
                return bad("head dimensions must be positive");
            }
            if h.transformed_dim > 65536 || h.hidden_dim > 65536 || h.embed_dim > 65536 {
                return bad("head dimensions must be at most 65536");
            }
            if h.d2 > h.transformed_dim {
                return bad("head.d2 must not exceed head.transformed_dim");
            }
        }
        self.validate_common()
    }

    /// The records of this config in on-disk order (ascending key). Returns how many were written.
    pub fn to_records(&self, out: &mut [(u32, u32, u64); Key::ALL.len()]) -> usize {
        let mut n = 0;
        for key in Key::ALL {
            let skip = match self.arch {
                Arch::EfficientLoftr => ModelConfig::loftr_only(key),
                Arch::Loftr => ModelConfig::eloftr_only(key),
            };
            if skip {
                continue;
            }
            let value = match self.value(key) {
                Some(v) => v,
                None => continue,
            };
            out[n] = (key as u32, key.kind(), value);
            n += 1;
        }
        n
    }

    fn value(&self, key: Key) -> Option<u64> {
        let u = |v: u32| Some(v as u64);
        let f = |v: f32| Some(v.to_bits() as u64);
        match key {
            Key::Arch => u(self.arch as u32),
            Key::BackboneBlocks0 => u(self.backbone_blocks[0]),
            Key::BackboneBlocks1 => u(self.backbone_blocks[1]),
            Key::BackboneBlocks2 => u(self.backbone_blocks[2]),
            Key::BackboneBlocks3 => u(self.backbone_blocks[3]),
            Key::BackboneWidth0 => u(self.backbone_widths[0]),
            Key::BackboneWidth1 => u(self.backbone_widths[1]),
            Key::BackboneWidth2 => u(self.backbone_widths[2]),
            Key::BackboneWidth3 => u(self.backbone_widths[3]),
            Key::DModel => u(self.d_model),
            Key::NHead => u(self.nhead),
            Key::LayerCount => u(self.layer_count),
            Key::LayerKinds => Some(self.layer_kinds),
            Key::AggSize0 => u(self.agg_size0),
            Key::AggSize1 => u(self.agg_size1),
            Key::MlpHidden => u(self.mlp_hidden),
            Key::Rope => u(self.rope as u32),
            Key::Npe0 => u(self.npe[0]),
            Key::Npe1 => u(self.npe[1]),
            Key::Npe2 => u(self.npe[2]),
            Key::Npe3 => u(self.npe[3]),
            Key::FineWindow => u(self.fine_window),
            Key::RegressSliceDim => u(self.regress_slice_dim),
            Key::RegressTemperature => f(self.regress_temperature),
            Key::FineCentredWindow => self.fine_centred_window.then_some(1),
            Key::FineMutualPick => self.fine_mutual_pick.then_some(1),
            Key::DsmaxTemperature => f(self.dsmax_temperature),
            Key::Threshold => f(self.threshold),
            Key::OptThreshold => f(self.opt_threshold),
            Key::BorderRm => u(self.border_rm),
            Key::HeadPresent => u(self.head.is_some() as u32),
            Key::HeadTransformedDim => self.head.map(|h| h.transformed_dim as u64),
            Key::HeadHiddenDim => self.head.map(|h| h.hidden_dim as u64),
            Key::HeadEmbedDim => self.head.map(|h| h.embed_dim as u64),
            Key::HeadD2 => self.head.map(|h| h.d2 as u64),
            Key::OutputOffset => self.output_offset.map(|o| o.to_bits() as u64),
            Key::ConvertAssumed => (self.assumed != 0).then_some(self.assumed),
            Key::LoftrMatchType => u(self.loftr.match_type as u32),
            Key::LoftrPeTempBugFix => u(self.loftr.pe_temp_bug_fix as u32),
            Key::LoftrFineNHead => u(self.loftr.fine_nhead),
            Key::LoftrFineLayerCount => u(self.loftr.fine_layer_count),
            Key::LoftrFineLayerKinds => Some(self.loftr.fine_layer_kinds),
            Key::LoftrFineConcatCoarse => u(self.loftr.concat_coarse as u32),
        }
    }

    /// Decodes the config section (`count` records). Never panics.
    pub(crate) fn parse(section: &[u8]) -> Result<ModelConfig, Error> {
        let mut values: [Option<u64>; Key::ALL.len()] = [None; Key::ALL.len()];
        let mut prev: Option<u32> = None;
        for (index, rec) in section.chunks_exact(RECORD_LEN).enumerate() {
            let index = index as u32;
            let key = le_u32(rec, 0);
            let kind = le_u32(rec, 4);
            let value = le_u64(rec, 8);
            if let Some(p) = prev {
                if key == p {
                    return Err(Error::ConfigDuplicateKey { key });
                }
                if key < p {
                    return Err(Error::ConfigUnsorted { index });
                }
            }
            prev = Some(key);
            let Some(k) = Key::from_u32(key) else {
                if key & REQ != 0 {
                    return Err(Error::ConfigUnknownRequiredKey { key });
                }
                continue;
            };
            if kind != k.kind() {
                return Err(Error::ConfigBadKind { key: k.name(), kind });
            }
            if kind != KIND_U64 && value >> 32 != 0 {
                return Err(Error::ConfigBadValue { key: k.name() });
            }
            if kind == KIND_F32 && !f32::from_bits(value as u32).is_finite() {
                return Err(Error::ConfigBadValue { key: k.name() });
            }
            if let Some(slot) = Key::ALL.iter().position(|x| *x == k).and_then(|i| values.get_mut(i)) {
                *slot = Some(value);
            }
        }
        let get = |k: Key| -> Result<u64, Error> {
            Key::ALL
                .iter()
                .position(|x| *x == k)
                .and_then(|i| values.get(i).copied().flatten())
                .ok_or(Error::ConfigMissingKey { key: k.name() })
        };
        let get_u32 = |k: Key| get(k).map(|v| v as u32);
        let get_f32 = |k: Key| get(k).map(|v| f32::from_bits(v as u32));
        let get_bool = |k: Key| match get(k)? {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(Error::ConfigBadValue { key: k.name() }),
        };
        let arch = match get_u32(Key::Arch)? {
            1 => Arch::EfficientLoftr,
            2 => Arch::Loftr,
            _ => return Err(Error::ConfigBadValue { key: Key::Arch.name() }),
        };
        // Keys of the other architecture are refused; the ones this architecture does not use
        // read as EfficientLoFTR's released values.
        let foreign = |k: &Key| match arch {
            Arch::EfficientLoftr => ModelConfig::loftr_only(*k),
            Arch::Loftr => ModelConfig::eloftr_only(*k),
        };
        if let Some(k) = Key::ALL.iter().zip(values.iter()).find(|(k, v)| v.is_some() && foreign(k)).map(|p| p.0) {
            return Err(Error::ConfigBadValue { key: k.name() });
        }
        let e = ModelConfig::released_eloftr();
        let unused_u32 = |k: Key, default: u32| if arch == Arch::Loftr { Ok(default) } else { get_u32(k) };
        let unused_f32 = |k: Key, default: f32| if arch == Arch::Loftr { Ok(default) } else { get_f32(k) };
        let unused_bool = |k: Key, default: bool| if arch == Arch::Loftr { Ok(default) } else { get_bool(k) };
        let loftr = if arch == Arch::Loftr {
            LoftrConfig {
                pe_temp_bug_fix: get_bool(Key::LoftrPeTempBugFix)?,
                fine_nhead: get_u32(Key::LoftrFineNHead)?,
                fine_layer_count: get_u32(Key::LoftrFineLayerCount)?,
                fine_layer_kinds: get(Key::LoftrFineLayerKinds)?,
                concat_coarse: get_bool(Key::LoftrFineConcatCoarse)?,
                match_type: match get_u32(Key::LoftrMatchType)? {
                    1 => LoftrMatchType::DualSoftmax,
                    _ => return Err(Error::ConfigBadValue { key: Key::LoftrMatchType.name() }),
                },
            }
        } else {
            LoftrConfig::UPSTREAM
        };
        let head = if get_bool(Key::HeadPresent)? {
            Some(HeadConfig {
                transformed_dim: get_u32(Key::HeadTransformedDim)?,
                hidden_dim: get_u32(Key::HeadHiddenDim)?,
                embed_dim: get_u32(Key::HeadEmbedDim)?,
                d2: get_u32(Key::HeadD2).unwrap_or(0),
            })
        } else {
            None
        };
        let config = ModelConfig {
            arch,
            backbone_blocks: [
                get_u32(Key::BackboneBlocks0)?,
                get_u32(Key::BackboneBlocks1)?,
                get_u32(Key::BackboneBlocks2)?,
                get_u32(Key::BackboneBlocks3)?,
            ],
            backbone_widths: [
                get_u32(Key::BackboneWidth0)?,
                get_u32(Key::BackboneWidth1)?,
                get_u32(Key::BackboneWidth2)?,
                get_u32(Key::BackboneWidth3)?,
            ],
            d_model: get_u32(Key::DModel)?,
            nhead: get_u32(Key::NHead)?,
            layer_count: get_u32(Key::LayerCount)?,
            layer_kinds: get(Key::LayerKinds)?,
            agg_size0: unused_u32(Key::AggSize0, e.agg_size0)?,
            agg_size1: unused_u32(Key::AggSize1, e.agg_size1)?,
            mlp_hidden: get_u32(Key::MlpHidden)?,
            rope: unused_bool(Key::Rope, false)?,
            npe: [
                unused_u32(Key::Npe0, e.npe[0])?,
                unused_u32(Key::Npe1, e.npe[1])?,
                unused_u32(Key::Npe2, e.npe[2])?,
                unused_u32(Key::Npe3, e.npe[3])?,
            ],
            fine_window: get_u32(Key::FineWindow)?,
            regress_slice_dim: unused_u32(Key::RegressSliceDim, e.regress_slice_dim)?,
            regress_temperature: unused_f32(Key::RegressTemperature, e.regress_temperature)?,
            fine_centred_window: get(Key::FineCentredWindow).is_ok() && get_bool(Key::FineCentredWindow)?,
            fine_mutual_pick: get(Key::FineMutualPick).is_ok() && get_bool(Key::FineMutualPick)?,
            dsmax_temperature: get_f32(Key::DsmaxTemperature)?,
            threshold: get_f32(Key::Threshold)?,
            opt_threshold: get_f32(Key::OptThreshold).unwrap_or(25.0),
            border_rm: get_u32(Key::BorderRm)?,
            head,
            output_offset: get_f32(Key::OutputOffset).ok(),
            assumed: get(Key::ConvertAssumed).unwrap_or(0),
            loftr,
        };
        config.validate()?;
        Ok(config)
    }
}

pub(crate) fn le_u32(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    if let Some(s) = b.get(at..at.saturating_add(4)) {
        a.copy_from_slice(s);
    }
    u32::from_le_bytes(a)
}

pub(crate) fn le_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    if let Some(s) = b.get(at..at.saturating_add(8)) {
        a.copy_from_slice(s);
    }
    u64::from_le_bytes(a)
}
