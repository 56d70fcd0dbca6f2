//! Seeded random EfficientLoFTR state dicts in upstream training form, for any architecture:
//! tests, benchmarks and examples need models of a given shape without PyTorch. BatchNorm
//! statistics are positive and near 1 so activations stay in range.

use matchgs_weights::{LayerKind, ModelConfig};

use crate::eloftr::{block_prefix, block_stride, ConvertOptions};
use crate::loftr::LoftrOptions;
use crate::safetensors_import::{ImportedTensor, StateDict};

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

struct Gen {
    rng: Lcg,
    dict: StateDict,
    prefix: String,
}

impl Gen {
    fn put(&mut self, key: &str, shape: &[usize], scale: f32, offset: f32) {
        let n = shape.iter().product();
        let values = (0..n).map(|_| offset + scale * self.rng.next()).collect();
        self.dict.insert(format!("{}{key}", self.prefix), ImportedTensor { shape: shape.to_vec(), values });
    }
    /// Kaiming-like scale for a fan-in.
    fn weight(&mut self, key: &str, shape: &[usize]) {
        let fan_in: usize = shape[1..].iter().product();
        self.put(key, shape, (3.0 / fan_in.max(1) as f32).sqrt(), 0.0);
    }
    fn bn(&mut self, prefix: &str, c: usize) {
        self.put(&format!("{prefix}.weight"), &[c], 0.2, 1.0);
        self.put(&format!("{prefix}.bias"), &[c], 0.1, 0.0);
        self.put(&format!("{prefix}.running_mean"), &[c], 0.1, 0.0);
        self.put(&format!("{prefix}.running_var"), &[c], 0.3, 1.0);
    }
}

/// A training-form state dict for `config` (keys optionally prefixed, e.g. `"matcher."`).
pub fn training_form(config: &ModelConfig, seed: u64, prefix: &str) -> StateDict {
    let mut g = Gen { rng: Lcg(seed ^ 0x9E37_79B9_7F4A_7C15), dict: StateDict::new(), prefix: prefix.into() };
    let w = config.backbone_widths.map(|v| v as usize);
    let mut cin = 1;
    for (stage, &width) in w.iter().enumerate() {
        for b in 0..config.backbone_blocks[stage] as usize {
            let p = block_prefix(stage, b);
            let ci = if b == 0 { cin } else { width };
            g.weight(&format!("{p}.rbr_dense.conv.weight"), &[width, ci, 3, 3]);
            g.bn(&format!("{p}.rbr_dense.bn"), width);
            g.weight(&format!("{p}.rbr_1x1.conv.weight"), &[width, ci, 1, 1]);
            g.bn(&format!("{p}.rbr_1x1.bn"), width);
            if ci == width && block_stride(stage, b) == 1 {
                g.bn(&format!("{p}.rbr_identity"), width);
            }
        }
        cin = width;
    }
    let (d, h, a) = (config.d_model as usize, config.mlp_hidden as usize, config.agg_size0 as usize);
    for i in 0..config.layer_count as usize {
        let p = format!("loftr_coarse.layers.{i}");
        g.weight(&format!("{p}.aggregate.weight"), &[d, 1, a, a]);
        for m in ["q_proj", "k_proj", "v_proj", "merge"] {
            g.weight(&format!("{p}.{m}.weight"), &[d, d]);
        }
        g.weight(&format!("{p}.mlp.0.weight"), &[h, 2 * d]);
        g.weight(&format!("{p}.mlp.2.weight"), &[d, h]);
        for n in ["norm1", "norm2"] {
            g.put(&format!("{p}.{n}.weight"), &[d], 0.1, 1.0);
            g.put(&format!("{p}.{n}.bias"), &[d], 0.1, 0.0);
        }
    }
    let (c1, c2) = (w[1], w[2]);
    let f = "fine_preprocess";
    g.weight(&format!("{f}.layer3_outconv.weight"), &[d, d, 1, 1]);
    g.weight(&format!("{f}.layer2_outconv.weight"), &[d, c2, 1, 1]);
    g.weight(&format!("{f}.layer2_outconv2.0.weight"), &[d, d, 3, 3]);
    g.bn(&format!("{f}.layer2_outconv2.1"), d);
    g.weight(&format!("{f}.layer2_outconv2.3.weight"), &[c2, d, 3, 3]);
    g.weight(&format!("{f}.layer1_outconv.weight"), &[c2, c1, 1, 1]);
    g.weight(&format!("{f}.layer1_outconv2.0.weight"), &[c2, c2, 3, 3]);
    g.bn(&format!("{f}.layer1_outconv2.1"), c2);
    g.weight(&format!("{f}.layer1_outconv2.3.weight"), &[c1, c2, 3, 3]);
    if let Some(hd) = config.head {
        let (t, e, q) = (hd.transformed_dim as usize, hd.hidden_dim as usize, hd.embed_dim as usize);
        g.weight("patch_head.transform.weight", &[t, d]);
        g.put("patch_head.transform.bias", &[t], 0.1, 0.0);
        g.weight("patch_head.conv.weight", &[e, t, 3, 3]);
        g.put("patch_head.conv.bias", &[e], 0.1, 0.0);
        g.weight("patch_head.proj.weight", &[q, e]);
        g.put("patch_head.proj.bias", &[q], 0.1, 0.0);
        g.put("patch_head.lambda", &[1], 0.0, 0.5);
    }
    g.dict
}

/// The options that make [`convert_eloftr`](crate::convert_eloftr) reproduce `config` from [`training_form`].
pub fn options_for(config: &ModelConfig) -> ConvertOptions {
    ConvertOptions {
        nhead: Some(config.nhead),
        layer_kinds: Some((0..config.layer_count as usize).map(|i| config.layer_kind(i)).collect()),
        agg_size1: Some(config.agg_size1),
        rope: config.rope,
        npe: config.npe,
        threshold: config.threshold,
        opt_threshold: config.opt_threshold,
        border_rm: config.border_rm,
        dsmax_temperature: config.dsmax_temperature,
        regress_temperature: config.regress_temperature,
        regress_slice_dim: config.regress_slice_dim,
        fine_centred_window: config.fine_centred_window,
        fine_mutual_pick: config.fine_mutual_pick,
        head_d2: config.head.map(|h| h.d2),
        output_offset: config.output_offset(),
    }
}

/// A seeded random LoFTR state dict in upstream's layout (BatchNorms unfolded) for a
/// [`Arch::Loftr`](matchgs_weights::Arch::Loftr) `config`, keys optionally prefixed.
pub fn loftr_training_form(config: &ModelConfig, seed: u64, prefix: &str) -> StateDict {
    let mut g = Gen { rng: Lcg(seed ^ 0x5EED_10F7_0000_0001), dict: StateDict::new(), prefix: prefix.into() };
    let w = config.backbone_widths.map(|v| v as usize);
    g.weight("backbone.conv1.weight", &[w[0], 1, 7, 7]);
    g.bn("backbone.bn1", w[0]);
    for s in 1..4 {
        for b in 0..2 {
            let p = format!("backbone.layer{s}.{b}");
            let ci = if b == 0 { w[s - 1] } else { w[s] };
            g.weight(&format!("{p}.conv1.weight"), &[w[s], ci, 3, 3]);
            g.bn(&format!("{p}.bn1"), w[s]);
            g.weight(&format!("{p}.conv2.weight"), &[w[s], w[s], 3, 3]);
            g.bn(&format!("{p}.bn2"), w[s]);
            if b == 0 && s > 1 {
                g.weight(&format!("{p}.downsample.0.weight"), &[w[s], ci, 1, 1]);
                g.bn(&format!("{p}.downsample.1"), w[s]);
            }
        }
    }
    let (c1, c2, c3) = (w[1], w[2], w[3]);
    g.weight("backbone.layer3_outconv.weight", &[c3, c3, 1, 1]);
    g.weight("backbone.layer2_outconv.weight", &[c3, c2, 1, 1]);
    g.weight("backbone.layer2_outconv2.0.weight", &[c3, c3, 3, 3]);
    g.bn("backbone.layer2_outconv2.1", c3);
    g.weight("backbone.layer2_outconv2.3.weight", &[c2, c3, 3, 3]);
    g.weight("backbone.layer1_outconv.weight", &[c2, c1, 1, 1]);
    g.weight("backbone.layer1_outconv2.0.weight", &[c2, c2, 3, 3]);
    g.bn("backbone.layer1_outconv2.1", c2);
    g.weight("backbone.layer1_outconv2.3.weight", &[c1, c2, 3, 3]);
    let l = &config.loftr;
    for (name, n, d) in [("loftr_coarse", config.layer_count, c3), ("loftr_fine", l.fine_layer_count, c1)] {
        for i in 0..n as usize {
            let p = format!("{name}.layers.{i}");
            for m in ["q_proj", "k_proj", "v_proj", "merge"] {
                g.weight(&format!("{p}.{m}.weight"), &[d, d]);
            }
            g.weight(&format!("{p}.mlp.0.weight"), &[2 * d, 2 * d]);
            g.weight(&format!("{p}.mlp.2.weight"), &[d, 2 * d]);
            for nm in ["norm1", "norm2"] {
                g.put(&format!("{p}.{nm}.weight"), &[d], 0.1, 1.0);
                g.put(&format!("{p}.{nm}.bias"), &[d], 0.1, 0.0);
            }
        }
    }
    if l.concat_coarse {
        g.weight("fine_preprocess.down_proj.weight", &[c1, c3]);
        g.put("fine_preprocess.down_proj.bias", &[c1], 0.1, 0.0);
        g.weight("fine_preprocess.merge_feat.weight", &[c1, 2 * c1]);
        g.put("fine_preprocess.merge_feat.bias", &[c1], 0.1, 0.0);
    }
    g.dict
}

/// The options that make [`convert_loftr`](crate::convert_loftr) reproduce `config` from
/// [`loftr_training_form`].
pub fn loftr_options_for(config: &ModelConfig) -> LoftrOptions {
    let kinds = |n: u32, kind: &dyn Fn(usize) -> LayerKind| Some((0..n as usize).map(kind).collect());
    LoftrOptions {
        nhead: Some(config.nhead),
        layer_kinds: kinds(config.layer_count, &|i| config.layer_kind(i)),
        fine_nhead: Some(config.loftr.fine_nhead),
        fine_layer_kinds: kinds(config.loftr.fine_layer_count, &|i| config.loftr.fine_layer_kind(i)),
        fine_window: Some(config.fine_window),
        pe_temp_bug_fix: Some(config.loftr.pe_temp_bug_fix),
        threshold: config.threshold,
        border_rm: config.border_rm,
        dsmax_temperature: config.dsmax_temperature,
        output_offset: config.output_offset(),
    }
}
