//! `matchgs datagen synth | render | run | ...`: the splat data generator (eval, verify and stats are in
//! `dataset_report`, mesh2splat, library and compose in their own modules)
//! (docs/datagen.md). Every numeric option is checked, and the memory estimated against
//! `--memory-limit`, before any work or file write (docs/reliability.md).

use std::path::{Path, PathBuf};
use std::time::Instant;

use super::CliResult;
use crate::cli_err;
use matchgs_splat::appearance::AppearanceConfig;
use matchgs_splat::camera::{self, to_cameras_json};
use matchgs_splat::dataset::{self, DatasetConfig, RunOptions};
use matchgs_splat::image_io::{write_atomic, Rgb8, Texture};
use matchgs_splat::render::{DepthMode, RenderOptions, Renderer};
use matchgs_splat::scene::Scene;
use matchgs_splat::synth::{self, SynthConfig};
use matchgs_splat::views::CheckReference;
use matchgs_splat::{ply, SplatError};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DepthArg {
    Alpha,
    Dominant,
    Plane,
}

impl From<DepthArg> for DepthMode {
    fn from(d: DepthArg) -> DepthMode {
        match d {
            DepthArg::Alpha => DepthMode::Alpha,
            DepthArg::Dominant => DepthMode::Dominant,
            DepthArg::Plane => DepthMode::Plane,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ReferenceArg {
    Train,
    Candidates,
}

#[derive(clap::Subcommand)]
pub enum DatagenCommand {
    /// Write a procedural scene (Gaussians on textured planes, boxes and a sphere) with its cameras
    /// and exact geometry: OUT/scene.ply, OUT/cameras.json, OUT/geometry.json.
    Synth(SynthArgs),
    /// Render one view: OUT/color.png, OUT/depth.npy, OUT/normal.npy, OUT/alpha.npy.
    Render(RenderArgs),
    /// Produce (or resume) a whole dataset.
    Run(Box<RunArgs>),
    /// Table I metrics of a dataset (and errors against exact geometry for procedural scenes).
    Eval(super::dataset_report::EvalArgs),
    /// Check a whole dataset: every file against manifest.json (size, CRC-32), its structure, no
    /// stray or temporary files. Exit status 0 only for a finished, intact dataset.
    Verify(super::dataset_report::VerifyArgs),
    /// Histograms (overlap, rotation, scale ratio, depth, texture sources) as PNG plots with
    /// stats.json, and a labelled contact sheet, of one or many finished datasets.
    Stats(super::dataset_report::StatsArgs),
    /// Convert a textured triangle mesh (.obj with .mtl, .gltf, .glb) to a 3DGS PLY of plane
    /// Gaussians tiling its surfaces at a chosen pixel footprint.
    Mesh2splat(super::mesh2splat::Mesh2SplatArgs),
    /// Index an asset library (furniture models, textures, photographs, with their licences)
    /// into ASSETS/library.json.
    Library(super::compose::LibraryArgs),
    /// Compose an indoor or outdoor scene from an indexed asset library: OUT/scene.ply,
    /// OUT/cameras.json (a trajectory), OUT/sources.json (every file used and its licence).
    Compose(super::compose::ComposeArgs),
}

/// Most worker threads accepted by `--threads`.
pub const MAX_THREADS: usize = 4096;

fn parse_memory_limit(s: &str) -> Result<u64, String> {
    super::limits::parse_bytes(s)
}

#[derive(clap::Args)]
pub struct SynthArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Approximate number of Gaussians.
    #[arg(long, default_value_t = 200_000)]
    pub gaussians: usize,
    /// Training cameras (a ring inside the room).
    #[arg(long, default_value_t = 24)]
    pub views: usize,
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Focal length as a fraction of the width.
    #[arg(long, default_value_t = 0.8)]
    pub focal: f64,
    #[arg(long, default_value_t = 3)]
    pub sh_degree: u32,
    /// Standard deviation of the (random) higher SH bands.
    #[arg(long, default_value_t = 0.0)]
    pub sh_noise: f64,
    /// Tangential Gaussian scale in units of the point spacing.
    #[arg(long, default_value_t = 1.25)]
    pub overlap: f64,
    /// Normal scale / tangential scale.
    #[arg(long, default_value_t = 0.02)]
    pub flatness: f64,
    #[arg(long, default_value_t = 0.99)]
    pub opacity: f64,
    /// Texture photographs (repeatable); default: the bundled scikit-image photographs.
    #[arg(long)]
    pub texture: Vec<PathBuf>,
    /// World size of one texture repeat.
    #[arg(long, default_value_t = 4.0)]
    pub texture_size: f64,
    /// Leave out the sphere (planes and boxes only: plane depth is then exact).
    #[arg(long)]
    pub no_sphere: bool,
    /// Largest plane-depth curvature bias σ²κ on curved surfaces, in pixels seen from the nearest
    /// camera: sizes their Gaussians (0: the same size everywhere).
    #[arg(long, default_value_t = 0.05)]
    pub curvature_bias_px: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Refuse to start above this estimated memory (e.g. 16G; default: half the machine's memory).
    #[arg(long, value_parser = parse_memory_limit)]
    pub memory_limit: Option<u64>,
}

#[derive(clap::Args)]
pub struct RenderArgs {
    /// The 3DGS PLY.
    #[arg(long)]
    pub scene: PathBuf,
    /// cameras.json, or a COLMAP model folder (cameras/images .bin or .txt).
    #[arg(long)]
    pub cameras: PathBuf,
    /// Camera index (in file order for cameras.json, by image name for COLMAP).
    #[arg(long, default_value_t = 0)]
    pub view: usize,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "plane")]
    pub depth: DepthArg,
    /// τ of the dominant depth.
    #[arg(long, default_value_t = 0.5)]
    pub tau: f32,
    /// Resolution factor.
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Background colour: three values R G B in [0, 1].
    #[arg(long, value_delimiter = ',', num_args = 3, default_values_t = [0.0, 0.0, 0.0])]
    pub background: Vec<f32>,
    /// Write the raw depth (no validity mask).
    #[arg(long)]
    pub raw_depth: bool,
    #[arg(long)]
    pub antialias: bool,
    /// Worker threads (0: all).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Refuse to start above this estimated memory (e.g. 16G; default: half the machine's memory).
    #[arg(long, value_parser = parse_memory_limit)]
    pub memory_limit: Option<u64>,
}

#[derive(clap::Args)]
pub struct RunArgs {
    #[arg(long)]
    pub scene: PathBuf,
    #[arg(long)]
    pub cameras: PathBuf,
    /// Dataset folder (created; re-running resumes).
    #[arg(long)]
    pub out: PathBuf,
    /// Exact geometry of a procedural scene (geometry.json from `synth`), recorded for `eval`.
    #[arg(long)]
    pub geometry: Option<PathBuf>,
    /// Resolution factor applied to the training cameras.
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Novel views per training view.
    #[arg(long, default_value_t = 1)]
    pub novel_per_view: usize,
    /// Candidates tried per novel view.
    #[arg(long, default_value_t = 8)]
    pub max_tries: usize,
    #[arg(long, default_value_t = 45.0)]
    pub max_rotation: f64,
    /// Maximum centre displacement as a fraction of the mean training translation.
    #[arg(long, default_value_t = 0.3)]
    pub translation_factor: f64,
    #[arg(long, default_value_t = 0.85)]
    pub focal_min: f64,
    #[arg(long, default_value_t = 1.25)]
    pub focal_max: f64,
    /// Resolution factor of the pre-rendering check.
    #[arg(long, default_value_t = 0.25)]
    pub check_scale: f64,
    /// Rejection threshold of the check, in standard deviations.
    #[arg(long, default_value_t = 2.0)]
    pub check_sigma: f64,
    /// Population defining the check's mean and σ.
    #[arg(long, value_enum, default_value = "train")]
    pub check_reference: ReferenceArg,
    /// τ_α of the check's valid-pixel fraction.
    #[arg(long, default_value_t = 0.5)]
    pub tau_alpha: f64,
    /// τ_D of the check's near-pixel fraction, as a fraction of the scene extent.
    #[arg(long, default_value_t = 0.05)]
    pub tau_near: f64,
    /// Depth stored in depths/.
    #[arg(long, value_enum, default_value = "plane")]
    pub depth: DepthArg,
    /// τ of the dominant depth.
    #[arg(long, default_value_t = 0.5)]
    pub tau: f32,
    /// Minimum alpha of a pixel with depth.
    #[arg(long, default_value_t = 0.9)]
    pub alpha_min: f64,
    /// Minimum |Σ w n| / Σ w of a pixel with depth.
    #[arg(long, default_value_t = 0.9)]
    pub coherence_min: f64,
    /// Maximum angle (degrees) between the normal and the viewing ray of a pixel with depth.
    #[arg(long, default_value_t = 80.0)]
    pub grazing_max: f64,
    /// Relative depth-consistency ε of ground-truth matches.
    #[arg(long, default_value_t = 0.05)]
    pub gt_eps: f64,
    #[arg(long, default_value_t = 0.05)]
    pub covisibility_min: f64,
    #[arg(long, default_value_t = 0.1)]
    pub overlap_min: f64,
    #[arg(long, default_value_t = 0.9)]
    pub overlap_max: f64,
    /// Pairs per view at most.
    #[arg(long, default_value_t = 4)]
    pub pairs_per_view: usize,
    /// Skip the Gaussian feature export.
    #[arg(long)]
    pub no_features: bool,
    /// Finest voxel size (default: 1/256 of the scene's largest side).
    #[arg(long)]
    pub voxel_size: Option<f64>,
    /// Also store alpha-blended, dominant and plane depth (`depths_<kind>/`).
    #[arg(long)]
    pub all_depths: bool,
    /// Also store normals/ and alpha/.
    #[arg(long)]
    pub extras: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Change the appearance between views: lighting states (sun or point light, with shadows),
    /// exposure, white balance, gamma, blur and sensor noise, drawn per view (docs/datagen.md).
    #[arg(long)]
    pub appearance: bool,
    /// Lighting states per dataset (default 4).
    #[arg(long)]
    pub light_states: Option<usize>,
    /// Range of the ambient term, A,B in [0, 1] (default 0.25,0.5).
    #[arg(long, value_name = "A,B", value_parser = parse_pair)]
    pub ambient_range: Option<[f64; 2]>,
    /// Exposure gain range, drawn log-uniformly (default 0.7,1.8).
    #[arg(long, value_name = "A,B", value_parser = parse_pair)]
    pub exposure_range: Option<[f64; 2]>,
    /// Red and blue gains relative to green are exp(U(-w, w)) (default 0.15).
    #[arg(long)]
    pub white_balance: Option<f64>,
    /// Gamma exponent range, drawn log-uniformly (default 0.8,1.25).
    #[arg(long, value_name = "A,B", value_parser = parse_pair)]
    pub gamma_range: Option<[f64; 2]>,
    /// Largest Gaussian blur sigma in pixels (default 1).
    #[arg(long)]
    pub blur_max: Option<f64>,
    /// Largest shot-noise level on the [0, 1] scale; read noise up to a quarter of it (default 0.03).
    #[arg(long)]
    pub noise_max: Option<f64>,
    /// Side of a shadow map in pixels (default 1024).
    #[arg(long)]
    pub shadow_map_size: Option<u32>,
    /// Lighting without shadows.
    #[arg(long)]
    pub no_shadows: bool,
    #[arg(long, value_delimiter = ',', num_args = 3, default_values_t = [0.0, 0.0, 0.0])]
    pub background: Vec<f32>,
    #[arg(long)]
    pub antialias: bool,
    /// Worker threads (0: all).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Render only the i-th of n blocks of views, e.g. 3/16 (then run once more without it).
    #[arg(long)]
    pub shard: Option<String>,
    /// Render only views A..B (half-open).
    #[arg(long)]
    pub views: Option<String>,
    /// Stop after rendering (no pairs stage).
    #[arg(long)]
    pub views_only: bool,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
    /// Refuse to start above this estimated peak memory (e.g. 16G, none; default: half the
    /// machine's memory).
    #[arg(long, value_parser = parse_memory_limit)]
    pub memory_limit: Option<u64>,
}

pub fn run(cmd: DatagenCommand) -> CliResult {
    match cmd {
        DatagenCommand::Synth(a) => synth_cmd(a),
        DatagenCommand::Render(a) => render_cmd(a),
        DatagenCommand::Run(a) => run_cmd(*a),
        DatagenCommand::Eval(a) => super::dataset_report::eval_cmd(a),
        DatagenCommand::Verify(a) => super::dataset_report::verify_cmd(a),
        DatagenCommand::Stats(a) => super::dataset_report::stats_cmd(a),
        DatagenCommand::Mesh2splat(a) => super::mesh2splat::run(a),
        DatagenCommand::Library(a) => super::compose::library(a),
        DatagenCommand::Compose(a) => super::compose::run(a),
    }
}

/// The argument checks of a `datagen` command that need no input file (see [`super::check`]).
pub fn check(cmd: &DatagenCommand) -> CliResult {
    match cmd {
        DatagenCommand::Synth(a) => synth_config(a).map(|_| ()),
        DatagenCommand::Render(a) => check_render_args(a),
        DatagenCommand::Run(a) => run_config(a).map(|_| ()),
        DatagenCommand::Eval(a) => super::dataset_report::check_eval_args(a),
        DatagenCommand::Verify(_) => Ok(()),
        DatagenCommand::Stats(a) => super::dataset_report::check_stats_args(a),
        DatagenCommand::Mesh2splat(a) => super::mesh2splat::check(a),
        DatagenCommand::Library(_) => Ok(()),
        DatagenCommand::Compose(a) => super::compose::check(a),
    }
}

fn check_threads(threads: usize) -> CliResult {
    if threads > MAX_THREADS {
        return Err(cli_err!("--threads {threads}: at most {MAX_THREADS} (0: all cores)"));
    }
    Ok(())
}

/// The synth configuration of `a`, every value checked (no I/O).
pub fn synth_config(a: &SynthArgs) -> Result<SynthConfig, super::CliError> {
    let cfg = SynthConfig {
        gaussians: a.gaussians,
        views: a.views,
        width: a.width,
        height: a.height,
        focal: a.focal,
        sh_degree: a.sh_degree,
        sh_noise: a.sh_noise,
        overlap: a.overlap,
        flatness: a.flatness,
        opacity: a.opacity,
        texture_size: a.texture_size,
        sphere: !a.no_sphere,
        curvature_bias_px: a.curvature_bias_px,
        seed: a.seed,
    };
    cfg.validate().map_err(e)?;
    Ok(cfg)
}

pub(super) fn e(e: SplatError) -> super::CliError {
    super::CliError(e.0)
}

fn mkdir(p: &Path) -> CliResult {
    std::fs::create_dir_all(p).map_err(|er| cli_err!("cannot create {}: {er}", p.display()))
}

fn synth_cmd(a: SynthArgs) -> CliResult {
    let cfg = synth_config(&a)?;
    super::limits::check(
        &format!("synth --gaussians {}", cfg.gaussians),
        cfg.memory_estimate(),
        &format!(" ({} bytes per Gaussian)", SynthConfig::BYTES_PER_GAUSSIAN),
        super::limits::limit(a.memory_limit),
        "use fewer --gaussians, or raise --memory-limit",
    )?;
    let textures = if a.texture.is_empty() {
        None
    } else {
        Some(a.texture.iter().map(|p| Texture::load(p)).collect::<Result<Vec<_>, _>>().map_err(e)?)
    };
    let t0 = Instant::now();
    let s = synth::room(&cfg, textures).map_err(e)?;
    mkdir(&a.out)?;
    ply::write(&a.out.join("scene.ply"), &s.gaussians).map_err(e)?;
    write_atomic(&a.out.join("cameras.json"), to_cameras_json(&s.cameras).as_bytes()).map_err(e)?;
    let geo = serde_json::to_string_pretty(&s.geometry).map_err(|er| cli_err!("{er}"))?;
    write_atomic(&a.out.join("geometry.json"), geo.as_bytes()).map_err(e)?;
    crate::outln!(
        "wrote {} Gaussians (SH degree {}) and {} cameras to {} in {:.1} s",
        s.gaussians.len(),
        s.gaussians.sh_degree,
        s.cameras.len(),
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    let planar = (0..s.geometry.surfaces.len())
        .filter(|&k| !s.geometry.is_curved(k))
        .map(|k| s.sizing.sigmas[k])
        .fold(0.0, f64::max);
    crate::outln!("Gaussian σ on the planar surfaces: {planar:.4}");
    for (k, surface) in s.geometry.surfaces.iter().enumerate() {
        if s.geometry.is_curved(k) {
            crate::outln!(
                "surface {k} (curved, radius {:.3}): σ = {:.4}, curvature bias σ²κ·f/z = {:.3} px from the nearest camera{}",
                1.0 / surface.curvature(),
                s.sizing.sigmas[k],
                s.sizing.bias_px[k],
                if s.sizing.capped { " (Gaussian budget share reached: pass more --gaussians)" } else { "" }
            );
        }
    }
    Ok(())
}

/// Checks the numeric options of `render` (no I/O).
pub fn check_render_args(a: &RenderArgs) -> CliResult {
    if !(a.scale.is_finite() && a.scale > 0.0 && a.scale <= 64.0) {
        return Err(cli_err!("--scale {}: must be a finite number in (0, 64]", a.scale));
    }
    if !(a.tau.is_finite() && (0.0..=1.0).contains(&a.tau)) {
        return Err(cli_err!("--tau {}: must be a finite number in [0, 1]", a.tau));
    }
    if let Some(b) = a.background.iter().find(|b| !(b.is_finite() && (0.0..=1.0).contains(*b))) {
        return Err(cli_err!("--background {b}: every component must be a finite number in [0, 1]"));
    }
    check_threads(a.threads)
}

fn render_cmd(a: RenderArgs) -> CliResult {
    check_render_args(&a)?;
    let t0 = Instant::now();
    let cams = camera::load_cameras(&a.cameras).map_err(e)?;
    let cam = cams.get(a.view).ok_or_else(|| {
        cli_err!("--view {} is out of range: {} has {} cameras", a.view, a.cameras.display(), cams.len())
    })?;
    let cam = if a.scale != 1.0 { cam.resized(a.scale) } else { cam.clone() };
    let max_side = camera::MAX_SIDE;
    if cam.width as u64 > max_side || cam.height as u64 > max_side {
        return Err(cli_err!(
            "--scale {}: view {} would be {}x{}; sides must be within 1..={max_side}",
            a.scale,
            a.view,
            cam.width,
            cam.height
        ));
    }
    let mut cfg = DatasetConfig::new(a.scene.clone(), a.cameras.clone());
    cfg.novel_per_view = 0;
    cfg.features = false;
    let gaussians = ply::header_vertex_count(&a.scene).map_err(e)?;
    let ply_bytes = std::fs::metadata(&a.scene).map(|m| m.len()).unwrap_or(0);
    let est = dataset::estimate_memory(&cfg, std::slice::from_ref(&cam), gaussians, ply_bytes);
    super::limits::check(
        &format!("rendering {}x{}", cam.width, cam.height),
        est.scene + est.render,
        "",
        super::limits::limit(a.memory_limit),
        "lower --scale, or raise --memory-limit",
    )?;
    let g = ply::read(&a.scene).map_err(e)?;
    let n = g.len();
    let scene = Scene::from_gaussians(g);
    let load = t0.elapsed().as_secs_f64();
    let opts = RenderOptions {
        background: [a.background[0], a.background[1], a.background[2]],
        tau_dominant: a.tau,
        threads: a.threads,
        antialias: a.antialias,
        ..RenderOptions::default()
    };
    let mut r = Renderer::new();
    if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        eprintln!("render: {} ({}x{}), {n} Gaussians ...", cam.name, cam.width, cam.height);
    }
    let t1 = Instant::now();
    let f = r.render(&scene, &cam, &opts, None);
    let secs = t1.elapsed().as_secs_f64();
    let (w, h) = (f.width, f.height);
    let mode = DepthMode::from(a.depth);
    let depth = if a.raw_depth {
        f.depth(mode).to_vec()
    } else {
        let mask = dataset::valid_mask(f, &cam, &dataset::Validity::default());
        dataset::masked_depth(f, mode, &mask)
    };
    mkdir(&a.out)?;
    Rgb8::from_f32(w, h, &f.color).write_png(&a.out.join("color.png")).map_err(e)?;
    let w_npy = |name: &str, d: &[f32], shape: &[usize]| {
        matchgs_splat::npy::write(&a.out.join(name), d, shape).map_err(|er| cli_err!("cannot write {name}: {er}"))
    };
    w_npy("depth.npy", &depth, &[h, w])?;
    w_npy("normal.npy", &f.normals(), &[h, w, 3])?;
    w_npy("alpha.npy", &f.alpha, &[h, w])?;
    crate::outln!(
        "{} ({}x{}): {} Gaussians, {} projected, {} contributing, {} blended pairs; load {:.2} s, render {:.3} s -> {}",
        cam.name,
        w,
        h,
        n,
        f.stats.projected,
        f.stats.contributing,
        f.stats.blended,
        load,
        secs,
        a.out.display()
    );
    Ok(())
}

fn parse_shard(s: &str) -> Result<(usize, usize), super::CliError> {
    let (i, n) = s.split_once('/').ok_or_else(|| cli_err!("--shard {s:?}: expected I/N, e.g. 0/4"))?;
    let i: usize = i.trim().parse().map_err(|_| cli_err!("--shard {s:?}: bad index"))?;
    let n: usize = n.trim().parse().map_err(|_| cli_err!("--shard {s:?}: bad count"))?;
    if n == 0 || i >= n {
        return Err(cli_err!("--shard {s:?}: need 0 <= I < N"));
    }
    Ok((i, n))
}

fn parse_range(s: &str) -> Result<std::ops::Range<usize>, super::CliError> {
    let (a, b) = s.split_once("..").ok_or_else(|| cli_err!("--views {s:?}: expected A..B"))?;
    let a: usize = a.trim().parse().map_err(|_| cli_err!("--views {s:?}: bad start"))?;
    let b: usize = b.trim().parse().map_err(|_| cli_err!("--views {s:?}: bad end"))?;
    if b < a {
        return Err(cli_err!("--views {s:?}: end before start"));
    }
    Ok(a..b)
}

/// The dataset configuration and run options of `a`, every value checked (no I/O besides reading
/// the machine's memory size for the default `--memory-limit`).
pub fn run_config(a: &RunArgs) -> Result<(DatasetConfig, RunOptions), super::CliError> {
    let mut cfg = DatasetConfig::new(a.scene.clone(), a.cameras.clone());
    cfg.image_scale = a.scale;
    cfg.novel_per_view = a.novel_per_view;
    cfg.max_tries = a.max_tries;
    cfg.sampling.max_rotation_deg = a.max_rotation;
    cfg.sampling.translation_factor = a.translation_factor;
    cfg.sampling.focal_min = a.focal_min;
    cfg.sampling.focal_max = a.focal_max;
    cfg.check.check_scale = a.check_scale;
    cfg.check.sigma = a.check_sigma;
    cfg.check.reference = match a.check_reference {
        ReferenceArg::Train => CheckReference::Train,
        ReferenceArg::Candidates => CheckReference::Candidates,
    };
    cfg.check.tau_alpha = a.tau_alpha;
    cfg.check.tau_near = a.tau_near;
    cfg.depth = a.depth.into();
    cfg.render.tau_dominant = a.tau;
    cfg.render.background = [a.background[0], a.background[1], a.background[2]];
    cfg.render.antialias = a.antialias;
    cfg.validity.alpha_min = a.alpha_min;
    cfg.validity.coherence_min = a.coherence_min;
    cfg.validity.grazing_max_deg = a.grazing_max;
    cfg.gt_eps = a.gt_eps;
    cfg.pairs.covisibility_min = a.covisibility_min;
    cfg.pairs.overlap_min = a.overlap_min;
    cfg.pairs.overlap_max = a.overlap_max;
    cfg.pairs.per_view = a.pairs_per_view;
    cfg.features = !a.no_features;
    cfg.voxel_size = a.voxel_size;
    cfg.all_depths = a.all_depths;
    cfg.extras = a.extras;
    cfg.seed = a.seed;
    cfg.geometry = a.geometry.clone();
    if let Some(ap) = appearance_config(a)? {
        cfg.appearance = ap;
    }
    cfg.validate().map_err(e)?;
    check_threads(a.threads)?;
    let ro = RunOptions {
        views: a.views.as_deref().map(parse_range).transpose()?,
        shard: a.shard.as_deref().map(parse_shard).transpose()?,
        views_only: a.views_only,
        progress: !a.quiet,
        threads: a.threads,
        memory_limit: Some(super::limits::limit(a.memory_limit)),
    };
    Ok((cfg, ro))
}

/// `A,B` (two numbers; their ranges are checked by `DatasetConfig::validate`).
fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    let (a, b) = s.split_once(',').ok_or_else(|| format!("{s:?}: expected two numbers A,B"))?;
    let num = |x: &str| x.trim().parse::<f64>().map_err(|_| format!("{s:?}: {x:?} is not a number"));
    Ok([num(a)?, num(b)?])
}

/// `--appearance` with its knobs (each unset one keeps the default strength; the values are
/// checked by `DatasetConfig::validate`). A knob without `--appearance` is refused, not ignored.
fn appearance_config(a: &RunArgs) -> Result<Option<AppearanceConfig>, super::CliError> {
    let knobs = [
        ("--light-states", a.light_states.is_some()),
        ("--ambient-range", a.ambient_range.is_some()),
        ("--exposure-range", a.exposure_range.is_some()),
        ("--white-balance", a.white_balance.is_some()),
        ("--gamma-range", a.gamma_range.is_some()),
        ("--blur-max", a.blur_max.is_some()),
        ("--noise-max", a.noise_max.is_some()),
        ("--shadow-map-size", a.shadow_map_size.is_some()),
        ("--no-shadows", a.no_shadows),
    ];
    if !a.appearance {
        return match knobs.iter().find(|k| k.1) {
            Some((flag, _)) => Err(cli_err!("{flag} changes the appearance between views: it needs --appearance")),
            None => Ok(None),
        };
    }
    let mut ap = AppearanceConfig::on();
    ap.light_states = a.light_states.unwrap_or(ap.light_states);
    ap.ambient = a.ambient_range.unwrap_or(ap.ambient);
    ap.exposure = a.exposure_range.unwrap_or(ap.exposure);
    ap.white_balance = a.white_balance.unwrap_or(ap.white_balance);
    ap.gamma = a.gamma_range.unwrap_or(ap.gamma);
    ap.blur_max = a.blur_max.unwrap_or(ap.blur_max);
    ap.noise_max = a.noise_max.unwrap_or(ap.noise_max);
    ap.shadow_map_size = a.shadow_map_size.unwrap_or(ap.shadow_map_size);
    ap.shadows = !a.no_shadows;
    Ok(Some(ap))
}

fn run_cmd(a: RunArgs) -> CliResult {
    let (cfg, ro) = run_config(&a)?;
    let t0 = Instant::now();
    let s = dataset::run(&cfg, &a.out, &ro).map_err(e)?;
    for t in &s.temporaries_removed {
        eprintln!("removed {t}, a temporary file of an interrupted run");
    }
    for r in &s.repaired {
        eprintln!("{r}: rendered again");
    }
    crate::outln!(
        "{}: {} views ({} rendered{}, {} already done and checked){} in {:.1} s",
        a.out.display(),
        s.views_total,
        s.views_rendered,
        if s.repaired.is_empty() { String::new() } else { format!(" ({} of them damaged)", s.repaired.len()) },
        s.views_skipped,
        s.pairs.map(|p| format!(", {p} pairs")).unwrap_or_default(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
