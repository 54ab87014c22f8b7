//! Index generations in a directory: `gen-<n>/index.sai` files plus a `MANIFEST` naming the
//! current one. A rebuild writes a new generation next to the old one and swaps by replacing the
//! manifest atomically (write temp, fsync, rename, fsync dir). Queries hold an `Arc<Index>`, so
//! one in flight keeps its generation; a retired generation's directory is removed once no `Arc`
//! to it is left (checked at each commit and by [`IndexDir::gc`]) or at the next open.

use crate::build::BuildReport;
use crate::error::IndexError;
use crate::format::sync_parent;
use crate::index::Index;
use arc_swap::ArcSwapOption;
use parking_lot::Mutex;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Weak};

const MANIFEST: &str = "MANIFEST";
const INDEX_FILE: &str = "index.sai";

/// Contents of `MANIFEST` (JSON).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub generation: u64,
    /// Path of the index file relative to the directory.
    pub file: String,
}

/// A generation being written: build into [`NewGeneration::file`], then [`IndexDir::commit`].
/// Dropping it uncommitted removes its directory.
#[derive(Debug)]
pub struct NewGeneration {
    number: u64,
    dir: PathBuf,
    committed: bool,
}

impl NewGeneration {
    pub fn number(&self) -> u64 {
        self.number
    }
    /// Where the builder must write the index file.
    pub fn file(&self) -> PathBuf {
        self.dir.join(INDEX_FILE)
    }
}

impl Drop for NewGeneration {
    fn drop(&mut self) {
        if !self.committed {
            // Best effort: a leftover directory is also swept at the next open.
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

struct Book {
    next: u64,
    current: Option<u64>,
    retired: Vec<(u64, Weak<Index>)>,
}

/// A directory of index generations with one current generation.
pub struct IndexDir {
    root: PathBuf,
    current: ArcSwapOption<Index>,
    book: Mutex<Book>,
}

fn gen_number(name: &str) -> Option<u64> {
    name.strip_prefix("gen-")?.parse().ok()
}

impl IndexDir {
    /// Opens (creating if needed) `root`; opens and verifies the current generation if the
    /// manifest names one, and removes every other `gen-*` directory (unfinished or retired).
    pub fn open(root: impl AsRef<Path>) -> Result<IndexDir, IndexError> {
        Self::open_inner(root.as_ref(), false).map(|(d, _)| d)
    }

    /// As [`IndexDir::open`], but a current generation that fails to open or verify (corrupt,
    /// truncated, an older format) is set aside instead of failing: the directory opens with no
    /// current generation and the error is returned beside it. An index is derived data, so a
    /// caller can serve exact scans and rebuild; the next build gets a fresh generation number
    /// and the unusable one is removed on the next open.
    pub fn open_or_set_aside(
        root: impl AsRef<Path>,
    ) -> Result<(IndexDir, Option<IndexError>), IndexError> {
        Self::open_inner(root.as_ref(), true)
    }

    fn open_inner(
        root: &Path,
        lenient: bool,
    ) -> Result<(IndexDir, Option<IndexError>), IndexError> {
        let root = root.to_path_buf();
        std::fs::create_dir_all(&root).map_err(|e| IndexError::io(&root, e))?;
        let mpath = root.join(MANIFEST);
        let manifest: Option<Manifest> = match std::fs::read(&mpath) {
            Ok(bytes) => {
                Some(
                    serde_json::from_slice(&bytes).map_err(|e| IndexError::Manifest {
                        path: mpath.clone(),
                        detail: e.to_string(),
                    })?,
                )
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(IndexError::io(&mpath, e)),
        };
        let mut set_aside = None;
        let current = match &manifest {
            Some(m) => match Index::open_verified(root.join(&m.file)) {
                Ok(i) => Some(Arc::new(i)),
                Err(e) if lenient => {
                    set_aside = Some(e);
                    None
                }
                Err(e) => return Err(e),
            },
            None => None,
        };
        let mut max_seen = manifest.as_ref().map_or(0, |m| m.generation);
        let entries = std::fs::read_dir(&root).map_err(|e| IndexError::io(&root, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| IndexError::io(&root, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if let Some(g) = gen_number(&name) {
                max_seen = max_seen.max(g);
                if Some(g) != manifest.as_ref().map(|m| m.generation) {
                    tracing::info!(dir = %entry.path().display(), "removing stale generation");
                    std::fs::remove_dir_all(entry.path())
                        .map_err(|e| IndexError::io(entry.path(), e))?;
                }
            }
        }
        let current_number = manifest.map(|m| m.generation).filter(|_| current.is_some());
        Ok((
            IndexDir {
                root,
                current: ArcSwapOption::new(current),
                book: Mutex::new(Book {
                    next: max_seen + 1,
                    current: current_number,
                    retired: Vec::new(),
                }),
            },
            set_aside,
        ))
    }

    /// The current generation (cheap: an atomic load and an `Arc` clone).
    pub fn current(&self) -> Option<Arc<Index>> {
        self.current.load_full()
    }

    /// Number of the current generation.
    pub fn current_generation(&self) -> Option<u64> {
        self.book.lock().current
    }

    /// Reserves the next generation directory.
    pub fn begin(&self) -> Result<NewGeneration, IndexError> {
        let number = {
            let mut b = self.book.lock();
            let n = b.next;
            b.next += 1;
            n
        };
        let dir = self.root.join(format!("gen-{number}"));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| IndexError::io(&dir, e))?;
        }
        std::fs::create_dir_all(&dir).map_err(|e| IndexError::io(&dir, e))?;
        Ok(NewGeneration {
            number,
            dir,
            committed: false,
        })
    }

    /// Verifies the new generation's file, makes it current (manifest swap), retires the old one.
    pub fn commit(&self, mut gen: NewGeneration) -> Result<Arc<Index>, IndexError> {
        let index = Arc::new(Index::open_verified(gen.file())?);
        let mut book = self.book.lock();
        let manifest = Manifest {
            generation: gen.number,
            file: format!("gen-{}/{INDEX_FILE}", gen.number),
        };
        let mpath = self.root.join(MANIFEST);
        let tmp = self.root.join("MANIFEST.tmp");
        let json = serde_json::to_vec_pretty(&manifest).map_err(|e| IndexError::Manifest {
            path: mpath.clone(),
            detail: e.to_string(),
        })?;
        write_synced(&tmp, &json)?;
        // From the rename on, the manifest may name this directory: never delete it on drop
        // (if the rename fails, the next open sweeps it as stale).
        gen.committed = true;
        std::fs::rename(&tmp, &mpath).map_err(|e| IndexError::io(&mpath, e))?;
        sync_parent(&mpath)?;
        let old = self.current.swap(Some(index.clone()));
        if let (Some(old), Some(g)) = (old, book.current) {
            book.retired.push((g, Arc::downgrade(&old)));
        }
        book.current = Some(gen.number);
        drop(book);
        self.gc();
        Ok(index)
    }

    /// Builds a generation with `build_fn(file)` and commits it.
    pub fn publish(
        &self,
        build_fn: impl FnOnce(&Path) -> Result<BuildReport, IndexError>,
    ) -> Result<(Arc<Index>, BuildReport), IndexError> {
        let gen = self.begin()?;
        let report = build_fn(&gen.file())?;
        let index = self.commit(gen)?;
        Ok((index, report))
    }

    /// Removes retired generations nobody holds any more; returns how many were removed.
    pub fn gc(&self) -> usize {
        let mut book = self.book.lock();
        let mut removed = 0;
        let root = self.root.clone();
        book.retired.retain(|(g, weak)| {
            if weak.strong_count() > 0 {
                return true;
            }
            let dir = root.join(format!("gen-{g}"));
            match std::fs::remove_dir_all(&dir) {
                Ok(()) => removed += 1,
                Err(e) => {
                    tracing::warn!(dir = %dir.display(), error = %e, "could not remove generation")
                }
            }
            false
        });
        removed
    }

    /// Retired generations still held by in-flight queries.
    pub fn retired_in_use(&self) -> usize {
        self.book.lock().retired.len()
    }

    pub fn root(&self) -> &Path {
        &self.root
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), IndexError> {
    use std::io::Write;
    let mut f = std::fs::File::create(path).map_err(|e| IndexError::io(path, e))?;
    f.write_all(bytes).map_err(|e| IndexError::io(path, e))?;
    f.sync_all().map_err(|e| IndexError::io(path, e))
}
