//! `matchgs convert IN.safetensors OUT.mgw`: upstream EfficientLoFTR state dict -> `.mgw`.
//! `matchgs convert IN.mgw OUT.mgw --output-offset X`: the same tensors with the output frame
//! recorded (for files written before `output.offset` existed).

use std::path::PathBuf;

use matchgs_weights::convert::{convert_eloftr, to_mgw, ConvertOptions, Form, TargetDtype};
use matchgs_weights::safetensors_import::import;
use matchgs_weights::LayerKind;

use super::CliResult;
use crate::cli_err;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DtypeArg {
    F32,
    F16,
    Int8,
}

#[derive(clap::Args)]
pub struct ConvertArgs {
    /// Input state dict (safetensors; see python/export_state_dict.py for .ckpt/.pth files), or
    /// a .mgw file whose output frame --output-offset re-stamps (nothing else changes).
    pub input: PathBuf,
    /// Output weights file.
    pub output: PathBuf,
    /// Precision of weight matrices; vectors (biases, norms) stay f32.
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: DtypeArg,
    /// Attention heads (not visible in shapes). Default: d_model / 32, as upstream.
    #[arg(long)]
    pub nhead: Option<u32>,
    /// Coarse layer order, e.g. "self,cross,self,cross". Default: alternating, starting with self.
    #[arg(long, value_delimiter = ',')]
    pub layers: Option<Vec<String>>,
    /// Key/value max-pool size. Default: the query aggregation size.
    #[arg(long)]
    pub agg_size1: Option<u32>,
    /// RoPE rescaling "train_h,train_w,test_h,test_w" (upstream: 832,832,832,832).
    #[arg(long, value_delimiter = ',')]
    pub npe: Option<Vec<u32>>,
    /// Default coarse threshold of the "full" mode.
    #[arg(long, default_value_t = 0.2)]
    pub threshold: f32,
    /// Default coarse threshold of the "opt" mode (raw logit).
    #[arg(long, default_value_t = 25.0)]
    pub opt_threshold: f32,
    /// Border cells removed before mutual-nearest matching.
    #[arg(long, default_value_t = 2)]
    pub border: u32,
    /// The "2D" share of the patch head's transformed channels (informational).
    #[arg(long)]
    pub head_d2: Option<u32>,
    /// The model was trained with the stage-2 window centred on the stage-1 pixel
    /// (`python/matchgs_train` models; upstream checkpoints: leave it off).
    #[arg(long)]
    pub fine_centred_window: bool,
    /// Stage 1 keeps only mutual-nearest-neighbour pixel pairs off the window's ring
    /// (`python/matchgs_train` models that set it; upstream checkpoints: leave it off).
    #[arg(long)]
    pub fine_mutual_pick: bool,
    /// Stage-2 softmax temperature (the 3x3 scores are divided by it; upstream: 10).
    #[arg(long, default_value_t = 10.0)]
    pub regress_temperature: f32,
    /// The model's output frame: what turns its raw fine coordinates into pixel positions
    /// (OpenCV convention). 0 for checkpoints trained by upstream code (the default), 3.5 for
    /// models trained by python/matchgs_train (its export passes it).
    #[arg(long)]
    pub output_offset: Option<f32>,
}

pub fn run(args: ConvertArgs) -> CliResult {
    let bytes = std::fs::read(&args.input).map_err(|e| cli_err!("cannot read {}: {e}", args.input.display()))?;
    if bytes.starts_with(&matchgs_weights::format::MAGIC) {
        return restamp(&args, &bytes);
    }
    let output_offset = args.output_offset.unwrap_or(0.0);
    if !(output_offset.is_finite() && output_offset.abs() <= 64.0) {
        return Err(cli_err!("--output-offset must be a finite number of pixels, at most 64 in magnitude"));
    }
    let dict = import(&bytes).map_err(|e| cli_err!("{}: {e}", args.input.display()))?;
    let layer_kinds = match &args.layers {
        None => None,
        Some(names) => Some(
            names
                .iter()
                .map(|n| match n.trim() {
                    "self" => Ok(LayerKind::SelfAttention),
                    "cross" => Ok(LayerKind::CrossAttention),
                    other => Err(cli_err!("--layers: {other:?} is neither \"self\" nor \"cross\"")),
                })
                .collect::<Result<Vec<_>, _>>()?,
        ),
    };
    let mut opts = ConvertOptions {
        nhead: args.nhead,
        layer_kinds,
        agg_size1: args.agg_size1,
        threshold: args.threshold,
        opt_threshold: args.opt_threshold,
        border_rm: args.border,
        head_d2: args.head_d2,
        fine_centred_window: args.fine_centred_window,
        fine_mutual_pick: args.fine_mutual_pick,
        regress_temperature: args.regress_temperature,
        output_offset,
        ..ConvertOptions::default()
    };
    if let Some(npe) = &args.npe {
        let [a, b, c, d] = npe[..] else {
            return Err(cli_err!("--npe needs 4 values train_h,train_w,test_h,test_w, got {}", npe.len()));
        };
        opts.npe = [a, b, c, d];
    }
    let conv = convert_eloftr(&dict, &opts).map_err(|e| cli_err!("{}: {e}", args.input.display()))?;
    let dtype = match args.dtype {
        DtypeArg::F32 => TargetDtype::F32,
        DtypeArg::F16 => TargetDtype::F16,
        DtypeArg::Int8 => TargetDtype::Int8,
    };
    let out = to_mgw(&conv, dtype).map_err(|e| cli_err!("{e}"))?;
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
    crate::atomic_file::write(path, bytes).map_err(|e| cli_err!("cannot write {}: {e}", path.display()))
}
