//! `matchgs inspect FILE`: header, config and tensor table of a `.mgw` file; with `--workspace
//! WxH`, the bytes `matchgs-core` needs to match pairs of that size, region by region.

use std::path::PathBuf;

use matchgs_weights::config::{Key, ASSUMABLE};
use matchgs_weights::{AlignedVec, LayerKind, WeightsFile};

use super::CliResult;
use crate::cli_err;

mod loftr;

#[derive(clap::Args)]
pub struct InspectArgs {
    /// The .mgw file.
    pub file: PathBuf,
    /// Skip the per-tensor CRC32C verification.
    #[arg(long)]
    pub no_verify: bool,
    /// Also print the workspace a pair of WxH images needs (sides multiples of 32), region by
    /// region: the memory a firmware reserves for this model besides the weights.
    #[arg(long, value_name = "WxH")]
    pub workspace: Option<String>,
    /// Tasks the workspace is sized for (`matchgs match --threads`).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

pub fn run(args: InspectArgs) -> CliResult {
    let mut out = String::new();
    let result = report(&args, &mut out);
    print_ignoring_closed_pipe(&out);
    result
}

/// Prints `text`; a reader that closed the pipe early (`| head`) is not an error.
pub fn print_ignoring_closed_pipe(text: &str) {
    use std::io::Write;
    let _ = std::io::stdout().lock().write_all(text.as_bytes());
}

fn report(args: &InspectArgs, out: &mut String) -> CliResult {
    use std::fmt::Write as _;
    // The report goes into `out` (writing to a String cannot fail).
    macro_rules! println {
        ($($t:tt)*) => { let _ = writeln!(out, $($t)*); };
    }
    let buf = AlignedVec::read_file(&args.file).map_err(|e| cli_err!("cannot read {}: {e}", args.file.display()))?;
    let file = WeightsFile::parse(&buf).map_err(|e| cli_err!("{}: {e}", args.file.display()))?;
    let h = file.header();
    println!("file            {}", args.file.display());
    println!("format          {}.{}", h.major, h.minor);
    println!("length          {} bytes", h.file_len);
    println!("flags           required {:#x}, optional {:#x}", h.flags_required, h.flags_optional);
    println!("tensors         {}", h.tensor_count);
    println!("data offset     {}", h.data_offset);
    println!("metadata crc32c {:#010x} (verified)", h.meta_crc);
    let c = file.config();
    println!("\nconfig");
    let layers: Vec<&str> = (0..c.layer_count as usize)
        .map(|i| match c.layer_kind(i) {
            LayerKind::SelfAttention => "self",
            LayerKind::CrossAttention => "cross",
        })
        .collect();
    let rows: Vec<(&str, String)> = vec![
        (Key::Arch.name(), format!("{:?}", c.arch)),
        ("backbone.blocks", format!("{:?}", c.backbone_blocks)),
        ("backbone.width", format!("{:?}", c.backbone_widths)),
        (Key::DModel.name(), c.d_model.to_string()),
        (Key::NHead.name(), c.nhead.to_string()),
        ("coarse.layers", layers.join(",")),
        (Key::AggSize0.name(), c.agg_size0.to_string()),
        (Key::AggSize1.name(), c.agg_size1.to_string()),
        (Key::MlpHidden.name(), c.mlp_hidden.to_string()),
        (Key::Rope.name(), c.rope.to_string()),
        ("coarse.npe", format!("{:?}", c.npe)),
        (Key::FineWindow.name(), c.fine_window.to_string()),
        (Key::RegressSliceDim.name(), c.regress_slice_dim.to_string()),
        (Key::RegressTemperature.name(), c.regress_temperature.to_string()),
        (Key::FineCentredWindow.name(), c.fine_centred_window.to_string()),
        (Key::FineMutualPick.name(), c.fine_mutual_pick.to_string()),
        (Key::DsmaxTemperature.name(), c.dsmax_temperature.to_string()),
        (Key::Threshold.name(), c.threshold.to_string()),
        (Key::OptThreshold.name(), c.opt_threshold.to_string()),
        (Key::BorderRm.name(), c.border_rm.to_string()),
        (
            "head",
            match c.head {
                Some(h) => format!(
                    "transformed {} (d2 {}), hidden {}, embed {}",
                    h.transformed_dim, h.d2, h.hidden_dim, h.embed_dim
                ),
                None => "none".into(),
            },
        ),
        (
            Key::OutputOffset.name(),
            match c.output_offset {
                Some(o) => format!("{o} (pixel position = raw network output + {o}, OpenCV convention)"),
                None => "not recorded (an older file): assumed 0, upstream's frame; \
                         `matchgs convert IN.mgw OUT.mgw --output-offset X` records it"
                    .into(),
            },
        ),
    ];
    let rows = if c.arch == matchgs_weights::Arch::Loftr {
        loftr::rows(c).into_iter().chain(rows.into_iter().filter(|r| r.0 == Key::OutputOffset.name())).collect()
    } else {
        rows
    };
    let assumed_key = |name: &str| match name {
        "coarse.layers" => Some(Key::LayerKinds),
        loftr::FINE_LAYERS => Some(Key::LoftrFineLayerKinds),
        "coarse.npe" => Some(Key::Npe0),
        "head" => Some(Key::HeadD2),
        n => ASSUMABLE.iter().copied().find(|k| k.name() == n),
    };
    for (k, v) in rows {
        let mark = if assumed_key(k).is_some_and(|key| c.is_assumed(key)) { "  (assumed by convert)" } else { "" };
        println!("  {k:<26} {v}{mark}");
    }
    println!("\n{:<52} {:<5} {:<18} {:>10}  crc32c", "tensor", "dtype", "shape", "bytes");
    let mut bad = 0usize;
    let mut total = 0usize;
    for t in file.tensors() {
        let t = t.map_err(|e| cli_err!("{}: {e}", args.file.display()))?;
        let status = if args.no_verify {
            "not checked"
        } else if t.verify().is_ok() {
            "ok"
        } else {
            bad += 1;
            "MISMATCH"
        };
        total += t.byte_len();
        println!(
            "{:<52} {:<5} {:<18} {:>10}  {status}",
            t.name,
            t.data.dtype().name(),
            format!("{:?}", t.shape.dims()),
            t.byte_len()
        );
    }
    println!("{} tensors, {total} bytes of data", file.tensor_count());
    if bad > 0 {
        return Err(cli_err!("{}: {bad} tensor(s) fail their CRC32C check", args.file.display()));
    }
    if let Some(size) = &args.workspace {
        workspace_report(c, size, args.threads, out)?;
    }
    Ok(())
}

/// The workspace of a `size` pair on `tasks` tasks: the total, and for EfficientLoFTR files the
/// persistent regions and each phase's scratch (the phases share one region, the largest).
fn workspace_report(c: &matchgs_weights::ModelConfig, size: &str, tasks: usize, out: &mut String) -> CliResult {
    use std::fmt::Write as _;
    let (w, h) = size
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
        .ok_or_else(|| cli_err!("--workspace {size}: expected WxH, e.g. 640x480"))?;
    let mb = |b: usize| b as f64 / 1e6;
    let total =
        matchgs_core::workspace_len_tasks(c, (h, w), (h, w), tasks).map_err(|e| cli_err!("--workspace {size}: {e}"))?;
    let _ = writeln!(out, "\nworkspace for a {w}x{h} pair, {tasks} task(s): {total} bytes ({:.1} MB)", mb(total));
    if c.arch == matchgs_weights::Arch::Loftr {
        return Ok(());
    }
    let stream = |slots: usize| matchgs_core::stream_workspace_len(c, (h, w), slots, tasks).ok();
    if let (Some(one), Some(two)) = (stream(1), stream(2)) {
        let _ = writeln!(
            out,
            "  a stream (matchgs_core::Stream) of K frames: {:.1} MB + K x {:.1} MB",
            mb(one - (two - one)),
            mb(two - one)
        );
    }
    let plan = matchgs_core::Plan::new(c, [(h, w), (h, w)], tasks).map_err(|e| cli_err!("--workspace {size}: {e}"))?;
    let persistent = plan.persistent_split().map_err(|e| cli_err!("{e}"))?;
    let scratch = plan.scratch_bytes().map_err(|e| cli_err!("{e}"))?;
    let _ = writeln!(out, "  persistent, for the whole call:");
    for (name, bytes) in persistent {
        let _ = writeln!(out, "    {name:<44} {:>8.1} MB", mb(bytes));
    }
    let largest = scratch.iter().map(|p| p.1).max().unwrap_or(0);
    let _ = writeln!(out, "  scratch, one region the phases use in turn ({:.1} MB, the largest):", mb(largest));
    for (name, bytes) in scratch {
        let _ = writeln!(out, "    {name:<44} {:>8.1} MB", mb(bytes));
    }
    Ok(())
}
