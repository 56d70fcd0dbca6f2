//! `contact_sheet.png`: a quick look at a finished dataset.

use std::path::Path;

use super::{load_depth, view_name, DatasetConfig, Plan};
use crate::camera::Camera;
use crate::corr::{DepthView, Pair};
use crate::image_io::{self, Rgb8};
use crate::rng::Rng;
use crate::{serr, Result};

fn load_image(p: &Path) -> Result<Rgb8> {
    let img = image::open(p).map_err(|e| serr!("cannot read {}: {e}", p.display()))?.to_rgb8();
    let (w, h) = img.dimensions();
    Ok(Rgb8 { width: w as usize, height: h as usize, data: img.into_raw() })
}

/// `contact_sheet.png`: for up to 4 pairs, a row [image i | depth i | image j | depth j] and a row
/// with both images side by side and 48 sampled ground-truth correspondences drawn as lines.
pub(super) fn contact_sheet(out: &Path, plan: &Plan, pairs: &[(usize, usize, f32)], cfg: &DatasetConfig) -> Result<()> {
    let tw = 240usize;
    let chosen: Vec<(usize, usize)> = if pairs.is_empty() {
        (0..plan.views.len().min(4)).map(|i| (i, i)).collect()
    } else {
        let step = (pairs.len() / 4).max(1);
        pairs.iter().step_by(step).take(4).map(|p| (p.0, p.1)).collect()
    };
    let mut rows: Vec<Rgb8> = Vec::new();
    let palette = [[255, 64, 64], [64, 255, 64], [64, 160, 255], [255, 220, 0], [255, 0, 255], [0, 255, 255]];
    for &(i, j) in &chosen {
        let (ci, cj) = (&plan.views[i].camera, &plan.views[j].camera);
        let (ii, ij) = (
            load_image(&out.join("images").join(format!("{}.png", view_name(i))))?,
            load_image(&out.join("images").join(format!("{}.png", view_name(j))))?,
        );
        let (di, dj) = (load_depth(out, "depths", i)?, load_depth(out, "depths", j)?);
        let th = |c: &Camera| (tw as f64 * c.height as f64 / c.width as f64).round().max(1.0) as usize;
        let (hi, hj) = (th(ci), th(cj));
        let rh = hi.max(hj);
        let mut row = Rgb8::new(tw * 4, rh, [16; 3]);
        row.blit(&ii.resize(tw, hi), 0, 0);
        row.blit(&image_io::colorize_depth(&di, ii.width, ii.height).resize(tw, hi), tw, 0);
        row.blit(&ij.resize(tw, hj), 2 * tw, 0);
        row.blit(&image_io::colorize_depth(&dj, ij.width, ij.height).resize(tw, hj), 3 * tw, 0);
        rows.push(row);
        let ow = 2 * tw;
        let mut ov = Rgb8::new(ow * 2, rh * 2, [16; 3]);
        ov.blit(&ii.resize(ow, 2 * hi), 0, 0);
        ov.blit(&ij.resize(ow, 2 * hj), ow, 0);
        let pair = Pair::new(DepthView { cam: ci, depth: &di }, DepthView { cam: cj, depth: &dj });
        let (w, h) = (ci.width as usize, ci.height as usize);
        let mut rng = Rng::derive(cfg.seed, 0xc5, (i * 100_000 + j) as u64);
        let mut drawn = 0;
        for _ in 0..20_000 {
            if drawn >= 48 {
                break;
            }
            let (x, y) = (rng.below(w as u64) as usize, rng.below(h as u64) as usize);
            if let Ok(m) = pair.warp(x, y, cfg.gt_eps) {
                let sa = ow as f64 / w as f64;
                let sb = ow as f64 / cj.width as f64;
                let pa = (((x as f64 + 0.5) * sa) as f32, ((y as f64 + 0.5) * sa) as f32);
                let pb = ((ow as f64 + (m.u + 0.5) * sb) as f32, ((m.v + 0.5) * sb) as f32);
                let c = palette[drawn % palette.len()];
                ov.line(pa, pb, c, 1.0);
                ov.dot(pa, c);
                ov.dot(pb, c);
                drawn += 1;
            }
        }
        rows.push(ov);
    }
    let width = rows.iter().map(|r| r.width).max().unwrap_or(1);
    let height: usize = rows.iter().map(|r| r.height + 4).sum::<usize>().max(1);
    let mut sheet = Rgb8::new(width, height, [0; 3]);
    let mut y = 0;
    for r in &rows {
        sheet.blit(r, 0, y);
        y += r.height + 4;
    }
    sheet.write_png(&out.join("contact_sheet.png"))
}
