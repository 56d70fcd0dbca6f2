//! `matchgs datagen library` (index an asset library) and `matchgs datagen compose` (an indoor
//! or outdoor scene from it: `matchgs_splat::compose`).

use std::path::PathBuf;
use std::time::Instant;

use super::CliResult;
use crate::cli_err;
use matchgs_splat::compose::{self, ComposeConfig, Library, SceneKind};

#[derive(clap::Args)]
pub struct LibraryArgs {
    /// The asset root (with collections/*/collection.json; tools/assets/install.sh makes one).
    #[arg(long)]
    pub assets: PathBuf,
    /// First write a tiny example library there (a cube model, procedural textures, one
    /// photograph): to try `compose` without installing the Debian assets.
    #[arg(long)]
    pub example: bool,
}

#[derive(clap::Args)]
pub struct ComposeArgs {
    /// The asset root, indexed (`matchgs datagen library`).
    #[arg(long)]
    pub assets: PathBuf,
    /// The folder to write scene.ply, cameras.json, sources.json and compose.json into.
    #[arg(long)]
    pub out: PathBuf,
    /// indoor (a furnished room) or outdoor (a street or a park).
    #[arg(long, default_value = "indoor")]
    pub kind: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The Gaussian budget of the surfaces.
    #[arg(long, default_value_t = 1_000_000)]
    pub gaussians: usize,
    /// Trajectory cameras (half a robot drive, half a handheld scan).
    #[arg(long, default_value_t = 40)]
    pub views: usize,
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Focal length in pixels (default 0.8 x width).
    #[arg(long)]
    pub focal: Option<f64>,
    /// Longest texture side kept (larger images are filtered down).
    #[arg(long, default_value_t = 1024)]
    pub max_texture_side: usize,
}

fn config(a: &ComposeArgs) -> Result<ComposeConfig, super::CliError> {
    let kind = match a.kind.as_str() {
        "indoor" => SceneKind::Indoor,
        "outdoor" => SceneKind::Outdoor,
        k => return Err(cli_err!("--kind {k}: expected indoor or outdoor")),
    };
    let cfg = ComposeConfig {
        kind,
        seed: a.seed,
        gaussians: a.gaussians,
        views: a.views,
        width: a.width,
        height: a.height,
        focal: a.focal.unwrap_or(0.8 * a.width as f64),
        max_texture_side: a.max_texture_side,
    };
    cfg.validate().map_err(|e| cli_err!("{}", e.0))?;
    Ok(cfg)
}

pub fn check(a: &ComposeArgs) -> CliResult {
    config(a).map(|_| ())
}

pub fn library(a: LibraryArgs) -> CliResult {
    if a.example {
        compose::library::write_example(&a.assets).map_err(|e| cli_err!("{}", e.0))?;
    }
    let lib = Library::index(&a.assets).map_err(|e| cli_err!("{}", e.0))?;
    for ((kind, category), n) in lib.summary() {
        crate::outln!("{kind:?} {category}: {n}");
    }
    crate::outln!("{}: {} assets indexed", a.assets.join(compose::library::LIBRARY_FILE).display(), lib.assets.len());
    Ok(())
}

pub fn run(a: ComposeArgs) -> CliResult {
    let cfg = config(&a)?;
    let t0 = Instant::now();
    let lib = Library::open(&a.assets).map_err(|e| cli_err!("{}", e.0))?;
    let scene = compose::compose(&lib, &cfg).map_err(|e| cli_err!("{}", e.0))?;
    compose::write(&a.out, &scene, &cfg).map_err(|e| cli_err!("{}", e.0))?;
    crate::outln!(
        "{}: {:?} scene, {} Gaussians from {} sources, {} cameras ({:.1} s)",
        a.out.display(),
        cfg.kind,
        scene.gaussians.len(),
        scene.sources.sources.len(),
        scene.cameras.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
