//! Compaction beside writes (the protocol and what recovery accepts are described in the
//! parent module): seal the log and cut the tail under the writer lock, write the segment
//! without it, commit the manifest and swap the state under it again.

use std::collections::BTreeMap;
use std::fs;
use std::sync::Arc;
use std::thread::JoinHandle;

use parking_lot::MutexGuard;

use super::{
    manifest_path, remove_path, segment_path, wal_path, Loc, Manifest, Shared, State, Writer,
};
use crate::durable::{fsync_dir, replace_file, ReplaceError};
use crate::error::StoreError;
use crate::experience::Experience;
use crate::faults::fault;
use crate::segment::{self, RowIn, Segment};
use crate::wal::Wal;

/// What one compaction moves into a segment: the state as of the last LSN of a sealed log.
pub(super) struct Cut {
    seg_id: u64,
    /// The sealed log; the manifest moves on to the one after it.
    sealed_seq: u64,
    /// The last LSN of the sealed log: every operation up to it is in the cut.
    lsn: u64,
    /// The live rows of the memory tail (shared with it, not copied).
    rows: Vec<(Arc<Experience>, u64)>,
    deleted: Vec<String>,
    /// Memory-tail slots (live or not) at the cut; these leave the tail when the cut commits.
    mem_len: usize,
}

impl Cut {
    /// The cut of the state as it stands, for the log the manifest names.
    pub(super) fn take(s: &State, manifest: &Manifest) -> Arc<Cut> {
        Arc::new(Cut {
            seg_id: manifest.segments.last().map_or(1, |l| l + 1),
            sealed_seq: manifest.wal,
            lsn: s.last_lsn,
            rows: s
                .mem
                .iter()
                .flatten()
                .map(|m| (m.exp.clone(), m.lsn))
                .collect(),
            deleted: s.deleted_since_flush.keys().cloned().collect(),
            mem_len: s.mem.len(),
        })
    }

    fn is_empty(&self) -> bool {
        self.rows.is_empty() && self.deleted.is_empty()
    }
}

/// The compaction of a sealed log: running, or waiting for a retry after a failure.
pub(super) struct Job {
    cut: Arc<Cut>,
    running: bool,
    /// The background thread, while one runs it.
    handle: Option<JoinHandle<()>>,
}

impl Job {
    pub(super) fn new(cut: Arc<Cut>) -> Job {
        Job {
            cut,
            running: false,
            handle: None,
        }
    }
    pub(super) fn running(&self) -> bool {
        self.running
    }
    pub(super) fn take_handle(&mut self) -> Option<JoinHandle<()>> {
        self.handle.take()
    }
}

// Steps of a compaction that tests stop at, to look at (or copy) the files there. Fault points:
// `compaction.segment` (sealed, no segment yet), `compaction.manifest` (segment written, manifest
// not; the writer lock is free at both), `compaction.log_removal` (manifest committed and state
// swapped, the sealed log not yet removed; under the writer lock).
fn at_segment() -> std::io::Result<()> {
    fault!("compaction.segment");
    Ok(())
}
fn at_manifest() -> std::io::Result<()> {
    fault!("compaction.manifest");
    Ok(())
}
fn at_log_removal() -> std::io::Result<()> {
    fault!("compaction.log_removal");
    Ok(())
}

impl State {
    /// The cut's segment committed. Tail rows of the cut that are still live move to it; a row
    /// written again or deleted after the cut leaves its segment copy dead (the tail row, or the
    /// absence of one, keeps shadowing it). Rows written after the cut stay in the tail,
    /// renumbered; deletes after the cut stay for the next segment.
    fn commit_cut(&mut self, cut: &Cut, seg: Option<Arc<Segment>>) {
        let base = cut.mem_len.min(self.mem.len());
        if let Some(seg) = seg {
            let si = self.segments.len() as u32;
            let mut live = vec![0u64; seg.rows().div_ceil(64)];
            for r in 0..seg.rows() {
                if let Some(loc) = self.ids.get_mut(seg.id_of(r)) {
                    if matches!(*loc, Loc::Mem(i) if (i as usize) < base) {
                        *loc = Loc::Seg {
                            seg: si,
                            row: r as u32,
                        };
                        live[r / 64] |= 1 << (r % 64);
                    }
                }
            }
            self.seg_live.push(live);
            self.segments.push(seg);
        }
        self.mem = self.mem.split_off(base);
        for (i, m) in self.mem.iter().enumerate() {
            if let Some(m) = m {
                if let Some(loc) = self.ids.get_mut(&m.exp.id) {
                    *loc = Loc::Mem(i as u32);
                }
            }
        }
        self.deleted_since_flush.retain(|_, lsn| *lsn > cut.lsn);
        self.mem_epoch += 1;
    }
}

impl Shared {
    /// Seal the current log at the last LSN and open the next one for the writes that follow;
    /// the cut waits in `w.job` (not started).
    pub(super) fn seal_locked(&self, w: &mut Writer) -> Result<(), StoreError> {
        let seq = w.manifest.wal + 1;
        let path = wal_path(&self.dir, seq);
        if path.exists() {
            return Err(StoreError::Corrupt {
                reason: "a log the manifest does not name yet already exists; it is kept".into(),
                path,
            });
        }
        w.wal.seal()?;
        let state = self.state.read();
        let opened = Wal::open(&path, state.last_lsn).and_then(|(wal, _)| {
            wal.sync()?;
            Ok(wal)
        });
        let next = match opened {
            Ok(wal) => wal,
            Err(e) => {
                // It did not exist before, so nothing but this attempt wrote it.
                let _ = fs::remove_file(&path);
                return Err(e);
            }
        };
        let cut = Cut::take(&state, &w.manifest);
        drop(state);
        w.sealed = Some(std::mem::replace(&mut w.wal, next));
        w.job = Some(Job::new(cut));
        Ok(())
    }

    /// Start the waiting cut's compaction on a background thread (nothing if one runs).
    pub(super) fn spawn_locked(shared: &Arc<Shared>, w: &mut Writer) {
        let Some(job) = w.job.as_mut() else {
            return;
        };
        if job.running {
            return;
        }
        job.running = true;
        let (me, cut) = (shared.clone(), job.cut.clone());
        let spawned = std::thread::Builder::new()
            .name(format!("compact-{}", shared.name))
            .spawn(move || {
                let built = me.build_segment(&cut);
                let mut w = me.writer.lock();
                if let Err(e) = me.finish_locked(&mut w, &cut, built) {
                    tracing::error!(collection = %me.name, error = %e, "compaction failed; the logs keep every write and a later write retries it");
                }
            });
        match spawned {
            Ok(h) => job.handle = Some(h),
            Err(e) => {
                job.running = false;
                tracing::error!(collection = %shared.name, error = %e, "could not start a compaction thread; a later write retries");
            }
        }
    }

    /// Run the waiting cut's compaction on this thread, the writer lock released while the
    /// segment is written.
    pub(super) fn run_here(&self, w: &mut MutexGuard<'_, Writer>) -> Result<(), StoreError> {
        let Some(job) = w.job.as_mut() else {
            return Ok(());
        };
        job.running = true;
        let cut = job.cut.clone();
        let built = MutexGuard::unlocked(w, || self.build_segment(&cut));
        self.finish_locked(w, &cut, built)
    }

    /// Write the cut as a segment and open it (no lock held). An empty cut (nothing but LSNs to
    /// move past) needs no segment.
    fn build_segment(&self, cut: &Cut) -> Result<Option<Arc<Segment>>, StoreError> {
        let dir = segment_path(&self.dir, cut.seg_id);
        at_segment().map_err(|e| StoreError::io(&dir, e))?;
        if cut.is_empty() {
            return Ok(None);
        }
        // Not named by the manifest, so it can only be what a failed attempt left.
        if dir.exists() {
            remove_path(&dir).map_err(|e| StoreError::io(&dir, e))?;
        }
        let modalities: BTreeMap<String, usize> = self
            .schema
            .modalities
            .iter()
            .map(|(k, v)| (k.clone(), v.dim))
            .collect();
        let rows: Vec<RowIn<'_>> = cut
            .rows
            .iter()
            .map(|(exp, lsn)| RowIn { exp, lsn: *lsn })
            .collect();
        segment::write(
            &dir,
            &rows,
            &cut.deleted,
            &modalities,
            self.schema.predicate_words(),
        )?;
        let seg = Segment::open(&dir, cut.seg_id)?;
        at_manifest().map_err(|e| StoreError::io(&manifest_path(&self.dir), e))?;
        Ok(Some(Arc::new(seg)))
    }

    /// End an attempt under the writer lock: commit what was built, or clean up after a failure.
    fn finish_locked(
        &self,
        w: &mut Writer,
        cut: &Cut,
        built: Result<Option<Arc<Segment>>, StoreError>,
    ) -> Result<(), StoreError> {
        let r = built.and_then(|seg| self.commit_locked(w, cut, seg));
        if r.is_err() {
            self.failed_locked(w, cut);
        }
        self.done.notify_all();
        r
    }

    fn commit_locked(
        &self,
        w: &mut Writer,
        cut: &Cut,
        seg: Option<Arc<Segment>>,
    ) -> Result<(), StoreError> {
        let mpath = manifest_path(&self.dir);
        let mut manifest = w.manifest.clone();
        if seg.is_some() {
            manifest.segments.push(cut.seg_id);
        }
        manifest.wal = cut.sealed_seq + 1;
        manifest.flushed_lsn = cut.lsn;
        let mjson =
            serde_json::to_vec_pretty(&manifest).map_err(|e| StoreError::encode("manifest", e))?;
        // The manifest rename is the commit point: before it the sealed log and old segments rule.
        let keep_sealed = match replace_file(&mpath, &mjson) {
            Ok(()) => false,
            Err(ReplaceError {
                renamed: false,
                error,
            }) => return Err(error),
            Err(ReplaceError {
                renamed: true,
                error,
            }) => {
                // Committed, but the rename may not be durable yet: keep the sealed log until the
                // next open finds the new manifest (it then removes the old log itself).
                tracing::warn!(collection = %self.name, error = %error, "manifest renamed but its directory fsync failed; keeping the sealed log");
                true
            }
        };
        w.manifest = manifest;
        self.state.write().commit_cut(cut, seg);
        let sealed = w.sealed.take();
        w.job = None;
        // A test stops here to copy the directory: committed, the sealed log still there.
        let _ = at_log_removal();
        if let (false, Some(sealed)) = (keep_sealed, sealed) {
            let p = sealed.path().to_path_buf();
            drop(sealed);
            if let Err(e) = fs::remove_file(&p) {
                tracing::warn!(path = %p.display(), error = %e, "could not remove the compacted log; the next open removes it");
            }
        }
        tracing::info!(collection = %self.name, segment = cut.seg_id, rows = cut.rows.len(), deleted = cut.deleted.len(), lsn = cut.lsn, "compacted");
        Ok(())
    }

    /// A failed attempt: remove the segment it wrote. If no write has reached the new log yet,
    /// undo the seal (the files are then as before the attempt); otherwise the cut waits for a
    /// retry.
    fn failed_locked(&self, w: &mut Writer, cut: &Cut) {
        let seg_dir = segment_path(&self.dir, cut.seg_id);
        if !w.manifest.segments.contains(&cut.seg_id) && seg_dir.exists() {
            if let Err(e) = remove_path(&seg_dir) {
                tracing::warn!(path = %seg_dir.display(), error = %e, "could not remove a failed compaction's segment; the next open removes it");
            }
        }
        if w.wal.bytes() == 0 && w.sealed.is_some() && fs::remove_file(w.wal.path()).is_ok() {
            let _ = fsync_dir(&self.dir);
            if let Some(sealed) = w.sealed.take() {
                w.wal = sealed;
            }
            w.job = None;
            return;
        }
        if let Some(job) = w.job.as_mut() {
            job.running = false;
            job.handle = None;
        }
    }
}
