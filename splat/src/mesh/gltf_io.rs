//! glTF 2.0 through the `gltf` crate: every triangle primitive of every node of the default scene
//! (or of all scenes when none is marked), node transforms applied, the PBR base colour and its
//! texture (texture coordinate set 0) as the material.

use std::path::Path;

use glam::{DMat4, DVec3};

use super::{Material, TriMesh, Triangle};
use crate::image_io::Texture;
use crate::{serr, Result};

/// Refuses what the `gltf` crate would panic on or misread, before it reads the file (found by
/// fuzzing gltf 1.4): its validation indexes a primitive's attribute accessors before checking
/// that they exist, and its typed readers assume the accessor shapes the specification
/// prescribes (POSITION: float VEC3; TEXCOORD_0: VEC2 of float or normalised u8/u16; indices:
/// unsigned SCALAR), at least one element, a stride at least the element size and elements that
/// end inside their buffer view, relative URIs that decode to UTF-8; its GLB reader subtracts the header
/// size from the length the header claims; and it unwraps an image's URI or MIME type.
fn precheck(bytes: &[u8], what: &str) -> Result<()> {
    use gltf::json::accessor::{ComponentType as C, Type as T};
    use gltf::json::mesh::Semantic;
    use gltf::json::validation::Checked::Valid;
    // A GLB header whose length is below the header's own 12 bytes underflows gltf's arithmetic.
    if bytes.starts_with(b"glTF") {
        let length = bytes.get(8..12).map_or(0, |b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
        if !(12..=bytes.len()).contains(&length) {
            return Err(serr!("{what}: the GLB header says {length} bytes, the file has {}", bytes.len()));
        }
    }
    let Ok(g) = gltf::Gltf::from_slice_without_validation(bytes) else { return Ok(()) }; // import reports it
    let root = g.document.as_json();
    let check = |m: usize, p: usize, role: &str, index: usize, shapes: &[(T, C)]| -> Result<()> {
        let here = || format!("{what}: mesh {m} primitive {p}: {role}");
        let a = root
            .accessors
            .get(index)
            .ok_or_else(|| serr!("{} uses accessor {index} of {}", here(), root.accessors.len()))?;
        let (Valid(t), Valid(c)) = (&a.type_, &a.component_type) else {
            return Err(serr!("{} (accessor {index}) has an unknown type", here()));
        };
        if !shapes.iter().any(|(st, sc)| st == t && *sc == c.0) {
            return Err(serr!("{} (accessor {index}) is {t:?} of {:?}, expected one of {shapes:?}", here(), c.0));
        }
        let count = a.count.0;
        if count == 0 || a.sparse.as_ref().is_some_and(|sp| sp.count.0 == 0) {
            return Err(serr!("{} (accessor {index}) has no elements", here()));
        }
        if let Some(v) = a.buffer_view.and_then(|v| root.buffer_views.get(v.value())) {
            let size = (t.multiplicity() * c.0.size()) as u64;
            let stride = v.byte_stride.map_or(size, |st| st.0 as u64);
            if stride < size {
                return Err(serr!("{} (accessor {index}): stride below its element size {size}", here()));
            }
            // the last element must end inside the view (gltf computes this without overflow checks)
            let end = (count - 1)
                .checked_mul(stride)
                .and_then(|x| x.checked_add(size))
                .and_then(|x| x.checked_add(a.byte_offset.map_or(0, |o| o.0)));
            if end.is_none_or(|e| e > v.byte_length.0) {
                return Err(serr!("{} (accessor {index}): {count} elements do not fit its buffer view", here()));
            }
        }
        Ok(())
    };
    // A relative URI must percent-decode to UTF-8 (gltf unwraps the decoding).
    let uris =
        root.buffers.iter().filter_map(|b| b.uri.as_deref()).chain(root.images.iter().filter_map(|i| i.uri.as_deref()));
    for uri in uris {
        if !uri.contains(':') && String::from_utf8(percent_decode(uri)).is_err() {
            return Err(serr!("{what}: the URI {uri:?} does not decode to UTF-8"));
        }
    }
    // An image is a URI, or a buffer view with a MIME type (gltf unwraps both).
    for (k, img) in root.images.iter().enumerate() {
        let ok = match img.buffer_view {
            Some(v) => v.value() < root.buffer_views.len() && img.mime_type.is_some(),
            None => img.uri.is_some(),
        };
        if !ok {
            return Err(serr!("{what}: image {k} has neither a URI nor a buffer view with a MIME type"));
        }
    }
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, prim) in mesh.primitives.iter().enumerate() {
            for (semantic, accessor) in &prim.attributes {
                let index = accessor.value();
                match semantic {
                    Valid(Semantic::Positions) => check(m, p, "POSITION", index, &[(T::Vec3, C::F32)])?,
                    Valid(Semantic::TexCoords(0)) => {
                        check(m, p, "TEXCOORD_0", index, &[(T::Vec2, C::F32), (T::Vec2, C::U8), (T::Vec2, C::U16)])?
                    }
                    _ if index >= root.accessors.len() => {
                        return Err(serr!(
                            "{what}: mesh {m} primitive {p}: an attribute uses accessor {index} of {}",
                            root.accessors.len()
                        ))
                    }
                    _ => {}
                }
            }
            if let Some(ix) = prim.indices {
                check(m, p, "indices", ix.value(), &[(T::Scalar, C::U8), (T::Scalar, C::U16), (T::Scalar, C::U32)])?;
            }
        }
    }
    Ok(())
}

/// `%XX` escapes to bytes (others kept as they are).
fn percent_decode(s: &str) -> Vec<u8> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        match (b[i], b.get(i + 1).and_then(|&c| hex(c)), b.get(i + 2).and_then(|&c| hex(c))) {
            (b'%', Some(h), Some(l)) => {
                out.push((h * 16 + l) as u8);
                i += 3;
            }
            (c, _, _) => {
                out.push(c);
                i += 1;
            }
        }
    }
    out
}

pub(super) fn load(path: &Path) -> Result<TriMesh> {
    let bytes = std::fs::read(path).map_err(|e| serr!("{}: {e}", path.display()))?;
    precheck(&bytes, &path.display().to_string())?;
    let (doc, buffers, images) =
        gltf::import(path).map_err(|e| serr!("{}: cannot read the glTF file: {e}", path.display()))?;
    build(doc, &buffers, &images, &path.display().to_string())
}

/// A `.glb`, or a `.gltf` whose buffers and images are embedded (data URIs), from memory.
pub(super) fn parse(bytes: &[u8]) -> Result<TriMesh> {
    precheck(bytes, "glTF data")?;
    let (doc, buffers, images) = gltf::import_slice(bytes).map_err(|e| serr!("cannot read the glTF data: {e}"))?;
    build(doc, &buffers, &images, "glTF data")
}

fn build(
    doc: gltf::Document,
    buffers: &[gltf::buffer::Data],
    images: &[gltf::image::Data],
    what: &str,
) -> Result<TriMesh> {
    let mut mesh = TriMesh::default();
    for m in doc.materials() {
        let pbr = m.pbr_metallic_roughness();
        let f = pbr.base_color_factor();
        let texture = match pbr.base_color_texture() {
            Some(info) => {
                let k = info.texture().source().index();
                let img = images.get(k).ok_or_else(|| serr!("{what}: image {k} is missing"))?;
                Some(texture_of(img).map_err(|e| serr!("{what}: image {k}: {e}"))?)
            }
            None => None,
        };
        let name = m.name().unwrap_or("unnamed").to_string();
        mesh.materials.push(Material { name, base_color: [f[0], f[1], f[2]], texture });
    }
    let fallback = mesh.materials.len() as u32;
    mesh.materials.push(Material::default());
    let scenes: Vec<gltf::Scene> = match doc.default_scene() {
        Some(s) => vec![s],
        None => doc.scenes().collect(),
    };
    for scene in scenes {
        for node in scene.nodes() {
            add_node(&mut mesh, &node, DMat4::IDENTITY, buffers, fallback, what)?;
        }
    }
    Ok(mesh)
}

fn add_node(
    mesh: &mut TriMesh,
    node: &gltf::Node,
    parent: DMat4,
    buffers: &[gltf::buffer::Data],
    fallback: u32,
    what: &str,
) -> Result<()> {
    let local = DMat4::from_cols_array_2d(&node.transform().matrix().map(|c| c.map(|v| v as f64)));
    let world = parent * local;
    if let Some(m) = node.mesh() {
        for prim in m.primitives() {
            if prim.mode() != gltf::mesh::Mode::Triangles {
                continue;
            }
            let reader = prim.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
            let Some(positions) = reader.read_positions() else { continue };
            let v0 = mesh.positions.len() as u32;
            mesh.positions
                .extend(positions.map(|p| world.transform_point3(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))));
            let n = mesh.positions.len() as u32 - v0;
            let t0 = mesh.uvs.len() as u32;
            // glTF's v points down the image; ours up.
            let uvs: Vec<[f64; 2]> = reader
                .read_tex_coords(0)
                .map(|t| t.into_f32().map(|t| [t[0] as f64, 1.0 - t[1] as f64]).collect())
                .unwrap_or_default();
            let has_uv = uvs.len() as u32 == n;
            if has_uv {
                mesh.uvs.extend(uvs);
            }
            let indices: Vec<u32> = match reader.read_indices() {
                Some(i) => i.into_u32().collect(),
                None => (0..n).collect(),
            };
            if let Some(&bad) = indices.iter().find(|&&i| i >= n) {
                return Err(serr!("{what}: a primitive indexes vertex {bad} of {n}"));
            }
            let material = prim.material().index().map_or(fallback, |i| i as u32);
            for f in indices.chunks_exact(3) {
                let uv = has_uv.then(|| [t0 + f[0], t0 + f[1], t0 + f[2]]);
                mesh.triangles.push(Triangle { v: [v0 + f[0], v0 + f[1], v0 + f[2]], uv, material });
            }
        }
    }
    for child in node.children() {
        add_node(mesh, &child, world, buffers, fallback, what)?;
    }
    Ok(())
}

fn texture_of(img: &gltf::image::Data) -> std::result::Result<Texture, String> {
    use gltf::image::Format;
    let channels = match img.format {
        Format::R8 => 1,
        Format::R8G8 => 2,
        Format::R8G8B8 => 3,
        Format::R8G8B8A8 => 4,
        f => return Err(format!("pixel format {f:?} is not read here (8-bit textures only)")),
    };
    let (w, h) = (img.width as usize, img.height as usize);
    if w == 0 || h == 0 || img.pixels.len() < w * h * channels {
        return Err(format!("{w}x{h} texture with {} bytes", img.pixels.len()));
    }
    let data = img
        .pixels
        .chunks_exact(channels)
        .take(w * h)
        .flat_map(|p| {
            let g = p[0] as f32 / 255.0;
            match channels {
                1 | 2 => [g, g, g],
                _ => [g, p[1] as f32 / 255.0, p[2] as f32 / 255.0],
            }
        })
        .collect();
    Ok(Texture { width: w, height: h, data })
}
