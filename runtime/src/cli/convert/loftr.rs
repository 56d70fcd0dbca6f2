//! `matchgs convert` for LoFTR checkpoints (zju3dv/kornia keys, with or without `matcher.`),
//! picked from the state-dict keys ([`matchgs_convert::is_loftr`]), no flag needed. The values
//! shapes cannot show come from flags, else the metadata (upstream's lower-case LoFTR config:
//! `coarse.nhead`, `coarse.layer_names`, `coarse.temp_bug_fix`, `fine.nhead`,
//! `fine.layer_names`, `fine_window_size`, `match_coarse.*`; `matchgs.output_offset`), else
//! they are assumed and said, as for EfficientLoFTR.

use matchgs_convert::safetensors_import::StateDict;
use matchgs_convert::{convert_loftr, loftr::pe_variant, to_mgw, LoftrOptions};
use matchgs_weights::config::{Key, ASSUMABLE};
use matchgs_weights::{LayerKind, LoftrConfig, ModelConfig};

use super::{
    as_f32, as_u32, assumed_name, assumed_value, layer_kind, write_atomically, ConvertArgs, Resolver,
    CONFIG_METADATA_KEY,
};
use crate::cli::CliResult;
use crate::cli_err;

/// The EfficientLoFTR-only flags given (refused for a LoFTR checkpoint).
fn eloftr_flags_given(a: &ConvertArgs) -> Vec<&'static str> {
    let given = [
        ("--agg-size1", a.agg_size1.is_some()),
        ("--rope", a.rope.is_some()),
        ("--npe", a.npe.is_some()),
        ("--regress-slice-dim", a.regress_slice_dim.is_some()),
        ("--regress-temperature", a.regress_temperature.is_some()),
        ("--fine-centred-window", a.fine_centred_window.is_some()),
        ("--fine-mutual-pick", a.fine_mutual_pick.is_some()),
        ("--opt-threshold", a.opt_threshold.is_some()),
        ("--head-d2", a.head_d2.is_some()),
    ];
    given.into_iter().filter(|g| g.1).map(|g| g.0).collect()
}

/// Refuses the LoFTR-only flags for an EfficientLoFTR checkpoint.
pub(super) fn refuse_loftr_flags(a: &ConvertArgs) -> CliResult {
    let given = [
        ("--fine-nhead", a.fine_nhead.is_some()),
        ("--fine-layers", a.fine_layers.is_some()),
        ("--fine-window", a.fine_window.is_some()),
        ("--pe-temp-bug-fix", a.pe_temp_bug_fix.is_some()),
    ];
    let named: Vec<&str> = given.into_iter().filter(|g| g.1).map(|g| g.0).collect();
    if named.is_empty() {
        Ok(())
    } else {
        Err(cli_err!("{}: LoFTR-only (the checkpoint is EfficientLoFTR)", named.join(", ")))
    }
}

fn kinds(names: &Option<Vec<String>>, flag: &str) -> Result<Option<Vec<LayerKind>>, crate::cli::CliError> {
    match names {
        None => Ok(None),
        Some(n) => Ok(Some(
            n.iter().map(|s| layer_kind(s).map_err(|e| cli_err!("{flag}: {e}"))).collect::<Result<Vec<_>, _>>()?,
        )),
    }
}

fn read_kinds(v: &serde_json::Value) -> Option<Vec<LayerKind>> {
    v.as_array()?.iter().map(|n| n.as_str().and_then(|s| layer_kind(s).ok())).collect()
}

/// Converts the LoFTR state dict `dict` (read from `args.input`) with the resolver `r`.
pub(super) fn run(args: &ConvertArgs, dict: &StateDict, mut r: Resolver) -> CliResult {
    let refused = eloftr_flags_given(args);
    if !refused.is_empty() {
        return Err(cli_err!("{}: EfficientLoFTR-only (the checkpoint is LoFTR)", refused.join(", ")));
    }
    if let Some(t) = ["match_coarse", "match_type"].iter().try_fold(&r.meta, |v, k| v.get(k)) {
        if t.as_str() != Some("dual_softmax") {
            return Err(cli_err!(
                "metadata {CONFIG_METADATA_KEY}: match_coarse.match_type = {t}: only dual_softmax is supported"
            ));
        }
    }
    let up = ModelConfig::released_loftr();
    let c = |k: &'static str| ["coarse", k];
    let f = |k: &'static str| ["fine", k];
    let mc = |k: &'static str| ["match_coarse", k];
    let nhead = r.pick(Key::NHead, "--nhead", args.nhead, &c("nhead"), as_u32, "upstream's 8")?;
    let layers = kinds(&args.layers, "--layers")?;
    let layer_kinds =
        r.pick(Key::LayerKinds, "--layers", layers, &c("layer_names"), read_kinds, "alternating from self")?;
    // The variant shows in the `pos_encoding.pe` buffer when the checkpoint has it.
    let pe_buffer = ["pos_encoding.pe", "matcher.pos_encoding.pe"].iter().find_map(|k| dict.get(*k));
    let pe_seen = pe_buffer.and_then(pe_variant);
    let pe_flag = if args.pe_temp_bug_fix.is_none() && pe_seen.is_some() { pe_seen } else { args.pe_temp_bug_fix };
    let pe = r.pick(
        Key::LoftrPeTempBugFix,
        "--pe-temp-bug-fix",
        pe_flag,
        &c("temp_bug_fix"),
        |v| v.as_bool(),
        "the released outdoor/indoor checkpoints' original encoding",
    )?;
    let fine_nhead =
        r.pick(Key::LoftrFineNHead, "--fine-nhead", args.fine_nhead, &f("nhead"), as_u32, "upstream's 8")?;
    let fl = kinds(&args.fine_layers, "--fine-layers")?;
    let fine_kinds =
        r.pick(Key::LoftrFineLayerKinds, "--fine-layers", fl, &f("layer_names"), read_kinds, "alternating from self")?;
    let fine_window =
        r.pick(Key::FineWindow, "--fine-window", args.fine_window, &["fine_window_size"], as_u32, "upstream's 5")?;
    let dsmax = r.pick(
        Key::DsmaxTemperature,
        "--dsmax-temperature",
        args.dsmax_temperature,
        &mc("dsmax_temperature"),
        as_f32,
        "upstream's",
    )?;
    let thr = r.pick(Key::Threshold, "--threshold", args.threshold, &mc("thr"), as_f32, "upstream's")?;
    let border = r.pick(Key::BorderRm, "--border", args.border, &mc("border_rm"), as_u32, "upstream's")?;
    let offset = r.pick(
        Key::OutputOffset,
        "--output-offset",
        args.output_offset,
        &["matchgs", "output_offset"],
        as_f32,
        "upstream-trained",
    )?;
    if args.strict && !r.assumed.is_empty() {
        let missing: Vec<String> = r.assumed.iter().map(|a| format!("{} ({})", assumed_name(a.key), a.flag)).collect();
        return Err(cli_err!(
            "--strict: neither a flag nor the checkpoint's metadata ({CONFIG_METADATA_KEY}) gives {}",
            missing.join(", ")
        ));
    }
    let opts = LoftrOptions {
        nhead,
        layer_kinds,
        fine_nhead,
        fine_layer_kinds: fine_kinds,
        fine_window,
        pe_temp_bug_fix: Some(pe.unwrap_or(LoftrConfig::UPSTREAM.pe_temp_bug_fix)),
        threshold: thr.unwrap_or(up.threshold),
        border_rm: border.unwrap_or(up.border_rm),
        dsmax_temperature: dsmax.unwrap_or(up.dsmax_temperature),
        output_offset: offset.unwrap_or(0.0),
    };
    let mut conv = convert_loftr(dict, &opts).map_err(|e| cli_err!("{}: {e}", args.input.display()))?;
    conv.config.assumed =
        r.assumed.iter().filter_map(|a| ASSUMABLE.iter().position(|k| *k == a.key)).fold(0, |mask, i| mask | 1 << i);
    for a in &r.assumed {
        eprintln!(
            "convert: assumed {} = {} ({}); not in the checkpoint's metadata: pass {} to set it",
            assumed_name(a.key),
            assumed_value(&conv.config, a.key),
            a.why,
            a.flag
        );
    }
    let out = to_mgw(&conv, super::target_dtype(args.dtype)).map_err(|e| cli_err!("{e}"))?;
    write_atomically(&args.output, &out)?;
    let c = &conv.config;
    crate::outln!(
        "converted {} (LoFTR, BatchNorms folded, {} keys, {} num_batches_tracked dropped) -> {} ({} tensors, {} bytes, {:?})",
        args.input.display(),
        dict.len(),
        conv.dropped.len(),
        args.output.display(),
        conv.tensors.len(),
        out.len(),
        args.dtype
    );
    let l = &c.loftr;
    crate::outln!(
        "architecture: LoFTR, widths {:?}, d_model {}, {} heads, {} coarse layers; fine {} heads, {} layers, window {}, {}concat coarse; {} position encoding",
        c.backbone_widths,
        c.d_model,
        c.nhead,
        c.layer_count,
        l.fine_nhead,
        l.fine_layer_count,
        c.fine_window,
        if l.concat_coarse { "" } else { "no " },
        if l.pe_temp_bug_fix { "temp_bug_fix" } else { "original" }
    );
    Ok(())
}
