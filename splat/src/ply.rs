//! The INRIA 3DGS PLY layout (`docs/research/splat-reference.md` §1.1-1.3).
//!
//! Reading: binary little-endian only, properties looked up by name (any order, any scalar type),
//! SH degree 0-3 derived from the number of `f_rest_*` properties, `red/green/blue` accepted in place
//! of `f_dc_*`. Every failure is a [`SplatError`] that names the property, vertex and byte; no input
//! makes the reader panic or allocate more than the file's size justifies.
//!
//! SH coefficients are re-interleaved from the file's channel-major `f_rest[c*K' + (k-1)]` into
//! coefficient-major `sh[(g*K + k)*3 + c]` (K = (degree+1)², coefficient 0 is `f_dc`).

use std::path::Path;

use super::{serr, Result, SplatError};

/// SH band-0 constant.
pub const SH_C0: f32 = 0.282_094_8;

/// Raw Gaussian parameters, exactly as stored in the PLY (logits, log-scales, unnormalised quaternions).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gaussians {
    /// 0..=3.
    pub sh_degree: u32,
    pub positions: Vec<[f32; 3]>,
    /// Opacity before the sigmoid.
    pub opacity_logits: Vec<f32>,
    /// log of the three scales.
    pub log_scales: Vec<[f32; 3]>,
    /// `(w, x, y, z)` as stored, not normalised.
    pub rotations: Vec<[f32; 4]>,
    /// `len() * sh_coeffs() * 3` values, coefficient-major per Gaussian.
    pub sh: Vec<f32>,
}

impl Gaussians {
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
    /// Number of SH coefficients per channel: (degree+1)².
    pub fn sh_coeffs(&self) -> usize {
        sh_coeffs(self.sh_degree)
    }
    /// The SH coefficients of Gaussian `g`: `[k*3 + c]`.
    pub fn sh_of(&self, g: usize) -> &[f32] {
        let k = self.sh_coeffs() * 3;
        &self.sh[g * k..(g + 1) * k]
    }
    /// Checks that all arrays agree in length.
    pub fn check_consistent(&self) -> Result<()> {
        let n = self.len();
        if self.sh_degree > 3 {
            return Err(serr!("SH degree {} is not supported (0..=3)", self.sh_degree));
        }
        if self.opacity_logits.len() != n
            || self.log_scales.len() != n
            || self.rotations.len() != n
            || self.sh.len() != n * self.sh_coeffs() * 3
        {
            return Err(serr!("inconsistent Gaussian arrays"));
        }
        Ok(())
    }
    /// Appends all Gaussians of `other` (same SH degree required).
    pub fn extend(&mut self, other: &Gaussians) -> Result<()> {
        if self.is_empty() && self.sh.is_empty() {
            self.sh_degree = other.sh_degree;
        }
        if other.sh_degree != self.sh_degree {
            return Err(serr!("cannot merge SH degrees {} and {}", self.sh_degree, other.sh_degree));
        }
        self.positions.extend_from_slice(&other.positions);
        self.opacity_logits.extend_from_slice(&other.opacity_logits);
        self.log_scales.extend_from_slice(&other.log_scales);
        self.rotations.extend_from_slice(&other.rotations);
        self.sh.extend_from_slice(&other.sh);
        Ok(())
    }
}

pub fn sh_coeffs(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// The largest header we read (the INRIA header is ~1.3 KB).
const MAX_HEADER: usize = 1 << 20;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Option<Ty> {
        Some(match s {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }
    /// Reads one value from `b` (which holds at least `size()` bytes).
    fn read(self, b: &[u8]) -> f64 {
        let a = |n: usize| -> [u8; 8] {
            let mut x = [0u8; 8];
            x[..n].copy_from_slice(&b[..n]);
            x
        };
        match self {
            Ty::I8 => b[0] as i8 as f64,
            Ty::U8 => b[0] as f64,
            Ty::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Ty::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Ty::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Ty::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Ty::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Ty::F64 => f64::from_le_bytes(a(8)),
        }
    }
}

#[derive(Debug)]
struct Prop {
    name: String,
    ty: Ty,
    offset: usize,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Prop>,
    /// Bytes per record; None when a list property makes records variable-sized.
    stride: Option<usize>,
}

/// Parsed header: the elements and where the body starts.
struct Header {
    elements: Vec<Element>,
    body: usize,
}

fn parse_header(bytes: &[u8]) -> Result<Header> {
    if !bytes.starts_with(b"ply\n") && !bytes.starts_with(b"ply\r\n") {
        return Err(serr!("not a PLY file (it does not start with \"ply\")"));
    }
    let window = &bytes[..bytes.len().min(MAX_HEADER)];
    let end = find(window, b"end_header\n")
        .map(|p| p + b"end_header\n".len())
        .or_else(|| find(window, b"end_header\r\n").map(|p| p + b"end_header\r\n".len()))
        .ok_or_else(|| {
            if bytes.len() > MAX_HEADER {
                serr!("PLY header: no end_header line in the first {MAX_HEADER} bytes")
            } else {
                serr!("PLY header: no end_header line (truncated file?)")
            }
        })?;
    let text =
        std::str::from_utf8(&bytes[..end]).map_err(|e| serr!("PLY header is not text: byte {}", e.valid_up_to()))?;
    let mut format_seen = false;
    let mut elements: Vec<Element> = Vec::new();
    for (lineno, raw) in text.lines().enumerate().skip(1) {
        let line = raw.trim_end_matches('\r');
        let mut it = line.split_ascii_whitespace();
        let Some(kw) = it.next() else { continue };
        let words: Vec<&str> = it.collect();
        let at = lineno + 1;
        match kw {
            "format" => {
                match words.first().copied() {
                    Some("binary_little_endian") => {}
                    Some(f @ ("ascii" | "binary_big_endian")) => {
                        return Err(serr!(
                            "PLY format {f} is not supported: only binary_little_endian (as 3DGS writes it)"
                        ))
                    }
                    _ => return Err(serr!("PLY header line {at}: bad format line {line:?}")),
                }
                if words.get(1).copied() != Some("1.0") {
                    return Err(serr!("PLY header line {at}: unsupported version in {line:?}"));
                }
                format_seen = true;
            }
            "comment" | "obj_info" => {}
            "element" => {
                let (Some(name), Some(count), None) = (words.first(), words.get(1), words.get(2)) else {
                    return Err(serr!("PLY header line {at}: bad element line {line:?}"));
                };
                let count: u64 =
                    count.parse().map_err(|_| serr!("PLY header line {at}: bad element count {count:?}"))?;
                elements.push(Element { name: name.to_string(), count, props: Vec::new(), stride: Some(0) });
            }
            "property" => {
                let Some(el) = elements.last_mut() else {
                    return Err(serr!("PLY header line {at}: property before any element"));
                };
                if words.first().copied() == Some("list") {
                    if words.len() != 4 {
                        return Err(serr!("PLY header line {at}: bad list property {line:?}"));
                    }
                    if el.name == "vertex" {
                        return Err(serr!(
                            "PLY header line {at}: list property `{}` in element vertex is not supported",
                            words[3]
                        ));
                    }
                    el.stride = None;
                    continue;
                }
                let (Some(ty), Some(name), None) = (words.first(), words.get(1), words.get(2)) else {
                    return Err(serr!("PLY header line {at}: bad property line {line:?}"));
                };
                let ty = Ty::parse(ty)
                    .ok_or_else(|| serr!("PLY header line {at}: unknown type {ty:?} of property `{name}`"))?;
                if el.props.iter().any(|p| p.name == *name) {
                    return Err(serr!("PLY header line {at}: property `{name}` appears twice in element {}", el.name));
                }
                let offset = el.stride.unwrap_or(0);
                el.props.push(Prop { name: name.to_string(), ty, offset });
                if let Some(s) = el.stride.as_mut() {
                    *s += ty.size();
                }
            }
            "end_header" => break,
            other => return Err(serr!("PLY header line {at}: unknown keyword {other:?}")),
        }
    }
    if !format_seen {
        return Err(serr!("PLY header has no format line"));
    }
    Ok(Header { elements, body: end })
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Where each field of the 3DGS record lives.
struct Layout {
    pos: [(usize, Ty); 3],
    dc: [(usize, Ty); 3],
    /// `red/green/blue` colours (0..255 or 0..1 for floats) instead of `f_dc_*`.
    rgb: bool,
    rest: Vec<(usize, Ty)>,
    opacity: (usize, Ty),
    scale: [(usize, Ty); 3],
    rot: [(usize, Ty); 4],
}

fn layout(el: &Element) -> Result<Layout> {
    let get = |name: &str| el.props.iter().find(|p| p.name == name).map(|p| (p.offset, p.ty));
    let need = |name: &str| {
        get(name).ok_or_else(|| {
            serr!("PLY element vertex has no property `{name}` (is this a 3DGS scene? a 3DGS PLY has x y z f_dc_0.. opacity scale_0.. rot_0..)")
        })
    };
    let pos = [need("x")?, need("y")?, need("z")?];
    let (dc, rgb) = match (get("f_dc_0"), get("f_dc_1"), get("f_dc_2")) {
        (Some(a), Some(b), Some(c)) => ([a, b, c], false),
        (None, None, None) => match (get("red"), get("green"), get("blue")) {
            (Some(a), Some(b), Some(c)) => ([a, b, c], true),
            _ => return Err(serr!("PLY element vertex has no property `f_dc_0` (nor red/green/blue)")),
        },
        _ => {
            let missing = ["f_dc_0", "f_dc_1", "f_dc_2"].into_iter().find(|n| get(n).is_none()).unwrap_or("f_dc_0");
            return Err(serr!("PLY element vertex has no property `{missing}`"));
        }
    };
    let mut rest_idx: Vec<(usize, usize, Ty)> = Vec::new();
    for p in &el.props {
        if let Some(k) = p.name.strip_prefix("f_rest_") {
            let k: usize = k.parse().map_err(|_| serr!("PLY property `{}`: bad f_rest index", p.name))?;
            rest_idx.push((k, p.offset, p.ty));
        }
    }
    rest_idx.sort_by_key(|r| r.0);
    for (i, r) in rest_idx.iter().enumerate() {
        if r.0 != i {
            return Err(serr!("PLY element vertex has no property `f_rest_{i}` (f_rest_* must be numbered 0..n-1)"));
        }
    }
    let n_rest = rest_idx.len();
    if ![0, 9, 24, 45].contains(&n_rest) {
        return Err(serr!(
            "PLY element vertex has {n_rest} f_rest_* properties: expected 0, 9, 24 or 45 (SH degree 0-3)"
        ));
    }
    if rgb && n_rest > 0 {
        return Err(serr!("PLY element vertex has f_rest_* but red/green/blue instead of f_dc_*"));
    }
    Ok(Layout {
        pos,
        dc,
        rgb,
        rest: rest_idx.into_iter().map(|r| (r.1, r.2)).collect(),
        opacity: need("opacity")?,
        scale: [need("scale_0")?, need("scale_1")?, need("scale_2")?],
        rot: [need("rot_0")?, need("rot_1")?, need("rot_2")?, need("rot_3")?],
    })
}

/// Parses a 3DGS PLY from memory.
pub fn parse(bytes: &[u8]) -> Result<Gaussians> {
    let header = parse_header(bytes)?;
    let mut offset = header.body;
    let mut vertex = None;
    for el in &header.elements {
        if el.name == "vertex" {
            vertex = Some(el);
            break;
        }
        let stride = el.stride.ok_or_else(|| {
            serr!("PLY element `{}` before vertex has a list property: cannot locate the vertex data", el.name)
        })?;
        let size = (el.count as u128) * stride as u128;
        offset = usize::try_from(offset as u128 + size)
            .ok()
            .filter(|&o| o <= bytes.len())
            .ok_or_else(|| serr!("PLY element `{}` ({} records) runs past the end of the file", el.name, el.count))?;
    }
    let el = vertex.ok_or_else(|| serr!("PLY file has no element vertex"))?;
    let stride = el.stride.unwrap_or(0);
    if stride == 0 {
        return Err(serr!("PLY element vertex has no properties"));
    }
    let lay = layout(el)?;
    let n = el.count;
    let avail = (bytes.len() - offset) / stride;
    if (avail as u64) < n {
        let end = offset as u128 + n as u128 * stride as u128;
        return Err(serr!(
            "PLY data truncated: vertex {avail} of {n} would end at byte {} but the file has {} bytes ({stride} bytes per vertex from byte {offset})",
            (offset + (avail + 1) * stride).min(end as usize),
            bytes.len()
        ));
    }
    let n = n as usize;
    let degree = match lay.rest.len() {
        0 => 0,
        9 => 1,
        24 => 2,
        _ => 3,
    };
    let k = sh_coeffs(degree);
    let rest_per = k - 1;
    let mut g = Gaussians {
        sh_degree: degree,
        positions: Vec::with_capacity(n),
        opacity_logits: Vec::with_capacity(n),
        log_scales: Vec::with_capacity(n),
        rotations: Vec::with_capacity(n),
        sh: Vec::with_capacity(n * k * 3),
    };
    let data = &bytes[offset..offset + n * stride];
    let all_f32 = el.props.iter().all(|p| p.ty == Ty::F32);
    let names = |o: usize| el.props.iter().find(|p| p.offset == o).map(|p| p.name.as_str()).unwrap_or("?");
    let mut sh_tmp = vec![0f32; k * 3];
    for (v, row) in data.chunks_exact(stride).enumerate() {
        // Values go through f32 either way: fast path for the all-float files 3DGS writes.
        let rd = |(o, t): (usize, Ty)| -> f32 {
            if all_f32 {
                f32::from_le_bytes([row[o], row[o + 1], row[o + 2], row[o + 3]])
            } else {
                t.read(&row[o..]) as f32
            }
        };
        let check = |x: f32, o: usize| -> Result<f32> {
            if x.is_finite() {
                Ok(x)
            } else {
                Err(serr!(
                    "PLY property `{}` of vertex {v} (byte {}) is {x}: not a finite number",
                    names(o),
                    offset + v * stride + o
                ))
            }
        };
        let f = |slot: (usize, Ty)| check(rd(slot), slot.0);
        g.positions.push([f(lay.pos[0])?, f(lay.pos[1])?, f(lay.pos[2])?]);
        for (c, &slot) in lay.dc.iter().enumerate() {
            let x = f(slot)?;
            sh_tmp[c] = if lay.rgb {
                let unit = if slot.1 == Ty::U8 { x / 255.0 } else { x };
                (unit - 0.5) / SH_C0
            } else {
                x
            };
        }
        for c in 0..3 {
            for j in 0..rest_per {
                sh_tmp[(j + 1) * 3 + c] = f(lay.rest[c * rest_per + j])?;
            }
        }
        g.sh.extend_from_slice(&sh_tmp);
        g.opacity_logits.push(f(lay.opacity)?);
        g.log_scales.push([f(lay.scale[0])?, f(lay.scale[1])?, f(lay.scale[2])?]);
        g.rotations.push([f(lay.rot[0])?, f(lay.rot[1])?, f(lay.rot[2])?, f(lay.rot[3])?]);
    }
    Ok(g)
}

/// Reads a 3DGS PLY file.
pub fn read(path: &Path) -> Result<Gaussians> {
    let bytes = std::fs::read(path).map_err(|e| serr!("cannot read {}: {e}", path.display()))?;
    parse(&bytes).map_err(|e| SplatError(format!("{}: {e}", path.display())))
}

/// The number of vertices (Gaussians) a PLY file's header declares, reading only the header (for
/// sizing a run before loading the scene).
pub fn header_vertex_count(path: &Path) -> Result<u64> {
    use std::io::Read;
    let f = std::fs::File::open(path).map_err(|e| serr!("cannot read {}: {e}", path.display()))?;
    let mut head = Vec::new();
    f.take(MAX_HEADER as u64).read_to_end(&mut head).map_err(|e| serr!("cannot read {}: {e}", path.display()))?;
    let h = parse_header(&head).map_err(|e| SplatError(format!("{}: {e}", path.display())))?;
    Ok(h.elements.iter().find(|e| e.name == "vertex").map_or(0, |e| e.count))
}

/// Serialises in the exact INRIA layout (`x y z nx ny nz f_dc_* f_rest_* opacity scale_* rot_*`).
pub fn to_bytes(g: &Gaussians) -> Result<Vec<u8>> {
    g.check_consistent()?;
    let k = g.sh_coeffs();
    let rest_per = k - 1;
    let mut h = String::from("ply\nformat binary_little_endian 1.0\n");
    h += &format!("element vertex {}\n", g.len());
    for p in ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] {
        h += &format!("property float {p}\n");
    }
    for i in 0..3 * rest_per {
        h += &format!("property float f_rest_{i}\n");
    }
    for p in ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"] {
        h += &format!("property float {p}\n");
    }
    h += "end_header\n";
    let floats = 17 + 3 * rest_per;
    let mut out = Vec::with_capacity(h.len() + g.len() * floats * 4);
    out.extend_from_slice(h.as_bytes());
    let mut put = |x: f32| out.extend_from_slice(&x.to_le_bytes());
    for i in 0..g.len() {
        let sh = g.sh_of(i);
        for x in g.positions[i] {
            put(x);
        }
        for _ in 0..3 {
            put(0.0);
        }
        for &v in &sh[..3] {
            put(v);
        }
        for c in 0..3 {
            for j in 0..rest_per {
                put(sh[(j + 1) * 3 + c]);
            }
        }
        put(g.opacity_logits[i]);
        for x in g.log_scales[i] {
            put(x);
        }
        for x in g.rotations[i] {
            put(x);
        }
    }
    Ok(out)
}

/// Writes a 3DGS PLY atomically (temporary name, then rename).
pub fn write(path: &Path, g: &Gaussians) -> Result<()> {
    let bytes = to_bytes(g)?;
    super::image_io::write_atomic(path, &bytes)
}
