//! Seeded random EfficientLoFTR state dicts in upstream training form, for any architecture:
//! tests, benchmarks and examples need models of a given shape without PyTorch. BatchNorm
//! statistics are positive and near 1 so activations stay in range.

use matchgs_weights::ModelConfig;

use crate::eloftr::{block_prefix, block_stride, ConvertOptions};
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
