//! The config rows `matchgs inspect` prints for a LoFTR file (its own keys; none of the
//! EfficientLoFTR ones that do not apply).

use matchgs_weights::config::Key;
use matchgs_weights::{LayerKind, ModelConfig};

/// `"self,cross,..."` for `n` layers of kinds `kind(i)`.
fn order(n: u32, kind: impl Fn(usize) -> LayerKind) -> String {
    (0..n as usize)
        .map(|i| if kind(i) == LayerKind::CrossAttention { "cross" } else { "self" })
        .collect::<Vec<_>>()
        .join(",")
}

/// The row name of the fine layer order (its assumed-mark key is `loftr.fine.layer_kinds`).
pub(super) const FINE_LAYERS: &str = "loftr.fine.layers";

/// `(name, value)` rows; `output.offset` is left to the caller (shared with EfficientLoFTR).
pub(super) fn rows(c: &ModelConfig) -> Vec<(&'static str, String)> {
    let l = &c.loftr;
    vec![
        (Key::Arch.name(), "Loftr (ResNet-FPN 8/2, sine position encoding, linear attention)".into()),
        ("backbone.width", format!("{:?}", c.backbone_widths)),
        (Key::DModel.name(), c.d_model.to_string()),
        (Key::NHead.name(), c.nhead.to_string()),
        ("coarse.layers", order(c.layer_count, |i| c.layer_kind(i))),
        (Key::MlpHidden.name(), c.mlp_hidden.to_string()),
        (
            Key::LoftrPeTempBugFix.name(),
            format!("{} ({} frequencies)", l.pe_temp_bug_fix, if l.pe_temp_bug_fix { "fixed" } else { "original" }),
        ),
        (Key::FineWindow.name(), c.fine_window.to_string()),
        (Key::LoftrFineNHead.name(), l.fine_nhead.to_string()),
        (FINE_LAYERS, order(l.fine_layer_count, |i| l.fine_layer_kind(i))),
        (Key::LoftrFineConcatCoarse.name(), l.concat_coarse.to_string()),
        (Key::LoftrMatchType.name(), format!("{:?}", l.match_type)),
        (Key::DsmaxTemperature.name(), c.dsmax_temperature.to_string()),
        (Key::Threshold.name(), c.threshold.to_string()),
        (Key::BorderRm.name(), c.border_rm.to_string()),
    ]
}
