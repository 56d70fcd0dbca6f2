//! The one 8-bit RGB raster the crate and the `matchgs` CLI draw on: pixels, blits, nearest-neighbour
//! resize, anti-aliased lines, dots, rectangles, 8x8-font text, and two small charts (a histogram
//! and labelled horizontal bars). Used by the dataset contact sheets, `datagen stats` and the match
//! visualisation (`matchgs match --viz`). PNG output lives in [`crate::image_io`].

/// An 8-bit RGB image, row-major, 3 bytes per pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Rgb8 {
    pub fn new(width: usize, height: usize, fill: [u8; 3]) -> Rgb8 {
        Rgb8 { width, height, data: fill.repeat(width * height) }
    }

    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        self.blend(x, y, c, 1.0);
    }

    pub fn get(&self, x: usize, y: usize) -> [u8; 3] {
        let o = (y * self.width + x) * 3;
        [self.data[o], self.data[o + 1], self.data[o + 2]]
    }

    /// Mixes `c` into pixel (x, y) at opacity `a` (1 = replace), clipped.
    pub fn blend(&mut self, x: i64, y: i64, c: [u8; 3], a: f32) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let at = (y as usize * self.width + x as usize) * 3;
        for (px, &ck) in self.data[at..at + 3].iter_mut().zip(c.iter()) {
            let old = *px as f32;
            *px = (old + (ck as f32 - old) * a).round() as u8;
        }
    }

    /// Copies `src` with its top-left corner at (x0, y0), clipped.
    pub fn blit(&mut self, src: &Rgb8, x0: usize, y0: usize) {
        for y in 0..src.height {
            for x in 0..src.width {
                self.put((x0 + x) as i64, (y0 + y) as i64, src.get(x, y));
            }
        }
    }

    /// Nearest-neighbour resize.
    pub fn resize(&self, width: usize, height: usize) -> Rgb8 {
        let mut out = Rgb8::new(width, height, [0; 3]);
        for y in 0..height {
            for x in 0..width {
                let sx = (x * self.width / width.max(1)).min(self.width.saturating_sub(1));
                let sy = (y * self.height / height.max(1)).min(self.height.saturating_sub(1));
                out.put(x as i64, y as i64, self.get(sx, sy));
            }
        }
        out
    }

    /// Anti-aliased line (Xiaolin Wu) from (x0, y0) to (x1, y1) at opacity `a`, clipped.
    pub fn line(&mut self, (mut x0, mut y0): (f32, f32), (mut x1, mut y1): (f32, f32), c: [u8; 3], a: f32) {
        if ![x0, y0, x1, y1].iter().all(|v| v.is_finite() && v.abs() < 1e6) {
            return;
        }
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
                self.blend(p, x, c, a * (1.0 - frac));
                self.blend(q, x, c, a * frac);
            } else {
                self.blend(x, p, c, a * (1.0 - frac));
                self.blend(x, q, c, a * frac);
            }
            y += grad;
        }
    }

    /// A filled disc of radius 2 with a dark rim, centred on the pixel nearest `(x, y)`.
    pub fn dot(&mut self, (x, y): (f32, f32), c: [u8; 3]) {
        if !(x.is_finite() && y.is_finite() && x.abs() < 1e6 && y.abs() < 1e6) {
            return;
        }
        let (cx, cy) = (x.round() as i64, y.round() as i64);
        for dy in -2i64..=2 {
            for dx in -2i64..=2 {
                let r2 = dx * dx + dy * dy;
                if r2 <= 2 {
                    self.blend(cx + dx, cy + dy, c, 1.0);
                } else if r2 <= 5 {
                    self.blend(cx + dx, cy + dy, [0, 0, 0], 0.6);
                }
            }
        }
    }

    /// A filled `w x h` rectangle with its top-left at (x, y), clipped.
    pub fn rect(&mut self, x: usize, y: usize, w: usize, h: usize, c: [u8; 3]) {
        for yy in y..(y + h).min(self.height) {
            for xx in x..(x + w).min(self.width) {
                self.put(xx as i64, yy as i64, c);
            }
        }
    }

    /// Draws `text` (ASCII, 8x8 font) with its top-left at `(x, y)`; returns the x after it.
    pub fn text(&mut self, x: usize, y: usize, text: &str, c: [u8; 3]) -> usize {
        let mut at = x;
        for ch in text.chars() {
            let glyph = font8x8::legacy::BASIC_LEGACY.get(ch as usize).copied().unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.put((at + col) as i64, (y + row) as i64, c);
                    }
                }
            }
            at += 8;
        }
        at
    }
}

const INK: [u8; 3] = [20, 20, 20];
const BAR: [u8; 3] = [70, 120, 190];
const PAPER: [u8; 3] = [255, 255, 255];

/// A short tick label: integers as such, otherwise 2 significant decimals.
pub fn tick(v: f64) -> String {
    if v == v.round() && v.abs() < 1e6 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// A histogram: `counts[k]` pairs with the bin `[edges[k], edges[k + 1])`, under `title`, with
/// `xlabel` below the axis and the count scale on the left (640 x 320).
pub fn histogram(title: &str, xlabel: &str, edges: &[f64], counts: &[u64]) -> Rgb8 {
    let (w, h) = (640usize, 320usize);
    let (left, right, top, bottom) = (64usize, 16usize, 28usize, 44usize);
    let mut img = Rgb8::new(w, h, PAPER);
    img.text((w - 8 * title.len().min(78)) / 2, 8, title, INK);
    let (pw, ph) = (w - left - right, h - top - bottom);
    // The count axis in steps of 1, 2 or 5 times a power of ten, at most 5 of them.
    let peak = counts.iter().copied().max().unwrap_or(0).max(1);
    let mut step = 1u64;
    while peak.div_ceil(step) > 5 {
        step = if ["1", "5"].iter().any(|d| step.to_string().starts_with(d)) { step * 2 } else { step * 5 / 2 };
    }
    let max = peak.div_ceil(step) * step;
    let nb = counts.len().max(1);
    for (k, &c) in counts.iter().enumerate() {
        let (x0, x1) = (left + k * pw / nb, left + (k + 1) * pw / nb);
        let bh = (c as f64 / max as f64 * ph as f64).round() as usize;
        img.rect(x0 + 1, top + ph - bh, (x1 - x0).saturating_sub(2).max(1), bh, BAR);
    }
    img.rect(left, top, 1, ph + 1, INK);
    img.rect(left, top + ph, pw, 1, INK);
    for q in 0..=max / step {
        let y = top + ph - (q * step * ph as u64 / max) as usize;
        img.rect(left - 4, y, 4, 1, INK);
        let t = (q * step).to_string();
        img.text((left - 6).saturating_sub(8 * t.len()), y.saturating_sub(4), &t, INK);
    }
    // At most 11 labelled edges, evenly spaced over the bins.
    let step = nb.div_ceil(10).max(1);
    for k in (0..=nb).step_by(step) {
        let Some(&e) = edges.get(k) else { continue };
        let x = left + k * pw / nb;
        img.rect(x, top + ph, 1, 4, INK);
        let t = tick(e);
        img.text(x.saturating_sub(4 * t.len()), top + ph + 8, &t, INK);
    }
    img.text((w - 8 * xlabel.len().min(78)) / 2, h - 14, xlabel, INK);
    img
}

/// Labelled horizontal bars, `items` as (label, value, value text), longest bar = the largest
/// value, under `title` (640 wide).
pub fn bars(title: &str, items: &[(String, f64, String)]) -> Rgb8 {
    let w = 640usize;
    let label_w = 8 * items.iter().map(|i| i.0.len()).max().unwrap_or(0).clamp(4, 24) + 16;
    let h = 36 + 16 * items.len().max(1) + 8;
    let mut img = Rgb8::new(w, h, PAPER);
    img.text((w - 8 * title.len().min(78)) / 2, 8, title, INK);
    let max = items.iter().map(|i| i.1).fold(0.0, f64::max);
    let text_w = 8 * items.iter().map(|i| i.2.len()).max().unwrap_or(0).min(32) + 16;
    let pw = w.saturating_sub(label_w + text_w).max(16);
    for (k, (label, v, text)) in items.iter().enumerate() {
        let y = 32 + 16 * k;
        let label: String = label.chars().take(24).collect();
        img.text(8, y + 2, &label, INK);
        let bw = if max > 0.0 { (v / max * pw as f64).round() as usize } else { 0 };
        img.rect(label_w, y, bw.max(1), 12, BAR);
        img.text(label_w + bw + 6, y + 2, text, INK);
    }
    img.rect(label_w - 1, 28, 1, 16 * items.len().max(1) + 4, INK);
    img
}

/// Stacks images vertically with `gap` pixels of `fill` between them (left-aligned).
pub fn stack(parts: &[Rgb8], gap: usize, fill: [u8; 3]) -> Rgb8 {
    let w = parts.iter().map(|p| p.width).max().unwrap_or(1);
    let h = parts.iter().map(|p| p.height).sum::<usize>() + gap * parts.len().saturating_sub(1);
    let mut out = Rgb8::new(w, h.max(1), fill);
    let mut y = 0;
    for p in parts {
        out.blit(p, 0, y);
        y += p.height + gap;
    }
    out
}
