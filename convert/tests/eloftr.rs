//! EfficientLoFTR conversion: architecture inference, fusion semantics, key diagnostics.

use matchgs_convert::safetensors_import::{export, import, ImportedTensor, StateDict};
use matchgs_convert::{
    convert_eloftr, fuse_repvgg_block, to_mgw, ConvertError, ConvertOptions, Form, TargetDtype, INT8_MIN_FAN_IN,
};
use matchgs_weights::{AlignedVec, LayerKind, TensorData, WeightsFile};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize, scale: f32, offset: f32) -> Vec<f32> {
        (0..n).map(|_| offset + scale * self.next()).collect()
    }
}

fn put(d: &mut StateDict, k: &str, shape: &[usize], rng: &mut Rng, scale: f32, offset: f32) {
    let n = shape.iter().product();
    d.insert(k.to_string(), ImportedTensor { shape: shape.to_vec(), values: rng.vec(n, scale, offset) });
}

fn bn(d: &mut StateDict, p: &str, c: usize, rng: &mut Rng) {
    put(d, &format!("{p}.weight"), &[c], rng, 0.3, 1.0);
    put(d, &format!("{p}.bias"), &[c], rng, 0.2, 0.0);
    put(d, &format!("{p}.running_mean"), &[c], rng, 0.5, 0.0);
    put(d, &format!("{p}.running_var"), &[c], rng, 0.4, 0.6);
}

/// A training-form state dict of a small architecture: blocks [1, 1, 2, 2], widths [16, 16, 24, 32].
fn small_training_dict(prefix: &str) -> StateDict {
    let mut rng = Rng(42);
    let mut d = StateDict::new();
    let widths = [16usize, 16, 24, 32];
    let blocks = [1usize, 1, 2, 2];
    let mut cin = 1;
    for s in 0..4 {
        for b in 0..blocks[s] {
            let p = if s == 0 { format!("{prefix}backbone.layer0") } else { format!("{prefix}backbone.layer{s}.{b}") };
            let ci = if b == 0 { cin } else { widths[s] };
            let stride = if b == 0 && s != 1 { 2 } else { 1 };
            put(&mut d, &format!("{p}.rbr_dense.conv.weight"), &[widths[s], ci, 3, 3], &mut rng, 0.3, 0.0);
            bn(&mut d, &format!("{p}.rbr_dense.bn"), widths[s], &mut rng);
            put(&mut d, &format!("{p}.rbr_1x1.conv.weight"), &[widths[s], ci, 1, 1], &mut rng, 0.3, 0.0);
            bn(&mut d, &format!("{p}.rbr_1x1.bn"), widths[s], &mut rng);
            if ci == widths[s] && stride == 1 {
                bn(&mut d, &format!("{p}.rbr_identity"), widths[s], &mut rng);
            }
            d.insert(
                format!("{p}.rbr_dense.bn.num_batches_tracked"),
                ImportedTensor { shape: vec![], values: vec![3.0] },
            );
        }
        cin = widths[s];
    }
    let dm = 32;
    for i in 0..2 {
        let p = format!("{prefix}loftr_coarse.layers.{i}");
        put(&mut d, &format!("{p}.aggregate.weight"), &[dm, 1, 4, 4], &mut rng, 0.3, 0.0);
        for m in ["q_proj", "k_proj", "v_proj", "merge"] {
            put(&mut d, &format!("{p}.{m}.weight"), &[dm, dm], &mut rng, 0.2, 0.0);
        }
        put(&mut d, &format!("{p}.mlp.0.weight"), &[64, 64], &mut rng, 0.2, 0.0);
        put(&mut d, &format!("{p}.mlp.2.weight"), &[dm, 64], &mut rng, 0.2, 0.0);
        for n in ["norm1", "norm2"] {
            put(&mut d, &format!("{p}.{n}.weight"), &[dm], &mut rng, 0.1, 1.0);
            put(&mut d, &format!("{p}.{n}.bias"), &[dm], &mut rng, 0.1, 0.0);
        }
    }
    let f = format!("{prefix}fine_preprocess");
    put(&mut d, &format!("{f}.layer3_outconv.weight"), &[32, 32, 1, 1], &mut rng, 0.2, 0.0);
    put(&mut d, &format!("{f}.layer2_outconv.weight"), &[32, 24, 1, 1], &mut rng, 0.2, 0.0);
    put(&mut d, &format!("{f}.layer2_outconv2.0.weight"), &[32, 32, 3, 3], &mut rng, 0.2, 0.0);
    bn(&mut d, &format!("{f}.layer2_outconv2.1"), 32, &mut rng);
    put(&mut d, &format!("{f}.layer2_outconv2.3.weight"), &[24, 32, 3, 3], &mut rng, 0.2, 0.0);
    put(&mut d, &format!("{f}.layer1_outconv.weight"), &[24, 16, 1, 1], &mut rng, 0.2, 0.0);
    put(&mut d, &format!("{f}.layer1_outconv2.0.weight"), &[24, 24, 3, 3], &mut rng, 0.2, 0.0);
    bn(&mut d, &format!("{f}.layer1_outconv2.1"), 24, &mut rng);
    put(&mut d, &format!("{f}.layer1_outconv2.3.weight"), &[16, 24, 3, 3], &mut rng, 0.2, 0.0);
    d
}

fn opts() -> ConvertOptions {
    ConvertOptions { nhead: Some(4), ..ConvertOptions::default() }
}

#[test]
fn infers_the_architecture_from_shapes() {
    let conv = convert_eloftr(&small_training_dict("matcher."), &opts()).unwrap();
    let c = conv.config;
    assert_eq!(conv.form, Form::Training);
    assert_eq!(c.backbone_blocks, [1, 1, 2, 2]);
    assert_eq!(c.backbone_widths, [16, 16, 24, 32]);
    assert_eq!((c.d_model, c.nhead, c.layer_count, c.mlp_hidden, c.agg_size0, c.agg_size1), (32, 4, 2, 64, 4, 4));
    assert_eq!(c.layer_kind(0), LayerKind::SelfAttention);
    assert_eq!(c.layer_kind(1), LayerKind::CrossAttention);
    assert_eq!(conv.dropped.len(), 6);
    // Deploy form: 6 blocks x (weight, bias) + 2 layers x 11 + 15 fine tensors (2 unfused BNs).
    assert_eq!(conv.tensors.len(), 12 + 22 + 15);
    assert!(conv.tensors.keys().all(|k| !k.contains("rbr_dense") && !k.starts_with("matcher.")));
    // Default head count is d_model / 32.
    let conv = convert_eloftr(&small_training_dict(""), &ConvertOptions::default()).unwrap();
    assert_eq!(conv.config.nhead, 1);
}

/// Reference: the three training-form branches evaluated as convolutions with eval BatchNorm.
fn branch_sum(d: &StateDict, p: &str, x: &[f32], cin: usize, h: usize, w: usize) -> Vec<f32> {
    let k3 = &d[&format!("{p}.rbr_dense.conv.weight")];
    let cout = k3.shape[0];
    let bn = |name: &str, c: usize, v: f64| -> f64 {
        let g = |s: &str| d[&format!("{p}.{name}.{s}")].values[c] as f64;
        (v - g("running_mean")) / (g("running_var") + 1e-5).sqrt() * g("weight") + g("bias")
    };
    let k1 = &d[&format!("{p}.rbr_1x1.conv.weight")].values;
    let identity = d.contains_key(&format!("{p}.rbr_identity.weight"));
    let mut out = vec![0f32; cout * h * w];
    for o in 0..cout {
        for y in 0..h {
            for xx in 0..w {
                let (mut s3, mut s1) = (0f64, 0f64);
                for i in 0..cin {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (yy, xs) = (y as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                            if yy >= 0 && xs >= 0 && (yy as usize) < h && (xs as usize) < w {
                                let v = x[(i * h + yy as usize) * w + xs as usize] as f64;
                                s3 += v * k3.values[((o * cin + i) * 3 + ky) * 3 + kx] as f64;
                            }
                        }
                    }
                    s1 += x[(i * h + y) * w + xx] as f64 * k1[o * cin + i] as f64;
                }
                let mut v = bn("rbr_dense.bn", o, s3) + bn("rbr_1x1.bn", o, s1);
                if identity {
                    v += bn("rbr_identity", o, x[(o * h + y) * w + xx] as f64);
                }
                out[(o * h + y) * w + xx] = v as f32;
            }
        }
    }
    out
}

#[test]
fn fused_blocks_compute_the_same_function_as_their_branches() {
    let d = small_training_dict("");
    let (h, w) = (5usize, 6usize);
    let p = "backbone.layer3.1"; // 32 -> 32 with identity
    let (fw, fb) = fuse_repvgg_block(&d, p);
    let mut rng = Rng(3);
    for (p, cin) in [(p, 32usize), ("backbone.layer2.0", 16), ("backbone.layer2.1", 24)] {
        let cout = d[&format!("{p}.rbr_dense.conv.weight")].shape[0];
        let (fw2, fb2) = if p == "backbone.layer3.1" { (fw.clone(), fb.clone()) } else { fuse_repvgg_block(&d, p) };
        let x = rng.vec(cin * h * w, 1.0, 0.0);
        let want = branch_sum(&d, p, &x, cin, h, w);
        let mut worst = 0f32;
        for o in 0..cout {
            for y in 0..h {
                for xx in 0..w {
                    let mut s = fb2[o] as f64;
                    for i in 0..cin {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (yy, xs) = (y as isize + ky - 1, xx as isize + kx - 1);
                                if yy >= 0 && xs >= 0 && (yy as usize) < h && (xs as usize) < w {
                                    s += x[(i * h + yy as usize) * w + xs as usize] as f64
                                        * fw2[((o * cin + i) * 3 + ky as usize) * 3 + kx as usize] as f64;
                                }
                            }
                        }
                    }
                    worst = worst.max((s as f32 - want[(o * h + y) * w + xx]).abs());
                }
            }
        }
        assert!(worst < 1e-4, "{p}: fused differs from branches by {worst}");
    }
}

#[test]
fn deploy_form_passes_through_and_matches_the_fused_training_form() {
    let train = convert_eloftr(&small_training_dict(""), &opts()).unwrap();
    // Build a deploy-form dict from the converted tensors plus the unfused fine BNs.
    let deploy: StateDict = train.tensors.clone();
    let again = convert_eloftr(&deploy, &opts()).unwrap();
    assert_eq!(again.form, Form::Deploy);
    assert_eq!(again.config, train.config);
    assert_eq!(again.tensors, train.tensors);
}

#[test]
fn names_every_missing_unexpected_and_misshaped_key() {
    let mut d = small_training_dict("");
    d.remove("loftr_coarse.layers.1.merge.weight");
    d.remove("backbone.layer2.1.rbr_identity.running_var");
    d.insert("extra.thing".into(), ImportedTensor { shape: vec![1], values: vec![0.0] });
    d.get_mut("fine_preprocess.layer1_outconv.weight").unwrap().shape = vec![24, 16, 3, 1];
    let e = convert_eloftr(&d, &opts()).unwrap_err();
    let ConvertError::Keys { missing, unexpected, wrong_shape } = &e else { panic!("{e}") };
    assert_eq!(missing, &["backbone.layer2.1.rbr_identity.running_var", "loftr_coarse.layers.1.merge.weight"]);
    assert_eq!(unexpected, &["extra.thing"]);
    assert_eq!(wrong_shape.len(), 1);
    let msg = e.to_string();
    assert!(!msg.contains('\n'));
    for k in
        ["extra.thing", "loftr_coarse.layers.1.merge.weight", "fine_preprocess.layer1_outconv.weight is [24, 16, 3, 1]"]
    {
        assert!(msg.contains(k), "{msg}");
    }
}

#[test]
fn a_foreign_state_dict_lists_the_released_keys_as_missing() {
    let mut d = StateDict::new();
    d.insert("conv1.weight".into(), ImportedTensor { shape: vec![4, 3, 3, 3], values: vec![0.0; 108] });
    let ConvertError::Keys { missing, unexpected, .. } = convert_eloftr(&d, &ConvertOptions::default()).unwrap_err()
    else {
        panic!()
    };
    assert_eq!(unexpected, vec!["conv1.weight".to_string()]);
    // The released architecture: 447 training-form keys minus 62 num_batches_tracked.
    assert_eq!(missing.len(), 447 - 62);
}

#[test]
fn rejects_inconsistent_options_and_non_finite_values() {
    let d = small_training_dict("");
    let o = ConvertOptions { layer_kinds: Some(vec![LayerKind::SelfAttention]), ..opts() };
    assert!(matches!(convert_eloftr(&d, &o), Err(ConvertError::Invalid(_))));
    let o = ConvertOptions { nhead: Some(3), ..opts() };
    assert!(matches!(convert_eloftr(&d, &o), Err(ConvertError::Invalid(_))));
    let mut d = d;
    d.get_mut("loftr_coarse.layers.0.q_proj.weight").unwrap().values[5] = f32::NAN;
    assert_eq!(
        convert_eloftr(&d, &opts()).unwrap_err(),
        ConvertError::NonFinite("loftr_coarse.layers.0.q_proj.weight".into())
    );
}

#[test]
fn writes_every_dtype_and_reads_back() {
    let conv = convert_eloftr(&small_training_dict(""), &opts()).unwrap();
    for dtype in [TargetDtype::F32, TargetDtype::F16, TargetDtype::Int8] {
        let bytes = AlignedVec::from_bytes(&to_mgw(&conv, dtype).unwrap());
        let f = WeightsFile::parse(&bytes).unwrap();
        f.verify_checksums().unwrap();
        assert_eq!(*f.config(), conv.config);
        // int8: every square 3x3 convolution gains its diagonal centre taps as `X.diag`; matrices
        // with fewer than INT8_MIN_FAN_IN inputs per output stay f32.
        let fan_in = |t: &ImportedTensor| t.shape.iter().skip(1).product::<usize>();
        if dtype == TargetDtype::Int8 {
            for (name, t) in conv.tensors.iter().filter(|(_, t)| t.shape.len() >= 2) {
                let want = if fan_in(t) < INT8_MIN_FAN_IN { "f32" } else { "int8" };
                assert_eq!(f.tensor(name).unwrap().data.dtype().name(), want, "{name} {:?}", t.shape);
            }
            let l0 = f.tensor("backbone.layer0.rbr_reparam.weight").unwrap();
            assert_eq!(l0.data.dtype().name(), "f32", "the 1-channel first convolution stays f32");
        }
        let square = conv
            .tensors
            .values()
            .filter(|t| matches!(t.shape[..], [a, b, 3, 3] if a == b) && fan_in(t) >= INT8_MIN_FAN_IN)
            .count();
        let extra = if dtype == TargetDtype::Int8 { square } else { 0 };
        assert!(square > 0);
        assert_eq!(f.tensor_count(), conv.tensors.len() + extra);
        if dtype == TargetDtype::Int8 {
            for (name, t) in conv
                .tensors
                .iter()
                .filter(|(_, t)| matches!(t.shape[..], [a, b, 3, 3] if a == b) && fan_in(t) >= INT8_MIN_FAN_IN)
            {
                let c = t.shape[0];
                let diag = f.tensor(&format!("{}.diag", name.trim_end_matches(".weight"))).unwrap();
                let diag = diag.f32().unwrap();
                let TensorData::I8 { values, scales } = f.tensor(name).unwrap().data else { panic!("{name} not int8") };
                for co in 0..c {
                    let at = (co * c + co) * 9 + 4;
                    assert_eq!(diag[co], t.values[at], "{name} diag {co}");
                    assert_eq!(values[at], 0, "{name}: the diagonal centre is kept out of the int8 weights");
                    // The other weights are within half a step of their channel's scale.
                    for k in 0..c * 9 {
                        if k != co * 9 + 4 {
                            let v = t.values[co * c * 9 + k];
                            let err = (values[co * c * 9 + k] as f32 * scales[co] - v).abs();
                            assert!(err <= 0.5 * scales[co] * (1.0 + 1e-6), "{name}[{co}][{k}]: {err}");
                        }
                    }
                }
            }
        }
        let bias = f.tensor("backbone.layer0.rbr_reparam.bias").unwrap();
        assert_eq!(bias.f32().unwrap(), &conv.tensors["backbone.layer0.rbr_reparam.bias"].values[..]);
        let w = f.tensor("loftr_coarse.layers.0.mlp.0.weight").unwrap();
        assert_eq!(
            w.data.dtype().name(),
            match dtype {
                TargetDtype::F32 => "f32",
                TargetDtype::F16 => "f16",
                TargetDtype::Int8 => "int8",
            }
        );
    }
}

#[test]
fn safetensors_round_trip() {
    let d = small_training_dict("matcher.");
    let bytes = export(&d).unwrap();
    assert_eq!(import(&bytes).unwrap(), d);
    assert!(import(&bytes[..bytes.len() / 2]).is_err());
    assert!(import(b"garbage").is_err());
}

#[test]
fn random_models_of_any_architecture_convert_back_to_their_config() {
    use matchgs_convert::random::{options_for, training_form};
    use matchgs_weights::{HeadConfig, ModelConfig};
    let released = ModelConfig::released_eloftr();
    let d = training_form(&released, 1, "matcher.");
    assert_eq!(d.len(), 447 - 62, "the released training form without num_batches_tracked");
    let conv = convert_eloftr(&d, &options_for(&released)).unwrap();
    assert_eq!(conv.config, released);
    // Upstream deploy form has 147 keys, two of them the fine BNs' num_batches_tracked.
    assert_eq!(conv.tensors.len(), 145);
    let params: usize = conv.tensors.values().map(|t| t.values.len()).sum();
    // Deploy backbone 8,557,312 (21 fused 3x3 blocks) + coarse 5,283,840 + fine 1,213,184
    // learnable, plus 768 fine BN running statistics. (A count from the constructors gave
    // 8,557,120 for the backbone, 192 short: layer0 alone is 64*9 + 64 = 640;
    // docs/research/eloftr-reference.md §3.)
    assert_eq!(params, 8_557_312 + 5_283_840 + 1_213_184 + 768);

    let mut small = released;
    small.backbone_blocks = [1, 2, 1, 3];
    small.backbone_widths = [16, 16, 32, 64];
    small.d_model = 64;
    small.nhead = 2;
    small.mlp_hidden = 128;
    small.layer_count = 3;
    small.layer_kinds = 0b010;
    small.head = Some(HeadConfig { transformed_dim: 24, hidden_dim: 16, embed_dim: 8, d2: 16 });
    let conv = convert_eloftr(&training_form(&small, 2, ""), &options_for(&small)).unwrap();
    assert_eq!(conv.config, small);
}

/// Compares our fusion with upstream `reparameter()` outputs written by
/// `python -m matchgs_train.tools.make_fusion_fixtures`: `<dir>/<variant>_train.safetensors` (training form) and
/// `<dir>/<variant>_deploy_ref.safetensors` (the fused `rbr_reparam` tensors). Returns the worst
/// relative error, max |ours - ref| / max |ref| per tensor.
fn fusion_error(dir: &std::path::Path, variant: &str) -> f64 {
    let read = |suffix: &str| {
        let p = dir.join(format!("{variant}_{suffix}.safetensors"));
        import(&std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
    };
    let (train, reference) = (read("train"), read("deploy_ref"));
    // The fixtures hold the backbone only: fuse each block the reference has.
    let train: StateDict =
        train.into_iter().map(|(k, v)| (k.strip_prefix("matcher.").unwrap_or(&k).to_string(), v)).collect();
    let mut worst = 0f64;
    let mut compared = 0;
    for (k, r) in &reference {
        let k = k.strip_prefix("matcher.").unwrap_or(k);
        let (prefix, which) = k.rsplit_once(".rbr_reparam.").unwrap_or_else(|| panic!("unexpected reference key {k}"));
        let (w, b) = fuse_repvgg_block(&train, prefix);
        let ours = if which == "weight" { w } else { b };
        assert_eq!(ours.len(), r.values.len(), "{k}");
        let max_ref = r.values.iter().fold(0f64, |m, v| m.max(v.abs() as f64));
        let max_err = ours.iter().zip(&r.values).fold(0f64, |m, (a, b)| m.max((*a as f64 - *b as f64).abs()));
        worst = worst.max(max_err / max_ref.max(1e-30));
        compared += 1;
    }
    let blocks = train.keys().filter(|k| k.ends_with("rbr_dense.conv.weight")).count();
    assert!(blocks > 0);
    assert_eq!(compared, 2 * blocks, "every fused block weight and bias compared");
    worst
}

#[test]
fn fusion_matches_upstream_reparameter_on_the_committed_fixture() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/fusion");
    for variant in ["small_a", "small_b"] {
        let worst = fusion_error(&dir, variant);
        println!("{variant}: worst relative fusion error {worst:e}");
        assert!(worst <= 1e-6, "{variant}: relative fusion error {worst:e}");
    }
}

/// Full-size check, outside CI: `python -m matchgs_train.tools.make_fusion_fixtures --variant released --out
/// /tmp/fusion_full`, then `MATCHGS_FUSION_DIR=/tmp/fusion_full cargo test -p matchgs-weights
/// --test convert full_size -- --ignored --nocapture`.
#[test]
#[ignore]
fn full_size_fusion_matches_upstream_reparameter() {
    let dir = std::env::var("MATCHGS_FUSION_DIR").unwrap_or_else(|_| "/tmp/fusion_full".into());
    let worst = fusion_error(std::path::Path::new(&dir), "released");
    println!("released architecture: worst relative fusion error {worst:e}");
    assert!(worst <= 1e-6, "relative fusion error {worst:e}");
}
