//! `matchgs datagen mesh2splat`: a textured mesh (OBJ+MTL, glTF) to a 3DGS PLY of plane Gaussians
//! (`matchgs_splat::mesh`).

use std::path::PathBuf;
use std::time::Instant;

use super::CliResult;
use crate::cli_err;
use matchgs_splat::mesh::{self, MeshSplatConfig};
use matchgs_splat::ply;

#[derive(clap::Args)]
pub struct Mesh2SplatArgs {
    /// The mesh: .obj (with its .mtl and textures), .gltf or .glb.
    #[arg(long)]
    pub mesh: PathBuf,
    /// The PLY to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Gaussian spacing in pixels as seen from --distance with --focal-px.
    #[arg(long, default_value_t = 1.5)]
    pub footprint_px: f64,
    /// Viewing distance the footprint is meant for (world units; default: the mesh's bounding
    /// radius).
    #[arg(long)]
    pub distance: Option<f64>,
    /// Focal length the footprint is meant for (pixels).
    #[arg(long, default_value_t = 512.0)]
    pub focal_px: f64,
    /// Tangential standard deviation in units of the spacing.
    #[arg(long, default_value_t = 1.25)]
    pub overlap: f64,
    /// Normal-axis scale / tangential scale.
    #[arg(long, default_value_t = 0.02)]
    pub flatness: f64,
    #[arg(long, default_value_t = 0.99)]
    pub opacity: f64,
    /// Refuse before converting when the mesh would need more Gaussians.
    #[arg(long, default_value_t = 20_000_000)]
    pub max_gaussians: usize,
}

fn config(a: &Mesh2SplatArgs, distance: f64) -> MeshSplatConfig {
    MeshSplatConfig {
        footprint_px: a.footprint_px,
        distance,
        focal_px: a.focal_px,
        overlap: a.overlap,
        flatness: a.flatness,
        opacity: a.opacity,
        max_gaussians: a.max_gaussians,
    }
}

/// The numeric checks (no I/O): the distance, when not given, is checked with a stand-in.
pub fn check(a: &Mesh2SplatArgs) -> CliResult {
    config(a, a.distance.unwrap_or(1.0)).validate().map_err(|e| cli_err!("{}", e.0))
}

pub fn run(a: Mesh2SplatArgs) -> CliResult {
    check(&a)?;
    let t0 = Instant::now();
    let m = mesh::load(&a.mesh).map_err(|e| cli_err!("{}", e.0))?;
    let (lo, hi) = m.bounds();
    let distance = a.distance.unwrap_or(0.5 * (hi - lo).length());
    let cfg = config(&a, distance);
    cfg.validate().map_err(|e| cli_err!("{}", e.0))?;
    let g = mesh::to_gaussians(&m, &cfg).map_err(|e| cli_err!("{}", e.0))?;
    ply::write(&a.out, &g).map_err(|e| cli_err!("{}", e.0))?;
    crate::outln!(
        "{}: {} triangles, {} materials, area {:.4} -> {} Gaussians (spacing {:.4e}) in {} ({:.1} s)",
        a.mesh.display(),
        m.triangles.len(),
        m.materials.len(),
        m.area(),
        g.len(),
        cfg.spacing(),
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
