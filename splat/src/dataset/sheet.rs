//! `contact_sheet.png`: a quick look at a finished dataset; [`pair_tiles`] is shared with the
//! labelled sheet of `datagen stats`.

use std::path::Path;

use super::{load_depth, view_name, DatasetConfig, Plan};
use crate::camera::Camera;
use crate::corr::{DepthView, Pair};
use crate::image_io::{self, Rgb8};
use crate::rng::Rng;
use crate::{serr, Result};

pub(super) fn load_image(p: &Path) -> Result<Rgb8> {
    let img = image::open(p).map_err(|e| serr!("cannot read {}: {e}", p.display()))?.to_rgb8();
    let (w, h) = img.dimensions();
    Ok(Rgb8 { width: w as usize, height: h as usize, data: img.into_raw() })
}

/// How the correspondence lines of [`pair_tiles`] are coloured.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(super) enum LineColours {
    /// Six fixed colours in turn (only to tell lines apart).
    Palette,
    /// The depth colour map of image i's depth at the match (the colours of its depth tile).
    DepthI,
}

/// The pictures of the pair (i, j) of dataset `out`: both images and their colour-mapped depths
/// `tw` wide, and both images `2·tw` wide side by side with `lines` ground-truth correspondences
/// (sampled from `rng`) drawn.
pub(super) struct PairTiles {
    pub image_i: Rgb8,
    pub image_j: Rgb8,
    pub depth_i: Rgb8,
    pub depth_j: Rgb8,
    pub overlay: Rgb8,
    /// The taller of the two tiles.
    pub height: usize,
}

#[allow(clippy::too_many_arguments)]
pub(super) fn pair_tiles(
    out: &Path,
    ci: &Camera,
    cj: &Camera,
    (i, j): (usize, usize),
    tw: usize,
    eps: f64,
    lines: usize,
    colours: LineColours,
    rng: &mut Rng,
) -> Result<PairTiles> {
    let palette = [[255, 64, 64], [64, 255, 64], [64, 160, 255], [255, 220, 0], [255, 0, 255], [0, 255, 255]];
    let (ii, ij) = (
        load_image(&out.join("images").join(format!("{}.png", view_name(i))))?,
        load_image(&out.join("images").join(format!("{}.png", view_name(j))))?,
    );
    let (di, dj) = (load_depth(out, "depths", i)?, load_depth(out, "depths", j)?);
    let th = |c: &Camera| (tw as f64 * c.height as f64 / c.width as f64).round().max(1.0) as usize;
    let (hi, hj) = (th(ci), th(cj));
    let rh = hi.max(hj);
    let ow = 2 * tw;
    let mut ov = Rgb8::new(ow * 2, rh * 2, [16; 3]);
    ov.blit(&ii.resize(ow, 2 * hi), 0, 0);
    ov.blit(&ij.resize(ow, 2 * hj), ow, 0);
    let range = image_io::depth_range(&di);
    let pair = Pair::new(DepthView { cam: ci, depth: &di }, DepthView { cam: cj, depth: &dj });
    let (w, h) = (ci.width as usize, ci.height as usize);
    let mut drawn = 0;
    for _ in 0..20_000 {
        if drawn >= lines {
            break;
        }
        let (x, y) = (rng.below(w as u64) as usize, rng.below(h as u64) as usize);
        if let Ok(m) = pair.warp(x, y, eps) {
            let sa = ow as f64 / w as f64;
            let sb = ow as f64 / cj.width as f64;
            let pa = (((x as f64 + 0.5) * sa) as f32, ((y as f64 + 0.5) * sa) as f32);
            let pb = ((ow as f64 + (m.u + 0.5) * sb) as f32, ((m.v + 0.5) * sb) as f32);
            let c = match (colours, range) {
                (LineColours::DepthI, Some((lo, hi))) => image_io::depth_colour(di[y * w + x], lo, hi),
                _ => palette[drawn % palette.len()],
            };
            ov.line(pa, pb, c, 1.0);
            ov.dot(pa, c);
            ov.dot(pb, c);
            drawn += 1;
        }
    }
    Ok(PairTiles {
        depth_i: image_io::colorize_depth(&di, ii.width, ii.height).resize(tw, hi),
        depth_j: image_io::colorize_depth(&dj, ij.width, ij.height).resize(tw, hj),
        image_i: ii.resize(tw, hi),
        image_j: ij.resize(tw, hj),
        overlay: ov,
        height: rh,
    })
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
    for &(i, j) in &chosen {
        let (ci, cj) = (&plan.views[i].camera, &plan.views[j].camera);
        let mut rng = Rng::derive(cfg.seed, 0xc5, (i * 100_000 + j) as u64);
        let t = pair_tiles(out, ci, cj, (i, j), tw, cfg.gt_eps, 48, LineColours::Palette, &mut rng)?;
        let mut row = Rgb8::new(tw * 4, t.height, [16; 3]);
        row.blit(&t.image_i, 0, 0);
        row.blit(&t.depth_i, tw, 0);
        row.blit(&t.image_j, 2 * tw, 0);
        row.blit(&t.depth_j, 3 * tw, 0);
        rows.push(row);
        rows.push(t.overlay);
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
