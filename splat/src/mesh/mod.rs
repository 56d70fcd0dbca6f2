//! Textured triangle meshes, and their conversion to flat (plane) Gaussians.
//!
//! [`load`] reads Wavefront OBJ (with its MTL materials and `map_Kd` textures) and glTF 2.0
//! (`.gltf` with its buffers and images, or a binary `.glb`; node transforms applied); other
//! formats convert to one of these first (for example `assimp export in.fbx out.glb`, from
//! Debian's `assimp-utils`). [`to_gaussians`] tiles every triangle with
//! plane Gaussians at a density chosen from a target pixel footprint; the result is an ordinary
//! 3DGS PLY ([`crate::ply::write`]). [`Raycaster`] intersects rays with the
//! mesh itself, the reference the conversion is checked against.

mod gltf_io;
mod obj;
pub mod raycast;
pub mod splat;

use std::path::Path;

use glam::DVec3;

use super::image_io::Texture;
use super::{serr, Result};

pub use raycast::{Hit, Raycaster};
pub use splat::{to_gaussians, MeshSplatConfig};

/// A material: a base colour (linear multiplier in [0, 1]) and an optional texture over it.
#[derive(Clone, Debug)]
pub struct Material {
    pub name: String,
    pub base_color: [f32; 3],
    pub texture: Option<Texture>,
}

impl Default for Material {
    fn default() -> Material {
        Material { name: "default".into(), base_color: [0.8; 3], texture: None }
    }
}

/// One triangle: vertex indices, texture-coordinate indices (when the mesh has them) and its
/// material.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Triangle {
    pub v: [u32; 3],
    pub uv: Option<[u32; 3]>,
    pub material: u32,
}

/// A triangle mesh in world units.
#[derive(Clone, Debug, Default)]
pub struct TriMesh {
    pub positions: Vec<DVec3>,
    /// Texture coordinates, `v` up (OBJ and glTF files are converted to this on reading).
    pub uvs: Vec<[f64; 2]>,
    pub triangles: Vec<Triangle>,
    pub materials: Vec<Material>,
}

impl TriMesh {
    /// The corners of triangle `t`.
    pub fn corners(&self, t: &Triangle) -> [DVec3; 3] {
        t.v.map(|i| self.positions[i as usize])
    }

    /// The texture coordinates of triangle `t`'s corners (0 without any).
    pub fn corner_uvs(&self, t: &Triangle) -> [[f64; 2]; 3] {
        t.uv.map_or([[0.0; 2]; 3], |uv| uv.map(|i| self.uvs[i as usize]))
    }

    /// The colour of material `m` at texture coordinates `uv` (`v` up).
    pub fn color(&self, m: u32, uv: [f64; 2]) -> [f32; 3] {
        let Some(mat) = self.materials.get(m as usize) else { return Material::default().base_color };
        let t = mat.texture.as_ref().map_or([1.0; 3], |t| t.sample(uv[0], 1.0 - uv[1]));
        [0, 1, 2].map(|c| (mat.base_color[c] * t[c]).clamp(0.0, 1.0))
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = self.corners(t);
                0.5 * (b - a).cross(c - a).length()
            })
            .sum()
    }

    /// Axis-aligned bounds `(min, max)`.
    pub fn bounds(&self) -> (DVec3, DVec3) {
        self.positions
            .iter()
            .fold((DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)), |(lo, hi), &p| (lo.min(p), hi.max(p)))
    }

    /// Checks every index and coordinate, so that the rest of the crate can index freely.
    pub fn validate(&self, what: &str) -> Result<()> {
        if self.triangles.is_empty() {
            return Err(serr!("{what}: the mesh has no triangles"));
        }
        if let Some(p) = self.positions.iter().position(|p| !p.is_finite()) {
            return Err(serr!("{what}: vertex {p} is not finite ({:?})", self.positions[p]));
        }
        if let Some(k) = self.uvs.iter().position(|uv| !uv[0].is_finite() || !uv[1].is_finite()) {
            return Err(serr!("{what}: texture coordinate {k} is not finite"));
        }
        for (k, t) in self.triangles.iter().enumerate() {
            if let Some(&i) = t.v.iter().find(|&&i| i as usize >= self.positions.len()) {
                return Err(serr!("{what}: triangle {k} uses vertex {i} of {}", self.positions.len()));
            }
            if let Some(&i) = t.uv.iter().flatten().find(|&&i| i as usize >= self.uvs.len()) {
                return Err(serr!("{what}: triangle {k} uses texture coordinate {i} of {}", self.uvs.len()));
            }
            if t.material as usize >= self.materials.len() {
                return Err(serr!("{what}: triangle {k} uses material {} of {}", t.material, self.materials.len()));
            }
        }
        Ok(())
    }
}

/// A mesh format [`parse`] reads from memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    /// OBJ text and the text of its one MTL file (texture files are not read).
    Obj,
    /// `.glb`, or `.gltf` with embedded buffers and images.
    Gltf,
}

/// Parses a mesh from memory and validates it: `data` is the file, and for [`MeshFormat::Obj`]
/// `mtl` its materials (empty for none).
pub fn parse(format: MeshFormat, data: &[u8], mtl: &[u8]) -> Result<TriMesh> {
    let mesh = match format {
        MeshFormat::Obj => obj::parse(data, mtl)?,
        MeshFormat::Gltf => gltf_io::parse(data)?,
    };
    mesh.validate("mesh data")?;
    Ok(mesh)
}

/// Reads a mesh: `.obj` (with its `.mtl`), `.gltf` or `.glb`, by extension.
pub fn load(path: &Path) -> Result<TriMesh> {
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).unwrap_or_default();
    let mesh = match ext.as_str() {
        "obj" => obj::load(path)?,
        "gltf" | "glb" => gltf_io::load(path)?,
        _ => {
            return Err(serr!(
            "{}: not a mesh format read here (.obj, .gltf, .glb); convert it first, e.g. `assimp export {} out.glb`",
            path.display(),
            path.display()
        ))
        }
    };
    mesh.validate(&path.display().to_string())?;
    Ok(mesh)
}
