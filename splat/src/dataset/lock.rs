//! The dataset folder's writer lock: an OS file lock on `DIR/.lock` (`flock` on Unix,
//! `LockFileEx` on Windows, through `std::fs::File::try_lock`), released by the OS when the
//! process ends however it ends (a SIGKILL included), so a stale lock never blocks a resume.
//!
//! * A whole-dataset writer (`run` without `--shard`/`--views`, `eval`) holds it **exclusively**.
//! * Shards (`run --shard i/n` or `--views A..B`) hold it **shared**: several shards of one
//!   configuration render their own views at the same time (the documented cluster workflow), but
//!   never while a whole-dataset writer runs. Their configuration is settled by an atomic
//!   create-if-absent of `config.json` (see `ensure_config`), so shards of two different
//!   configurations cannot both write.
//! * `verify` takes it shared too: it refuses a folder that a writer is changing.
//!
//! The holder's process id is written into the lock file so that a refused process can name it.
//! The file is emptied when an exclusive holder releases it, so a finished dataset's `.lock` is an
//! empty file.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::{serr, Result};

/// The lock file's name inside a dataset folder.
pub const LOCK_FILE: &str = ".lock";

/// How a [`DatasetLock`] is held.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LockMode {
    /// The only writer (or reader-writer) of the folder.
    Exclusive,
    /// One of several shards of one configuration, or a reader.
    Shared,
}

/// A held dataset lock; released when dropped (or when the process ends).
#[derive(Debug)]
pub struct DatasetLock {
    file: File,
    path: PathBuf,
    mode: LockMode,
    writable: bool,
}

impl DatasetLock {
    /// Takes the lock of the existing folder `dir` without waiting. `what` says what the caller is
    /// doing, for the message ("write", "verify", ...). Fails with a message naming the holder's
    /// process id when another process holds it in a conflicting mode.
    pub fn acquire(dir: &Path, mode: LockMode, what: &str) -> Result<DatasetLock> {
        let path = dir.join(LOCK_FILE);
        let opened = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path);
        // A reader (`verify`) of a read-only dataset locks a read-only descriptor instead.
        let (mut file, writable) = match opened {
            Ok(f) => (f, true),
            Err(e) if mode == LockMode::Shared => match File::open(&path) {
                Ok(f) => (f, false),
                Err(_) => return Err(serr!("cannot open the dataset lock {}: {e}", path.display())),
            },
            Err(e) => return Err(serr!("cannot open the dataset lock {}: {e}", path.display())),
        };
        let r = match mode {
            LockMode::Exclusive => file.try_lock(),
            LockMode::Shared => file.try_lock_shared(),
        };
        match r {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                file.read_to_string(&mut holder).ok();
                let holder = holder.trim();
                let who = if holder.is_empty() {
                    "another process".to_string()
                } else {
                    format!("another process ({holder})")
                };
                return Err(serr!(
                    "cannot {what} {}: {who} is using it (lock {}); wait for it to finish, or use another folder",
                    dir.display(),
                    path.display()
                ));
            }
            Err(TryLockError::Error(e)) => return Err(serr!("cannot lock {}: {e}", path.display())),
        }
        // Only the holder writes its id; shared holders overwrite each other (any one is named).
        let id = format!("pid {}", std::process::id());
        if writable && file.set_len(0).is_ok() && file.seek(SeekFrom::Start(0)).is_ok() {
            file.write_all(id.as_bytes()).ok();
        }
        Ok(DatasetLock { file, path, mode, writable })
    }

    pub fn mode(&self) -> LockMode {
        self.mode
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for DatasetLock {
    fn drop(&mut self) {
        // Empty the file when no other holder remains (an exclusive holder, or the last shard:
        // converting to exclusive succeeds only then), so a finished folder's lock file is empty.
        if self.writable && (self.mode == LockMode::Exclusive || self.file.try_lock().is_ok()) {
            self.file.set_len(0).ok();
        }
        self.file.unlock().ok();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exclusive_and_shared_holders_exclude_each_other() {
        let dir = std::env::temp_dir().join(format!("matchgs_lock_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let a = DatasetLock::acquire(&dir, LockMode::Exclusive, "write").unwrap();
        let e = DatasetLock::acquire(&dir, LockMode::Shared, "verify").unwrap_err();
        assert!(e.0.contains(&format!("pid {}", std::process::id())) && e.0.contains("cannot verify"), "{e}");
        drop(a);
        let (b, c) = (
            DatasetLock::acquire(&dir, LockMode::Shared, "write").unwrap(),
            DatasetLock::acquire(&dir, LockMode::Shared, "write").unwrap(),
        );
        assert!(DatasetLock::acquire(&dir, LockMode::Exclusive, "write").is_err());
        drop((b, c));
        let d = DatasetLock::acquire(&dir, LockMode::Exclusive, "write").unwrap();
        drop(d);
        assert_eq!(std::fs::read(dir.join(LOCK_FILE)).unwrap(), b"", "released: the lock file is empty");
        std::fs::remove_dir_all(&dir).ok();
    }
}
