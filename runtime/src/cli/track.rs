//! `matchgs track FRAME... --weights M.mgw`: a frame sequence matched the way a robot does it,
//! each frame against the previous one and against the kept keyframes, every frame's backbone
//! computed once ([`matchgs_core::Stream`]; the matches are those `matchgs match` gives each
//! pair).
//!
//! Keyframes: frame 0 is the first; every `--keyframe-every N` frames the current frame becomes
//! a keyframe, replacing the oldest once `--keyframes K` are kept. One JSON line per pair goes to
//! `--jsonl` (frame indices, paths, matches in the original images' pixel positions, times), and
//! the summary (frames per second, median times) to stdout.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use matchgs_core::{GrayImage, Match, MatchMode, MatchOptions, Model, NoInspector, Parallel, Stream};
use matchgs_weights::{AlignedVec, WeightsFile};

use super::match_cmd::{ensure_parent, parse_refine, prepare, read_sized, FineArg, Prepared, COORDINATES, MAX_THREADS};
use super::CliResult;
use crate::cli_err;
use crate::image_io::{self, Resize};
use crate::threads::ScopedThreads;

/// Most keyframes (the stream also holds the previous and the current frame).
pub const MAX_KEYFRAMES: usize = matchgs_core::stream::MAX_SLOTS - 2;

#[derive(clap::Args)]
pub struct TrackArgs {
    /// The frames, in order: image files, or one directory (its PNG, JPEG and PGM files, sorted
    /// by name).
    #[arg(required = true)]
    pub frames: Vec<PathBuf>,
    /// The .mgw weights (EfficientLoFTR architecture).
    #[arg(long)]
    pub weights: PathBuf,
    /// Keyframes kept besides the previous frame, 0 ..= 14.
    #[arg(long, default_value_t = 1)]
    pub keyframes: usize,
    /// A new keyframe every N frames.
    #[arg(long, default_value_t = 10)]
    pub keyframe_every: usize,
    /// Network input size, as `matchgs match --resize` (every frame must give the same size).
    #[arg(long, default_value = "floor32")]
    pub resize: String,
    /// Coarse threshold (strictly greater). Default: the one stored in the weights.
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Photometric refinement patch radius 1 ..= 8, or none.
    #[arg(long, default_value = "7", value_name = "RADIUS|none")]
    pub refine: String,
    /// How much of the fine feature maps to compute (the matches are the same).
    #[arg(long, value_enum, default_value = "sparse")]
    pub fine: FineArg,
    /// Threads (default: the number of cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Write one JSON line per matched pair here.
    #[arg(long)]
    pub jsonl: Option<PathBuf>,
}

pub fn check_args(args: &TrackArgs) -> CliResult {
    args.resize.parse::<Resize>().map_err(|e: String| cli_err!("{e}"))?;
    if args.keyframes > MAX_KEYFRAMES {
        return Err(cli_err!("--keyframes {}: at most {MAX_KEYFRAMES}", args.keyframes));
    }
    if args.keyframe_every == 0 {
        return Err(cli_err!("--keyframe-every must be at least 1"));
    }
    if let Some(t) = args.threshold {
        if !t.is_finite() {
            return Err(cli_err!("--threshold {t}: must be a finite number"));
        }
    }
    match args.threads {
        Some(0) => return Err(cli_err!("--threads must be at least 1")),
        Some(n) if n > MAX_THREADS => return Err(cli_err!("--threads {n}: at most {MAX_THREADS}")),
        _ => {}
    }
    parse_refine(&args.refine)?;
    Ok(())
}

/// The frame paths: the arguments, or the images of a single directory argument, sorted.
fn frame_paths(args: &TrackArgs) -> Result<Vec<PathBuf>, super::CliError> {
    if let [dir] = &args.frames[..] {
        if dir.is_dir() {
            let v = image_io::images_in(dir).map_err(|e| cli_err!("{e}"))?;
            if v.len() < 2 {
                return Err(cli_err!("{}: needs at least two images", dir.display()));
            }
            return Ok(v);
        }
    }
    if args.frames.len() < 2 {
        return Err(cli_err!("track needs at least two frames"));
    }
    Ok(args.frames.clone())
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

pub fn run(args: TrackArgs) -> CliResult {
    check_args(&args)?;
    let resize: Resize = args.resize.parse().map_err(|e: String| cli_err!("{e}"))?;
    let paths = frame_paths(&args)?;
    let bytes = AlignedVec::read_file(&args.weights)
        .map_err(|e| cli_err!("cannot read weights {}: {e}", args.weights.display()))?;
    let file = WeightsFile::parse(&bytes)
        .map_err(|e| cli_err!("{}: not a valid weights file: {e}", args.weights.display()))?;
    let model = Model::from_weights(&file).map_err(|e| cli_err!("{}: {e}", args.weights.display()))?;
    let cfg = *model.config();
    let mut opts = MatchOptions::from_config(&cfg, MatchMode::Full);
    if let Some(t) = args.threshold {
        opts.threshold = t;
    }
    opts.refine = parse_refine(&args.refine)?;
    opts.fine = args.fine.into();
    let mut first_sized = Some(read_sized(&paths[0], resize)?);
    let (w, h) = first_sized.as_ref().map_or((0, 0), |s| s.net);
    let threads = args.threads.unwrap_or_else(ScopedThreads::available);
    let par = ScopedThreads::new(threads);
    let slots = args.keyframes + 2;
    let ws_len = matchgs_core::stream_workspace_len(&cfg, (h, w), slots, par.tasks())
        .map_err(|e| cli_err!("{}: {e}", paths[0].display()))?;
    let mut workspace = vec![0u8; ws_len];
    let mut stream = Stream::new(&model, (h, w), slots, par.tasks(), &mut workspace).map_err(|e| cli_err!("{e}"))?;
    let mut jsonl = match &args.jsonl {
        Some(p) => {
            ensure_parent(p)?;
            Some(std::io::BufWriter::new(
                std::fs::File::create(p).map_err(|e| cli_err!("cannot create {}: {e}", p.display()))?,
            ))
        }
        None => None,
    };
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; (h / 8) * (w / 8)];
    // Slots 0 .. K: keyframes (with the frame each holds); K, K + 1: previous and current.
    let mut keys: Vec<(usize, usize)> = Vec::new();
    let mut frames: Vec<Prepared> = Vec::new();
    let (mut frame_ms, mut pairs) = (Vec::new(), 0usize);
    let t_all = Instant::now();
    for (k, path) in paths.iter().enumerate() {
        let s =
            if k == 0 { first_sized.take().ok_or_else(|| cli_err!("first frame"))? } else { read_sized(path, resize)? };
        if s.net != (w, h) {
            return Err(cli_err!(
                "{}: gives a {}x{} network input, the first frame {w}x{h}: every frame needs the same size",
                path.display(),
                s.net.0,
                s.net.1
            ));
        }
        let p = prepare(s)?;
        let t = Instant::now();
        let cur = args.keyframes + k % 2;
        let g = GrayImage::new(&p.net.pixels, w, h);
        stream.put(cur, &g, &par).map_err(|e| cli_err!("{}: {e}", path.display()))?;
        let mut against: Vec<(usize, usize)> = Vec::new();
        if k > 0 {
            against.push((args.keyframes + (k - 1) % 2, k - 1));
        }
        against.extend(keys.iter().copied().filter(|&(_, f)| k > 0 && f + 1 != k));
        let mut lines = Vec::new();
        for (slot, f0) in against {
            let t_pair = Instant::now();
            let st = stream
                .match_frames(slot, cur, &opts, &mut out, &mut NoInspector, &par)
                .map_err(|e| cli_err!("frames {f0} and {k}: {e}"))?;
            pairs += 1;
            if jsonl.is_some() {
                lines.push(pair_json(&frames[f0], &p, f0, k, &out[..st.written], t_pair.elapsed().as_secs_f64() * 1e3));
            }
        }
        // Keep this frame as a keyframe: its slot copied, the backbone not run again.
        if args.keyframes > 0 && k % args.keyframe_every == 0 {
            let slot =
                if keys.len() < args.keyframes { keys.len() } else { (k / args.keyframe_every) % args.keyframes };
            stream.copy_slot(cur, slot, &par).map_err(|e| cli_err!("{}: {e}", path.display()))?;
            match keys.iter_mut().find(|(s, _)| *s == slot) {
                Some(e) => e.1 = k,
                None => keys.push((slot, k)),
            }
        }
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if k > 0 {
            frame_ms.push(ms);
        }
        if let Some(wr) = &mut jsonl {
            for l in lines {
                writeln!(wr, "{l}").map_err(|e| cli_err!("cannot write --jsonl: {e}"))?;
            }
        }
        crate::outln!("frame {k} {}: {ms:.0} ms", path.display());
        frames.push(p);
    }
    if let Some(mut wr) = jsonl {
        wr.flush().map_err(|e| cli_err!("cannot write --jsonl: {e}"))?;
    }
    let med = median(&mut frame_ms);
    crate::outln!(
        "{} frames at {w}x{h}, {pairs} pairs, {threads} threads, {} keyframe(s): median {med:.0} ms a frame ({:.2} frames/s), {:.1} s in all; workspace {}",
        paths.len(),
        args.keyframes,
        1e3 / med,
        t_all.elapsed().as_secs_f64(),
        super::limits::human(ws_len as u64)
    );
    Ok(())
}

/// One pair's JSON line, the matches in the original images' pixel positions.
fn pair_json(p0: &Prepared, p1: &Prepared, f0: usize, f1: usize, m: &[Match], ms: f64) -> String {
    let (n0, n1) = (&p0.net, &p1.net);
    let matches: Vec<serde_json::Value> = m
        .iter()
        .map(|m| {
            serde_json::json!({
                "x0": image_io::to_original(m.x0, n0.width, p0.original.width),
                "y0": image_io::to_original(m.y0, n0.height, p0.original.height),
                "x1": image_io::to_original(m.x1, n1.width, p1.original.width),
                "y1": image_io::to_original(m.y1, n1.height, p1.original.height),
                "confidence": m.confidence,
            })
        })
        .collect();
    serde_json::json!({
        "frame0": f0,
        "frame1": f1,
        "image0": p0.path.display().to_string(),
        "image1": p1.path.display().to_string(),
        "coordinates": COORDINATES,
        "num_matches": m.len(),
        "matches": matches,
        "match_ms": ms,
    })
    .to_string()
}
