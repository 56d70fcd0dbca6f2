//! `matchgs datagen verify`: checks a whole dataset against its manifest and its own structure.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::manifest::{self, Manifest, MANIFEST_FILE};
use super::{view_files, view_state, DatasetConfig, DatasetLock, LockMode, Plan, ViewState};
use crate::{npy, serr, Result};

/// What [`verify`] found.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct VerifyReport {
    /// Whether the dataset is finished (has a manifest).
    pub finished: bool,
    pub views: usize,
    /// Views finished and intact (an unfinished dataset's progress).
    pub views_done: usize,
    /// Files checked (size and CRC-32) and their bytes.
    pub files: usize,
    pub bytes: u64,
    /// Everything wrong, one line each; empty when the dataset is whole.
    pub problems: Vec<String>,
}

impl VerifyReport {
    /// A finished dataset without problems.
    pub fn ok(&self) -> bool {
        self.finished && self.problems.is_empty()
    }
}

/// Checks the dataset in `dir`: that no writer holds it, that `config.json` and `views.json` are
/// valid, and then, for a finished dataset, every file against `manifest.json` (present, same size
/// and CRC-32, no file outside the manifest, no leftover temporary file, every view's files and
/// `pairs.npy` listed and consistent); for an unfinished one, every view against its records.
/// Errors only when `dir` is not a dataset at all or is being written; damage is reported in
/// [`VerifyReport::problems`].
pub fn verify(dir: &Path) -> Result<VerifyReport> {
    let cfg_path = dir.join("config.json");
    if !dir.is_dir() {
        return Err(serr!("{} is not a folder", dir.display()));
    }
    if !cfg_path.exists() {
        return Err(serr!(
            "{} has no config.json: it is not a dataset made by `matchgs datagen run` (or its first run was stopped before writing anything)",
            dir.display()
        ));
    }
    let _lock = DatasetLock::acquire(dir, LockMode::Shared, "verify")?;
    let mut rep = VerifyReport::default();
    let cfg: Option<DatasetConfig> = match std::fs::read(&cfg_path).map(|b| serde_json::from_slice(&b)) {
        Ok(Ok(c)) => Some(c),
        Ok(Err(e)) => {
            rep.problems.push(format!("config.json is not a valid configuration: {e}"));
            None
        }
        Err(e) => {
            rep.problems.push(format!("config.json cannot be read: {e}"));
            None
        }
    };
    let plan: Option<Plan> = match std::fs::read(dir.join("views.json")).map(|b| serde_json::from_slice::<Plan>(&b)) {
        Ok(Ok(p)) => Some(p),
        Ok(Err(e)) => {
            rep.problems.push(format!("views.json is not a valid view plan: {e}"));
            None
        }
        Err(e) => {
            rep.problems.push(format!("views.json cannot be read: {e}"));
            None
        }
    };
    if let Some(c) = &cfg {
        if let Err(e) = c.validate() {
            rep.problems.push(format!("config.json: {e}"));
        }
    }
    let manifest = match Manifest::read(dir) {
        Ok(m) => m,
        Err(e) => {
            rep.problems.push(e.0);
            rep.finished = true;
            return Ok(rep);
        }
    };
    rep.views = plan.as_ref().map_or(0, |p| p.views.len());
    let Some(m) = manifest else {
        // Unfinished: report the views' state.
        if let (Some(c), Some(p)) = (&cfg, &plan) {
            for i in 0..p.views.len() {
                match view_state(dir, i, c) {
                    ViewState::Done(recs) => {
                        rep.views_done += 1;
                        rep.files += recs.len();
                        rep.bytes += recs.iter().map(|r| r.size).sum::<u64>();
                    }
                    ViewState::Missing => {}
                    ViewState::Damaged(why) => rep.problems.push(format!("view {i}: {why}")),
                }
            }
        }
        return Ok(rep);
    };
    rep.finished = true;
    rep.files = m.files.len();
    rep.bytes = m.files.iter().map(|r| r.size).sum();
    rep.problems.extend(m.check(dir, None));
    for rel in manifest::list_files(dir)? {
        if rel == MANIFEST_FILE {
            continue;
        }
        if manifest::is_temporary(&rel) {
            rep.problems.push(format!("{rel} is a temporary file of an interrupted write"));
        } else if m.get(&rel).is_none() {
            rep.problems.push(format!("{rel} is not in {MANIFEST_FILE} (added after the dataset was finished?)"));
        }
    }
    for rel in ["config.json", "views.json", "pairs.npy", "overlaps.npy", "report.json"] {
        if m.get(rel).is_none() {
            rep.problems.push(format!("{MANIFEST_FILE} does not list {rel}"));
        }
    }
    if let (Some(c), Some(p)) = (&cfg, &plan) {
        for i in 0..p.views.len() {
            for rel in view_files(i, c) {
                if m.get(&rel).is_none() {
                    rep.problems.push(format!("{MANIFEST_FILE} does not list {rel} (view {i})"));
                }
            }
            // The view's own records agree with the manifest (both were written by the runs).
            if let ViewState::Damaged(why) = view_state(dir, i, c) {
                rep.problems.push(format!("view {i}: {why}"));
            }
        }
        match npy::read::<i64>(&dir.join("pairs.npy")) {
            Ok((pairs, shape)) => {
                let n = p.views.len() as i64;
                if shape.len() != 2 || shape[1] != 2 {
                    rep.problems.push(format!("pairs.npy has shape {shape:?}, expected [P, 2]"));
                } else if pairs.iter().any(|&v| v < 0 || v >= n) {
                    rep.problems.push(format!("pairs.npy refers to views outside 0..{n}"));
                }
            }
            Err(e) => rep.problems.push(format!("pairs.npy: {e}")),
        }
    }
    rep.views_done = if rep.problems.is_empty() { rep.views } else { 0 };
    rep.problems.dedup();
    Ok(rep)
}
