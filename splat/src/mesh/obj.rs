//! Wavefront OBJ + MTL through `tobj` (triangulated; `map_Kd` textures relative to the MTL file).

use std::path::Path;

use glam::DVec3;

use super::{Material, TriMesh, Triangle};
use crate::image_io::Texture;
use crate::{serr, Result};

pub(super) fn load(path: &Path) -> Result<TriMesh> {
    let opts = tobj::LoadOptions { triangulate: true, ignore_points: true, ignore_lines: true, ..Default::default() };
    let (models, materials) =
        tobj::load_obj(path, &opts).map_err(|e| serr!("{}: cannot read the OBJ file: {e}", path.display()))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut mesh = TriMesh::default();
    // A missing or unreadable MTL file leaves the default material (OBJ viewers do the same).
    let materials = materials.unwrap_or_else(|e| {
        eprintln!("{}: materials not read ({e}); using a grey default", path.display());
        Vec::new()
    });
    for m in &materials {
        let texture = match &m.diffuse_texture {
            Some(t) if !t.trim().is_empty() => Some(Texture::load(&dir.join(t.trim()))?),
            _ => None,
        };
        let base = m.diffuse.unwrap_or(if texture.is_some() { [1.0; 3] } else { [0.8; 3] });
        mesh.materials.push(Material { name: m.name.clone(), base_color: base, texture });
    }
    let fallback = mesh.materials.len() as u32;
    mesh.materials.push(Material::default());
    for model in &models {
        let m = &model.mesh;
        let v0 = mesh.positions.len() as u32;
        let t0 = mesh.uvs.len() as u32;
        mesh.positions.extend(m.positions.chunks_exact(3).map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64)));
        mesh.uvs.extend(m.texcoords.chunks_exact(2).map(|t| [t[0] as f64, t[1] as f64]));
        let has_uv = !m.texcoord_indices.is_empty() && m.texcoord_indices.len() == m.indices.len();
        let material = m.material_id.filter(|&i| i < materials.len()).map_or(fallback, |i| i as u32);
        for (k, f) in m.indices.chunks_exact(3).enumerate() {
            let uv = has_uv.then(|| {
                let ti = &m.texcoord_indices[3 * k..3 * k + 3];
                [t0 + ti[0], t0 + ti[1], t0 + ti[2]]
            });
            mesh.triangles.push(Triangle { v: [v0 + f[0], v0 + f[1], v0 + f[2]], uv, material });
        }
    }
    Ok(mesh)
}
