//! Durable file-system steps: fsync a directory after a rename, replace a file atomically.

use std::fs::{self, File};
use std::io::Write;
use std::path::Path;

use crate::error::StoreError;
use crate::faults::fault;

/// fsync a directory so a rename or create inside it is durable.
pub fn fsync_dir(dir: &Path) -> Result<(), StoreError> {
    File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(|e| StoreError::io(dir, e))
}

fn write_synced(tmp: &Path, bytes: &[u8]) -> std::io::Result<()> {
    fault!("atomic.write");
    let mut f = File::create(tmp)?;
    f.write_all(bytes)?;
    f.sync_all()
}

fn rename(from: &Path, to: &Path) -> std::io::Result<()> {
    fault!("atomic.rename");
    fs::rename(from, to)
}

/// A failed [`replace_file`]: whether the new content had already been renamed into place (only
/// the directory fsync after the rename failed) decides whether the caller's commit happened.
#[derive(Debug)]
pub struct ReplaceError {
    pub renamed: bool,
    pub error: StoreError,
}

/// Write a file so that readers see either the old or the new content, never a mix. On failure
/// the temporary file (`<path>.tmp`, by extension) is removed: a full disk is not left fuller.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    replace_file(path, bytes).map_err(|e| e.error)
}

/// [`write_atomic`], telling a failure before the rename (the old content stands) from one
/// after it (the new content is in place, its directory entry perhaps not yet durable).
pub fn replace_file(path: &Path, bytes: &[u8]) -> Result<(), ReplaceError> {
    let tmp = path.with_extension("tmp");
    let before = |error| ReplaceError {
        renamed: false,
        error,
    };
    if let Err(e) = write_synced(&tmp, bytes) {
        let _ = fs::remove_file(&tmp);
        return Err(before(StoreError::io(&tmp, e)));
    }
    if let Err(e) = rename(&tmp, path) {
        let _ = fs::remove_file(&tmp);
        return Err(before(StoreError::io(path, e)));
    }
    if let Some(p) = path.parent() {
        fsync_dir(p).map_err(|error| ReplaceError {
            renamed: true,
            error,
        })?;
    }
    Ok(())
}
