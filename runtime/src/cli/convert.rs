//! `matchgs convert IN.safetensors OUT.mgw`: upstream EfficientLoFTR or LoFTR state dict (told
//! apart by its keys: `convert/loftr.rs`) -> `.mgw`.
//! `matchgs convert IN.mgw OUT.mgw --output-offset X`: the same tensors with the output frame
//! recorded (for files written before `output.offset` existed).

use std::path::PathBuf;

use matchgs_convert::safetensors_import::{import, metadata};
use matchgs_convert::{convert_eloftr, to_mgw, ConvertOptions, Form, TargetDtype};
use matchgs_weights::config::{Key, ASSUMABLE};
use matchgs_weights::{LayerKind, ModelConfig};

use super::CliResult;
use crate::cli_err;

mod loftr;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DtypeArg {
    F32,
    F16,
    Int8,
}

#[derive(clap::Args)]
pub struct ConvertArgs {
    /// Input state dict (safetensors; see matchgs_train.tools.export_state_dict for .ckpt/.pth files), or
    /// a .mgw file whose output frame --output-offset re-stamps (nothing else changes).
    pub input: PathBuf,
    /// Output weights file.
    pub output: PathBuf,
    /// Precision of weight matrices; vectors (biases, norms) stay f32.
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: DtypeArg,
    /// Refuse to assume any value that neither a flag nor the checkpoint's metadata gives.
    #[arg(long)]
    pub strict: bool,
    /// Attention heads. Default: the metadata's, else d_model / 32 (upstream's), assumed.
    #[arg(long)]
    pub nhead: Option<u32>,
    /// Coarse layer order, e.g. "self,cross,self,cross". Default: the metadata's, else
    /// alternating from self, assumed.
    #[arg(long, value_delimiter = ',')]
    pub layers: Option<Vec<String>>,
    /// Key/value max-pool size. Default: the metadata's, else the query aggregation size, assumed.
    #[arg(long)]
    pub agg_size1: Option<u32>,
    /// Rotary position encoding in the self layers (true/false). Default: the metadata's, else
    /// true (upstream), assumed.
    #[arg(long)]
    pub rope: Option<bool>,
    /// RoPE rescaling "train_h,train_w,test_h,test_w". Default: the metadata's, else 832 x 4.
    #[arg(long, value_delimiter = ',')]
    pub npe: Option<Vec<u32>>,
    /// Coarse similarity temperature. Default: the metadata's, else 0.1.
    #[arg(long)]
    pub dsmax_temperature: Option<f32>,
    /// Trailing fine channels of the stage-2 regression. Default: the metadata's, else 8.
    #[arg(long)]
    pub regress_slice_dim: Option<u32>,
    /// Stage-2 softmax temperature (the 3x3 scores are divided by it). Default: the metadata's,
    /// else 10.
    #[arg(long)]
    pub regress_temperature: Option<f32>,
    /// The stage-2 window is centred on the stage-1 pixel (python/matchgs_train models).
    /// Default: the metadata's, else false (upstream).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub fine_centred_window: Option<bool>,
    /// Stage 1 keeps only mutual-nearest-neighbour pixel pairs off the window's ring
    /// (python/matchgs_train models that set it). Default: the metadata's, else false.
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub fine_mutual_pick: Option<bool>,
    /// Default coarse threshold of the "full" mode. Default: the metadata's, else 0.2.
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Default coarse threshold of the "opt" mode (raw logit). Default: the metadata's, else 25.
    #[arg(long)]
    pub opt_threshold: Option<f32>,
    /// Border cells removed before mutual-nearest matching. Default: the metadata's, else 2.
    #[arg(long)]
    pub border: Option<u32>,
    /// The "2D" share of the patch head's transformed channels (informational). Default: the
    /// metadata's, else 0 (unknown).
    #[arg(long)]
    pub head_d2: Option<u32>,
    /// The model's output frame: what turns its raw fine coordinates into pixel positions
    /// (OpenCV convention). Default: the metadata's, else 0 (checkpoints trained by upstream
    /// code); 3.5 for models trained by python/matchgs_train (its export records it).
    #[arg(long)]
    pub output_offset: Option<f32>,
    /// LoFTR: heads of the fine transformer. Default: the metadata's (`fine.nhead`), else 8, assumed.
    #[arg(long)]
    pub fine_nhead: Option<u32>,
    /// LoFTR: fine layer order, e.g. "self,cross". Default: the metadata's (`fine.layer_names`),
    /// else alternating from self, assumed.
    #[arg(long, value_delimiter = ',')]
    pub fine_layers: Option<Vec<String>>,
    /// LoFTR: fine window side (odd). Default: the metadata's (`fine_window_size`), else 5, assumed.
    #[arg(long)]
    pub fine_window: Option<u32>,
    /// LoFTR: the `temp_bug_fix` position encoding (true/false). Default: the metadata's
    /// (`coarse.temp_bug_fix`), else what a `pos_encoding.pe` buffer shows, else false (the
    /// released outdoor/indoor checkpoints), assumed.
    #[arg(long)]
    pub pe_temp_bug_fix: Option<bool>,
}

/// The safetensors metadata key holding the checkpoint's configuration as JSON: upstream's
/// lower-case LoFTR config (`coarse`, `match_coarse`, `match_fine`) plus a `matchgs` section for
/// what upstream has no key for (matchgs_train.tools.export_state_dict and the trainer's export write it).
pub const CONFIG_METADATA_KEY: &str = "matchgs.config";

/// A value neither a flag nor the metadata gave: the converter's default is used (or, for the
/// shape-dependent ones, its rule), and said.
struct Assumption {
    key: Key,
    flag: &'static str,
    why: &'static str,
}

/// Where each value the shapes cannot show comes from: a flag, else the metadata, else an
/// [`Assumption`].
struct Resolver {
    meta: serde_json::Value,
    assumed: Vec<Assumption>,
}

impl Resolver {
    /// `given` (a flag), else the metadata at `path`; `None` (recorded as an assumption) when
    /// neither has it.
    fn pick<T>(
        &mut self,
        key: Key,
        flag: &'static str,
        given: Option<T>,
        path: &[&str],
        read: impl Fn(&serde_json::Value) -> Option<T>,
        why: &'static str,
    ) -> Result<Option<T>, super::CliError> {
        if given.is_some() {
            return Ok(given);
        }
        let Some(v) = path.iter().try_fold(&self.meta, |v, k| v.get(k)) else {
            self.assumed.push(Assumption { key, flag, why });
            return Ok(None);
        };
        match read(v) {
            Some(t) => Ok(Some(t)),
            None => {
                Err(cli_err!("metadata {CONFIG_METADATA_KEY}: {} = {v} is not a valid {}", path.join("."), key.name()))
            }
        }
    }
}

/// How an assumed value is named to the user (the four `coarse.npe` keys count as one).
fn assumed_name(key: Key) -> &'static str {
    if key == Key::Npe0 {
        "coarse.npe"
    } else {
        key.name()
    }
}

/// The value `config` holds for an assumable `key`, as `convert` reports it.
fn assumed_value(c: &ModelConfig, key: Key) -> String {
    match key {
        Key::NHead => c.nhead.to_string(),
        Key::LayerKinds => (0..c.layer_count as usize)
            .map(|i| if c.layer_kind(i) == LayerKind::CrossAttention { "cross" } else { "self" })
            .collect::<Vec<_>>()
            .join(","),
        Key::AggSize1 => c.agg_size1.to_string(),
        Key::Rope => c.rope.to_string(),
        Key::Npe0 => format!("{:?}", c.npe),
        Key::DsmaxTemperature => c.dsmax_temperature.to_string(),
        Key::RegressSliceDim => c.regress_slice_dim.to_string(),
        Key::RegressTemperature => c.regress_temperature.to_string(),
        Key::FineCentredWindow => c.fine_centred_window.to_string(),
        Key::FineMutualPick => c.fine_mutual_pick.to_string(),
        Key::Threshold => c.threshold.to_string(),
        Key::OptThreshold => c.opt_threshold.to_string(),
        Key::BorderRm => c.border_rm.to_string(),
        Key::HeadD2 => c.head.map_or(0, |h| h.d2).to_string(),
        Key::OutputOffset => c.output_offset().to_string(),
        Key::FineWindow => c.fine_window.to_string(),
        Key::LoftrPeTempBugFix => c.loftr.pe_temp_bug_fix.to_string(),
        Key::LoftrFineNHead => c.loftr.fine_nhead.to_string(),
        Key::LoftrFineLayerKinds => (0..c.loftr.fine_layer_count as usize)
            .map(|i| if c.loftr.fine_layer_kind(i) == LayerKind::CrossAttention { "cross" } else { "self" })
            .collect::<Vec<_>>()
            .join(","),
        _ => String::new(),
    }
}

fn as_u32(v: &serde_json::Value) -> Option<u32> {
    v.as_u64().and_then(|n| u32::try_from(n).ok())
}

fn as_f32(v: &serde_json::Value) -> Option<f32> {
    v.as_f64().map(|f| f as f32).filter(|f| f.is_finite())
}

fn layer_kind(name: &str) -> Result<LayerKind, String> {
    match name.trim() {
        "self" => Ok(LayerKind::SelfAttention),
        "cross" => Ok(LayerKind::CrossAttention),
        other => Err(format!("{other:?} is neither \"self\" nor \"cross\"")),
    }
}

/// The configuration in the checkpoint's metadata (an empty object when there is none).
fn metadata_config(bytes: &[u8], input: &std::path::Path) -> Result<serde_json::Value, super::CliError> {
    let meta = metadata(bytes).map_err(|e| cli_err!("{}: {e}", input.display()))?;
    match meta.get(CONFIG_METADATA_KEY) {
        None => Ok(serde_json::json!({})),
        Some(text) => {
            let v: serde_json::Value = serde_json::from_str(text)
                .map_err(|e| cli_err!("{}: metadata {CONFIG_METADATA_KEY} is not JSON: {e}", input.display()))?;
            if !v.is_object() {
                return Err(cli_err!("{}: metadata {CONFIG_METADATA_KEY} is not a JSON object", input.display()));
            }
            Ok(v)
        }
    }
}

/// Whether `a` and `b` name the same file (compared as files: canonical paths, and device and
/// inode where both exist, so hard links and `./x` versus `x` count as the same).
pub fn same_file(a: &std::path::Path, b: &std::path::Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    let canon = |p: &std::path::Path| -> Option<PathBuf> {
        if let Ok(c) = p.canonicalize() {
            return Some(c);
        }
        // A file that does not exist yet: its folder's canonical path and its name.
        let parent = match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.canonicalize().ok()?,
            _ => std::env::current_dir().ok()?,
        };
        Some(parent.join(p.file_name()?))
    };
    matches!((canon(a), canon(b)), (Some(x), Some(y)) if x == y)
}

/// Checks the numeric flags and the output path before anything is read.
pub fn check_args(args: &ConvertArgs) -> CliResult {
    let positive =
        [("--dsmax-temperature", args.dsmax_temperature), ("--regress-temperature", args.regress_temperature)];
    for (flag, v) in positive {
        if let Some(v) = v {
            if !(v.is_finite() && v > 0.0) {
                return Err(cli_err!("{flag} {v}: temperatures must be finite and positive"));
            }
        }
    }
    for (flag, v) in [
        ("--threshold", args.threshold),
        ("--opt-threshold", args.opt_threshold),
        ("--output-offset", args.output_offset),
    ] {
        if let Some(v) = v {
            if !v.is_finite() {
                return Err(cli_err!("{flag} {v}: must be a finite number"));
            }
        }
    }
    if args.nhead == Some(0) {
        return Err(cli_err!("--nhead 0: at least one attention head"));
    }
    if same_file(&args.input, &args.output) {
        return Err(cli_err!(
            "the output {} is the input {}: convert never overwrites its input; write to another file",
            args.output.display(),
            args.input.display()
        ));
    }
    if args.output.is_dir() {
        return Err(cli_err!("the output {} is a folder; give a file name", args.output.display()));
    }
    Ok(())
}

pub fn run(args: ConvertArgs) -> CliResult {
    check_args(&args)?;
    let bytes = std::fs::read(&args.input).map_err(|e| cli_err!("cannot read {}: {e}", args.input.display()))?;
    if bytes.starts_with(&matchgs_weights::format::MAGIC) {
        return restamp(&args, &bytes);
    }
    let dict = import(&bytes).map_err(|e| cli_err!("{}: {e}", args.input.display()))?;
    let mut r = Resolver { meta: metadata_config(&bytes, &args.input)?, assumed: Vec::new() };
    if matchgs_convert::is_loftr(&dict) {
        return loftr::run(&args, &dict, r);
    }
    loftr::refuse_loftr_flags(&args)?;
    let up = ModelConfig::released_eloftr();
    let layers_flag = match &args.layers {
        None => None,
        Some(names) => Some(
            names
                .iter()
                .map(|n| layer_kind(n).map_err(|e| cli_err!("--layers: {e}")))
                .collect::<Result<Vec<_>, _>>()?,
        ),
    };
    let read_layers = |v: &serde_json::Value| {
        v.as_array()?.iter().map(|n| n.as_str().and_then(|s| layer_kind(s).ok())).collect::<Option<Vec<_>>>()
    };
    let npe_flag = match &args.npe {
        None => None,
        Some(v) => match v[..] {
            [a, b, c, d] => Some([a, b, c, d]),
            _ => return Err(cli_err!("--npe needs 4 values train_h,train_w,test_h,test_w, got {}", v.len())),
        },
    };
    let read_npe = |v: &serde_json::Value| match v.as_array()?.iter().map(as_u32).collect::<Option<Vec<_>>>()?[..] {
        [a, b, c, d] => Some([a, b, c, d]),
        _ => None,
    };
    let c = |k: &'static str| ["coarse", k];
    let nhead = r.pick(Key::NHead, "--nhead", args.nhead, &c("nhead"), as_u32, "d_model / 32, upstream's rule")?;
    let layer_kinds =
        r.pick(Key::LayerKinds, "--layers", layers_flag, &c("layer_names"), read_layers, "alternating from self")?;
    let agg_size1 =
        r.pick(Key::AggSize1, "--agg-size1", args.agg_size1, &c("agg_size1"), as_u32, "the query aggregation size")?;
    let rope = r.pick(Key::Rope, "--rope", args.rope, &c("rope"), |v| v.as_bool(), "upstream's")?;
    let npe = r.pick(
        Key::Npe0,
        "--npe",
        npe_flag.map(|a| a.to_vec()),
        &c("npe"),
        |v| read_npe(v).map(|a| a.to_vec()),
        "upstream's",
    )?;
    let mc = |k: &'static str| ["match_coarse", k];
    let mf = |k: &'static str| ["match_fine", k];
    let ours = |k: &'static str| ["matchgs", k];
    let dsmax = r.pick(
        Key::DsmaxTemperature,
        "--dsmax-temperature",
        args.dsmax_temperature,
        &mc("dsmax_temperature"),
        as_f32,
        "upstream's",
    )?;
    let slice = r.pick(
        Key::RegressSliceDim,
        "--regress-slice-dim",
        args.regress_slice_dim,
        &mf("local_regress_slicedim"),
        as_u32,
        "upstream's",
    )?;
    let rtemp = r.pick(
        Key::RegressTemperature,
        "--regress-temperature",
        args.regress_temperature,
        &mf("local_regress_temperature"),
        as_f32,
        "upstream's",
    )?;
    let centred = r.pick(
        Key::FineCentredWindow,
        "--fine-centred-window",
        args.fine_centred_window,
        &ours("fine_centred_window"),
        |v| v.as_bool(),
        "upstream's window",
    )?;
    let mutual = r.pick(
        Key::FineMutualPick,
        "--fine-mutual-pick",
        args.fine_mutual_pick,
        &ours("fine_mutual_pick"),
        |v| v.as_bool(),
        "upstream's pick",
    )?;
    let thr = r.pick(Key::Threshold, "--threshold", args.threshold, &mc("thr"), as_f32, "upstream's")?;
    let opt_thr =
        r.pick(Key::OptThreshold, "--opt-threshold", args.opt_threshold, &ours("opt_threshold"), as_f32, "upstream's")?;
    let border = r.pick(Key::BorderRm, "--border", args.border, &mc("border_rm"), as_u32, "upstream's")?;
    let has_head = dict.keys().any(|k| k.starts_with("patch_head.") || k.starts_with("matcher.patch_head."));
    let head_d2 = if has_head {
        r.pick(Key::HeadD2, "--head-d2", args.head_d2, &ours("head_d2"), as_u32, "unknown, informational")?
    } else {
        None
    };
    let offset = r.pick(
        Key::OutputOffset,
        "--output-offset",
        args.output_offset,
        &ours("output_offset"),
        as_f32,
        "upstream-trained",
    )?;
    // Its range is checked with the rest of the config when the file is written.
    let output_offset = offset.unwrap_or(0.0);
    if args.strict && !r.assumed.is_empty() {
        let missing: Vec<String> = r.assumed.iter().map(|a| format!("{} ({})", assumed_name(a.key), a.flag)).collect();
        return Err(cli_err!(
            "--strict: neither a flag nor the checkpoint's metadata ({CONFIG_METADATA_KEY}) gives {}",
            missing.join(", ")
        ));
    }
    let opts = ConvertOptions {
        nhead,
        layer_kinds,
        agg_size1,
        rope: rope.unwrap_or(up.rope),
        npe: npe.and_then(|v| v.try_into().ok()).unwrap_or(up.npe),
        threshold: thr.unwrap_or(up.threshold),
        opt_threshold: opt_thr.unwrap_or(up.opt_threshold),
        border_rm: border.unwrap_or(up.border_rm),
        dsmax_temperature: dsmax.unwrap_or(up.dsmax_temperature),
        regress_temperature: rtemp.unwrap_or(up.regress_temperature),
        regress_slice_dim: slice.unwrap_or(up.regress_slice_dim),
        fine_centred_window: centred.unwrap_or(false),
        fine_mutual_pick: mutual.unwrap_or(false),
        head_d2,
        output_offset,
    };
    let mut conv = convert_eloftr(&dict, &opts).map_err(|e| cli_err!("{}: {e}", args.input.display()))?;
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
    let out = to_mgw(&conv, target_dtype(args.dtype)).map_err(|e| cli_err!("{e}"))?;
    write_atomically(&args.output, &out)?;
    let c = &conv.config;
    let form = match conv.form {
        Form::Training => "training form (RepVGG branches fused)",
        Form::Deploy => "deploy form",
        Form::Mixed => "mixed training/deploy form",
    };
    crate::outln!(
        "converted {} ({form}, {} keys, {} num_batches_tracked dropped) -> {} ({} tensors, {} bytes, {:?})",
        args.input.display(),
        dict.len(),
        conv.dropped.len(),
        args.output.display(),
        conv.tensors.len(),
        out.len(),
        args.dtype
    );
    crate::outln!(
        "architecture: blocks {:?}, widths {:?}, d_model {}, {} heads, {} layers, agg {}/{}, mlp {}{}",
        c.backbone_blocks,
        c.backbone_widths,
        c.d_model,
        c.nhead,
        c.layer_count,
        c.agg_size0,
        c.agg_size1,
        c.mlp_hidden,
        match c.head {
            Some(h) => format!(", patch head {}->{}->{}", h.transformed_dim, h.hidden_dim, h.embed_dim),
            None => String::new(),
        }
    );
    Ok(())
}

fn target_dtype(d: DtypeArg) -> TargetDtype {
    match d {
        DtypeArg::F32 => TargetDtype::F32,
        DtypeArg::F16 => TargetDtype::F16,
        DtypeArg::Int8 => TargetDtype::Int8,
    }
}

/// `.mgw` in, `.mgw` out: the same tensors, with `--output-offset` recorded. Every other option
/// would change what the tensors mean, so it is refused.
fn restamp(args: &ConvertArgs, bytes: &[u8]) -> CliResult {
    let Some(offset) = args.output_offset else {
        return Err(cli_err!(
            "{} is already a .mgw file; converting one again only re-stamps its output frame (--output-offset X)",
            args.input.display()
        ));
    };
    let aligned = matchgs_weights::AlignedVec::from_bytes(bytes);
    let file = matchgs_weights::WeightsFile::parse(&aligned)
        .map_err(|e| cli_err!("{}: not a valid weights file: {e}", args.input.display()))?;
    file.verify_checksums().map_err(|e| cli_err!("{}: {e}", args.input.display()))?;
    let mut config = *file.config();
    config.output_offset = Some(offset);
    let out = matchgs_weights::writer::with_config(&file, config).map_err(|e| cli_err!("{e}"))?;
    write_atomically(&args.output, &out)?;
    crate::outln!(
        "re-stamped {} -> {}: output.offset {} (was {}), {} tensors unchanged",
        args.input.display(),
        args.output.display(),
        offset,
        file.config().output_offset.map_or("not recorded".to_string(), |o| o.to_string()),
        file.tensor_count()
    );
    Ok(())
}

/// Writes `bytes` atomically, so a failed run never leaves a partial file.
pub fn write_atomically(path: &std::path::Path, bytes: &[u8]) -> CliResult {
    matchgs_splat::atomic_file::write(path, bytes).map_err(|e| cli_err!("cannot write {}: {e}", path.display()))
}
