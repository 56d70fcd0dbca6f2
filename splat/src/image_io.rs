//! Atomic file writes, PNG output of rendered frames (drawing is in [`crate::draw`]), texture
//! loading and the depth colour ramp.

use std::path::Path;

use super::{serr, Result};

/// Writes `bytes` atomically (see [`crate::atomic_file`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    crate::atomic_file::write(path, bytes).map_err(|e| serr!("cannot write {}: {e}", path.display()))
}

pub use crate::draw::Rgb8;

/// Checks that PNG or JPEG bytes are structurally complete, since decoders can return a partial
/// image without an error (the JPEG decoder fills a truncated scan with grey). PNG: the chunk
/// sequence must reach `IEND`. JPEG: the marker segments must lead to a scan, and the scans to the
/// `EOI` marker (APPn segments, embedded thumbnails included, are skipped by their lengths). Other
/// formats pass. Bytes after the end marker are allowed. Never panics.
pub fn check_complete(bytes: &[u8]) -> std::result::Result<(), String> {
    const PNG_SIG: &[u8] = b"\x89PNG\r\n\x1a\n";
    if let Some(mut rest) = bytes.strip_prefix(PNG_SIG) {
        loop {
            if rest.len() < 12 {
                return Err("truncated PNG: the file ends before its IEND chunk".into());
            }
            let len = u32::from_be_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize;
            let kind = &rest[4..8];
            let Some(next) = len.checked_add(12).and_then(|n| rest.get(n..)) else {
                return Err(format!(
                    "truncated PNG: chunk {} needs {len} bytes, the file ends first",
                    String::from_utf8_lossy(kind)
                ));
            };
            if kind == b"IEND" {
                return Ok(());
            }
            rest = next;
        }
    }
    if bytes.starts_with(&[0xFF, 0xD8]) {
        let truncated = || Err("truncated JPEG: the file ends before its end-of-image marker".to_string());
        let mut i = 2;
        let mut in_scan = false;
        loop {
            if in_scan {
                // Entropy-coded data: 0xFF is followed by 0x00 (a stuffed byte), a restart marker
                // or fill bytes; any other marker ends the scan.
                match bytes[i..].iter().position(|&b| b == 0xFF) {
                    None => return truncated(),
                    Some(k) => i += k,
                }
                match bytes.get(i + 1) {
                    None => return truncated(),
                    Some(0x00) | Some(0xD0..=0xD7) => {
                        i += 2;
                        continue;
                    }
                    Some(0xFF) => {
                        i += 1;
                        continue;
                    }
                    Some(_) => in_scan = false,
                }
            }
            // At a marker.
            while bytes.get(i) == Some(&0xFF) && bytes.get(i + 1) == Some(&0xFF) {
                i += 1;
            }
            let (Some(&0xFF), Some(&m)) = (bytes.get(i), bytes.get(i + 1)) else {
                return if i >= bytes.len().saturating_sub(1) {
                    truncated()
                } else {
                    Err(format!("corrupt JPEG: no marker at byte {i}"))
                };
            };
            i += 2;
            match m {
                0xD9 => return Ok(()),
                0x01 | 0xD0..=0xD7 => continue,
                _ => {
                    let (Some(&a), Some(&b)) = (bytes.get(i), bytes.get(i + 1)) else { return truncated() };
                    let len = u16::from_be_bytes([a, b]) as usize;
                    if len < 2 {
                        return Err(format!("corrupt JPEG: segment length {len} at byte {i}"));
                    }
                    if i + len > bytes.len() {
                        return truncated();
                    }
                    i += len;
                    in_scan = m == 0xDA;
                }
            }
        }
    }
    Ok(())
}

impl Rgb8 {
    /// Quantises a float RGB image (H x W x 3) clamped to [0, 1].
    pub fn from_f32(width: usize, height: usize, rgb: &[f32]) -> Rgb8 {
        Rgb8 { width, height, data: rgb.iter().map(|&v| quantize(v)).collect() }
    }

    pub fn png_bytes(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        let enc = image::codecs::png::PngEncoder::new(&mut out);
        image::ImageEncoder::write_image(
            enc,
            &self.data,
            self.width as u32,
            self.height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| serr!("PNG encoding failed: {e}"))?;
        Ok(out)
    }

    /// Writes a PNG atomically.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.png_bytes()?)
    }
}

pub fn quantize(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// A float RGB texture in [0, 1], sampled bilinearly with clamped borders.
#[derive(Clone, Debug)]
pub struct Texture {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Texture {
    pub fn from_bytes(bytes: &[u8], what: &str) -> Result<Texture> {
        check_complete(bytes).map_err(|e| serr!("cannot decode image {what}: {e}"))?;
        let img = image::load_from_memory(bytes).map_err(|e| serr!("cannot decode image {what}: {e}"))?.to_rgb8();
        let (w, h) = img.dimensions();
        if w == 0 || h == 0 {
            return Err(serr!("image {what} is empty"));
        }
        Ok(Texture {
            width: w as usize,
            height: h as usize,
            data: img.into_raw().into_iter().map(|v| v as f32 / 255.0).collect(),
        })
    }

    pub fn load(path: &Path) -> Result<Texture> {
        let bytes = std::fs::read(path).map_err(|e| serr!("cannot read {}: {e}", path.display()))?;
        Texture::from_bytes(&bytes, &path.display().to_string())
    }

    /// Bilinear sample at (u, v) in [0, 1]² (u along the width), repeating.
    pub fn sample(&self, u: f64, v: f64) -> [f32; 3] {
        let fx = (u.rem_euclid(1.0)) * (self.width as f64 - 1.0);
        let fy = (v.rem_euclid(1.0)) * (self.height as f64 - 1.0);
        let x0 = fx.floor() as usize;
        let y0 = fy.floor() as usize;
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let ax = (fx - x0 as f64) as f32;
        let ay = (fy - y0 as f64) as f32;
        let px = |x: usize, y: usize, c: usize| self.data[(y * self.width + x) * 3 + c];
        let mut out = [0f32; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let top = px(x0, y0, c) * (1.0 - ax) + px(x1, y0, c) * ax;
            let bot = px(x0, y1, c) * (1.0 - ax) + px(x1, y1, c) * ax;
            *o = top * (1.0 - ay) + bot * ay;
        }
        out
    }
}

/// The photographs bundled with the crate (scikit-image sample data, CC0; see `runtime/assets`).
pub fn bundled_textures() -> Vec<Texture> {
    let sources: [(&[u8], &str); 2] = [
        (include_bytes!("../assets/chelsea.jpg"), "chelsea.jpg"),
        (include_bytes!("../assets/coffee.jpg"), "coffee.jpg"),
    ];
    sources.iter().filter_map(|(b, n)| Texture::from_bytes(b, n).ok()).collect()
}

/// A "turbo"-like colour map for depth pictures: 0 (invalid) is black; the colours span the 2nd to
/// 98th percentile of the valid depths ([`depth_range`]).
pub fn colorize_depth(depth: &[f32], width: usize, height: usize) -> Rgb8 {
    let mut img = Rgb8::new(width, height, [0; 3]);
    let Some((lo, hi)) = depth_range(depth) else { return img };
    for (i, &d) in depth.iter().enumerate() {
        if d > 0.0 && d.is_finite() {
            let o = i * 3;
            img.data[o..o + 3].copy_from_slice(&depth_colour(d, lo, hi));
        }
    }
    img
}

/// The 2nd and 98th percentiles of the valid (positive, finite) depths; None without any.
pub fn depth_range(depth: &[f32]) -> Option<(f32, f32)> {
    let mut valid: Vec<f32> = depth.iter().copied().filter(|&d| d > 0.0 && d.is_finite()).collect();
    if valid.is_empty() {
        return None;
    }
    valid.sort_by(f32::total_cmp);
    let lo = valid[valid.len() / 50];
    Some((lo, valid[valid.len() - 1 - valid.len() / 50].max(lo + 1e-6)))
}

/// The colour of depth `d` on the scale [lo, hi] of [`colorize_depth`].
pub fn depth_colour(d: f32, lo: f32, hi: f32) -> [u8; 3] {
    ramp(((d - lo) / (hi - lo)).clamp(0.0, 1.0))
}

/// The depth colour map at t in [0, 1] (near to far).
pub fn ramp(t: f32) -> [u8; 3] {
    // Piecewise-linear blue -> cyan -> green -> yellow -> red.
    let stops: [[f32; 3]; 5] =
        [[0.19, 0.07, 0.23], [0.1, 0.6, 0.9], [0.2, 0.85, 0.4], [0.95, 0.8, 0.1], [0.8, 0.1, 0.05]];
    let x = t * 4.0;
    let i = (x.floor() as usize).min(3);
    let a = x - i as f32;
    let mut c = [0u8; 3];
    for k in 0..3 {
        c[k] = quantize(stops[i][k] * (1.0 - a) + stops[i + 1][k] * a);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::check_complete;

    #[test]
    fn truncated_images_are_incomplete() {
        for (name, b) in [
            ("chelsea.jpg", &include_bytes!("../assets/chelsea.jpg")[..]),
            ("coffee.jpg", &include_bytes!("../assets/coffee.jpg")[..]),
        ] {
            assert_eq!(check_complete(b), Ok(()), "{name}");
            for cut in [b.len() / 2, b.len() - 2, 100, 3] {
                assert!(check_complete(&b[..cut]).is_err(), "{name} cut at {cut}");
            }
        }
        let png = super::Rgb8::new(5, 4, [9, 8, 7]).png_bytes().unwrap();
        assert_eq!(check_complete(&png), Ok(()));
        assert!(check_complete(&png[..png.len() - 6]).is_err());
    }
}
