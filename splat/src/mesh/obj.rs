//! Wavefront OBJ + MTL through `tobj` (triangulated; `map_Kd` textures relative to the MTL file).

use std::path::Path;

use glam::DVec3;

use super::{Material, TriMesh, Triangle};
use crate::image_io::Texture;
use crate::{serr, Result};

const OPTIONS: tobj::LoadOptions =
    tobj::LoadOptions { triangulate: true, ignore_points: true, ignore_lines: true, single_index: false };

/// The MTL text with the colour lines tobj 4 would panic on (`Ka`/`Kd`/`Ks`/`Ke` with fewer
/// than three values; found by fuzzing) left out.
fn sanitize_mtl(mtl: &[u8]) -> Vec<u8> {
    let text = String::from_utf8_lossy(mtl);
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        let mut words = line.split_whitespace();
        let colour = matches!(words.next(), Some("Ka" | "Kd" | "Ks" | "Ke"));
        if colour && words.count() < 3 {
            continue;
        }
        out.push_str(line);
        out.push('\n');
    }
    out.into_bytes()
}

/// Checks the face, line and point indices tobj 4 would overflow its index arithmetic on (found
/// by fuzzing): 0, a relative index past the elements defined before it (what tobj counts them
/// from), an absolute one beyond 2^40. tobj itself refuses other absolute indices past the
/// elements of their object (which may be defined after the face).
fn check_indices(obj: &[u8], what: &str) -> Result<()> {
    let (mut v, mut vt, mut vn) = (0i64, 0i64, 0i64);
    for (n, line) in String::from_utf8_lossy(obj).lines().enumerate() {
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => v += 1,
            Some("vt") => vt += 1,
            Some("vn") => vn += 1,
            Some("f" | "l" | "p") => {
                for word in words {
                    for (k, part) in word.split('/').enumerate() {
                        let Ok(x) = part.parse::<i64>() else { continue }; // tobj reports malformed ones
                        let count = [v, vt, vn].get(k).copied().unwrap_or(0);
                        if x == 0 || x > 1 << 40 || x < -count {
                            return Err(serr!("{what}: line {}: index {x} with {count} defined before it", n + 1));
                        }
                    }
                }
            }
            _ => {}
        }
    }
    Ok(())
}

fn load_mtl(mtl: &[u8]) -> tobj::MTLLoadResult {
    tobj::load_mtl_buf(&mut std::io::BufReader::new(&sanitize_mtl(mtl)[..]))
}

pub(super) fn load(path: &Path) -> Result<TriMesh> {
    let bytes = std::fs::read(path).map_err(|e| serr!("{}: {e}", path.display()))?;
    check_indices(&bytes, &path.display().to_string())?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let (models, materials) = tobj::load_obj_buf(&mut std::io::BufReader::new(&bytes[..]), &OPTIONS, |mtl| {
        std::fs::read(dir.join(mtl)).map_or(Err(tobj::LoadError::OpenFileFailed), |b| load_mtl(&b))
    })
    .map_err(|e| serr!("{}: cannot read the OBJ file: {e}", path.display()))?;
    // A missing or unreadable MTL file leaves the default material (OBJ viewers do the same).
    let materials = materials.unwrap_or_else(|e| {
        eprintln!("{}: materials not read ({e}); using a grey default", path.display());
        Vec::new()
    });
    build(&models, &materials, |t| Texture::load(&dir.join(t)).map(Some))
}

/// An OBJ file and its MTL file from memory; texture files are not read (their materials keep
/// their base colour).
pub(super) fn parse(obj: &[u8], mtl: &[u8]) -> Result<TriMesh> {
    check_indices(obj, "OBJ data")?;
    let (models, materials) = tobj::load_obj_buf(&mut std::io::BufReader::new(obj), &OPTIONS, |_| load_mtl(mtl))
        .map_err(|e| serr!("cannot read the OBJ data: {e}"))?;
    build(&models, &materials.unwrap_or_default(), |_| Ok(None))
}

fn build(
    models: &[tobj::Model],
    materials: &[tobj::Material],
    texture: impl Fn(&str) -> Result<Option<Texture>>,
) -> Result<TriMesh> {
    let mut mesh = TriMesh::default();
    for m in materials {
        let texture = match &m.diffuse_texture {
            Some(t) if !t.trim().is_empty() => texture(t.trim())?,
            _ => None,
        };
        let base = m.diffuse.unwrap_or(if texture.is_some() { [1.0; 3] } else { [0.8; 3] });
        mesh.materials.push(Material { name: m.name.clone(), base_color: base, texture });
    }
    let fallback = mesh.materials.len() as u32;
    mesh.materials.push(Material::default());
    for model in models {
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
                [ti[0], ti[1], ti[2]].map(|i| t0.saturating_add(i))
            });
            mesh.triangles.push(Triangle { v: [f[0], f[1], f[2]].map(|i| v0.saturating_add(i)), uv, material });
        }
    }
    Ok(mesh)
}
