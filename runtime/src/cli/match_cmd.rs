//! `matchgs match IMG0 IMG1 --weights M.mgw`: semi-dense matching of two images.
//!
//! Images are read as 8-bit grayscale and resized to the network size (see [`crate::image_io`]).
//! Every coordinate this command reports (stdout, `--json`, `--viz`) is a pixel position in the
//! original image, in the OpenCV convention (x right, y down, pixel centres at integer
//! coordinates): the core returns pixel positions of the network input (it applies the model's
//! `output.offset`), and [`image_io::to_original`] undoes the resize. `--dump` writes the
//! network-frame intermediates the parity tests compare, in the reference's raw frame.

use std::path::{Path, PathBuf};
use std::time::Instant;

use matchgs_core::{
    CoarseMatch, FineStage, GrayImage, Inspector, Match, MatchMode, MatchOptions, Model, Parallel, Phase, Refinement,
};
use matchgs_weights::{AlignedVec, WeightsFile};

use super::CliResult;
use crate::cli_err;
use crate::image_io::{self, Gray, Resize};
use crate::threads::ScopedThreads;
use crate::viz;
use matchgs_splat::npy;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    /// Dual-softmax confidence (upstream "full" model).
    Full,
    /// Raw similarity logit (upstream "opt" model).
    Opt,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FineArg {
    /// Only the rows of the fine feature maps that the matches' windows read.
    Sparse,
    /// Every row, as the reference computes them.
    Dense,
}

impl From<FineArg> for FineStage {
    fn from(a: FineArg) -> FineStage {
        match a {
            FineArg::Sparse => FineStage::Sparse,
            FineArg::Dense => FineStage::Dense,
        }
    }
}

#[derive(clap::Args)]
pub struct MatchArgs {
    /// First image (PNG or JPEG, any colour type; converted to grayscale).
    pub img0: PathBuf,
    /// Second image.
    pub img1: PathBuf,
    /// Weights file (.mgw, f32).
    #[arg(long)]
    pub weights: PathBuf,
    /// Coarse confidence: dual softmax (full) or raw logit (opt).
    #[arg(long, value_enum, default_value = "full")]
    pub mode: ModeArg,
    /// Coarse threshold (strictly greater). Default: the one stored in the weights for the mode.
    /// 0 keeps every mutual nearest neighbour.
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Coarse border cells removed. Default: the one stored in the weights.
    #[arg(long)]
    pub border: Option<u32>,
    /// Photometric sub-pixel refinement of the image-1 points after the network: the patch
    /// radius, 1 to 8 (7: a 15x15 patch), or none for the network's own positions (what the
    /// PyTorch reference computes).
    #[arg(long, default_value = "7", value_name = "RADIUS|none")]
    pub refine: String,
    /// How much of the fine feature maps to compute. The matches are bit-identical either way;
    /// the JSON's fine_fpn_work says what share of the dense work was done.
    #[arg(long, value_enum, default_value = "sparse")]
    pub fine: FineArg,
    /// Network input size: floor32 (default: floor each side to a multiple of 32), none (sides
    /// must be multiples of 32), WxH, or long=N (longer side N, then floor32).
    #[arg(long, default_value = "floor32")]
    pub resize: String,
    /// Threads (default: the number of cores). The matches are bit-identical for any count.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Write the matches and timings as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write a side-by-side PNG of the matches (coloured by confidence, or by --viz-homography /
    /// --viz-fundamental), with a legend.
    #[arg(long)]
    pub viz: Option<PathBuf>,
    /// Most matches --viz draws, picked evenly over image 0 (the most confident in each region).
    /// Default: one per 30x30 px of image 0, at most 300.
    #[arg(long)]
    pub viz_max: Option<usize>,
    /// Colour --viz by a known homography from image 0 to image 1 (a text file of 9 numbers,
    /// row-major, original pixel coordinates): green within --viz-threshold px, red beyond.
    #[arg(long, conflicts_with = "viz_fundamental")]
    pub viz_homography: Option<PathBuf>,
    /// Colour --viz by a known fundamental matrix (9 numbers, row-major, `p1^T F p0 = 0` in
    /// original pixel coordinates) by the symmetric epipolar distance.
    #[arg(long)]
    pub viz_fundamental: Option<PathBuf>,
    /// Inlier threshold in pixels for --viz-homography and --viz-fundamental.
    #[arg(long, default_value_t = 3.0)]
    pub viz_threshold: f32,
    /// Write .npy intermediates (network-input frame) into this directory.
    #[arg(long)]
    pub dump: Option<PathBuf>,
    /// With --dump, also write the L0 x L1 confidence matrix (conf_matrix.npy).
    #[arg(long)]
    pub dump_conf: bool,
    /// Untimed matches of the same pair to run first, on the same workspace, so that the
    /// reported timings are those of a warm, long-running process (as a robot's loop, or a
    /// benchmark's warm-up round) rather than including the workspace's first-touch page faults.
    #[arg(long, default_value_t = 0)]
    pub warmup: usize,
    /// Skip the check of the weights' CRC32C checksums (on by default; it reads the file once).
    #[arg(long)]
    pub no_verify: bool,
    /// Refuse to start when the estimated peak memory (workspace, decoded and resized images)
    /// exceeds this (e.g. 4G, none; default: half the machine's memory).
    #[arg(long, value_parser = super::limits::parse_bytes)]
    pub memory_limit: Option<u64>,
    /// Report each finished phase on stderr (default: only when stderr is a terminal and the
    /// network inputs exceed 1 megapixel together).
    #[arg(long)]
    pub progress: bool,
}

/// Most `--warmup` rounds.
pub const MAX_WARMUP: usize = 1000;
/// Most `--threads`.
pub const MAX_THREADS: usize = 4096;

/// Checks every option that needs no file (before anything is read or written): numbers finite
/// and in range, `--dump` a folder, `--resize` well-formed. Returns the parsed resize mode.
pub fn check_args(args: &MatchArgs) -> Result<Resize, super::CliError> {
    let resize: Resize = args.resize.parse().map_err(|e: String| cli_err!("{e}"))?;
    if let Resize::Exact(w, h) | Resize::Long(w @ h) = resize {
        let max = image_io::MAX_DECODE_SIDE as usize;
        if w > max || h > max {
            return Err(cli_err!("--resize {}: sides above {max} are not supported", args.resize));
        }
    }
    if args.dump_conf && args.dump.is_none() {
        return Err(cli_err!("--dump-conf needs --dump DIR"));
    }
    if !(args.viz_threshold.is_finite() && args.viz_threshold > 0.0) {
        return Err(cli_err!("--viz-threshold {}: must be a positive number of pixels", args.viz_threshold));
    }
    if let Some(t) = args.threshold {
        if !t.is_finite() {
            return Err(cli_err!("--threshold {t}: must be a finite number"));
        }
    }
    if args.viz_max == Some(0) {
        return Err(cli_err!("--viz-max 0: draw at least one match (or leave out --viz)"));
    }
    match args.threads {
        Some(0) => return Err(cli_err!("--threads must be at least 1")),
        Some(n) if n > MAX_THREADS => return Err(cli_err!("--threads {n}: at most {MAX_THREADS}")),
        _ => {}
    }
    if args.warmup > MAX_WARMUP {
        return Err(cli_err!("--warmup {}: at most {MAX_WARMUP}", args.warmup));
    }
    if let Some(d) = &args.dump {
        if d.exists() && !d.is_dir() {
            return Err(cli_err!(
                "--dump {}: this is an existing file; --dump takes a folder to write the .npy files into",
                d.display()
            ));
        }
    }
    for (flag, p) in [("--json", &args.json), ("--viz", &args.viz)] {
        if let Some(p) = p {
            if p.is_dir() {
                return Err(cli_err!("{flag} {}: this is a folder; {flag} takes a file name", p.display()));
            }
        }
    }
    Ok(resize)
}

/// What the reported coordinates are (printed, and recorded in `--json`).
pub(super) const COORDINATES: &str =
    "pixel positions in the original images, OpenCV convention: x right, y down, pixel centres at integer coordinates";

/// Records what `--dump`, `--json` and the summary need, and phase times.
struct Recorder {
    start: Instant,
    last: Instant,
    phases: Vec<(&'static str, f64)>,
    feat: [Vec<f32>; 2],
    l_c: [(usize, usize); 2],
    coarse: Vec<CoarseMatch>,
    w_c: (usize, usize),
    conf: Option<Vec<f32>>,
    /// The fine FPN's multiply-adds per image, `(computed, dense)`.
    fpn_work: [(u64, u64); 2],
    /// Print each finished phase on stderr.
    progress: bool,
}

impl Inspector for Recorder {
    fn coarse_features(&mut self, image: usize, feat: &[f32], l: usize, c: usize) {
        if let Some(slot) = self.feat.get_mut(image) {
            *slot = feat.to_vec();
            self.l_c[image] = (l, c);
        }
    }
    fn wants_conf_matrix(&self) -> bool {
        self.conf.is_some()
    }
    fn conf_rows(&mut self, _first_row: usize, rows: &[f32], _l1: usize) {
        if let Some(c) = &mut self.conf {
            c.extend_from_slice(rows);
        }
    }
    fn coarse_matches(&mut self, m: &[CoarseMatch], w0c: usize, w1c: usize) {
        self.coarse = m.to_vec();
        self.w_c = (w0c, w1c);
    }
    fn fine_fpn_work(&mut self, image: usize, computed: u64, dense: u64) {
        if let Some(w) = self.fpn_work.get_mut(image) {
            *w = (computed, dense);
        }
    }
    fn phase_done(&mut self, phase: Phase) {
        let now = Instant::now();
        let name = match phase {
            Phase::Backbone => "backbone",
            Phase::Transformer => "transformer",
            Phase::Head => "head",
            Phase::CoarseMatching => "coarse_matching",
            Phase::FineFpn => "fine_fpn",
            Phase::FineMatching => "fine_matching",
            Phase::Refinement => "refinement",
        };
        self.phases.push((name, now.duration_since(self.last).as_secs_f64() * 1e3));
        if self.progress {
            eprintln!(
                "match: {name} done ({:.1} s, {:.1} s in all)",
                now.duration_since(self.last).as_secs_f64(),
                now.duration_since(self.start).as_secs_f64()
            );
        }
        self.last = now;
    }
}

pub(super) struct Prepared {
    pub(super) path: PathBuf,
    pub(super) original: Gray,
    pub(super) net: Gray,
}

/// An image's bytes and sizes, read before any pixel is decoded.
pub(super) struct Sized {
    pub(super) path: PathBuf,
    bytes: Vec<u8>,
    size: (usize, usize),
    pub(super) net: (usize, usize),
}

pub(super) fn read_sized(path: &Path, resize: Resize) -> Result<Sized, super::CliError> {
    let bytes = std::fs::read(path).map_err(|e| cli_err!("cannot open image {}: {e}", path.display()))?;
    let (w, h) = image_io::dimensions(&bytes).map_err(|e| cli_err!("{}: {e}", path.display()))?;
    let max = image_io::MAX_DECODE_SIDE as usize;
    if w > max || h > max || (w * h) as u64 > image_io::MAX_DECODE_BYTES {
        return Err(cli_err!(
            "{}: cannot decode image: it is {w}x{h}; images above {max} pixels a side or {} MB decoded are refused",
            path.display(),
            image_io::MAX_DECODE_BYTES >> 20
        ));
    }
    let net = image_io::target_size(w, h, resize).map_err(|e| cli_err!("{}: {e}", path.display()))?;
    Ok(Sized { path: path.to_path_buf(), bytes, size: (w, h), net })
}

pub(super) fn prepare(s: Sized) -> Result<Prepared, super::CliError> {
    let original = image_io::decode_gray(&s.bytes).map_err(|e| cli_err!("{}: {e}", s.path.display()))?;
    if (original.width, original.height) != s.size {
        return Err(cli_err!("{}: the decoded size differs from the header's", s.path.display()));
    }
    let net = image_io::resize(&original, s.net.0, s.net.1);
    Ok(Prepared { path: s.path, original, net })
}

pub fn run(args: MatchArgs) -> CliResult {
    let t_start = Instant::now();
    let resize = check_args(&args)?;
    let bytes = AlignedVec::read_file(&args.weights)
        .map_err(|e| cli_err!("cannot read weights {}: {e}", args.weights.display()))?;
    let file = WeightsFile::parse(&bytes)
        .map_err(|e| cli_err!("{}: not a valid weights file: {e}", args.weights.display()))?;
    if !args.no_verify {
        file.verify_checksums().map_err(|e| {
            cli_err!(
                "{}: the weights are damaged: {e} (convert or download the file again; --no-verify skips this check)",
                args.weights.display()
            )
        })?;
    }
    let model = Model::from_weights(&file).map_err(|e| cli_err!("{}: {e}", args.weights.display()))?;
    let cfg = *model.config();
    if cfg.output_offset.is_none() {
        eprintln!(
            "warning: {} does not record its output frame (output.offset; files written before 2026-12-21): \
             assuming 0, upstream EfficientLoFTR's. A model trained by matchgs_train needs 3.5: \
             `matchgs convert {} FIXED.mgw --output-offset 3.5`",
            args.weights.display(),
            args.weights.display()
        );
    }
    let read_matrix = |p: &Path| -> Result<[f64; 9], super::CliError> {
        let text = std::fs::read_to_string(p).map_err(|e| cli_err!("cannot read {}: {e}", p.display()))?;
        viz::parse_matrix3(&text).map_err(|e| cli_err!("{}: {e}", p.display()))
    };
    let homography = args.viz_homography.as_deref().map(read_matrix).transpose()?;
    let fundamental = args.viz_fundamental.as_deref().map(read_matrix).transpose()?;

    let s0 = read_sized(&args.img0, resize)?;
    let s1 = read_sized(&args.img1, resize)?;
    let threads = args.threads.unwrap_or_else(ScopedThreads::available);
    let executor = ScopedThreads::new(threads);
    // Sizes and memory before any pixel is decoded or resized.
    let ws_len = matchgs_core::workspace_len_tasks(&cfg, (s0.net.1, s0.net.0), (s1.net.1, s1.net.0), executor.tasks())
        .map_err(|e| cli_err!("{} and {}: {e}", s0.path.display(), s1.path.display()))?;
    let peak = peak_memory(&args, ws_len, &s0, &s1);
    super::limits::check(
        &format!("matching {}x{} with {}x{}", s0.net.0, s0.net.1, s1.net.0, s1.net.1),
        peak,
        &format!(
            " (workspace {}, images and outputs {})",
            super::limits::human(ws_len as u64),
            super::limits::human(peak - ws_len as u64)
        ),
        super::limits::limit(args.memory_limit),
        "match smaller images (--resize long=N), or raise --memory-limit",
    )?;
    let net_pixels = s0.net.0 * s0.net.1 + s1.net.0 * s1.net.1;
    let progress = args.progress || (std::io::IsTerminal::is_terminal(&std::io::stderr()) && net_pixels > 1 << 20);
    if progress {
        eprintln!(
            "match: {}x{} and {}x{}, workspace {}, {threads} threads",
            s0.net.0,
            s0.net.1,
            s1.net.0,
            s1.net.1,
            super::limits::human(ws_len as u64)
        );
    }
    let p0 = prepare(s0)?;
    let p1 = prepare(s1)?;
    let t_loaded = Instant::now();

    let mode = match args.mode {
        ModeArg::Full => MatchMode::Full,
        ModeArg::Opt => MatchMode::Opt,
    };
    let mut opts = MatchOptions::from_config(&cfg, mode);
    if let Some(t) = args.threshold {
        opts.threshold = t;
    }
    if let Some(b) = args.border {
        opts.border_rm = b;
    }
    opts.refine = parse_refine(&args.refine)?;
    opts.fine = args.fine.into();
    let (n0, n1) = (&p0.net, &p1.net);
    let mut workspace = vec![0u8; ws_len];
    let capacity = (n0.height / 8) * (n0.width / 8);
    let mut out = vec![Match { x0: 0.0, y0: 0.0, x1: 0.0, y1: 0.0, confidence: 0.0, i: 0, j: 0 }; capacity];
    let g0 = GrayImage::new(&n0.pixels, n0.width, n0.height);
    let g1 = GrayImage::new(&n1.pixels, n1.width, n1.height);
    for _ in 0..args.warmup {
        model
            .match_pair_with(&g0, &g1, &opts, &mut workspace, &mut out, &mut matchgs_core::NoInspector, &executor)
            .map_err(|e| cli_err!("matching failed: {e}"))?;
    }
    let now = Instant::now();
    let mut rec = Recorder {
        start: now,
        last: now,
        phases: Vec::new(),
        feat: [Vec::new(), Vec::new()],
        l_c: [(0, 0); 2],
        coarse: Vec::new(),
        w_c: (0, 0),
        conf: if args.dump_conf { Some(Vec::new()) } else { None },
        fpn_work: [(0, 0); 2],
        progress,
    };
    let stats = model
        .match_pair_with(&g0, &g1, &opts, &mut workspace, &mut out, &mut rec, &executor)
        .map_err(|e| cli_err!("matching failed: {e}"))?;
    let match_ms = rec.start.elapsed().as_secs_f64() * 1e3;
    out.truncate(stats.written);

    // Pixel positions in the original images (the core's are in the network inputs).
    let lines: Vec<viz::Line> = out
        .iter()
        .map(|m| viz::Line {
            x0: image_io::to_original(m.x0, n0.width, p0.original.width),
            y0: image_io::to_original(m.y0, n0.height, p0.original.height),
            x1: image_io::to_original(m.x1, n1.width, p1.original.width),
            y1: image_io::to_original(m.y1, n1.height, p1.original.height),
            confidence: m.confidence,
        })
        .collect();
    let geometry = match (&homography, &fundamental) {
        (Some(h), _) => Some((viz::homography_errors(h, &lines), "homography")),
        (_, Some(f)) => Some((viz::epipolar_errors(f, &lines), "epipolar geometry")),
        _ => None,
    };

    if let Some(dir) = &args.dump {
        dump(dir, &rec, &out, cfg.output_offset())?;
    }
    if let Some(path) = &args.viz {
        ensure_parent(path)?;
        let colouring = match &geometry {
            Some((errors, what)) => {
                viz::Colouring::Geometry { errors: errors.clone(), threshold: args.viz_threshold, what }
            }
            None => viz::Colouring::Confidence { logits: mode == MatchMode::Opt },
        };
        let (w, h) = (p0.original.width, p0.original.height);
        let max_lines = args.viz_max.unwrap_or((w * h / 900).clamp(1, 300));
        viz::write_png(path, &p0.original, &p1.original, &lines, max_lines, &colouring).map_err(|e| cli_err!("{e}"))?;
    }
    let total_ms = t_start.elapsed().as_secs_f64() * 1e3;
    if let Some(path) = &args.json {
        let image_json = |p: &Prepared| {
            serde_json::json!({
                "path": p.path.display().to_string(),
                "width": p.original.width, "height": p.original.height,
                "network_width": p.net.width, "network_height": p.net.height,
            })
        };
        let matches: Vec<serde_json::Value> = out
            .iter()
            .zip(&lines)
            .enumerate()
            .map(|(k, (m, p))| {
                let mut v = serde_json::json!({
                    "x0": p.x0, "y0": p.y0, "x1": p.x1, "y1": p.y1,
                    "confidence": m.confidence, "i": m.i, "j": m.j,
                });
                if let Some((errors, _)) = &geometry {
                    v["geometry_error_px"] = errors[k].into();
                }
                v
            })
            .collect();
        let mut timings = serde_json::Map::new();
        timings.insert("load".into(), ((t_loaded - t_start).as_secs_f64() * 1e3).into());
        for (name, ms) in &rec.phases {
            timings.insert((*name).into(), (*ms).into());
        }
        timings.insert("match".into(), match_ms.into());
        timings.insert("total".into(), total_ms.into());
        let doc = serde_json::json!({
            "image0": image_json(&p0),
            "image1": image_json(&p1),
            "weights": args.weights.display().to_string(),
            "mode": match mode { MatchMode::Full => "full", MatchMode::Opt => "opt" },
            "threshold": opts.threshold,
            "border": opts.border_rm,
            "refine_radius": opts.refine.map_or(0, |r| r.radius),
            "fine": match opts.fine { FineStage::Sparse => "sparse", FineStage::Dense => "dense" },
            // null where the model computes its fine maps in the backbone (LoFTR: always dense).
            "fine_fpn_work": rec.fpn_work.map(|(c, d)| (d > 0).then(|| c as f64 / d as f64)),
            "coordinates": COORDINATES,
            "output_offset": cfg.output_offset(),
            "num_matches": out.len(),
            "matches": matches,
            "workspace_bytes": ws_len,
            "threads": threads,
            "timings_ms": timings,
        });
        let text = serde_json::to_string_pretty(&doc).map_err(|e| cli_err!("json: {e}"))?;
        ensure_parent(path)?;
        super::convert::write_atomically(path, text.as_bytes())?;
    }

    let phase_list: Vec<String> = rec.phases.iter().map(|(n, ms)| format!("{n} {ms:.0}")).collect();
    crate::outln!(
        "{} ({}x{} -> {}x{}) <-> {} ({}x{} -> {}x{}): {} matches, mode {}, threshold {}, border {}",
        p0.path.display(),
        p0.original.width,
        p0.original.height,
        n0.width,
        n0.height,
        p1.path.display(),
        p1.original.width,
        p1.original.height,
        n1.width,
        n1.height,
        out.len(),
        match mode {
            MatchMode::Full => "full",
            MatchMode::Opt => "opt",
        },
        opts.threshold,
        opts.border_rm
    );
    crate::outln!(
        "time: match {match_ms:.0} ms ({}), total {total_ms:.0} ms; workspace {:.1} MB",
        phase_list.join(", "),
        ws_len as f64 / 1e6
    );
    if let Some((errors, what)) = &geometry {
        let inliers = errors.iter().filter(|&&e| e < args.viz_threshold).count();
        crate::outln!("{inliers} of {} matches within {} px of the given {what}", errors.len(), args.viz_threshold);
    }
    if !lines.is_empty() {
        let shown = lines.len().min(3);
        crate::outln!("first {shown} matches, x0 y0 -> x1 y1 ({COORDINATES}):");
        for p in &lines[..shown] {
            crate::outln!("  {:.2} {:.2} -> {:.2} {:.2}", p.x0, p.y0, p.x1, p.y1);
        }
    }
    if out.is_empty() {
        eprintln!(
            "warning: no matches above threshold {} (mode {:?}); try a lower --threshold or --border 0",
            opts.threshold, args.mode
        );
    }
    Ok(())
}

/// The peak bytes of a match: the workspace, each image's encoded bytes, its decoded pixels (at most
/// 8 bytes each: 16-bit RGBA), its grayscale and network copies, the matches, the optional
/// confidence matrix of `--dump-conf` and the `--viz` picture.
fn peak_memory(args: &MatchArgs, ws_len: usize, s0: &Sized, s1: &Sized) -> u64 {
    let img = |s: &Sized| {
        let px = (s.size.0 * s.size.1) as u64;
        s.bytes.len() as u64 + px * 9 + (s.net.0 * s.net.1) as u64
    };
    let cells = |s: &Sized| ((s.net.0 / 8) * (s.net.1 / 8)) as u64;
    let mut total = ws_len as u64 + img(s0) + img(s1) + cells(s0) * 64;
    if args.dump_conf {
        total += cells(s0) * cells(s1) * 4;
    }
    if args.viz.is_some() {
        total += ((s0.size.0 + s1.size.0) * s0.size.1.max(s1.size.1) * 3) as u64;
    }
    total
}

/// Creates the parent directory of an output file (so `--viz out/matches.png` works on a fresh tree).
pub(super) fn ensure_parent(path: &Path) -> CliResult {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => {
            std::fs::create_dir_all(p).map_err(|e| cli_err!("cannot create {}: {e}", p.display()))
        }
        _ => Ok(()),
    }
}

/// Writes the `--dump` intermediates in the reference's raw network frame (the parity contract):
/// the fine points are the core's pixel positions less the model's `output_offset`.
fn dump(dir: &Path, rec: &Recorder, out: &[Match], offset: f32) -> CliResult {
    std::fs::create_dir_all(dir).map_err(|e| cli_err!("cannot create {}: {e}", dir.display()))?;
    let w =
        |name: &str, r: std::io::Result<()>| r.map_err(|e| cli_err!("cannot write {}: {e}", dir.join(name).display()));
    for k in 0..2 {
        let (l, c) = rec.l_c[k];
        let name = format!("feat_c{k}.npy");
        w(&name, npy::write(&dir.join(&name), &rec.feat[k], &[l, c]))?;
    }
    let m = out.len();
    let coarse = &rec.coarse[..m.min(rec.coarse.len())];
    let p0: Vec<f32> = coarse.iter().flat_map(|cm| cm.points(rec.w_c.0, rec.w_c.1)[..2].to_vec()).collect();
    let p1: Vec<f32> = coarse.iter().flat_map(|cm| cm.points(rec.w_c.0, rec.w_c.1)[2..].to_vec()).collect();
    w("mkpts0_c.npy", npy::write(&dir.join("mkpts0_c.npy"), &p0, &[m, 2]))?;
    w("mkpts1_c.npy", npy::write(&dir.join("mkpts1_c.npy"), &p1, &[m, 2]))?;
    let f0: Vec<f32> = out.iter().flat_map(|p| [p.x0 - offset, p.y0 - offset]).collect();
    let f1: Vec<f32> = out.iter().flat_map(|p| [p.x1 - offset, p.y1 - offset]).collect();
    w("mkpts0_f.npy", npy::write(&dir.join("mkpts0_f.npy"), &f0, &[m, 2]))?;
    w("mkpts1_f.npy", npy::write(&dir.join("mkpts1_f.npy"), &f1, &[m, 2]))?;
    let conf: Vec<f32> = out.iter().map(|p| p.confidence).collect();
    w("mconf.npy", npy::write(&dir.join("mconf.npy"), &conf, &[m]))?;
    let ii: Vec<i64> = out.iter().map(|p| p.i as i64).collect();
    let jj: Vec<i64> = out.iter().map(|p| p.j as i64).collect();
    w("i_ids.npy", npy::write(&dir.join("i_ids.npy"), &ii, &[m]))?;
    w("j_ids.npy", npy::write(&dir.join("j_ids.npy"), &jj, &[m]))?;
    if let Some(c) = &rec.conf {
        let (l0, l1) = (rec.l_c[0].0, rec.l_c[1].0);
        w("conf_matrix.npy", npy::write(&dir.join("conf_matrix.npy"), c, &[l0, l1]))?;
    }
    Ok(())
}

/// `--refine`: `none`, or a patch radius 1 ..= [`matchgs_core::refine::MAX_RADIUS`].
pub(super) fn parse_refine(s: &str) -> Result<Option<Refinement>, super::CliError> {
    if s == "none" {
        return Ok(None);
    }
    let max = matchgs_core::refine::MAX_RADIUS;
    match s.parse::<u8>() {
        Ok(r) if (1..=max).contains(&r) => Ok(Some(Refinement { radius: r, ..Refinement::DEFAULT })),
        _ => Err(cli_err!("--refine {s}: must be none or a patch radius from 1 to {max}")),
    }
}
