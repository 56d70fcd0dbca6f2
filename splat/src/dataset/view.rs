//! One view of a dataset: its files, its `meta/` record and how a resume checks it.

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::{masked_depth, put, valid_mask, view_name, DatasetConfig, FileRecord, ViewPlan};
use crate::appearance::{self, Shader, ViewAppearance};
use crate::image_io::Rgb8;
use crate::npy;
use crate::render::{DepthMode, RenderOptions, Renderer};
use crate::scene::Scene;
use crate::{serr, Result};

/// Per-view metadata, written last (its presence marks the view finished); `files` records the
/// size and CRC-32 of the view's other files.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ViewMeta {
    pub index: usize,
    pub name: String,
    pub source: String,
    pub width: usize,
    pub height: usize,
    pub valid_fraction: f64,
    pub stats: crate::render::FrameStats,
    pub render_seconds: f64,
    /// Absent in datasets written before the records existed (such views are rendered again).
    #[serde(default)]
    pub files: Vec<FileRecord>,
    /// What the view drew with `--appearance` (absent without it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub appearance: Option<ViewAppearance>,
}

/// The files of view `i` (relative to the dataset folder), its `meta/` file last.
pub fn view_files(i: usize, cfg: &DatasetConfig) -> Vec<String> {
    let n = view_name(i);
    let mut v = vec![format!("images/{n}.png"), format!("depths/{n}.npy"), format!("visible/{n}.npy")];
    if cfg.all_depths {
        for m in DepthMode::ALL {
            v.push(format!("depths_{}/{n}.npy", m.name()));
        }
    }
    if cfg.extras {
        v.push(format!("normals/{n}.npy"));
        v.push(format!("alpha/{n}.npy"));
    }
    v.push(format!("meta/{n}.json"));
    v
}

/// Where a view stands.
#[derive(Clone, Debug, PartialEq)]
pub enum ViewState {
    /// Not rendered (no `meta/` file).
    Missing,
    /// Finished, every file matching its record (the records, the `meta/` file's own last).
    Done(Vec<FileRecord>),
    /// Marked finished, but a file is missing, damaged or unrecorded: why.
    Damaged(String),
}

/// Checks view `i` of `out` against the records in its `meta/` file.
pub fn view_state(out: &Path, i: usize, cfg: &DatasetConfig) -> ViewState {
    let files = view_files(i, cfg);
    let meta_rel = files.last().cloned().unwrap_or_default();
    let bytes = match std::fs::read(out.join(&meta_rel)) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return ViewState::Missing,
        Err(e) => return ViewState::Damaged(format!("{meta_rel} cannot be read: {e}")),
    };
    let meta: ViewMeta = match serde_json::from_slice(&bytes) {
        Ok(m) => m,
        Err(e) => return ViewState::Damaged(format!("{meta_rel} is not valid: {e}")),
    };
    let mut records = Vec::with_capacity(files.len());
    for rel in &files[..files.len() - 1] {
        let Some(r) = meta.files.iter().find(|r| &r.path == rel) else {
            return ViewState::Damaged(format!("{meta_rel} has no record of {rel} (written by an older matchgs?)"));
        };
        if let Some(p) = r.problem(out) {
            return ViewState::Damaged(p);
        }
        records.push(r.clone());
    }
    records.push(FileRecord::of_bytes(&meta_rel, &bytes));
    ViewState::Done(records)
}

/// Whether view `i` is finished and intact (see [`view_state`]).
pub fn view_done(out: &Path, i: usize, cfg: &DatasetConfig) -> bool {
    matches!(view_state(out, i, cfg), ViewState::Done(_))
}

pub(super) fn render_view(
    r: &mut Renderer,
    scene: &Scene,
    v: &ViewPlan,
    cfg: &DatasetConfig,
    opts: &RenderOptions,
    shader: Option<&mut Shader>,
    out: &Path,
) -> Result<Vec<FileRecord>> {
    let t0 = Instant::now();
    let cam = &v.camera;
    // With appearance: the view's own draws, the colours relit for its lighting state (the
    // geometry, hence every output but the image, is the unlit render's).
    let mut drawn = None;
    let frame = match shader {
        Some(s) => {
            let (va, rng) = appearance::draw_view(&cfg.appearance, &s.lights, cfg.seed, v.index);
            let sh = s.shaded_sh(scene, va.light_state, cam.c());
            drawn = Some((va, rng));
            r.render_sh(scene, sh, cam, opts, None)
        }
        None => r.render(scene, cam, opts, None),
    };
    let (w, h) = (frame.width, frame.height);
    let image = match &mut drawn {
        Some((va, rng)) => Rgb8::from_f32(w, h, &appearance::photometric(&frame.color, w, h, va, rng)),
        None => Rgb8::from_f32(w, h, &frame.color),
    };
    let secs = t0.elapsed().as_secs_f64();
    let n = view_name(v.index);
    let mask = valid_mask(frame, cam, &cfg.validity);
    let depth = masked_depth(frame, cfg.depth, &mask);
    let mut recs = Vec::new();
    let npy = |rel: &str, bytes: std::result::Result<Vec<u8>, std::io::Error>| {
        bytes.map_err(|e| serr!("{}: {e}", out.join(rel).display()))
    };
    put(out, format!("images/{n}.png"), &image.png_bytes()?, &mut recs)?;
    let rel = format!("depths/{n}.npy");
    put(out, rel.clone(), &npy(&rel, npy::to_bytes(&depth, &[h, w]))?, &mut recs)?;
    if cfg.all_depths {
        for m in DepthMode::ALL {
            let d = masked_depth(frame, m, &mask);
            let rel = format!("depths_{}/{n}.npy", m.name());
            put(out, rel.clone(), &npy(&rel, npy::to_bytes(&d, &[h, w]))?, &mut recs)?;
        }
    }
    if cfg.extras {
        let rel = format!("normals/{n}.npy");
        put(out, rel.clone(), &npy(&rel, npy::to_bytes(&frame.normals(), &[h, w, 3]))?, &mut recs)?;
        let rel = format!("alpha/{n}.npy");
        put(out, rel.clone(), &npy(&rel, npy::to_bytes(&frame.alpha, &[h, w]))?, &mut recs)?;
    }
    let ids: Vec<i32> = frame.contributing_ids().into_iter().map(|g| g as i32).collect();
    let rel = format!("visible/{n}.npy");
    put(out, rel.clone(), &npy(&rel, npy::to_bytes(&ids, &[ids.len()]))?, &mut recs)?;
    let meta = ViewMeta {
        index: v.index,
        name: cam.name.clone(),
        source: v.source.clone(),
        width: w,
        height: h,
        valid_fraction: depth.iter().filter(|&&d| d > 0.0).count() as f64 / (w * h).max(1) as f64,
        stats: frame.stats,
        render_seconds: secs,
        files: recs.clone(),
        appearance: drawn.map(|d| d.0),
    };
    let bytes = serde_json::to_vec_pretty(&meta).map_err(|e| serr!("JSON encoding failed: {e}"))?;
    put(out, format!("meta/{n}.json"), &bytes, &mut recs)?;
    Ok(recs)
}
