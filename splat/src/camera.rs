//! Pinhole cameras, the 3DGS `cameras.json` reader/writer and the COLMAP `cameras`/`images` readers
//! (`.bin` and `.txt`).
//!
//! Convention (see the module docs of [`crate`]): `cx`, `cy` are in pixel-*index* coordinates
//! (pixel j's centre is at u = j). `cameras.json` stores no principal point: like the INRIA
//! rasterizer we put it at the image centre, `cx = W/2 − 0.5`. COLMAP stores the principal point in
//! its continuous convention (pixel centre at j + 0.5), so we subtract 0.5 (INRIA discards COLMAP's
//! cx, cy altogether; we honour them).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{serr, Result, SplatError};
use glam::{DMat3, DQuat, DVec3};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    /// Principal point in pixel-index coordinates.
    pub cx: f64,
    pub cy: f64,
    /// World→camera rotation, row-major (x right, y down, z forward).
    pub rotation: [[f64; 3]; 3],
    /// World→camera translation: `X_cam = R X_world + t`.
    pub translation: [f64; 3],
}

/// Row-major `m[r][c]` (our `Camera`, `cameras.json` and `.npy` layout) to glam's column-major matrix.
pub fn from_rows(m: &[[f64; 3]; 3]) -> DMat3 {
    DMat3::from_cols_array_2d(m).transpose()
}

/// glam matrix to row-major `m[r][c]`.
pub fn to_rows(m: DMat3) -> [[f64; 3]; 3] {
    m.transpose().to_cols_array_2d()
}

/// A rotation whose third row is `forward` (camera z) and whose second row is as close as possible
/// to `down` (camera y): the world→camera rotation of a camera looking along `forward`. (glam's
/// `look_to_*` exist for `DMat4` only and have no fallback for `down ∥ forward`.)
pub fn look_rotation(forward: DVec3, down: DVec3) -> DMat3 {
    let z = forward.normalize_or(forward);
    let down = [down, DVec3::X].into_iter().find(|d| d.cross(z).length() >= 1e-9).unwrap_or(DVec3::Y);
    let x = down.cross(z).normalize_or(DVec3::ZERO);
    DMat3::from_rows(x, z.cross(x), z)
}

/// Largest deviation of `m·mᵀ` from the identity and `det(m) − 1` (orthonormality check; glam has
/// no such measure).
pub fn orthonormality_error(m: &DMat3) -> f64 {
    let e = (*m * m.transpose() - DMat3::IDENTITY).abs().to_cols_array().into_iter().fold(0.0, f64::max);
    e.max((m.determinant() - 1.0).abs())
}

/// Unit quaternion `(w, x, y, z)` with `w >= 0` of a rotation matrix.
pub fn mat_to_quat(m: &DMat3) -> [f64; 4] {
    let q = DQuat::from_mat3(m).normalize();
    let q = if q.w < 0.0 { -q } else { q };
    [q.w, q.x, q.y, q.z]
}

/// The largest image side we accept from a camera file.
pub const MAX_SIDE: u64 = 1 << 15;

impl Camera {
    /// A camera at the image-centre principal point (`cx = W/2 − 0.5`).
    pub fn centered(
        name: &str,
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        rotation: [[f64; 3]; 3],
        translation: [f64; 3],
    ) -> Camera {
        Camera {
            name: name.to_string(),
            width,
            height,
            fx,
            fy,
            cx: width as f64 * 0.5 - 0.5,
            cy: height as f64 * 0.5 - 0.5,
            rotation,
            translation,
        }
    }

    /// A camera at `center` looking at `target`, with image "down" as close to `down` as possible.
    pub fn look_at(
        name: &str,
        width: u32,
        height: u32,
        focal: f64,
        center: [f64; 3],
        target: [f64; 3],
        down: [f64; 3],
    ) -> Camera {
        let (center, target) = (DVec3::from(center), DVec3::from(target));
        let r = look_rotation(target - center, down.into());
        Camera::centered(name, width, height, focal, focal, to_rows(r), (-(r * center)).into())
    }

    /// The world→camera rotation as a glam matrix.
    pub fn r(&self) -> DMat3 {
        from_rows(&self.rotation)
    }

    /// The world→camera translation as a glam vector.
    pub fn t(&self) -> DVec3 {
        self.translation.into()
    }

    /// The camera centre in world coordinates: `C = −Rᵀ t`.
    pub fn c(&self) -> DVec3 {
        -(self.r().transpose() * self.t())
    }

    /// [`Camera::c`] as an array.
    pub fn center(&self) -> [f64; 3] {
        self.c().into()
    }

    pub fn world_to_cam(&self, x: DVec3) -> DVec3 {
        self.r() * x + self.t()
    }

    pub fn cam_to_world(&self, x: DVec3) -> DVec3 {
        self.r().transpose() * (x - self.t())
    }

    /// Projects a camera-frame point to index coordinates.
    pub fn project_cam(&self, x: DVec3) -> (f64, f64) {
        (self.fx * x.x / x.z + self.cx, self.fy * x.y / x.z + self.cy)
    }

    /// Camera-frame point at index coordinates (u, v) and z-depth `z`.
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> DVec3 {
        DVec3::new((u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z)
    }

    /// Camera-frame direction of the ray through index coordinates (u, v) (z = 1).
    pub fn ray(&self, u: f64, v: f64) -> DVec3 {
        DVec3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// The intrinsic matrix in pixel-index convention, row-major.
    pub fn k(&self) -> [[f64; 3]; 3] {
        [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]
    }

    /// World→camera 4x4, row-major.
    pub fn pose(&self) -> [[f64; 4]; 4] {
        let r = &self.rotation;
        let t = self.translation;
        [
            [r[0][0], r[0][1], r[0][2], t[0]],
            [r[1][0], r[1][1], r[1][2], t[1]],
            [r[2][0], r[2][1], r[2][2], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// The same camera at `s` times the resolution (rounded), intrinsics scaled in the continuous
    /// convention (so the image still covers the same field of view).
    pub fn resized(&self, s: f64) -> Camera {
        let w = ((self.width as f64 * s).round() as u32).max(1);
        let h = ((self.height as f64 * s).round() as u32).max(1);
        let sx = w as f64 / self.width as f64;
        let sy = h as f64 / self.height as f64;
        Camera {
            width: w,
            height: h,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            ..self.clone()
        }
    }

    /// Relative pose `(R, t)` taking this camera's frame to `other`'s: `X_o = R X_s + t`.
    pub fn relative_to(&self, other: &Camera) -> (DMat3, DVec3) {
        let r = other.r() * self.r().transpose();
        (r, other.t() - r * self.t())
    }

    fn validate(&self, what: &str) -> Result<()> {
        let w = self.width as u64;
        let h = self.height as u64;
        if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
            return Err(serr!("{what}: image size {w}x{h} is out of range (1..={MAX_SIDE})"));
        }
        for (n, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(serr!("{what}: {n} = {v} must be a positive finite number"));
            }
        }
        for (n, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(serr!("{what}: {n} = {v} is not finite"));
            }
        }
        if self.rotation.iter().flatten().chain(self.translation.iter()).any(|v| !v.is_finite()) {
            return Err(serr!("{what}: pose has a non-finite value"));
        }
        let e = orthonormality_error(&self.r());
        if e > 1e-3 {
            return Err(serr!("{what}: rotation is not a rotation matrix (orthonormality error {e:.2e})"));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// 3DGS cameras.json

#[derive(Serialize, Deserialize)]
struct JsonCam {
    #[serde(default)]
    id: Option<i64>,
    #[serde(default)]
    img_name: Option<String>,
    width: u64,
    height: u64,
    /// Camera centre (world).
    position: [f64; 3],
    /// Camera→world rotation, rows.
    rotation: [[f64; 3]; 3],
    fx: f64,
    fy: f64,
}

/// Parses a 3DGS `cameras.json` (a list of `{id, img_name, width, height, position, rotation, fx, fy}`
/// where `rotation` is the camera→world rotation and `position` the camera centre).
pub fn parse_cameras_json(bytes: &[u8]) -> Result<Vec<Camera>> {
    let list: Vec<JsonCam> = serde_json::from_slice(bytes).map_err(|e| serr!("cameras.json: {e}"))?;
    let mut out = Vec::with_capacity(list.len());
    for (i, c) in list.into_iter().enumerate() {
        let name = c.img_name.clone().unwrap_or_else(|| format!("{:06}", c.id.unwrap_or(i as i64)));
        let what = format!("cameras.json entry {i} ({name})");
        if c.width == 0 || c.height == 0 || c.width > MAX_SIDE || c.height > MAX_SIDE {
            return Err(serr!("{what}: image size {}x{} is out of range (1..={MAX_SIDE})", c.width, c.height));
        }
        let r = from_rows(&c.rotation).transpose();
        let t = -(r * DVec3::from(c.position));
        let cam = Camera::centered(&name, c.width as u32, c.height as u32, c.fx, c.fy, to_rows(r), t.into());
        cam.validate(&what)?;
        out.push(cam);
    }
    if out.is_empty() {
        return Err(serr!("cameras.json has no cameras"));
    }
    Ok(out)
}

/// Serialises cameras in the 3DGS `cameras.json` form. The principal point is not stored (3DGS
/// assumes the image centre), so only centred cameras round-trip exactly.
pub fn to_cameras_json(cams: &[Camera]) -> String {
    let list: Vec<JsonCam> = cams
        .iter()
        .enumerate()
        .map(|(i, c)| JsonCam {
            id: Some(i as i64),
            img_name: Some(c.name.clone()),
            width: c.width as u64,
            height: c.height as u64,
            position: c.center(),
            rotation: to_rows(c.r().transpose()),
            fx: c.fx,
            fy: c.fy,
        })
        .collect();
    serde_json::to_string_pretty(&list).unwrap_or_else(|_| "[]".into())
}

// ---------------------------------------------------------------------------------------------
// COLMAP

/// COLMAP camera model names and parameter counts, by model id.
const MODELS: [(&str, usize); 11] = [
    ("SIMPLE_PINHOLE", 3),
    ("PINHOLE", 4),
    ("SIMPLE_RADIAL", 4),
    ("RADIAL", 5),
    ("OPENCV", 8),
    ("OPENCV_FISHEYE", 8),
    ("FULL_OPENCV", 12),
    ("FOV", 5),
    ("SIMPLE_RADIAL_FISHEYE", 4),
    ("RADIAL_FISHEYE", 5),
    ("THIN_PRISM_FISHEYE", 12),
];

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    pub id: i64,
    pub model: usize,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub id: i64,
    /// (qw, qx, qy, qz), world→camera.
    pub q: [f64; 4],
    pub t: [f64; 3],
    pub camera_id: i64,
    pub name: String,
}

struct Cursor<'a> {
    b: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, field: &str) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.b.len()).ok_or_else(|| {
            serr!("{}: truncated at byte {} reading {field} (file has {} bytes)", self.what, self.pos, self.b.len())
        })?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u64(&mut self, f: &str) -> Result<u64> {
        let s = self.take(8, f)?;
        Ok(u64::from_le_bytes(s.try_into().unwrap_or([0; 8])))
    }
    fn i32(&mut self, f: &str) -> Result<i32> {
        let s = self.take(4, f)?;
        Ok(i32::from_le_bytes(s.try_into().unwrap_or([0; 4])))
    }
    fn f64(&mut self, f: &str) -> Result<f64> {
        let s = self.take(8, f)?;
        Ok(f64::from_le_bytes(s.try_into().unwrap_or([0; 8])))
    }
    fn remaining(&self) -> usize {
        self.b.len() - self.pos
    }
}

fn model_of(id: i64, model: i64, what: &str) -> Result<usize> {
    if model < 0 || model as usize >= MODELS.len() {
        return Err(serr!("{what}: camera {id} has unknown model id {model}"));
    }
    Ok(model as usize)
}

/// Parses COLMAP `cameras.bin`.
pub fn parse_cameras_bin(bytes: &[u8]) -> Result<Vec<ColmapCamera>> {
    let mut c = Cursor { b: bytes, pos: 0, what: "cameras.bin" };
    let n = c.u64("num_cameras")?;
    let mut out = Vec::with_capacity((n as usize).min(c.remaining() / 24));
    for i in 0..n {
        let id = c.i32(&format!("camera {i} id"))? as i64;
        let model = model_of(id, c.i32(&format!("camera {id} model"))? as i64, "cameras.bin")?;
        let width = c.u64(&format!("camera {id} width"))?;
        let height = c.u64(&format!("camera {id} height"))?;
        let mut params = Vec::with_capacity(MODELS[model].1);
        for k in 0..MODELS[model].1 {
            params.push(c.f64(&format!("camera {id} parameter {k}"))?);
        }
        out.push(ColmapCamera { id, model, width, height, params });
    }
    if c.remaining() != 0 {
        return Err(serr!("cameras.bin: {} trailing bytes after {n} cameras", c.remaining()));
    }
    Ok(out)
}

/// Parses COLMAP `images.bin` (the 2D points are skipped).
pub fn parse_images_bin(bytes: &[u8]) -> Result<Vec<ColmapImage>> {
    let mut c = Cursor { b: bytes, pos: 0, what: "images.bin" };
    let n = c.u64("num_reg_images")?;
    let mut out = Vec::with_capacity((n as usize).min(c.remaining() / 73));
    for i in 0..n {
        let id = c.i32(&format!("image {i} id"))? as i64;
        let mut q = [0f64; 4];
        for (k, v) in q.iter_mut().enumerate() {
            *v = c.f64(&format!("image {id} q[{k}]"))?;
        }
        let mut t = [0f64; 3];
        for (k, v) in t.iter_mut().enumerate() {
            *v = c.f64(&format!("image {id} t[{k}]"))?;
        }
        let camera_id = c.i32(&format!("image {id} camera_id"))? as i64;
        let start = c.pos;
        let nul = bytes[start..].iter().take(4096).position(|&b| b == 0).ok_or_else(|| {
            serr!("images.bin: image {id} name at byte {start} has no NUL terminator within 4096 bytes")
        })?;
        let name = std::str::from_utf8(&bytes[start..start + nul])
            .map_err(|_| serr!("images.bin: image {id} name at byte {start} is not UTF-8"))?
            .to_string();
        c.pos = start + nul + 1;
        let np = c.u64(&format!("image {id} num_points2D"))?;
        let skip = np
            .checked_mul(24)
            .and_then(|s| usize::try_from(s).ok())
            .ok_or_else(|| serr!("images.bin: image {id} has an impossible num_points2D {np}"))?;
        c.take(skip, &format!("image {id} points2D ({np} points)"))?;
        out.push(ColmapImage { id, q, t, camera_id, name });
    }
    if c.remaining() != 0 {
        return Err(serr!("images.bin: {} trailing bytes after {n} images", c.remaining()));
    }
    Ok(out)
}

fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r'))).filter(|(_, l)| !l.starts_with('#'))
}

fn num<T: std::str::FromStr>(w: Option<&str>, what: &str, line: usize, field: &str) -> Result<T> {
    let w = w.ok_or_else(|| serr!("{what} line {line}: missing {field}"))?;
    w.parse().map_err(|_| serr!("{what} line {line}: bad {field} {w:?}"))
}

/// Parses COLMAP `cameras.txt`.
pub fn parse_cameras_txt(text: &str) -> Result<Vec<ColmapCamera>> {
    let what = "cameras.txt";
    let mut out = Vec::new();
    for (ln, line) in data_lines(text) {
        let mut w = line.split_ascii_whitespace();
        let Some(first) = w.next() else { continue };
        let id: i64 = num(Some(first), what, ln, "CAMERA_ID")?;
        let model_name = w.next().ok_or_else(|| serr!("{what} line {ln}: missing MODEL"))?;
        let model = MODELS
            .iter()
            .position(|m| m.0 == model_name)
            .ok_or_else(|| serr!("{what} line {ln}: unknown camera model {model_name:?}"))?;
        let width: u64 = num(w.next(), what, ln, "WIDTH")?;
        let height: u64 = num(w.next(), what, ln, "HEIGHT")?;
        let params: Vec<f64> = w
            .map(|s| s.parse::<f64>().map_err(|_| serr!("{what} line {ln}: bad parameter {s:?}")))
            .collect::<Result<_>>()?;
        if params.len() != MODELS[model].1 {
            return Err(serr!(
                "{what} line {ln}: model {model_name} needs {} parameters, got {}",
                MODELS[model].1,
                params.len()
            ));
        }
        out.push(ColmapCamera { id, model, width, height, params });
    }
    Ok(out)
}

/// Parses COLMAP `images.txt` (two lines per image; the second, the 2D points, is skipped).
pub fn parse_images_txt(text: &str) -> Result<Vec<ColmapImage>> {
    let what = "images.txt";
    let mut out = Vec::new();
    let mut lines = data_lines(text);
    while let Some((ln, line)) = lines.next() {
        if line.trim().is_empty() {
            continue;
        }
        let mut w = line.split_ascii_whitespace();
        let id: i64 = num(w.next(), what, ln, "IMAGE_ID")?;
        let mut q = [0f64; 4];
        for (k, v) in q.iter_mut().enumerate() {
            *v = num(w.next(), what, ln, ["QW", "QX", "QY", "QZ"][k])?;
        }
        let mut t = [0f64; 3];
        for (k, v) in t.iter_mut().enumerate() {
            *v = num(w.next(), what, ln, ["TX", "TY", "TZ"][k])?;
        }
        let camera_id: i64 = num(w.next(), what, ln, "CAMERA_ID")?;
        let name: Vec<&str> = w.collect();
        if name.is_empty() {
            return Err(serr!("{what} line {ln}: missing NAME"));
        }
        out.push(ColmapImage { id, q, t, camera_id, name: name.join(" ") });
        lines.next(); // POINTS2D line (may be empty or absent at the end)
    }
    Ok(out)
}

/// Combines COLMAP cameras and images into [`Camera`]s, sorted by image name (as 3DGS does).
pub fn colmap_to_cameras(cams: &[ColmapCamera], images: &[ColmapImage]) -> Result<Vec<Camera>> {
    let mut out = Vec::with_capacity(images.len());
    for im in images {
        let cam = cams.iter().find(|c| c.id == im.camera_id).ok_or_else(|| {
            serr!("COLMAP image {} ({}) refers to camera {}, which does not exist", im.id, im.name, im.camera_id)
        })?;
        let (fx, fy, cx, cy) = match cam.model {
            0 => (cam.params[0], cam.params[0], cam.params[1], cam.params[2]),
            1 => (cam.params[0], cam.params[1], cam.params[2], cam.params[3]),
            m => {
                return Err(serr!(
                    "COLMAP camera {} uses model {} (id {m}): only PINHOLE and SIMPLE_PINHOLE (undistorted) are supported; undistort the images first (colmap image_undistorter), as 3DGS requires",
                    cam.id,
                    MODELS[m].0
                ))
            }
        };
        if cam.width == 0 || cam.height == 0 || cam.width > MAX_SIDE || cam.height > MAX_SIDE {
            return Err(serr!("COLMAP camera {}: image size {}x{} is out of range", cam.id, cam.width, cam.height));
        }
        let qn = im.q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(qn.is_finite() && qn > 1e-9) {
            return Err(serr!("COLMAP image {} ({}): quaternion {:?} cannot be normalised", im.id, im.name, im.q));
        }
        let q = [im.q[0] / qn, im.q[1] / qn, im.q[2] / qn, im.q[3] / qn];
        let c = Camera {
            name: im.name.clone(),
            width: cam.width as u32,
            height: cam.height as u32,
            fx,
            fy,
            cx: cx - 0.5,
            cy: cy - 0.5,
            rotation: to_rows(DMat3::from_quat(DQuat::from_xyzw(q[1], q[2], q[3], q[0]))),
            translation: im.t,
        };
        c.validate(&format!("COLMAP image {} ({})", im.id, im.name))?;
        out.push(c);
    }
    if out.is_empty() {
        return Err(serr!("COLMAP model has no images"));
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Loads cameras from a `cameras.json`, a COLMAP model folder (`cameras.bin`+`images.bin`, or the
/// `.txt` pair), or one of the COLMAP files inside such a folder.
pub fn load_cameras(path: &Path) -> Result<Vec<Camera>> {
    let read = |p: &Path| std::fs::read(p).map_err(|e| serr!("cannot read {}: {e}", p.display()));
    let ctx = |e: SplatError| SplatError(format!("{}: {e}", path.display()));
    if path.extension().is_some_and(|e| e == "json") {
        return parse_cameras_json(&read(path)?).map_err(ctx);
    }
    let dir = if path.is_dir() { path.to_path_buf() } else { path.parent().unwrap_or(Path::new(".")).to_path_buf() };
    if dir.join("cameras.bin").exists() && dir.join("images.bin").exists() {
        let cams = parse_cameras_bin(&read(&dir.join("cameras.bin"))?).map_err(ctx)?;
        let ims = parse_images_bin(&read(&dir.join("images.bin"))?).map_err(ctx)?;
        return colmap_to_cameras(&cams, &ims).map_err(ctx);
    }
    if dir.join("cameras.txt").exists() && dir.join("images.txt").exists() {
        let text = |p: &Path| -> Result<String> {
            String::from_utf8(read(p)?).map_err(|_| serr!("{} is not UTF-8 text", p.display()))
        };
        let cams = parse_cameras_txt(&text(&dir.join("cameras.txt"))?).map_err(ctx)?;
        let ims = parse_images_txt(&text(&dir.join("images.txt"))?).map_err(ctx)?;
        return colmap_to_cameras(&cams, &ims).map_err(ctx);
    }
    Err(serr!(
        "{}: not a cameras.json and no COLMAP cameras/images (.bin or .txt) found in {}",
        path.display(),
        dir.display()
    ))
}

/// Serialises COLMAP cameras as `cameras.bin` (for tests and tools).
pub fn cameras_bin_bytes(cams: &[ColmapCamera]) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(&(cams.len() as u64).to_le_bytes());
    for c in cams {
        out.extend_from_slice(&(c.id as i32).to_le_bytes());
        out.extend_from_slice(&(c.model as i32).to_le_bytes());
        out.extend_from_slice(&c.width.to_le_bytes());
        out.extend_from_slice(&c.height.to_le_bytes());
        for p in &c.params {
            out.extend_from_slice(&p.to_le_bytes());
        }
    }
    out
}

/// Serialises COLMAP images as `images.bin` with `points` 2D points each (for tests and tools).
pub fn images_bin_bytes(images: &[ColmapImage], points: u64) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(&(images.len() as u64).to_le_bytes());
    for im in images {
        out.extend_from_slice(&(im.id as i32).to_le_bytes());
        for v in im.q.iter().chain(im.t.iter()) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&(im.camera_id as i32).to_le_bytes());
        out.extend_from_slice(im.name.as_bytes());
        out.push(0);
        out.extend_from_slice(&points.to_le_bytes());
        for k in 0..points {
            out.extend_from_slice(&(k as f64).to_le_bytes());
            out.extend_from_slice(&(k as f64 * 0.5).to_le_bytes());
            out.extend_from_slice(&(-1i64).to_le_bytes());
        }
    }
    out
}

/// A COLMAP camera as it would describe `c` (PINHOLE, continuous principal point).
pub fn to_colmap(c: &Camera, id: i64) -> (ColmapCamera, ColmapImage) {
    (
        ColmapCamera {
            id,
            model: 1,
            width: c.width as u64,
            height: c.height as u64,
            params: vec![c.fx, c.fy, c.cx + 0.5, c.cy + 0.5],
        },
        ColmapImage { id, q: mat_to_quat(&c.r()), t: c.translation, camera_id: id, name: c.name.clone() },
    )
}
