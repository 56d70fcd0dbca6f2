//! Scene composition: indoor rooms and outdoor streets and parks built from an asset
//! [`Library`] (furniture models, photographic textures, photographs), converted to plane
//! Gaussians, with camera trajectories through them and a record of every source file used.
//!
//! [`compose`] is deterministic in its [`ComposeConfig`] (the seed included). It writes
//! `scene.ply` (an ordinary 3DGS PLY), `cameras.json` (the trajectory, 3DGS layout),
//! `sources.json` (every asset used: file, package, version, licence, how many Gaussians it
//! became) and `compose.json` (the configuration). World frame: y up, metres.

mod indoor;
pub mod library;
mod outdoor;
mod trajectory;

use std::path::Path;

use glam::{DMat3, DVec3};
use serde::{Deserialize, Serialize};

pub use library::{Asset, AssetKind, Library};

use crate::image_io::Texture;
use crate::mesh::{self, Material, MeshSplatConfig, Raycaster, TriMesh, Triangle};
use crate::ply::Gaussians;
use crate::rng::Rng;
use crate::{serr, Camera, Result};

/// Which kind of scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    /// A furnished room: walls, floor, ceiling, doors, windows, pictures, furniture, clutter.
    Indoor,
    /// A street between building blocks, or a park on hilly ground, with trees and objects.
    Outdoor,
}

/// Everything a composed scene depends on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComposeConfig {
    pub kind: SceneKind,
    pub seed: u64,
    /// The Gaussian budget for the surfaces (furniture with very many small triangles can add to it:
    /// every triangle gets at least one Gaussian).
    pub gaussians: usize,
    /// Trajectory cameras.
    pub views: usize,
    pub width: u32,
    pub height: u32,
    /// Focal length in pixels (both axes).
    pub focal: f64,
    /// Longest texture side kept in memory (larger images are box-filtered down on reading).
    pub max_texture_side: usize,
}

impl Default for ComposeConfig {
    fn default() -> ComposeConfig {
        ComposeConfig {
            kind: SceneKind::Indoor,
            seed: 0,
            gaussians: 1_000_000,
            views: 40,
            width: 640,
            height: 480,
            focal: 0.8 * 640.0,
            max_texture_side: 1024,
        }
    }
}

impl ComposeConfig {
    pub fn validate(&self) -> Result<()> {
        if !(1000..=50_000_000).contains(&self.gaussians) {
            return Err(serr!("--gaussians must be in 1000..=50000000, got {}", self.gaussians));
        }
        if !(2..=100_000).contains(&self.views) {
            return Err(serr!("--views must be in 2..=100000, got {}", self.views));
        }
        if !(16..=8192).contains(&self.width) || !(16..=8192).contains(&self.height) {
            return Err(serr!("--width and --height must be in 16..=8192, got {}x{}", self.width, self.height));
        }
        if !(self.focal.is_finite() && self.focal > 0.0) {
            return Err(serr!("--focal must be a positive number of pixels, got {}", self.focal));
        }
        if !(16..=16384).contains(&self.max_texture_side) {
            return Err(serr!("--max-texture-side must be in 16..=16384, got {}", self.max_texture_side));
        }
        Ok(())
    }
}

/// One source file and what it became.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SourceUse {
    /// Relative to the library root; "procedural" for generated surfaces (painted walls).
    pub file: String,
    /// "furniture", "texture", "photo" or "procedural".
    pub kind: String,
    pub category: String,
    pub package: String,
    pub version: String,
    pub licence: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub creator: String,
    /// Gaussians made from it.
    pub gaussians: u64,
}

/// `sources.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sources {
    pub kind: SceneKind,
    pub seed: u64,
    pub gaussians: u64,
    pub sources: Vec<SourceUse>,
}

/// A composed scene before conversion: surfaces grouped into parts, one source file each.
pub struct Composition {
    pub parts: Vec<Part>,
    /// Trajectory anchors the scene suggests: (position, look-at target) hints.
    pub walk: trajectory::Walk,
}

/// One group of triangles from one source (or one procedural surface).
pub struct Part {
    pub mesh: TriMesh,
    pub source: SourceUse,
    /// This part's Gaussian spacing relative to the scene's (more than 1 for surfaces only seen
    /// from far away).
    pub coarseness: f64,
}

/// A composed scene: its Gaussians, cameras and sources.
pub struct ComposedScene {
    pub gaussians: Gaussians,
    pub cameras: Vec<Camera>,
    pub sources: Sources,
}

/// Builds the scene of `cfg` from `lib`.
pub fn compose(lib: &Library, cfg: &ComposeConfig) -> Result<ComposedScene> {
    cfg.validate()?;
    let mut rng = Rng::derive(cfg.seed, 0xC0_3905E, 0);
    let assets = AssetCache::new(lib, cfg.max_texture_side);
    let comp = match cfg.kind {
        SceneKind::Indoor => indoor::room(&assets, &mut rng)?,
        SceneKind::Outdoor => outdoor::scene(&assets, &mut rng)?,
    };
    // One spacing for the whole scene, the largest that meets the budget (bisection on the exact
    // count; every triangle gets at least one Gaussian, so dense models can exceed it).
    let count =
        |s: f64| -> usize { comp.parts.iter().map(|p| mesh::splat::gaussian_count(&p.mesh, s * p.coarseness)).sum() };
    let area: f64 = comp.parts.iter().map(|p| p.mesh.area()).sum();
    let (mut lo, mut hi) = (1e-4, (2.0 * area / cfg.gaussians as f64).sqrt().max(1e-4) * 4.0);
    for _ in 0..40 {
        let mid = (lo * hi).sqrt();
        if count(mid) > cfg.gaussians {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let spacing = hi;
    let splat_cfg = MeshSplatConfig {
        footprint_px: spacing,
        distance: 1.0,
        focal_px: 1.0,
        max_gaussians: cfg.gaussians.saturating_mul(4).max(1_000_000),
        ..Default::default()
    };
    let mut gaussians = Gaussians::default();
    let mut sources: Vec<SourceUse> = Vec::new();
    for part in &comp.parts {
        if part.mesh.triangles.is_empty() {
            continue;
        }
        part.mesh.validate(&part.source.file)?;
        let cfg = MeshSplatConfig { footprint_px: spacing * part.coarseness, ..splat_cfg.clone() };
        let g = mesh::to_gaussians(&part.mesh, &cfg)?;
        gaussians.extend(&g)?;
        match sources.iter_mut().find(|s| s.file == part.source.file) {
            Some(s) => s.gaussians += g.len() as u64,
            None => sources.push(SourceUse { gaussians: g.len() as u64, ..part.source.clone() }),
        }
    }
    if gaussians.len() > splat_cfg.max_gaussians {
        return Err(serr!(
            "the scene became {} Gaussians, above {}: lower --gaussians",
            gaussians.len(),
            splat_cfg.max_gaussians
        ));
    }
    let all = merged(&comp.parts);
    let caster = Raycaster::new(&all);
    let cameras = trajectory::cameras(&comp.walk, &caster, cfg, &mut rng)?;
    sources.sort_by(|a, b| a.file.cmp(&b.file));
    let sources = Sources { kind: cfg.kind, seed: cfg.seed, gaussians: gaussians.len() as u64, sources };
    Ok(ComposedScene { gaussians, cameras, sources })
}

/// Writes `scene.ply`, `cameras.json`, `sources.json` and `compose.json` into `dir`.
pub fn write(dir: &Path, scene: &ComposedScene, cfg: &ComposeConfig) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| serr!("cannot create {}: {e}", dir.display()))?;
    crate::ply::write(&dir.join("scene.ply"), &scene.gaussians)?;
    crate::image_io::write_atomic(
        &dir.join("cameras.json"),
        crate::camera::to_cameras_json(&scene.cameras).as_bytes(),
    )?;
    crate::image_io::write_atomic(&dir.join("sources.json"), &to_json(&scene.sources)?)?;
    crate::image_io::write_atomic(&dir.join("compose.json"), &to_json(cfg)?)?;
    Ok(())
}

fn to_json<T: Serialize>(v: &T) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(v).map_err(|e| serr!("json: {e}"))
}

/// Every part in one mesh (for ray casting).
fn merged(parts: &[Part]) -> TriMesh {
    let mut all = TriMesh::default();
    all.materials.push(Material::default());
    for p in parts {
        let v0 = all.positions.len() as u32;
        all.positions.extend(&p.mesh.positions);
        all.triangles.extend(p.mesh.triangles.iter().map(|t| Triangle {
            v: t.v.map(|i| i + v0),
            uv: None,
            material: 0,
        }));
    }
    all
}

// ---------------------------------------------------------------------------------------------
// Building blocks shared by the indoor and outdoor generators.

/// Loads textures and furniture once per scene, and records where they came from.
pub struct AssetCache<'l> {
    lib: &'l Library,
    max_side: usize,
}

impl<'l> AssetCache<'l> {
    fn new(lib: &'l Library, max_side: usize) -> AssetCache<'l> {
        AssetCache { lib, max_side }
    }

    /// A random asset of `kind` in one of `categories`, or `None` when the library has none.
    fn pick(&self, rng: &mut Rng, kind: AssetKind, categories: &[&str]) -> Option<&'l Asset> {
        let list = self.lib.select(kind, categories);
        (!list.is_empty()).then(|| list[rng.below(list.len() as u64) as usize])
    }

    /// A textured material from a texture or photo asset, and its source record.
    fn material(&self, a: &Asset) -> Result<(Material, SourceUse)> {
        let tex = load_texture(&self.lib.path(a), self.max_side)?;
        Ok((Material { name: a.name.clone(), base_color: [1.0; 3], texture: Some(tex) }, source_of(a)))
    }

    /// A surface material: a texture of one of `categories`, or (with probability `painted`, or
    /// when there is none) a flat painted colour.
    fn surface(&self, rng: &mut Rng, categories: &[&str], painted: f64) -> Result<(Material, SourceUse)> {
        if rng.f64() >= painted {
            if let Some(a) = self.pick(rng, AssetKind::Texture, categories) {
                return self.material(a);
            }
        }
        let hue = rng.f64();
        let c = pastel(hue, rng.range(0.05, 0.35), rng.range(0.55, 0.92));
        let name = format!("painted {:.2} {:.2} {:.2}", c[0], c[1], c[2]);
        Ok((Material { name, base_color: c, texture: None }, procedural("painted")))
    }

    /// A furniture model scaled to its catalogue size, standing on y = 0, centred in x and z,
    /// front towards +z.
    fn furniture(&self, a: &Asset) -> Result<TriMesh> {
        let mut m = mesh::load(&self.lib.path(a))?;
        for mat in &mut m.materials {
            if let Some(t) = &mat.texture {
                mat.texture = Some(shrink(t, self.max_side));
            }
        }
        if let Some(r) = a.rotation {
            let r = crate::camera::from_rows(&r);
            m.positions.iter_mut().for_each(|p| *p = r * *p);
        }
        let (lo, hi) = m.bounds();
        let ext = (hi - lo).max(DVec3::splat(1e-9));
        let size = DVec3::from(a.size.unwrap_or([1.0; 3]));
        let scale = size / ext;
        let base = DVec3::new(0.5 * (lo.x + hi.x), lo.y, 0.5 * (lo.z + hi.z));
        m.positions.iter_mut().for_each(|p| *p = (*p - base) * scale);
        Ok(m)
    }
}

fn source_of(a: &Asset) -> SourceUse {
    SourceUse {
        file: a.file.clone(),
        kind: match a.kind {
            AssetKind::Furniture => "furniture",
            AssetKind::Texture => "texture",
            AssetKind::Photo => "photo",
        }
        .into(),
        category: a.category.clone(),
        package: a.package.clone(),
        version: a.version.clone(),
        licence: a.licence.clone(),
        creator: a.creator.clone(),
        gaussians: 0,
    }
}

fn procedural(category: &str) -> SourceUse {
    SourceUse {
        file: format!("procedural:{category}"),
        kind: "procedural".into(),
        category: category.into(),
        package: "matchgs".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        licence: "MIT OR Apache-2.0".into(),
        creator: String::new(),
        gaussians: 0,
    }
}

/// An HSV colour (hue in [0, 1)).
fn pastel(h: f64, s: f64, v: f64) -> [f32; 3] {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let c = match i as i64 % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    };
    c.map(|x| x as f32)
}

fn load_texture(path: &Path, max_side: usize) -> Result<Texture> {
    Ok(shrink(&Texture::load(path)?, max_side))
}

/// Box-filters `t` by an integer factor until its longer side is at most `max_side`.
fn shrink(t: &Texture, max_side: usize) -> Texture {
    let f = t.width.max(t.height).div_ceil(max_side.max(1));
    if f <= 1 {
        return t.clone();
    }
    let (w, h) = ((t.width / f).max(1), (t.height / f).max(1));
    let mut data = vec![0f32; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut s = 0.0;
                for dy in 0..f {
                    for dx in 0..f {
                        s += t.data[((y * f + dy).min(t.height - 1) * t.width + (x * f + dx).min(t.width - 1)) * 3 + c];
                    }
                }
                data[(y * w + x) * 3 + c] = s / (f * f) as f32;
            }
        }
    }
    Texture { width: w, height: h, data }
}

/// A mesh under construction with one material per source.
#[derive(Default)]
struct Builder {
    parts: Vec<Part>,
}

impl Builder {
    /// A new part with `material` (one material per part).
    fn part(&mut self, material: Material, source: SourceUse) -> usize {
        self.parts.push(Part {
            mesh: TriMesh { materials: vec![material], ..Default::default() },
            source,
            coarseness: 1.0,
        });
        self.parts.len() - 1
    }

    /// A planar quad `a, b, c, d` (counter-clockwise seen from its front) in part `p`, its
    /// texture repeating every `repeat` metres (`None`: stretched once over the quad).
    fn quad(&mut self, p: usize, q: [DVec3; 4], repeat: Option<f64>) {
        let m = &mut self.parts[p].mesh;
        let (u_len, v_len) = ((q[1] - q[0]).length(), (q[3] - q[0]).length());
        let (su, sv) = repeat.map_or((1.0, 1.0), |r| (u_len / r, v_len / r));
        let v0 = m.positions.len() as u32;
        let t0 = m.uvs.len() as u32;
        m.positions.extend(q);
        m.uvs.extend([[0.0, 0.0], [su, 0.0], [su, sv], [0.0, sv]]);
        for (a, b, c) in [(0, 1, 2), (0, 2, 3)] {
            m.triangles.push(Triangle { v: [v0 + a, v0 + b, v0 + c], uv: Some([t0 + a, t0 + b, t0 + c]), material: 0 });
        }
    }

    /// A box (in the frame `rot`, centred at `c` with half sizes `h`) in part `p`, with the faces
    /// `faces` says: +z, -z, +x, -x, +y, -y (faces no camera can see need no Gaussians).
    fn cuboid(&mut self, p: usize, c: DVec3, rot: DMat3, h: DVec3, repeat: Option<f64>, faces: [bool; 6]) {
        let at = |x: f64, y: f64, z: f64| c + rot * DVec3::new(x * h.x, y * h.y, z * h.z);
        let quads = [
            [at(-1., -1., 1.), at(1., -1., 1.), at(1., 1., 1.), at(-1., 1., 1.)],
            [at(1., -1., -1.), at(-1., -1., -1.), at(-1., 1., -1.), at(1., 1., -1.)],
            [at(1., -1., 1.), at(1., -1., -1.), at(1., 1., -1.), at(1., 1., 1.)],
            [at(-1., -1., -1.), at(-1., -1., 1.), at(-1., 1., 1.), at(-1., 1., -1.)],
            [at(-1., 1., 1.), at(1., 1., 1.), at(1., 1., -1.), at(-1., 1., -1.)],
            [at(-1., -1., -1.), at(1., -1., -1.), at(1., -1., 1.), at(-1., -1., 1.)],
        ];
        for (q, on) in quads.into_iter().zip(faces) {
            if on {
                self.quad(p, q, repeat);
            }
        }
    }

    /// A furniture mesh placed by `transform`, as a part of its own.
    fn add_mesh(&mut self, mut m: TriMesh, source: SourceUse, transform: impl Fn(DVec3) -> DVec3) {
        m.positions.iter_mut().for_each(|p| *p = transform(*p));
        self.parts.push(Part { mesh: m, source, coarseness: 1.0 });
    }
}

/// A rotation about the vertical axis by `yaw` radians.
fn yaw(yaw: f64) -> DMat3 {
    DMat3::from_rotation_y(yaw)
}
