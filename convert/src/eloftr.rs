//! Conversion of upstream EfficientLoFTR state dicts into `.mgw` files (std).
//!
//! Accepts the training form (RepVGG blocks with `rbr_dense`, `rbr_1x1`, `rbr_identity` branches
//! and their BatchNorms; the released checkpoint has 447 keys) or the deploy form (`rbr_reparam`),
//! with or without the Lightning `matcher.` prefix. Training-form blocks are fused exactly as
//! upstream `RepVGGBlock.get_equivalent_kernel_bias` does, in f32 and in the same operation order:
//!
//! ```text
//! std = sqrt(running_var + eps);  t = gamma / std
//! K_b' = K_b * t;                 b_b' = beta - (running_mean * gamma) / std
//! W = (K_3x3' + pad(K_1x1')) + K_id';   b = (b_3x3' + b_1x1') + b_id'
//! ```
//!
//! The architecture is inferred from the tensor shapes (blocks per stage and widths, d_model,
//! layer count, aggregation size, MLP width, head dimensions). Three things cannot be seen in
//! shapes and come from [`ConvertOptions`] with upstream defaults: the number of heads (default
//! `d_model / 32`, i.e. upstream's head dimension 32), the self/cross order (default alternating,
//! starting with self) and the max-pool size of key aggregation (default: the query aggregation
//! size).

use std::collections::{BTreeMap, BTreeSet};

use matchgs_weights::writer::{OwnedData, WriteError, Writer};
use matchgs_weights::{HeadConfig, LayerKind, ModelConfig};

use crate::quantize;
use crate::safetensors_import::{ImportedTensor, StateDict};

/// BatchNorm epsilon of every upstream BatchNorm.
pub const BN_EPS: f32 = 1e-5;

/// Precision of the written weight matrices (tensors of rank >= 2); vectors always stay f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TargetDtype {
    F32,
    F16,
    /// Symmetric per-output-channel int8 with f32 scales (full 8-bit range).
    Int8,
}

/// Settings that shapes cannot tell, and matching defaults to record in the config.
#[derive(Clone, Debug, PartialEq)]
pub struct ConvertOptions {
    pub nhead: Option<u32>,
    pub layer_kinds: Option<Vec<LayerKind>>,
    pub agg_size1: Option<u32>,
    pub rope: bool,
    pub npe: [u32; 4],
    pub threshold: f32,
    pub opt_threshold: f32,
    pub border_rm: u32,
    pub dsmax_temperature: f32,
    pub regress_temperature: f32,
    pub regress_slice_dim: u32,
    /// Stage-2 window centred on the stage-1 pixel (see `ModelConfig::fine_centred_window`).
    pub fine_centred_window: bool,
    /// Mutual-nearest-neighbour stage-1 pick (see `ModelConfig::fine_mutual_pick`).
    pub fine_mutual_pick: bool,
    /// Informational split of the head's transformed channels (docs/architecture.md §2; the default model uses 128).
    pub head_d2: Option<u32>,
    /// The model's output frame (see `ModelConfig::output_offset`): 0 for upstream-trained
    /// checkpoints, 3.5 for models trained by `python/matchgs_train`. Always recorded.
    pub output_offset: f32,
}

impl Default for ConvertOptions {
    fn default() -> Self {
        let r = ModelConfig::released_eloftr();
        ConvertOptions {
            nhead: None,
            layer_kinds: None,
            agg_size1: None,
            rope: r.rope,
            npe: r.npe,
            threshold: r.threshold,
            opt_threshold: r.opt_threshold,
            border_rm: r.border_rm,
            dsmax_temperature: r.dsmax_temperature,
            regress_temperature: r.regress_temperature,
            regress_slice_dim: r.regress_slice_dim,
            fine_centred_window: r.fine_centred_window,
            fine_mutual_pick: r.fine_mutual_pick,
            head_d2: None,
            output_offset: r.output_offset(),
        }
    }
}

/// Which form the backbone was given in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Form {
    Training,
    Deploy,
    /// Some blocks fused, some not (accepted; each block is handled on its own).
    Mixed,
}

/// A converted model: config plus deploy-form f32 tensors, in name order.
#[derive(Clone, Debug)]
pub struct Converted {
    pub config: ModelConfig,
    pub tensors: BTreeMap<String, ImportedTensor>,
    pub form: Form,
    /// Keys that were dropped on purpose (`num_batches_tracked`).
    pub dropped: Vec<String>,
}

/// Why a state dict was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum ConvertError {
    /// The key set does not describe an EfficientLoFTR model; every offending key is named.
    Keys {
        missing: Vec<String>,
        unexpected: Vec<String>,
        wrong_shape: Vec<(String, Vec<usize>, Vec<usize>)>,
    },
    /// The same key appears with and without the `matcher.` prefix.
    DuplicateAfterPrefix(String),
    /// Inferred or given settings are inconsistent.
    Invalid(String),
    /// A value is NaN or infinite.
    NonFinite(String),
    Write(WriteError),
}

impl std::fmt::Display for ConvertError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ConvertError::Keys { missing, unexpected, wrong_shape } => {
                write!(f, "not an EfficientLoFTR or LoFTR state dict of a consistent architecture:")?;
                let mut sep = " ";
                if !missing.is_empty() {
                    write!(f, "{sep}{} missing key(s): {}", missing.len(), missing.join(", "))?;
                    sep = "; ";
                }
                if !unexpected.is_empty() {
                    write!(f, "{sep}{} unexpected key(s): {}", unexpected.len(), unexpected.join(", "))?;
                    sep = "; ";
                }
                if !wrong_shape.is_empty() {
                    let list: Vec<String> =
                        wrong_shape.iter().map(|(k, want, got)| format!("{k} is {got:?}, expected {want:?}")).collect();
                    write!(f, "{sep}{} wrong shape(s): {}", list.len(), list.join(", "))?;
                }
                Ok(())
            }
            ConvertError::DuplicateAfterPrefix(k) => {
                write!(f, "key {k:?} appears both with and without the \"matcher.\" prefix")
            }
            ConvertError::Invalid(m) => write!(f, "{m}"),
            ConvertError::NonFinite(k) => write!(f, "tensor {k:?} contains NaN or infinite values"),
            ConvertError::Write(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ConvertError {}

const BN: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// Expected keys with shapes, built from an inferred architecture.
#[derive(Default)]
struct Expect(BTreeMap<String, Vec<usize>>);

impl Expect {
    fn add(&mut self, key: String, shape: &[usize]) {
        self.0.insert(key, shape.to_vec());
    }
    fn bn(&mut self, prefix: &str, c: usize) {
        for p in BN {
            self.add(format!("{prefix}.{p}"), &[c]);
        }
    }
}

/// The backbone block key prefix: stage 0 is a single block without an index.
pub(crate) fn block_prefix(stage: usize, block: usize) -> String {
    if stage == 0 {
        "backbone.layer0".to_string()
    } else {
        format!("backbone.layer{stage}.{block}")
    }
}

pub(crate) fn block_stride(stage: usize, block: usize) -> usize {
    if block == 0 && stage != 1 {
        2
    } else {
        1
    }
}

/// Largest `N + 1` such that `prefix{N}.` starts some key, or 0.
fn count_indexed(keys: &BTreeSet<String>, prefix: &str) -> usize {
    keys.iter()
        .filter_map(|k| k.strip_prefix(prefix))
        .filter_map(|rest| rest.split('.').next()?.parse::<usize>().ok())
        .map(|n| n + 1)
        .max()
        .unwrap_or(0)
}

fn shape_of<'a>(dict: &'a StateDict, key: &str) -> Option<&'a [usize]> {
    dict.get(key).map(|t| t.shape.as_slice())
}

/// Strips the optional `matcher.` prefix and drops `num_batches_tracked`.
fn normalise(dict: &StateDict) -> Result<(StateDict, Vec<String>), ConvertError> {
    let mut out = StateDict::new();
    let mut dropped = Vec::new();
    for (k, v) in dict {
        if k.ends_with("num_batches_tracked") {
            dropped.push(k.clone());
            continue;
        }
        let name = k.strip_prefix("matcher.").unwrap_or(k).to_string();
        if out.insert(name.clone(), v.clone()).is_some() {
            return Err(ConvertError::DuplicateAfterPrefix(name));
        }
    }
    Ok((out, dropped))
}

/// Infers the architecture and checks the key set; returns the config and per-block forms.
fn infer(dict: &StateDict, opts: &ConvertOptions) -> Result<(ModelConfig, Vec<Vec<bool>>), ConvertError> {
    let keys: BTreeSet<String> = dict.keys().cloned().collect();
    let released = ModelConfig::released_eloftr();
    let mut cfg = released;
    cfg.head = None;

    // Backbone: blocks per stage and widths.
    let mut deploy_blocks: Vec<Vec<bool>> = Vec::new();
    for stage in 0..4 {
        let n = if stage == 0 {
            1
        } else {
            match count_indexed(&keys, &format!("backbone.layer{stage}.")) {
                0 => released.backbone_blocks[stage] as usize,
                n => n,
            }
        };
        cfg.backbone_blocks[stage] = n as u32;
        let mut forms = Vec::with_capacity(n);
        for b in 0..n {
            let p = block_prefix(stage, b);
            let deploy = keys.contains(&format!("{p}.rbr_reparam.weight"));
            forms.push(deploy);
            let w = if deploy { format!("{p}.rbr_reparam.weight") } else { format!("{p}.rbr_dense.conv.weight") };
            if b == 0 {
                let out = match shape_of(dict, &w) {
                    Some(s) if s.len() == 4 => s[0],
                    _ => released.backbone_widths[stage] as usize,
                };
                cfg.backbone_widths[stage] = out as u32;
            }
        }
        deploy_blocks.push(forms);
    }
    let d = cfg.backbone_widths[3] as usize;
    cfg.d_model = d as u32;

    // Coarse transformer.
    let layers = match count_indexed(&keys, "loftr_coarse.layers.") {
        0 => released.layer_count as usize,
        n => n,
    };
    cfg.layer_count = layers as u32;
    let agg = match shape_of(dict, "loftr_coarse.layers.0.aggregate.weight") {
        Some(s) if s.len() == 4 => s[2],
        _ => released.agg_size0 as usize,
    };
    cfg.agg_size0 = agg as u32;
    cfg.agg_size1 = opts.agg_size1.unwrap_or(agg as u32);
    let hidden = match shape_of(dict, "loftr_coarse.layers.0.mlp.0.weight") {
        Some(s) if s.len() == 2 => s[0],
        _ => 2 * d,
    };
    cfg.mlp_hidden = hidden as u32;
    cfg.nhead = opts.nhead.unwrap_or(((d / 32).max(1)) as u32);
    cfg.layer_kinds = match &opts.layer_kinds {
        Some(kinds) => {
            if kinds.len() != layers {
                return Err(ConvertError::Invalid(format!(
                    "--layers names {} layers but the state dict has {layers}",
                    kinds.len()
                )));
            }
            kinds.iter().enumerate().fold(0u64, |m, (i, k)| m | ((*k == LayerKind::CrossAttention) as u64) << i)
        }
        None => (0..layers.min(64)).filter(|i| i % 2 == 1).fold(0u64, |m, i| m | 1 << i),
    };
    cfg.rope = opts.rope;
    cfg.npe = opts.npe;
    cfg.threshold = opts.threshold;
    cfg.opt_threshold = opts.opt_threshold;
    cfg.border_rm = opts.border_rm;
    cfg.dsmax_temperature = opts.dsmax_temperature;
    cfg.regress_temperature = opts.regress_temperature;
    cfg.regress_slice_dim = opts.regress_slice_dim;
    cfg.fine_centred_window = opts.fine_centred_window;
    cfg.fine_mutual_pick = opts.fine_mutual_pick;
    cfg.output_offset = Some(opts.output_offset);

    // Optional patch-embedding head.
    if keys.iter().any(|k| k.starts_with("patch_head.")) {
        let t = shape_of(dict, "patch_head.transform.weight").filter(|s| s.len() == 2).map(|s| s[0]).unwrap_or(192);
        let e = shape_of(dict, "patch_head.conv.weight").filter(|s| s.len() == 4).map(|s| s[0]).unwrap_or(128);
        let q = shape_of(dict, "patch_head.proj.weight").filter(|s| s.len() == 2).map(|s| s[0]).unwrap_or(128);
        cfg.head = Some(HeadConfig {
            transformed_dim: t as u32,
            hidden_dim: e as u32,
            embed_dim: q as u32,
            d2: opts.head_d2.unwrap_or(0).min(t as u32),
        });
    }

    // The full expected key set for this architecture.
    let mut exp = Expect::default();
    let mut cin = 1usize;
    for (stage, forms) in deploy_blocks.iter().enumerate() {
        let cout = cfg.backbone_widths[stage] as usize;
        for (b, &deploy) in forms.iter().enumerate() {
            let p = block_prefix(stage, b);
            let ci = if b == 0 { cin } else { cout };
            if deploy {
                exp.add(format!("{p}.rbr_reparam.weight"), &[cout, ci, 3, 3]);
                exp.add(format!("{p}.rbr_reparam.bias"), &[cout]);
            } else {
                exp.add(format!("{p}.rbr_dense.conv.weight"), &[cout, ci, 3, 3]);
                exp.bn(&format!("{p}.rbr_dense.bn"), cout);
                exp.add(format!("{p}.rbr_1x1.conv.weight"), &[cout, ci, 1, 1]);
                exp.bn(&format!("{p}.rbr_1x1.bn"), cout);
                if ci == cout && block_stride(stage, b) == 1 {
                    exp.bn(&format!("{p}.rbr_identity"), cout);
                }
            }
        }
        cin = cout;
    }
    for i in 0..layers {
        let p = format!("loftr_coarse.layers.{i}");
        exp.add(format!("{p}.aggregate.weight"), &[d, 1, agg, agg]);
        for m in ["q_proj", "k_proj", "v_proj", "merge"] {
            exp.add(format!("{p}.{m}.weight"), &[d, d]);
        }
        exp.add(format!("{p}.mlp.0.weight"), &[hidden, 2 * d]);
        exp.add(format!("{p}.mlp.2.weight"), &[d, hidden]);
        for n in ["norm1", "norm2"] {
            exp.add(format!("{p}.{n}.weight"), &[d]);
            exp.add(format!("{p}.{n}.bias"), &[d]);
        }
    }
    let (c1, c2) = (cfg.backbone_widths[1] as usize, cfg.backbone_widths[2] as usize);
    let fp = "fine_preprocess";
    exp.add(format!("{fp}.layer3_outconv.weight"), &[d, d, 1, 1]);
    exp.add(format!("{fp}.layer2_outconv.weight"), &[d, c2, 1, 1]);
    exp.add(format!("{fp}.layer2_outconv2.0.weight"), &[d, d, 3, 3]);
    exp.bn(&format!("{fp}.layer2_outconv2.1"), d);
    exp.add(format!("{fp}.layer2_outconv2.3.weight"), &[c2, d, 3, 3]);
    exp.add(format!("{fp}.layer1_outconv.weight"), &[c2, c1, 1, 1]);
    exp.add(format!("{fp}.layer1_outconv2.0.weight"), &[c2, c2, 3, 3]);
    exp.bn(&format!("{fp}.layer1_outconv2.1"), c2);
    exp.add(format!("{fp}.layer1_outconv2.3.weight"), &[c1, c2, 3, 3]);
    if let Some(h) = cfg.head {
        let (t, e, q) = (h.transformed_dim as usize, h.hidden_dim as usize, h.embed_dim as usize);
        exp.add("patch_head.transform.weight".into(), &[t, d]);
        exp.add("patch_head.transform.bias".into(), &[t]);
        exp.add("patch_head.conv.weight".into(), &[e, t, 3, 3]);
        exp.add("patch_head.conv.bias".into(), &[e]);
        exp.add("patch_head.proj.weight".into(), &[q, e]);
        exp.add("patch_head.proj.bias".into(), &[q]);
        exp.add("patch_head.lambda".into(), &[1]);
    }

    let missing: Vec<String> = exp.0.keys().filter(|k| !keys.contains(*k)).cloned().collect();
    let unexpected: Vec<String> = keys.iter().filter(|k| !exp.0.contains_key(*k)).cloned().collect();
    let wrong_shape: Vec<(String, Vec<usize>, Vec<usize>)> = exp
        .0
        .iter()
        .filter_map(|(k, want)| {
            let got = &dict.get(k)?.shape;
            (got != want).then(|| (k.clone(), want.clone(), got.clone()))
        })
        .collect();
    if !(missing.is_empty() && unexpected.is_empty() && wrong_shape.is_empty()) {
        return Err(ConvertError::Keys { missing, unexpected, wrong_shape });
    }
    cfg.validate().map_err(|e| ConvertError::Invalid(format!("inferred architecture is not usable: {e}")))?;
    Ok((cfg, deploy_blocks))
}

/// One BatchNorm's fusion factors as upstream `_fuse_bn_tensor` computes them: per channel
/// `t = gamma / sqrt(var + eps)` and bias `beta - (mean * gamma) / std`.
fn bn_fuse(dict: &StateDict, prefix: &str) -> (Vec<f32>, Vec<f32>) {
    let get = |p: &str| &dict[&format!("{prefix}.{p}")].values;
    let (gamma, beta, mean, var) = (get("weight"), get("bias"), get("running_mean"), get("running_var"));
    let mut t = Vec::with_capacity(gamma.len());
    let mut b = Vec::with_capacity(gamma.len());
    for c in 0..gamma.len() {
        let std = (var[c] + BN_EPS).sqrt();
        t.push(gamma[c] / std);
        b.push(beta[c] - mean[c] * gamma[c] / std);
    }
    (t, b)
}

/// Fuses one training-form RepVGG block into a 3x3 kernel `[cout, cin, 3, 3]` and bias `[cout]`.
pub fn fuse_repvgg_block(dict: &StateDict, prefix: &str) -> (Vec<f32>, Vec<f32>) {
    let k3 = &dict[&format!("{prefix}.rbr_dense.conv.weight")];
    let k1 = &dict[&format!("{prefix}.rbr_1x1.conv.weight")].values;
    let (cout, cin) = (k3.shape[0], k3.shape[1]);
    let (t3, b3) = bn_fuse(dict, &format!("{prefix}.rbr_dense.bn"));
    let (t1, b1) = bn_fuse(dict, &format!("{prefix}.rbr_1x1.bn"));
    let identity = dict.contains_key(&format!("{prefix}.rbr_identity.weight"));
    let (tid, bid) =
        if identity { bn_fuse(dict, &format!("{prefix}.rbr_identity")) } else { (vec![0.0; cout], vec![0.0; cout]) };
    let mut w = vec![0.0f32; cout * cin * 9];
    let mut bias = vec![0.0f32; cout];
    for o in 0..cout {
        for i in 0..cin {
            for k in 0..9 {
                let at = (o * cin + i) * 9 + k;
                let dense = k3.values[at] * t3[o];
                // pad(K1 * t1) is zero off-centre; the identity kernel is 1 at the centre of (o, o).
                let (one, id) = if k == 4 {
                    (k1[o * cin + i] * t1[o], if identity && i == o % cin { tid[o] } else { 0.0 })
                } else {
                    (0.0, 0.0)
                };
                w[at] = dense + one + id;
            }
        }
        bias[o] = b3[o] + b1[o] + if identity { bid[o] } else { 0.0 };
    }
    (w, bias)
}

/// Converts an imported state dict into deploy-form f32 tensors and a config.
pub fn convert_eloftr(dict: &StateDict, opts: &ConvertOptions) -> Result<Converted, ConvertError> {
    let (dict, dropped) = normalise(dict)?;
    let (config, deploy_blocks) = infer(&dict, opts)?;
    if let Some((k, _)) = dict.iter().find(|(_, t)| t.values.iter().any(|v| !v.is_finite())) {
        return Err(ConvertError::NonFinite(k.clone()));
    }
    let mut tensors = BTreeMap::new();
    for (stage, forms) in deploy_blocks.iter().enumerate() {
        for (b, &deploy) in forms.iter().enumerate() {
            let p = block_prefix(stage, b);
            let (w, bias) = if deploy {
                (
                    dict[&format!("{p}.rbr_reparam.weight")].values.clone(),
                    dict[&format!("{p}.rbr_reparam.bias")].values.clone(),
                )
            } else {
                fuse_repvgg_block(&dict, &p)
            };
            let shape = dict
                .get(&format!("{p}.rbr_reparam.weight"))
                .or_else(|| dict.get(&format!("{p}.rbr_dense.conv.weight")))
                .map(|t| t.shape.clone())
                .unwrap_or_default();
            tensors.insert(format!("{p}.rbr_reparam.weight"), ImportedTensor { shape, values: w });
            tensors.insert(format!("{p}.rbr_reparam.bias"), ImportedTensor { shape: vec![bias.len()], values: bias });
        }
    }
    for (k, v) in &dict {
        if !k.starts_with("backbone.") {
            tensors.insert(k.clone(), v.clone());
        }
    }
    let all_deploy = deploy_blocks.iter().flatten().all(|&d| d);
    let none_deploy = deploy_blocks.iter().flatten().all(|&d| !d);
    let form = match (all_deploy, none_deploy) {
        (true, _) => Form::Deploy,
        (_, true) => Form::Training,
        _ => Form::Mixed,
    };
    Ok(Converted { config, tensors, form, dropped })
}

/// Inputs per output below which an int8 conversion keeps a matrix in f32 (see [`to_mgw`]).
pub const INT8_MIN_FAN_IN: usize = 64;

/// Serialises a converted model; matrices (rank >= 2) are stored in `dtype`, vectors in f32.
///
/// int8: a square 3x3 convolution `X.weight` (`[c, c, 3, 3]`) is stored as its weights with the
/// diagonal centre taps `W[co][co][1][1]` set to 0, quantized, plus those taps in f32 as `X.diag`
/// (`[c]`); the matcher adds `diag[co] * x[co]` at the centre. A fused RepVGG block's identity
/// branch lives in those taps, ~15x larger than the others, and would otherwise set every
/// channel's scale and wipe out the small weights (5-7 % weight error instead of ~1 %).
///
/// int8 also keeps in f32 every matrix whose outputs sum fewer than [`INT8_MIN_FAN_IN`] inputs
/// (the first convolution, on the 1-channel image: 9): a short sum averages no rounding error
/// away. On the default model, quantizing that one convolution alone cost a third of the int8
/// file's coarse-match agreement with f32 (rocket pair: Jaccard 0.834 with it, 0.935 without),
/// for about 1 % of the FLOPs.
pub fn to_mgw(conv: &Converted, dtype: TargetDtype) -> Result<Vec<u8>, ConvertError> {
    let mut w = Writer::new(conv.config).map_err(ConvertError::Write)?;
    for (name, t) in &conv.tensors {
        let fan_in: usize = t.shape.iter().skip(1).product();
        if dtype == TargetDtype::Int8 && t.shape.len() >= 2 && fan_in < INT8_MIN_FAN_IN {
            w.add(name, &t.shape, OwnedData::F32(t.values.clone())).map_err(ConvertError::Write)?;
            continue;
        }
        let square3x3 = matches!(t.shape[..], [a, b, 3, 3] if a == b);
        if dtype == TargetDtype::Int8 && square3x3 && name.ends_with(".weight") {
            let c = t.shape[0];
            let mut values = t.values.clone();
            let mut diag = vec![0.0f32; c];
            for (co, d) in diag.iter_mut().enumerate() {
                let at = (co * c + co) * 9 + 4;
                *d = values[at];
                values[at] = 0.0;
            }
            let (q, scales) =
                quantize::to_i8_per_channel(&values, c, 127).ok_or_else(|| ConvertError::NonFinite(name.clone()))?;
            w.add(name, &t.shape, OwnedData::I8 { values: q, scales }).map_err(ConvertError::Write)?;
            let diag_name = format!("{}.diag", name.trim_end_matches(".weight"));
            w.add(&diag_name, &[c], OwnedData::F32(diag)).map_err(ConvertError::Write)?;
            continue;
        }
        let data = match dtype {
            _ if t.shape.len() < 2 => OwnedData::F32(t.values.clone()),
            TargetDtype::F32 => OwnedData::F32(t.values.clone()),
            TargetDtype::F16 => OwnedData::F16(quantize::to_f16(&t.values)),
            TargetDtype::Int8 => {
                let (values, scales) = quantize::to_i8_per_channel(&t.values, t.shape[0], 127)
                    .ok_or_else(|| ConvertError::NonFinite(name.clone()))?;
                OwnedData::I8 { values, scales }
            }
        };
        w.add(name, &t.shape, data).map_err(ConvertError::Write)?;
    }
    Ok(w.to_bytes())
}
