//! Image input for `matchgs match`: decoding, grayscale conversion and resizing to the network size.
//!
//! * **Decoding**: PNG and JPEG of any colour type and bit depth (the `image` crate).
//! * **Grayscale** like OpenCV's `cv2.IMREAD_GRAYSCALE` / `cvtColor(RGB2GRAY)` that the upstream
//!   demo uses: BT.601 luma `Y = 0.299 R + 0.587 G + 0.114 B`, computed in OpenCV's fixed point,
//!   `(4899 R + 9617 G + 1868 B + 8192) >> 14`. Gray images are taken as they are; alpha is
//!   ignored (not composited); 16-bit samples are reduced to 8 bits by keeping the high byte
//!   (`v >> 8`, libpng's `png_set_strip_16`, which OpenCV uses); float samples are clamped to
//!   [0, 1] and rounded. (OpenCV decodes a JPEG straight to its luma plane; decoding to RGB first
//!   and converting back can differ by one grey level on some pixels.)
//! * **Resizing** like `cv2.resize(..., interpolation=INTER_LINEAR)`: bilinear with half-pixel
//!   centres (`src = (dst + 0.5) * in/out - 0.5`, clamped to the border) in OpenCV's 11-bit fixed
//!   point, no antialiasing.

use std::path::Path;

/// An 8-bit grayscale image, rows packed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Gray {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

/// Largest image side accepted by the decoder (a decompression-bomb guard).
pub const MAX_DECODE_SIDE: u32 = 32_768;
/// Most bytes the decoder may allocate for one image.
pub const MAX_DECODE_BYTES: u64 = 1 << 30;

/// Reads `path` as 8-bit grayscale (see the module docs). Errors are one-line messages.
pub fn load_gray(path: &Path) -> Result<Gray, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot open image {}: {e}", path.display()))?;
    decode_gray(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// The images directly in `dir` (`.png`, `.jpg`, `.jpeg`, `.pgm`, any case), sorted by path.
pub fn images_in(dir: &Path) -> Result<Vec<std::path::PathBuf>, String> {
    let rd = std::fs::read_dir(dir).map_err(|e| format!("cannot list {}: {e}", dir.display()))?;
    let mut v: Vec<std::path::PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
            matches!(ext.as_str(), "png" | "jpg" | "jpeg" | "pgm")
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Decodes PNG or JPEG bytes to 8-bit grayscale, refusing images over [`MAX_DECODE_SIDE`] or
/// needing more than [`MAX_DECODE_BYTES`], and truncated or structurally corrupt files (a JPEG
/// decoder returns a partial image for a truncated file: see
/// [`matchgs_splat::image_io::check_complete`]). Never panics; errors are one-line messages.
pub fn decode_gray(bytes: &[u8]) -> Result<Gray, String> {
    matchgs_splat::image_io::check_complete(bytes)?;
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read image: {e}"))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_DECODE_SIDE);
    limits.max_image_height = Some(MAX_DECODE_SIDE);
    limits.max_alloc = Some(MAX_DECODE_BYTES);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| format!("cannot decode image: {e}"))?;
    Ok(to_gray(&img))
}

/// The width and height of PNG or JPEG bytes, read from the header only (no pixel is decoded), so
/// that sizes can be checked before any large allocation.
pub fn dimensions(bytes: &[u8]) -> Result<(usize, usize), String> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read image: {e}"))?;
    let (w, h) = reader.into_dimensions().map_err(|e| format!("cannot decode image: {e}"))?;
    Ok((w as usize, h as usize))
}

/// OpenCV's fixed-point BT.601 luma of one 8-bit RGB pixel.
#[inline]
pub fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((4899 * r as u32 + 9617 * g as u32 + 1868 * b as u32 + 8192) >> 14) as u8
}

fn f2u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Converts any decoded image to 8-bit grayscale.
pub fn to_gray(img: &image::DynamicImage) -> Gray {
    use image::DynamicImage as D;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let hi = |v: u16| (v >> 8) as u8;
    let pixels: Vec<u8> = match img {
        D::ImageLuma8(b) => b.as_raw().clone(),
        D::ImageLumaA8(b) => b.as_raw().chunks_exact(2).map(|p| p[0]).collect(),
        D::ImageRgb8(b) => b.as_raw().chunks_exact(3).map(|p| luma(p[0], p[1], p[2])).collect(),
        D::ImageRgba8(b) => b.as_raw().chunks_exact(4).map(|p| luma(p[0], p[1], p[2])).collect(),
        D::ImageLuma16(b) => b.as_raw().iter().map(|&v| hi(v)).collect(),
        D::ImageLumaA16(b) => b.as_raw().chunks_exact(2).map(|p| hi(p[0])).collect(),
        D::ImageRgb16(b) => b.as_raw().chunks_exact(3).map(|p| luma(hi(p[0]), hi(p[1]), hi(p[2]))).collect(),
        D::ImageRgba16(b) => b.as_raw().chunks_exact(4).map(|p| luma(hi(p[0]), hi(p[1]), hi(p[2]))).collect(),
        D::ImageRgb32F(b) => b.as_raw().chunks_exact(3).map(|p| luma(f2u8(p[0]), f2u8(p[1]), f2u8(p[2]))).collect(),
        D::ImageRgba32F(b) => b.as_raw().chunks_exact(4).map(|p| luma(f2u8(p[0]), f2u8(p[1]), f2u8(p[2]))).collect(),
        other => other.to_rgb8().as_raw().chunks_exact(3).map(|p| luma(p[0], p[1], p[2])).collect(),
    };
    Gray { width: w, height: h, pixels }
}

/// How the network input size is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resize {
    /// Floor each side to a multiple of 32 (upstream's demo; the default).
    Floor32,
    /// Use the image as it is (sides must already be multiples of 32).
    None,
    /// Exactly `w x h` (multiples of 32).
    Exact(usize, usize),
    /// Scale so the longer side is `n` (aspect kept, rounded), then floor each side to a
    /// multiple of 32.
    Long(usize),
}

impl std::str::FromStr for Resize {
    type Err = String;
    fn from_str(s: &str) -> Result<Resize, String> {
        let s = s.trim();
        match s {
            "floor32" | "default" => return Ok(Resize::Floor32),
            "none" => return Ok(Resize::None),
            _ => {}
        }
        if let Some(n) = s.strip_prefix("long=") {
            let n: usize = n.parse().map_err(|_| format!("--resize long=N: {n:?} is not a number"))?;
            if n < 32 {
                return Err("--resize long=N: N must be at least 32".into());
            }
            return Ok(Resize::Long(n));
        }
        if let Some((w, h)) = s.split_once(['x', 'X']) {
            let w: usize = w.parse().map_err(|_| format!("--resize WxH: {w:?} is not a number"))?;
            let h: usize = h.parse().map_err(|_| format!("--resize WxH: {h:?} is not a number"))?;
            if w < 32 || h < 32 || !w.is_multiple_of(32) || !h.is_multiple_of(32) {
                return Err(format!("--resize {w}x{h}: both sides must be multiples of 32, at least 32"));
            }
            return Ok(Resize::Exact(w, h));
        }
        Err(format!("--resize {s:?}: expected floor32, none, WxH or long=N"))
    }
}

fn floor32(v: usize) -> usize {
    v / 32 * 32
}

/// The network size for an image of `w x h`, or a one-line reason why there is none.
pub fn target_size(w: usize, h: usize, mode: Resize) -> Result<(usize, usize), String> {
    let (tw, th) = match mode {
        Resize::Floor32 => (floor32(w), floor32(h)),
        Resize::None => {
            if !w.is_multiple_of(32) || !h.is_multiple_of(32) {
                return Err(format!(
                    "image is {w}x{h}; with --resize none both sides must be multiples of 32 (use the default resize)"
                ));
            }
            (w, h)
        }
        Resize::Exact(tw, th) => (tw, th),
        Resize::Long(n) => {
            let s = n as f64 / w.max(h).max(1) as f64;
            (floor32((w as f64 * s).round() as usize), floor32((h as f64 * s).round() as usize))
        }
    };
    if tw < 32 || th < 32 {
        return Err(format!(
            "image is {w}x{h}; it needs at least 32 pixels on each side after resizing (got {tw}x{th})"
        ));
    }
    Ok((tw, th))
}

/// Per-axis source indices and 11-bit weights of OpenCV's INTER_LINEAR.
fn axis_coeffs(src: usize, dst: usize) -> Vec<(usize, usize, i32, i32)> {
    const ONE: f32 = 2048.0;
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut sx = f.floor() as isize;
            let mut fx = f - sx as f32;
            if sx < 0 {
                fx = 0.0;
                sx = 0;
            }
            if sx as usize >= src - 1 {
                fx = 0.0;
                sx = src as isize - 1;
            }
            let c0 = ((1.0 - fx) * ONE).round() as i32;
            let s0 = sx as usize;
            let s1 = (s0 + 1).min(src - 1);
            (s0, s1, c0, 2048 - c0)
        })
        .collect()
}

/// Maps a coordinate of a resized image back to the image it was resized from: a point `v` on
/// an axis of `net` pixels lies at `(v + 0.5) * orig / net - 0.5` on the original axis of `orig`
/// pixels. Both are in the OpenCV convention (pixel centres at integer coordinates, so pixel `k`
/// covers `[k - 0.5, k + 0.5]`), and this is the exact inverse of the sampling position of
/// [`resize`] (and of OpenCV's `INTER_LINEAR` and `INTER_AREA`): the centre of network pixel `k`
/// maps to the original position [`resize`] sampled for it. Identity when `net == orig`.
pub fn to_original(v: f32, net: usize, orig: usize) -> f32 {
    if net == orig || net == 0 {
        return v;
    }
    ((v as f64 + 0.5) * (orig as f64 / net as f64) - 0.5) as f32
}

/// Bilinear resize (OpenCV INTER_LINEAR semantics for 8-bit images).
pub fn resize(img: &Gray, tw: usize, th: usize) -> Gray {
    if tw == img.width && th == img.height {
        return img.clone();
    }
    let xs = axis_coeffs(img.width, tw);
    let ys = axis_coeffs(img.height, th);
    let hrow = |y: usize| -> Vec<i32> {
        let row = &img.pixels[y * img.width..(y + 1) * img.width];
        xs.iter().map(|&(a, b, ca, cb)| row[a] as i32 * ca + row[b] as i32 * cb).collect()
    };
    let mut pixels = Vec::with_capacity(tw * th);
    for &(a, b, ca, cb) in &ys {
        let (ra, rb) = (hrow(a), hrow(b));
        for (&va, &vb) in ra.iter().zip(&rb) {
            let v = (va as i64 * ca as i64 + vb as i64 * cb as i64 + (1 << 21)) >> 22;
            pixels.push(v.clamp(0, 255) as u8);
        }
    }
    Gray { width: tw, height: th, pixels }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn luma_matches_opencv_fixed_point() {
        assert_eq!(luma(255, 255, 255), 255);
        assert_eq!(luma(0, 0, 0), 0);
        assert_eq!(luma(255, 0, 0), 76); // 0.299 * 255 = 76.2
        assert_eq!(luma(0, 255, 0), 150); // 0.587 * 255 = 149.7
        assert_eq!(luma(0, 0, 255), 29); // 0.114 * 255 = 29.1
    }

    #[test]
    fn resize_sizes_and_identity() {
        assert_eq!(target_size(640, 480, Resize::Floor32), Ok((640, 480)));
        assert_eq!(target_size(700, 500, Resize::Floor32), Ok((672, 480)));
        assert!(target_size(700, 500, Resize::None).is_err());
        assert_eq!(target_size(1000, 500, Resize::Long(640)), Ok((640, 320)));
        assert!(target_size(31, 100, Resize::Floor32).is_err());
        assert_eq!("320x256".parse::<Resize>(), Ok(Resize::Exact(320, 256)));
        assert!("100x100".parse::<Resize>().is_err());
        let g = Gray { width: 4, height: 2, pixels: vec![0, 10, 20, 30, 40, 50, 60, 70] };
        assert_eq!(resize(&g, 4, 2), g);
        // 2x downscale with half-pixel centres averages pixel pairs.
        let d = resize(&g, 2, 1);
        assert_eq!(d.pixels, vec![25, 45]);
    }

    /// An image whose value is its own x (a ramp), resized down and up: each network pixel's value
    /// is the original x that `resize` sampled for it, and `to_original` of that pixel's centre
    /// must give the same x (to the 8-bit rounding). Plain scaling (`x * orig / net`) is off by
    /// `0.5 * (orig / net - 1)`, which the downscale below makes 0.75 px.
    #[test]
    fn to_original_inverts_the_resize_sampling() {
        let (w, h) = (250usize, 4usize);
        let ramp = Gray { width: w, height: h, pixels: (0..w * h).map(|k| (k % w) as u8).collect() };
        for tw in [100usize, 125, 160, 250, 320] {
            let net = resize(&ramp, tw, h);
            let scale = w as f32 / tw as f32;
            let mut worst = 0.0f32;
            // skip the clamped borders, where the sample position leaves the image
            let margin = (scale.ceil() as usize).max(1) + 1;
            for k in margin..tw - margin {
                let sampled = net.pixels[k] as f32;
                worst = worst.max((to_original(k as f32, tw, w) - sampled).abs());
            }
            assert!(worst <= 0.5 + 1e-4, "{w} -> {tw}: to_original is {worst} px from the sampled x");
            let naive = |k: usize| k as f32 * scale;
            if tw == 100 {
                let k = tw / 2;
                assert!((naive(k) - net.pixels[k] as f32).abs() >= 0.7, "the ramp must tell the two mappings apart");
            }
        }
        assert_eq!(to_original(12.25, 640, 640), 12.25);
    }
}
