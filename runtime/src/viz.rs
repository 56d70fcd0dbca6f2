//! Match visualisation: the two images side by side (image 0 left, image 1 right, top-aligned),
//! at most a few hundred matches drawn as lines with a dot at each end, spread evenly over image
//! 0, and a legend strip below saying what the colours mean and how many matches are shown.
//!
//! Colours: by confidence through a jet-like colormap (blue = low, red = high), or, when the
//! caller knows the geometry (a homography or a fundamental matrix), green for matches within a
//! pixel threshold of it and red for the others.

use std::path::Path;

use matchgs_splat::draw::Rgb8;

use crate::image_io::Gray;

/// A match to draw, in each image's own pixel coordinates (OpenCV convention).
#[derive(Clone, Copy, Debug)]
pub struct Line {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
    /// Confidence as given by the matcher (higher = better); used to pick and to colour.
    pub confidence: f32,
}

/// How lines are coloured.
#[derive(Clone, Debug, PartialEq)]
pub enum Colouring {
    /// By confidence: full-mode probabilities as they are, opt-mode logits rescaled
    /// (see [`colour_values`]).
    Confidence { logits: bool },
    /// By a known geometry: `errors[k]` (pixels) of match `k` against it; `< threshold` is an inlier.
    Geometry { errors: Vec<f32>, threshold: f32, what: &'static str },
}

/// Height of the legend strip below the images.
const LEGEND_H: usize = 24;
const GREEN: [u8; 3] = [40, 220, 60];
const RED: [u8; 3] = [235, 40, 40];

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

/// Picks at most `max` of `lines`, spread evenly over image 0 (`width x height`): the image is
/// cut into about `max` square cells, each match is ranked within its cell by confidence, and
/// the matches are taken by rank (every cell's best first, then every cell's second...), higher
/// confidence first within a rank. Returns indices into `lines`, ascending. Deterministic.
pub fn spread(lines: &[Line], width: usize, height: usize, max: usize) -> Vec<usize> {
    if lines.len() <= max {
        return (0..lines.len()).collect();
    }
    if max == 0 {
        return Vec::new();
    }
    let cell = ((width.max(1) * height.max(1)) as f64 / max as f64).sqrt().max(1.0);
    let cols = (width as f64 / cell).ceil().max(1.0) as usize;
    let cells: Vec<usize> = lines
        .iter()
        .map(|l| {
            let cx = ((l.x0.max(0.0) as f64 / cell) as usize).min(cols - 1);
            let cy = (l.y0.max(0.0) as f64 / cell) as usize;
            cy * cols + cx
        })
        .collect();
    let conf = |k: usize| if lines[k].confidence.is_finite() { lines[k].confidence } else { f32::NEG_INFINITY };
    let mut order: Vec<usize> = (0..lines.len()).collect();
    order.sort_by(|&a, &b| cells[a].cmp(&cells[b]).then(conf(b).total_cmp(&conf(a))));
    let mut rank = vec![0usize; lines.len()];
    for w in 1..order.len() {
        if cells[order[w]] == cells[order[w - 1]] {
            rank[order[w]] = rank[order[w - 1]] + 1;
        }
    }
    order.sort_by(|&a, &b| rank[a].cmp(&rank[b]).then(conf(b).total_cmp(&conf(a))).then(a.cmp(&b)));
    order.truncate(max);
    order.sort_unstable();
    order
}

/// Reprojection error (px) of each match under a homography `h` (row-major, image 0 -> image 1):
/// `|H p0 - p1|`; infinite where `H p0` is at infinity.
pub fn homography_errors(h: &[f64; 9], lines: &[Line]) -> Vec<f32> {
    lines
        .iter()
        .map(|l| {
            let (x, y) = (l.x0 as f64, l.y0 as f64);
            let w = h[6] * x + h[7] * y + h[8];
            if w.abs() < 1e-12 {
                return f32::INFINITY;
            }
            let u = (h[0] * x + h[1] * y + h[2]) / w;
            let v = (h[3] * x + h[4] * y + h[5]) / w;
            ((u - l.x1 as f64).hypot(v - l.y1 as f64)) as f32
        })
        .collect()
}

/// Symmetric epipolar distance (px) of each match under a fundamental matrix `f` (row-major,
/// `p1^T F p0 = 0`): the larger of p1's distance to the line `F p0` and p0's distance to `F^T p1`.
pub fn epipolar_errors(f: &[f64; 9], lines: &[Line]) -> Vec<f32> {
    lines
        .iter()
        .map(|l| {
            let p0 = [l.x0 as f64, l.y0 as f64, 1.0];
            let p1 = [l.x1 as f64, l.y1 as f64, 1.0];
            let l1: Vec<f64> = (0..3).map(|r| (0..3).map(|c| f[3 * r + c] * p0[c]).sum()).collect();
            let l0: Vec<f64> = (0..3).map(|c| (0..3).map(|r| f[3 * r + c] * p1[r]).sum()).collect();
            let d1 = (l1[0] * p1[0] + l1[1] * p1[1] + l1[2]).abs() / l1[0].hypot(l1[1]);
            let d0 = (l0[0] * p0[0] + l0[1] * p0[1] + l0[2]).abs() / l0[0].hypot(l0[1]);
            let d = d0.max(d1);
            if d.is_finite() {
                d as f32
            } else {
                f32::INFINITY
            }
        })
        .collect()
}

/// Reads a 3x3 matrix from text: nine numbers, row-major, separated by whitespace, commas,
/// semicolons or brackets (numpy's `savetxt`, a JSON array, a MATLAB literal...).
pub fn parse_matrix3(text: &str) -> Result<[f64; 9], String> {
    let cleaned: String = text.chars().map(|c| if "[](),;".contains(c) { ' ' } else { c }).collect();
    let values: Vec<f64> = cleaned
        .split_whitespace()
        .map(|t| t.parse::<f64>().map_err(|_| format!("{t:?} is not a number")))
        .collect::<Result<_, _>>()?;
    let m: [f64; 9] =
        values.as_slice().try_into().map_err(|_| format!("expected 9 numbers, found {}", values.len()))?;
    if m.iter().any(|v| !v.is_finite()) {
        return Err("the matrix has a non-finite entry".into());
    }
    Ok(m)
}

/// Renders the visualisation as an RGB buffer `(width, height, rgb)`: at most `max_lines` of
/// `lines` (see [`spread`]), coloured as `colouring` says, with the legend strip below.
pub fn render(
    img0: &Gray,
    img1: &Gray,
    lines: &[Line],
    max_lines: usize,
    colouring: &Colouring,
) -> (usize, usize, Vec<u8>) {
    let (w, h_img) = (img0.width + img1.width, img0.height.max(img1.height));
    let h = h_img + LEGEND_H;
    let mut cv = Rgb8::new(w, h, [0; 3]);
    for (img, off) in [(img0, 0usize), (img1, img0.width)] {
        for y in 0..img.height {
            for x in 0..img.width {
                let v = img.pixels[y * img.width + x];
                let at = (y * w + off + x) * 3;
                cv.data[at..at + 3].copy_from_slice(&[v, v, v]);
            }
        }
    }
    let shown = spread(lines, img0.width, img0.height, max_lines);
    let values = match colouring {
        Colouring::Confidence { logits } => {
            colour_values(&lines.iter().map(|l| l.confidence).collect::<Vec<_>>(), *logits)
        }
        Colouring::Geometry { .. } => Vec::new(),
    };
    let colour = |k: usize| match colouring {
        Colouring::Confidence { .. } => jet(values[k]),
        Colouring::Geometry { errors, threshold, .. } => {
            if errors.get(k).is_some_and(|&e| e < *threshold) {
                GREEN
            } else {
                RED
            }
        }
    };
    let off = img0.width as f32;
    for &k in &shown {
        let l = &lines[k];
        cv.line((l.x0, l.y0), (l.x1 + off, l.y1), colour(k), 0.7);
    }
    for &k in &shown {
        let l = &lines[k];
        cv.dot((l.x0, l.y0), colour(k));
        cv.dot((l.x1 + off, l.y1), colour(k));
    }
    legend(&mut cv, h_img, shown.len(), lines.len(), colouring);
    (w, h, cv.data)
}

fn legend(cv: &mut Rgb8, top: usize, shown: usize, total: usize, colouring: &Colouring) {
    let y = top + (LEGEND_H - 8) / 2;
    let white = [235, 235, 235];
    let mut x = cv.text(6, y, &format!("{shown} of {total} matches shown"), white) + 16;
    match colouring {
        Colouring::Confidence { logits } => {
            x = cv.text(x, y, if *logits { "logit low " } else { "confidence 0 " }, white);
            for k in 0..100 {
                cv.rect(x + k, y, 1, 8, jet(k as f32 / 99.0));
            }
            cv.text(x + 104, y, if *logits { "high" } else { "1" }, white);
        }
        Colouring::Geometry { errors, threshold, what } => {
            let inliers = errors.iter().filter(|&&e| e < *threshold).count();
            cv.rect(x, y, 8, 8, GREEN);
            x = cv.text(x + 12, y, &format!("< {threshold} px from the {what} ({inliers})"), white) + 16;
            cv.rect(x, y, 8, 8, RED);
            cv.text(x + 12, y, &format!("outlier ({})", errors.len() - inliers), white);
        }
    }
}

/// Writes the visualisation (see [`render`]) as a PNG.
pub fn write_png(
    path: &Path,
    img0: &Gray,
    img1: &Gray,
    lines: &[Line],
    max_lines: usize,
    colouring: &Colouring,
) -> Result<(), String> {
    let (w, h, rgb) = render(img0, img1, lines, max_lines, colouring);
    let buf = image::RgbImage::from_raw(w as u32, h as u32, rgb).ok_or("visualisation buffer size")?;
    buf.save_with_format(path, image::ImageFormat::Png).map_err(|e| format!("cannot write {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(x0: f32, y0: f32, conf: f32) -> Line {
        Line { x0, y0, x1: x0, y1: y0, confidence: conf }
    }

    #[test]
    fn colormap_ends_and_opt_rescale() {
        assert_eq!(jet(0.0), [0, 0, 128]);
        assert_eq!(jet(1.0), [128, 0, 0]);
        assert_eq!(colour_values(&[25.0], true), vec![0.5]);
    }

    #[test]
    fn render_size_includes_the_legend() {
        let a = Gray { width: 4, height: 3, pixels: vec![10; 12] };
        let b = Gray { width: 5, height: 2, pixels: vec![20; 10] };
        let l = [Line { x0: 0.0, y0: 0.0, x1: 4.0, y1: 1.0, confidence: 1.0 }];
        let (w, h, rgb) = render(&a, &b, &l, 10, &Colouring::Confidence { logits: false });
        assert_eq!((w, h, rgb.len()), (9, 3 + LEGEND_H, 9 * (3 + LEGEND_H) * 3));
    }

    #[test]
    fn spread_covers_the_image_instead_of_the_densest_corner() {
        // 900 confident matches packed in the top-left 30x30 px, 100 weaker ones spread over the rest.
        let mut lines: Vec<Line> = (0..900).map(|k| line((k % 30) as f32, (k / 30) as f32, 0.9)).collect();
        lines.extend((0..100).map(|k| line(40.0 + 50.0 * (k % 10) as f32, 40.0 + 40.0 * (k / 10) as f32, 0.3)));
        let picked = spread(&lines, 560, 440, 100);
        assert_eq!(picked.len(), 100);
        let far = picked.iter().filter(|&&k| lines[k].x0 >= 30.0 || lines[k].y0 >= 30.0).count();
        assert!(far >= 90, "only {far} of 100 picked outside the dense corner");
        assert!(picked.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(spread(&lines[..50], 560, 440, 100), (0..50).collect::<Vec<_>>());
    }

    #[test]
    fn geometry_errors() {
        let h = [2.0, 0.0, 1.0, 0.0, 2.0, -1.0, 0.0, 0.0, 1.0];
        let l = [Line { x0: 1.0, y0: 2.0, x1: 3.0, y1: 3.0, confidence: 1.0 }];
        assert_eq!(homography_errors(&h, &l), vec![0.0]);
        // a pure x translation by 5: F = [t]x with t = (5, 0, 0); epipolar lines are horizontal
        let f = [0.0, 0.0, 0.0, 0.0, 0.0, -5.0, 0.0, 5.0, 0.0];
        let l = [Line { x0: 10.0, y0: 20.0, x1: 15.0, y1: 22.0, confidence: 1.0 }];
        let e = epipolar_errors(&f, &l);
        assert!((e[0] - 2.0).abs() < 1e-6, "{e:?}");
    }

    #[test]
    fn matrices_parse_from_common_text_forms() {
        let want = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0];
        assert_eq!(parse_matrix3("1 2 3\n4 5 6\n7 8 9\n"), Ok(want));
        assert_eq!(parse_matrix3("[[1, 2, 3], [4, 5, 6], [7, 8, 9]]"), Ok(want));
        assert!(parse_matrix3("1 2 3").unwrap_err().contains("expected 9 numbers, found 3"));
        assert!(parse_matrix3("1 2 x 4 5 6 7 8 9").unwrap_err().contains("\"x\""));
    }
}
