//! The LoFTR converter: shape inference, BatchNorm folding, refusals that name keys.

use matchgs_convert::random::{loftr_options_for, loftr_training_form};
use matchgs_convert::{convert_loftr, is_loftr, to_mgw, ConvertError, LoftrOptions, TargetDtype};
use matchgs_weights::{AlignedVec, Arch, ModelConfig, WeightsFile};

fn small() -> ModelConfig {
    let mut c = ModelConfig::released_loftr();
    c.backbone_widths = [16, 16, 24, 32];
    c.d_model = 32;
    c.mlp_hidden = 64;
    c.nhead = 4;
    c.layer_count = 2;
    c.layer_kinds = 0b10;
    c.loftr.fine_nhead = 2;
    c
}

#[test]
fn infers_the_architecture_and_folds_batchnorm() {
    let cfg = small();
    for prefix in ["", "matcher."] {
        let dict = loftr_training_form(&cfg, 3, prefix);
        assert!(is_loftr(&dict));
        let conv = convert_loftr(&dict, &loftr_options_for(&cfg)).unwrap();
        assert_eq!(conv.config, cfg);
        // Shapes alone: upstream's heads (8, 8) and orders.
        let up = convert_loftr(&dict, &LoftrOptions::default()).unwrap().config;
        assert_eq!((up.nhead, up.loftr.fine_nhead, up.layer_kinds, up.fine_window), (8, 8, 0b10, 5));
        // The stem: W' = W * gamma / sqrt(var + eps), b' = beta - mean * that.
        let p = |k: &str| &dict[&format!("{prefix}{k}")].values;
        let t = p("backbone.bn1.weight")[1] / (p("backbone.bn1.running_var")[1] + 1e-5).sqrt();
        assert_eq!(conv.tensors["backbone.conv1.weight"].values[49 + 3], p("backbone.conv1.weight")[49 + 3] * t);
        let b = p("backbone.bn1.bias")[1] - p("backbone.bn1.running_mean")[1] * t;
        assert_eq!(conv.tensors["backbone.conv1.bias"].values[1], b);
        assert!(!conv.tensors.keys().any(|k| k.contains("bn") || k.contains("downsample.1")));
        let bytes = to_mgw(&conv, TargetDtype::F32).unwrap();
        let buf = AlignedVec::from_bytes(&bytes);
        let f = WeightsFile::parse(&buf).unwrap();
        assert_eq!(f.config().arch, Arch::Loftr);
    }
}

#[test]
fn refuses_with_named_keys() {
    let cfg = small();
    let mut dict = loftr_training_form(&cfg, 3, "");
    dict.remove("backbone.layer2.0.downsample.0.weight");
    let mut t = dict["backbone.layer3_outconv.weight"].clone();
    t.shape = vec![32, 16, 1, 1];
    t.values.truncate(32 * 16);
    dict.insert("backbone.layer3_outconv.weight".into(), t);
    dict.insert("extra.weight".into(), dict["backbone.bn1.bias"].clone());
    let ConvertError::Keys { missing, unexpected, wrong_shape } =
        convert_loftr(&dict, &loftr_options_for(&cfg)).unwrap_err()
    else {
        panic!()
    };
    assert_eq!(missing, ["backbone.layer2.0.downsample.0.weight"]);
    assert_eq!(unexpected, ["extra.weight"]);
    assert_eq!(wrong_shape[0].0, "backbone.layer3_outconv.weight");
}

#[test]
fn reads_the_pe_variant_from_the_buffer() {
    let cfg = small();
    let (c, h, w) = (32usize, 4usize, 4usize);
    for fixed in [false, true] {
        let mut dict = loftr_training_form(&cfg, 3, "");
        let mut values = vec![0.0f32; c * h * w];
        let div = if fixed { (-2.0f64 * 1e4f64.ln() / (c / 2) as f64).exp() } else { (-2.0f64).exp() };
        values[4 * h * w] = div.sin() as f32;
        dict.insert(
            "pos_encoding.pe".into(),
            matchgs_convert::safetensors_import::ImportedTensor { shape: vec![1, c, h, w], values },
        );
        let mut o = loftr_options_for(&cfg);
        o.pe_temp_bug_fix = None;
        assert_eq!(convert_loftr(&dict, &o).unwrap().config.loftr.pe_temp_bug_fix, fixed);
        o.pe_temp_bug_fix = Some(!fixed);
        assert!(convert_loftr(&dict, &o).is_err());
    }
}
