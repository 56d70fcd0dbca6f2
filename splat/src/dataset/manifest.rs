//! The dataset manifest: every file of a finished dataset with its size and CRC-32
//! (`manifest.json`, written last by the run that finishes the dataset), and the per-view records
//! of the same form in `meta/NNNNNN.json` (written last for each view, so they are what marks a
//! view finished). A resume re-checks the records of the views it skips, `eval` the files it reads,
//! `datagen verify` everything.
//!
//! ```json
//! { "format": "matchgs-dataset-manifest", "version": 1,
//!   "files": [ { "path": "images/000000.png", "size": 31337, "crc32": "8c7b1a2f" }, ... ] }
//! ```
//!
//! Paths are relative to the dataset folder, `/`-separated, without `.` or `..` components.

use std::io::Read;
use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::lock::LOCK_FILE;
use crate::{serr, Result};

/// The manifest's name inside a dataset folder.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The `format` field of a manifest.
pub const MANIFEST_FORMAT: &str = "matchgs-dataset-manifest";
/// The manifest version this crate writes and reads.
pub const MANIFEST_VERSION: u32 = 1;
/// Longest accepted relative path in a manifest.
pub const MAX_PATH_LEN: usize = 1024;

/// One file: its path relative to the dataset folder, size and CRC-32 (IEEE, as `zlib.crc32`),
/// written as 8 lower-case hex digits.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct FileRecord {
    pub path: String,
    pub size: u64,
    pub crc32: String,
}

impl FileRecord {
    /// The record of `bytes` stored at `path`.
    pub fn of_bytes(path: &str, bytes: &[u8]) -> FileRecord {
        FileRecord { path: path.to_string(), size: bytes.len() as u64, crc32: hex(crc32fast::hash(bytes)) }
    }

    /// Checks the record's own form (path and checksum syntax).
    pub fn validate(&self) -> Result<()> {
        check_rel_path(&self.path)?;
        if self.crc32.len() != 8 || !self.crc32.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)) {
            return Err(serr!("{}: crc32 {:?} is not 8 lower-case hex digits", self.path, self.crc32));
        }
        Ok(())
    }

    /// What is wrong with the file this record describes in `dir`, or None when it matches.
    pub fn problem(&self, dir: &Path) -> Option<String> {
        let p = dir.join(&self.path);
        match checksum_file(&p) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Some(format!("{} is missing", self.path)),
            Err(e) => Some(format!("{} cannot be read: {e}", self.path)),
            Ok((size, _)) if size != self.size => {
                Some(format!("{} has {size} bytes, the record says {} (truncated or replaced)", self.path, self.size))
            }
            Ok((_, crc)) if hex(crc) != self.crc32 => {
                Some(format!("{} has CRC-32 {}, the record says {} (damaged)", self.path, hex(crc), self.crc32))
            }
            Ok(_) => None,
        }
    }
}

fn hex(v: u32) -> String {
    format!("{v:08x}")
}

/// A relative, `/`-separated path of normal components (no `.`, `..`, root or drive), not empty,
/// at most [`MAX_PATH_LEN`] bytes.
pub fn check_rel_path(p: &str) -> Result<()> {
    if p.is_empty() || p.len() > MAX_PATH_LEN {
        return Err(serr!("manifest path {p:?}: empty or longer than {MAX_PATH_LEN} bytes"));
    }
    if p.contains('\\') || p.contains('\0') || p.starts_with('/') || p.ends_with('/') || p.contains("//") {
        return Err(serr!("manifest path {p:?} is not a relative /-separated path"));
    }
    if !Path::new(p).components().all(|c| matches!(c, Component::Normal(_))) || p.split('/').any(|s| s == ".") {
        return Err(serr!("manifest path {p:?} leaves the dataset folder or has . components"));
    }
    Ok(())
}

/// The size and CRC-32 of a file, read in 1 MiB blocks.
pub fn checksum_file(path: &Path) -> std::io::Result<(u64, u32)> {
    let mut f = std::fs::File::open(path)?;
    let mut h = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut size = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        size += n as u64;
        h.update(&buf[..n]);
    }
    Ok((size, h.finalize()))
}

/// The record of the file `rel` in `dir`, computed from its bytes.
pub fn record_file(dir: &Path, rel: &str) -> Result<FileRecord> {
    let p = dir.join(rel);
    let (size, crc) = checksum_file(&p).map_err(|e| serr!("cannot read {}: {e}", p.display()))?;
    Ok(FileRecord { path: rel.to_string(), size, crc32: hex(crc) })
}

/// A dataset's `manifest.json`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    /// Sorted by path, no path twice.
    pub files: Vec<FileRecord>,
}

impl Manifest {
    /// A manifest of `files` (sorted here).
    pub fn new(mut files: Vec<FileRecord>) -> Manifest {
        files.sort();
        files.dedup_by(|a, b| a.path == b.path);
        Manifest { format: MANIFEST_FORMAT.into(), version: MANIFEST_VERSION, files }
    }

    /// Parses and validates manifest bytes: the format and version, every record's form, sorted
    /// unique paths. Never panics.
    pub fn parse(bytes: &[u8]) -> Result<Manifest> {
        let m: Manifest = serde_json::from_slice(bytes).map_err(|e| serr!("{MANIFEST_FILE}: {e}"))?;
        if m.format != MANIFEST_FORMAT {
            return Err(serr!("{MANIFEST_FILE}: format {:?}, expected {MANIFEST_FORMAT:?}", m.format));
        }
        if m.version != MANIFEST_VERSION {
            return Err(serr!(
                "{MANIFEST_FILE}: version {} is not supported (this matchgs reads version {MANIFEST_VERSION})",
                m.version
            ));
        }
        for r in &m.files {
            r.validate().map_err(|e| serr!("{MANIFEST_FILE}: {e}"))?;
        }
        if let Some(w) = m.files.windows(2).find(|w| w[0].path >= w[1].path) {
            return Err(serr!("{MANIFEST_FILE}: paths are not sorted and unique ({:?}, {:?})", w[0].path, w[1].path));
        }
        Ok(m)
    }

    /// Reads `dir/manifest.json`; Ok(None) when there is none.
    pub fn read(dir: &Path) -> Result<Option<Manifest>> {
        let p = dir.join(MANIFEST_FILE);
        match std::fs::read(&p) {
            Ok(b) => Manifest::parse(&b).map(Some).map_err(|e| serr!("{}: {e}", dir.display())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(serr!("cannot read {}: {e}", p.display())),
        }
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        serde_json::to_vec_pretty(self).map_err(|e| serr!("JSON encoding failed: {e}"))
    }

    pub fn get(&self, path: &str) -> Option<&FileRecord> {
        self.files.binary_search_by(|r| r.path.as_str().cmp(path)).ok().map(|i| &self.files[i])
    }

    /// Checks the files `paths` (all of them when None) in `dir` against the manifest: the first
    /// problems found (missing from the manifest, missing on disk, other size or checksum).
    pub fn check(&self, dir: &Path, paths: Option<&[String]>) -> Vec<String> {
        let mut out = Vec::new();
        let check = |r: &FileRecord, out: &mut Vec<String>| {
            if let Some(p) = r.problem(dir) {
                out.push(p);
            }
        };
        match paths {
            None => self.files.iter().for_each(|r| check(r, &mut out)),
            Some(ps) => {
                for p in ps {
                    match self.get(p) {
                        Some(r) => check(r, &mut out),
                        None => out.push(format!("{p} is not in {MANIFEST_FILE}")),
                    }
                }
            }
        }
        out
    }
}

/// Every file under `dir` (relative, `/`-separated, sorted), except the lock file.
pub fn list_files(dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    let mut stack: Vec<(PathBuf, String)> = vec![(dir.to_path_buf(), String::new())];
    while let Some((d, prefix)) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|e| serr!("cannot list {}: {e}", d.display()))?;
        for e in entries {
            let e = e.map_err(|e| serr!("cannot list {}: {e}", d.display()))?;
            let name = e.file_name().to_string_lossy().to_string();
            let rel = if prefix.is_empty() { name.clone() } else { format!("{prefix}/{name}") };
            let ft = e.file_type().map_err(|er| serr!("{}: {er}", e.path().display()))?;
            if ft.is_dir() {
                stack.push((e.path(), rel));
            } else if !(prefix.is_empty() && name == LOCK_FILE) {
                out.push(rel);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Whether `rel` is a temporary file of an atomic write (`NAME.<pid>.<k>.tmp`, or any `*.tmp`).
pub fn is_temporary(rel: &str) -> bool {
    rel.ends_with(".tmp")
}

/// Removes the temporary files that a killed run left behind; returns their paths. Only the
/// exclusive holder of the dataset lock may call it (a shard's live temporaries look the same).
pub fn remove_temporaries(dir: &Path) -> Result<Vec<String>> {
    let mut removed = Vec::new();
    for rel in list_files(dir)?.into_iter().filter(|r| is_temporary(r)) {
        let p = dir.join(&rel);
        std::fs::remove_file(&p).map_err(|e| serr!("cannot remove the stale temporary {}: {e}", p.display()))?;
        removed.push(rel);
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_round_trip_and_rejections() {
        let m = Manifest::new(vec![FileRecord::of_bytes("b/x.npy", b"123"), FileRecord::of_bytes("a.json", b"{}")]);
        let b = m.to_bytes().unwrap();
        assert_eq!(Manifest::parse(&b).unwrap(), m);
        assert_eq!(m.files[0].path, "a.json");
        assert_eq!(FileRecord::of_bytes("x", b"123456789").crc32, "cbf43926");
        for bad in ["../x", "/etc/passwd", "a//b", "a/./b", "", "a\\b", "a/", "a/../../b"] {
            assert!(check_rel_path(bad).is_err(), "{bad:?}");
        }
        let text = String::from_utf8(b).unwrap();
        assert!(Manifest::parse(text.replace("\"version\": 1", "\"version\": 2").as_bytes()).is_err());
        assert!(Manifest::parse(text.replace("a.json", "c.json").as_bytes()).is_err(), "unsorted");
        assert!(Manifest::parse(text.replace(&m.files[0].crc32, "XYZ").as_bytes()).is_err());
        assert!(Manifest::parse(b"[]").is_err());
    }
}
