//! Match visualisation: the two images side by side (image 0 left, image 1 right, top-aligned)
//! with one line per match, coloured by confidence through a jet-like colormap (blue = low,
//! red = high), and a dot at each end.

use std::path::Path;

use crate::image_io::Gray;

/// A match to draw, in each image's own pixel coordinates, with a colour value in [0, 1].
#[derive(Clone, Copy, Debug)]
pub struct Line {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
    pub value: f32,
}

/// Jet-like colormap of `t` in [0, 1].
pub fn jet(t: f32) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let f = |x: f32| ((1.5 - (4.0 * t - x).abs()).clamp(0.0, 1.0) * 255.0).round() as u8;
    [f(3.0), f(2.0), f(1.0)]
}

/// Confidence to colour value: full-mode probabilities as they are; opt-mode logits rescaled the
/// way the upstream README displays them: `(c - min(20, cmin)) / (max(30, cmax) - min(20, cmin))`.
pub fn colour_values(conf: &[f32], logits: bool) -> Vec<f32> {
    if !logits {
        return conf.to_vec();
    }
    let cmin = conf.iter().copied().fold(f32::INFINITY, f32::min).min(20.0);
    let cmax = conf.iter().copied().fold(f32::NEG_INFINITY, f32::max).max(30.0);
    conf.iter().map(|&c| (c - cmin) / (cmax - cmin)).collect()
}

struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn blend(&mut self, x: i64, y: i64, c: [u8; 3], a: f32) {
        if x < 0 || y < 0 || x as usize >= self.w || y as usize >= self.h {
            return;
        }
        let at = (y as usize * self.w + x as usize) * 3;
        for (px, &ck) in self.rgb[at..at + 3].iter_mut().zip(c.iter()) {
            let old = *px as f32;
            *px = (old + (ck as f32 - old) * a).round() as u8;
        }
    }

    /// Anti-aliased line (Xiaolin Wu).
    fn line(&mut self, mut x0: f32, mut y0: f32, mut x1: f32, mut y1: f32, c: [u8; 3]) {
        let steep = (y1 - y0).abs() > (x1 - x0).abs();
        if steep {
            std::mem::swap(&mut x0, &mut y0);
            std::mem::swap(&mut x1, &mut y1);
        }
        if x0 > x1 {
            std::mem::swap(&mut x0, &mut x1);
            std::mem::swap(&mut y0, &mut y1);
        }
        let dx = x1 - x0;
        let grad = if dx == 0.0 { 1.0 } else { (y1 - y0) / dx };
        let (xs, xe) = (x0.round() as i64, x1.round() as i64);
        let mut y = y0 + grad * (xs as f32 - x0);
        for x in xs..=xe {
            let yf = y.floor();
            let frac = y - yf;
            let (p, q) = (yf as i64, yf as i64 + 1);
            if steep {
                self.blend(p, x, c, 1.0 - frac);
                self.blend(q, x, c, frac);
            } else {
                self.blend(x, p, c, 1.0 - frac);
                self.blend(x, q, c, frac);
            }
            y += grad;
        }
    }

    fn dot(&mut self, x: f32, y: f32, c: [u8; 3]) {
        let (cx, cy) = (x.round() as i64, y.round() as i64);
        for dy in -1..=1 {
            for dx in -1..=1 {
                self.blend(cx + dx, cy + dy, c, 1.0);
            }
        }
    }
}

/// Renders the side-by-side visualisation as an RGB buffer `(width, height, rgb)`.
pub fn render(img0: &Gray, img1: &Gray, lines: &[Line]) -> (usize, usize, Vec<u8>) {
    let (w, h) = (img0.width + img1.width, img0.height.max(img1.height));
    let mut cv = Canvas { w, h, rgb: vec![0u8; w * h * 3] };
    for (img, off) in [(img0, 0usize), (img1, img0.width)] {
        for y in 0..img.height {
            for x in 0..img.width {
                let v = img.pixels[y * img.width + x];
                let at = (y * w + off + x) * 3;
                cv.rgb[at..at + 3].copy_from_slice(&[v, v, v]);
            }
        }
    }
    let off = img0.width as f32;
    for l in lines {
        let c = jet(l.value);
        cv.line(l.x0, l.y0, l.x1 + off, l.y1, c);
    }
    for l in lines {
        let c = jet(l.value);
        cv.dot(l.x0, l.y0, c);
        cv.dot(l.x1 + off, l.y1, c);
    }
    (w, h, cv.rgb)
}

/// Writes the visualisation as a PNG.
pub fn write_png(path: &Path, img0: &Gray, img1: &Gray, lines: &[Line]) -> Result<(), String> {
    let (w, h, rgb) = render(img0, img1, lines);
    let buf = image::RgbImage::from_raw(w as u32, h as u32, rgb).ok_or("visualisation buffer size")?;
    buf.save_with_format(path, image::ImageFormat::Png).map_err(|e| format!("cannot write {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colormap_ends_and_opt_rescale() {
        assert_eq!(jet(0.0), [0, 0, 128]);
        assert_eq!(jet(1.0), [128, 0, 0]);
        assert_eq!(colour_values(&[25.0], true), vec![0.5]);
    }

    #[test]
    fn render_size() {
        let a = Gray { width: 4, height: 3, pixels: vec![10; 12] };
        let b = Gray { width: 5, height: 2, pixels: vec![20; 10] };
        let (w, h, rgb) = render(&a, &b, &[Line { x0: 0.0, y0: 0.0, x1: 4.0, y1: 1.0, value: 1.0 }]);
        assert_eq!((w, h, rgb.len()), (9, 3, 81));
    }
}
