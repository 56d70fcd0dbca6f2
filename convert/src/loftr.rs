//! Conversion of upstream LoFTR state dicts (zju3dv `src/loftr`, kornia `feature.loftr`: the same
//! keys, with or without the Lightning `matcher.` prefix) into `.mgw` tensors (std).
//!
//! Every BatchNorm is folded into the convolution before it, in f32:
//! `t = gamma / sqrt(running_var + 1e-5)`, `W' = W * t`, `b' = beta - running_mean * t`
//! (upstream evaluates the two in sequence; the folded form differs by rounding only).
//!
//! The architecture is inferred from tensor shapes: `initial_dim` and `block_dims` from the
//! backbone convolutions, d_model, the coarse and fine layer counts, and whether the fine windows
//! are concatenated with the coarse features (`fine_preprocess.down_proj` present). What shapes
//! cannot show comes from [`LoftrOptions`]: the head counts (upstream 8 and 8), the self/cross
//! orders (upstream alternating from self), the fine window (upstream 5) and the position
//! encoding variant, which the optional `pos_encoding.pe` buffer shows when the checkpoint has
//! it ([`pe_variant`]).

use std::collections::{BTreeMap, BTreeSet};

use matchgs_weights::{Arch, LayerKind, LoftrConfig, ModelConfig};

use crate::eloftr::{ConvertError, Converted, Form, BN_EPS};
use crate::safetensors_import::{ImportedTensor, StateDict};

/// Settings shapes cannot tell. `None`: upstream's value.
#[derive(Clone, Debug, PartialEq)]
pub struct LoftrOptions {
    pub nhead: Option<u32>,
    pub layer_kinds: Option<Vec<LayerKind>>,
    pub fine_nhead: Option<u32>,
    pub fine_layer_kinds: Option<Vec<LayerKind>>,
    pub fine_window: Option<u32>,
    /// `None`: read from `pos_encoding.pe` if present, else upstream's `false`.
    pub pe_temp_bug_fix: Option<bool>,
    pub threshold: f32,
    pub border_rm: u32,
    pub dsmax_temperature: f32,
    pub output_offset: f32,
}

impl Default for LoftrOptions {
    fn default() -> Self {
        let r = ModelConfig::released_loftr();
        LoftrOptions {
            nhead: None,
            layer_kinds: None,
            fine_nhead: None,
            fine_layer_kinds: None,
            fine_window: None,
            pe_temp_bug_fix: None,
            threshold: r.threshold,
            border_rm: r.border_rm,
            dsmax_temperature: r.dsmax_temperature,
            output_offset: 0.0,
        }
    }
}

/// Whether a state dict has LoFTR's keys (the ResNet stem `backbone.conv1` and a BasicBlock),
/// with or without the `matcher.` prefix.
pub fn is_loftr(dict: &StateDict) -> bool {
    let has = |k: &str| dict.contains_key(k) || dict.contains_key(&format!("matcher.{k}"));
    has("backbone.conv1.weight") && has("backbone.layer1.0.conv1.weight")
}

/// The position-encoding variant a `pos_encoding.pe` buffer (`[1, C, H, W]`) was made with:
/// `Some(true)` for `temp_bug_fix`, `Some(false)` for the original, `None` if it matches neither.
/// Channel 4 at grid (0, 0) is `sin(1 * div_2)`, `div_2` = `exp(-2)` (original) or
/// `exp(-2 ln(1e4) / (C/2))` (fixed).
pub fn pe_variant(pe: &ImportedTensor) -> Option<bool> {
    let [1, c, h, w] = pe.shape[..] else { return None };
    if c < 8 || h == 0 || w == 0 {
        return None;
    }
    let v = *pe.values.get(4 * h * w)?;
    let fixed = (-2.0f64 * (1e4f64).ln() / (c / 2) as f64).exp().sin() as f32;
    let buggy = (-2.0f64).exp().sin() as f32;
    let close = |a: f32| (v - a).abs() < 1e-4;
    match (close(fixed), close(buggy)) {
        (true, false) => Some(true),
        (false, true) => Some(false),
        _ => None,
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

fn kinds_mask(kinds: &Option<Vec<LayerKind>>, n: usize, what: &str) -> Result<u64, ConvertError> {
    match kinds {
        Some(k) if k.len() != n => {
            Err(ConvertError::Invalid(format!("{what} names {} layers but the state dict has {n}", k.len())))
        }
        Some(k) => Ok(k.iter().enumerate().fold(0u64, |m, (i, k)| m | ((*k == LayerKind::CrossAttention) as u64) << i)),
        None => Ok((0..n.min(64)).filter(|i| i % 2 == 1).fold(0u64, |m, i| m | 1 << i)),
    }
}

const BN: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// The BasicBlock prefixes and their (cin, cout, stride).
fn blocks(w: [usize; 4]) -> Vec<(String, usize, usize, usize)> {
    let mut v = Vec::new();
    for s in 1..4 {
        let stride = if s == 1 { 1 } else { 2 };
        v.push((format!("backbone.layer{s}.0"), w[s - 1], w[s], stride));
        v.push((format!("backbone.layer{s}.1"), w[s], w[s], 1));
    }
    v
}

/// The expected input keys and shapes of a LoFTR state dict of widths `w`.
fn expected(w: [usize; 4], coarse: usize, fine: usize, concat: bool) -> BTreeMap<String, Vec<usize>> {
    let mut e = BTreeMap::new();
    let mut add = |k: String, s: &[usize]| {
        e.insert(k, s.to_vec());
    };
    add("backbone.conv1.weight".into(), &[w[0], 1, 7, 7]);
    for p in BN {
        add(format!("backbone.bn1.{p}"), &[w[0]]);
    }
    for (pre, ci, co, stride) in blocks(w) {
        add(format!("{pre}.conv1.weight"), &[co, ci, 3, 3]);
        add(format!("{pre}.conv2.weight"), &[co, co, 3, 3]);
        for p in BN {
            add(format!("{pre}.bn1.{p}"), &[co]);
            add(format!("{pre}.bn2.{p}"), &[co]);
        }
        if stride != 1 {
            add(format!("{pre}.downsample.0.weight"), &[co, ci, 1, 1]);
            for p in BN {
                add(format!("{pre}.downsample.1.{p}"), &[co]);
            }
        }
    }
    let (c1, c2, c3) = (w[1], w[2], w[3]);
    add("backbone.layer3_outconv.weight".into(), &[c3, c3, 1, 1]);
    add("backbone.layer2_outconv.weight".into(), &[c3, c2, 1, 1]);
    add("backbone.layer2_outconv2.0.weight".into(), &[c3, c3, 3, 3]);
    add("backbone.layer2_outconv2.3.weight".into(), &[c2, c3, 3, 3]);
    add("backbone.layer1_outconv.weight".into(), &[c2, c1, 1, 1]);
    add("backbone.layer1_outconv2.0.weight".into(), &[c2, c2, 3, 3]);
    add("backbone.layer1_outconv2.3.weight".into(), &[c1, c2, 3, 3]);
    for p in BN {
        add(format!("backbone.layer2_outconv2.1.{p}"), &[c3]);
        add(format!("backbone.layer1_outconv2.1.{p}"), &[c2]);
    }
    for (name, n, d) in [("loftr_coarse", coarse, c3), ("loftr_fine", fine, c1)] {
        for i in 0..n {
            let p = format!("{name}.layers.{i}");
            for m in ["q_proj", "k_proj", "v_proj", "merge"] {
                add(format!("{p}.{m}.weight"), &[d, d]);
            }
            add(format!("{p}.mlp.0.weight"), &[2 * d, 2 * d]);
            add(format!("{p}.mlp.2.weight"), &[d, 2 * d]);
            for nm in ["norm1", "norm2"] {
                add(format!("{p}.{nm}.weight"), &[d]);
                add(format!("{p}.{nm}.bias"), &[d]);
            }
        }
    }
    if concat {
        add("fine_preprocess.down_proj.weight".into(), &[c1, c3]);
        add("fine_preprocess.down_proj.bias".into(), &[c1]);
        add("fine_preprocess.merge_feat.weight".into(), &[c1, 2 * c1]);
        add("fine_preprocess.merge_feat.bias".into(), &[c1]);
    }
    e
}

/// Folds BatchNorm `bn` into convolution weights `w` (`[cout, ...]`): returns (weights, bias).
fn fold(dict: &StateDict, w: &str, bn: &str) -> (ImportedTensor, ImportedTensor) {
    let conv = &dict[w];
    let get = |p: &str| &dict[&format!("{bn}.{p}")].values;
    let (gamma, beta, mean, var) = (get("weight"), get("bias"), get("running_mean"), get("running_var"));
    let cout = conv.shape[0];
    let per = conv.values.len() / cout.max(1);
    let mut values = conv.values.clone();
    let mut bias = vec![0.0f32; cout];
    for c in 0..cout {
        let t = gamma[c] / (var[c] + BN_EPS).sqrt();
        values[c * per..(c + 1) * per].iter_mut().for_each(|v| *v *= t);
        bias[c] = beta[c] - mean[c] * t;
    }
    (ImportedTensor { shape: conv.shape.clone(), values }, ImportedTensor { shape: vec![cout], values: bias })
}

/// Converts a LoFTR state dict into folded f32 tensors (named as `weights-format/FORMAT.md`
/// lists) and its config.
pub fn convert_loftr(dict: &StateDict, opts: &LoftrOptions) -> Result<Converted, ConvertError> {
    let mut d = StateDict::new();
    let mut dropped = Vec::new();
    for (k, v) in dict {
        if k.ends_with("num_batches_tracked") {
            dropped.push(k.clone());
            continue;
        }
        let name = k.strip_prefix("matcher.").unwrap_or(k).to_string();
        if d.insert(name.clone(), v.clone()).is_some() {
            return Err(ConvertError::DuplicateAfterPrefix(name));
        }
    }
    let pe = d.remove("pos_encoding.pe");
    let keys: BTreeSet<String> = d.keys().cloned().collect();
    let r = ModelConfig::released_loftr();
    let dim = |k: &str, axis: usize, default: u32| {
        d.get(k).and_then(|t| t.shape.get(axis).copied()).map_or(default as usize, |v| v)
    };
    let w = [
        dim("backbone.conv1.weight", 0, r.backbone_widths[0]),
        dim("backbone.layer1.0.conv1.weight", 0, r.backbone_widths[1]),
        dim("backbone.layer2.0.conv1.weight", 0, r.backbone_widths[2]),
        dim("backbone.layer3.0.conv1.weight", 0, r.backbone_widths[3]),
    ];
    let coarse = count_indexed(&keys, "loftr_coarse.layers.");
    let fine = count_indexed(&keys, "loftr_fine.layers.");
    let concat = keys.contains("fine_preprocess.down_proj.weight");
    let exp = expected(w, coarse, fine, concat);
    let missing: Vec<String> = exp.keys().filter(|k| !keys.contains(*k)).cloned().collect();
    let unexpected: Vec<String> = keys.iter().filter(|k| !exp.contains_key(*k)).cloned().collect();
    let wrong_shape: Vec<(String, Vec<usize>, Vec<usize>)> = exp
        .iter()
        .filter_map(|(k, want)| {
            let got = &d.get(k)?.shape;
            (got != want).then(|| (k.clone(), want.clone(), got.clone()))
        })
        .collect();
    if !(missing.is_empty() && unexpected.is_empty() && wrong_shape.is_empty()) || coarse == 0 || fine == 0 {
        return Err(ConvertError::Keys { missing, unexpected, wrong_shape });
    }
    if let Some((k, _)) = d.iter().find(|(_, t)| t.values.iter().any(|v| !v.is_finite())) {
        return Err(ConvertError::NonFinite(k.clone()));
    }
    let pe_flag = match (opts.pe_temp_bug_fix, pe.as_ref().map(pe_variant)) {
        (Some(given), Some(Some(seen))) if given != seen => {
            return Err(ConvertError::Invalid(format!(
                "pos_encoding.pe was made with temp_bug_fix = {seen}, but {given} was given"
            )))
        }
        (Some(given), _) => given,
        (None, Some(Some(seen))) => seen,
        (None, Some(None)) => {
            return Err(ConvertError::Invalid("pos_encoding.pe matches neither position-encoding variant".into()))
        }
        (None, None) => LoftrConfig::UPSTREAM.pe_temp_bug_fix,
    };
    let mut cfg = r;
    cfg.backbone_widths = w.map(|v| v as u32);
    cfg.d_model = w[3] as u32;
    cfg.mlp_hidden = 2 * w[3] as u32;
    cfg.nhead = opts.nhead.unwrap_or(r.nhead);
    cfg.layer_count = coarse as u32;
    cfg.layer_kinds = kinds_mask(&opts.layer_kinds, coarse, "--layers")?;
    cfg.fine_window = opts.fine_window.unwrap_or(r.fine_window);
    cfg.threshold = opts.threshold;
    cfg.border_rm = opts.border_rm;
    cfg.dsmax_temperature = opts.dsmax_temperature;
    cfg.output_offset = Some(opts.output_offset);
    cfg.loftr = LoftrConfig {
        pe_temp_bug_fix: pe_flag,
        fine_nhead: opts.fine_nhead.unwrap_or(LoftrConfig::UPSTREAM.fine_nhead),
        fine_layer_count: fine as u32,
        fine_layer_kinds: kinds_mask(&opts.fine_layer_kinds, fine, "--fine-layers")?,
        concat_coarse: concat,
        match_type: LoftrConfig::UPSTREAM.match_type,
    };
    debug_assert_eq!(cfg.arch, Arch::Loftr);
    cfg.validate().map_err(|e| ConvertError::Invalid(format!("inferred LoFTR architecture is not usable: {e}")))?;

    let mut tensors = BTreeMap::new();
    let put_folded = |t: &mut BTreeMap<String, ImportedTensor>, w: &str, bn: &str, out: &str| {
        let (wt, b) = fold(&d, w, bn);
        t.insert(format!("{out}.weight"), wt);
        t.insert(format!("{out}.bias"), b);
    };
    put_folded(&mut tensors, "backbone.conv1.weight", "backbone.bn1", "backbone.conv1");
    for (pre, _, _, stride) in blocks(w) {
        for (c, bn) in [("conv1", "bn1"), ("conv2", "bn2")] {
            put_folded(&mut tensors, &format!("{pre}.{c}.weight"), &format!("{pre}.{bn}"), &format!("{pre}.{c}"));
        }
        if stride != 1 {
            let p = format!("{pre}.downsample");
            put_folded(&mut tensors, &format!("{p}.0.weight"), &format!("{p}.1"), &format!("{p}.0"));
        }
    }
    for l in ["layer1", "layer2"] {
        let p = format!("backbone.{l}_outconv2");
        put_folded(&mut tensors, &format!("{p}.0.weight"), &format!("{p}.1"), &format!("{p}.0"));
    }
    for (k, v) in &d {
        let folded_elsewhere =
            k.starts_with("backbone.") && !(k.ends_with("_outconv.weight") || k.ends_with("_outconv2.3.weight"));
        if !folded_elsewhere {
            tensors.insert(k.clone(), v.clone());
        }
    }
    Ok(Converted { config: cfg, tensors, form: Form::Training, dropped })
}
