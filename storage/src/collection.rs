//! A collection: a schema, a write-ahead log, immutable segments and an in-memory tail.
//!
//! Durability promise: `upsert`/`delete` return only after their log record is fsync'ed, so an
//! acknowledged write survives a process crash or power loss (given a disk that honours fsync).
//! A batch is one log record and is applied to memory only after it is durable: a rejected or
//! failed batch changes nothing.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parking_lot::{Mutex, RwLock};
use serde::{Deserialize, Serialize};

use crate::durable::{fsync_dir, replace_file, write_atomic, ReplaceError};
use crate::error::StoreError;
use crate::experience::Experience;
use crate::faults::fault;
use crate::schema::Schema;
use crate::segment::{self, RowIn, Segment};
use crate::wal::{self, Op, Wal};

/// When the in-memory tail holds this many rows, it is compacted into a segment.
pub const DEFAULT_COMPACT_ROWS: usize = 100_000;
/// ... or when the log grows past this many bytes.
pub const DEFAULT_COMPACT_WAL_BYTES: u64 = 512 << 20;

/// Where a live row is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Loc {
    Seg { seg: u32, row: u32 },
    Mem(u32),
}

#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq)]
pub(crate) struct Manifest {
    pub(crate) format: u32,
    pub(crate) segments: Vec<u64>,
    pub(crate) wal: u64,
    /// Every op with an LSN up to this one is in the segments.
    pub(crate) flushed_lsn: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct CollectionFile {
    pub(crate) name: String,
    pub(crate) schema: Schema,
    created_unix: u64,
}

struct MemRow {
    exp: Arc<Experience>,
    lsn: u64,
}

/// A borrowed view of a live row, wherever it lives.
pub enum RowRef<'a> {
    Seg(&'a Segment, usize),
    Mem(&'a Experience, u64),
}

impl RowRef<'_> {
    pub fn id(&self) -> &str {
        match self {
            RowRef::Seg(s, r) => s.id_of(*r),
            RowRef::Mem(e, _) => &e.id,
        }
    }
    pub fn lsn(&self) -> u64 {
        match self {
            RowRef::Seg(s, r) => s.lsn_of(*r),
            RowRef::Mem(_, l) => *l,
        }
    }
    pub fn vector(&self, modality: &str) -> Option<&[f32]> {
        match self {
            RowRef::Seg(s, r) => s.vector(modality, *r),
            RowRef::Mem(e, _) => e.vectors.get(modality).map(Vec::as_slice),
        }
    }
    pub fn predicates(&self) -> &[u64] {
        match self {
            RowRef::Seg(s, r) => s.predicates(*r),
            RowRef::Mem(e, _) => &e.predicates,
        }
    }
    pub fn payload(&self) -> &str {
        match self {
            RowRef::Seg(s, r) => s.payload(*r),
            RowRef::Mem(e, _) => &e.payload,
        }
    }
    pub fn text(&self) -> Option<&str> {
        match self {
            RowRef::Seg(s, r) => s.text(*r),
            RowRef::Mem(e, _) => e.text.as_deref(),
        }
    }
    pub fn text_embedding(&self) -> Option<Vec<f32>> {
        match self {
            RowRef::Seg(s, r) => s.text_embedding(*r),
            RowRef::Mem(e, _) => e.text_embedding.clone(),
        }
    }
    pub fn to_experience(&self) -> Experience {
        match self {
            RowRef::Seg(s, r) => s.experience(*r),
            RowRef::Mem(e, _) => (*e).clone(),
        }
    }
}

/// The in-memory view of a collection. Readers hold a read lock for the duration of a query.
pub struct State {
    pub segments: Vec<Arc<Segment>>,
    /// One bit per segment row: is it still the live version of its id?
    seg_live: Vec<Vec<u64>>,
    mem: Vec<Option<MemRow>>,
    ids: HashMap<String, Loc>,
    /// Ids deleted since the last compaction; written into the next segment.
    deleted_since_flush: BTreeSet<String>,
    /// Bumped by every applied operation.
    pub version: u64,
    /// Bumped when the memory tail is compacted (mem row numbers restart).
    pub mem_epoch: u64,
    pub last_lsn: u64,
    /// Ids touched (upserted or deleted) by applied operations, in order; `changes[0]` is change
    /// number `changes_base`. Readers that cache per-id state (the ANN generation's tombstones)
    /// catch up from their last position instead of rescanning everything.
    changes: Vec<String>,
    changes_base: u64,
}

/// Changes kept before the oldest half is dropped (a reader that far behind rescans).
const MAX_CHANGES: usize = 1 << 20;

impl State {
    /// Position after the last change.
    pub fn change_pos(&self) -> u64 {
        self.changes_base + self.changes.len() as u64
    }

    /// Ids changed since position `pos`, or `None` if they were dropped (rescan instead).
    pub fn changes_since(&self, pos: u64) -> Option<&[String]> {
        let i = pos.checked_sub(self.changes_base)? as usize;
        self.changes.get(i..)
    }

    fn record_change(&mut self, id: &str) {
        if self.changes.len() >= MAX_CHANGES {
            let half = self.changes.len() / 2;
            self.changes.drain(..half);
            self.changes_base += half as u64;
        }
        self.changes.push(id.to_string());
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
    pub fn get(&self, id: &str) -> Option<RowRef<'_>> {
        self.ids.get(id).and_then(|l| self.row(*l))
    }
    pub fn loc(&self, id: &str) -> Option<Loc> {
        self.ids.get(id).copied()
    }
    pub fn row(&self, loc: Loc) -> Option<RowRef<'_>> {
        match loc {
            Loc::Seg { seg, row } => self
                .segments
                .get(seg as usize)
                .map(|s| RowRef::Seg(s, row as usize)),
            Loc::Mem(i) => self
                .mem
                .get(i as usize)
                .and_then(Option::as_ref)
                .map(|m| RowRef::Mem(&m.exp, m.lsn)),
        }
    }
    /// Is this segment row the live version of its id?
    pub fn seg_row_live(&self, seg: usize, row: usize) -> bool {
        self.seg_live
            .get(seg)
            .and_then(|b| b.get(row / 64))
            .is_some_and(|w| w & (1 << (row % 64)) != 0)
    }
    /// Number of rows of the memory tail (live or not) in this epoch.
    pub fn mem_rows(&self) -> usize {
        self.mem.len()
    }
    pub fn mem_live(&self, i: usize) -> bool {
        self.mem.get(i).is_some_and(Option::is_some)
    }
    pub fn mem_live_rows(&self) -> usize {
        self.mem.iter().filter(|m| m.is_some()).count()
    }
    /// Every live row in a deterministic order: segments in order, then the memory tail.
    pub fn live(&self) -> impl Iterator<Item = (Loc, RowRef<'_>)> {
        let segs = self.segments.iter().enumerate().flat_map(move |(si, s)| {
            (0..s.rows())
                .filter(move |&r| self.seg_row_live(si, r))
                .map(move |r| {
                    (
                        Loc::Seg {
                            seg: si as u32,
                            row: r as u32,
                        },
                        RowRef::Seg(s, r),
                    )
                })
        });
        let mem = self.mem.iter().enumerate().filter_map(|(i, m)| {
            m.as_ref()
                .map(|m| (Loc::Mem(i as u32), RowRef::Mem(&m.exp, m.lsn)))
        });
        segs.chain(mem)
    }

    fn set_seg_live(&mut self, seg: usize, row: usize, live: bool) {
        if let Some(w) = self.seg_live.get_mut(seg).and_then(|b| b.get_mut(row / 64)) {
            if live {
                *w |= 1 << (row % 64);
            } else {
                *w &= !(1 << (row % 64));
            }
        }
    }

    fn unlink(&mut self, id: &str) -> bool {
        match self.ids.remove(id) {
            Some(Loc::Mem(i)) => {
                if let Some(m) = self.mem.get_mut(i as usize) {
                    *m = None;
                }
                true
            }
            Some(Loc::Seg { seg, row }) => {
                self.set_seg_live(seg as usize, row as usize, false);
                true
            }
            None => false,
        }
    }

    fn apply(&mut self, lsn: u64, op: Op) {
        match op {
            Op::Upsert(exps) => {
                for e in exps {
                    self.record_change(&e.id);
                    self.unlink(&e.id);
                    self.deleted_since_flush.remove(&e.id);
                    let i = self.mem.len() as u32;
                    self.ids.insert(e.id.clone(), Loc::Mem(i));
                    self.mem.push(Some(MemRow {
                        exp: Arc::new(e),
                        lsn,
                    }));
                }
            }
            Op::Delete(ids) => {
                for id in ids {
                    self.record_change(&id);
                    self.unlink(&id);
                    self.deleted_since_flush.insert(id);
                }
            }
        }
        self.version += 1;
        self.last_lsn = self.last_lsn.max(lsn);
    }

    fn push_segment(&mut self, seg: Arc<Segment>) {
        let si = self.segments.len();
        for id in seg.deleted_ids() {
            self.unlink(id);
        }
        self.seg_live.push(vec![0; seg.rows().div_ceil(64)]);
        for r in 0..seg.rows() {
            let id = seg.id_of(r).to_string();
            self.unlink(&id);
            self.ids.insert(
                id,
                Loc::Seg {
                    seg: si as u32,
                    row: r as u32,
                },
            );
            self.set_seg_live(si, r, true);
        }
        self.segments.push(seg);
    }
}

struct Writer {
    wal: Wal,
    manifest: Manifest,
    next_lsn: u64,
}

/// Summary numbers of a collection.
#[derive(Debug, Clone, Serialize)]
pub struct CollectionStats {
    pub experiences: usize,
    pub segments: usize,
    pub segment_rows: usize,
    pub memory_rows: usize,
    pub wal_bytes: u64,
    pub last_lsn: u64,
}

pub struct Collection {
    pub name: String,
    pub schema: Arc<Schema>,
    dir: PathBuf,
    writer: Mutex<Writer>,
    state: RwLock<State>,
    compact_rows: usize,
    compact_wal_bytes: u64,
    // Held for the collection's lifetime: a second process opening the same directory fails.
    _lock: File,
}

pub(crate) fn manifest_path(dir: &Path) -> PathBuf {
    dir.join("MANIFEST.json")
}
pub(crate) fn wal_path(dir: &Path, seq: u64) -> PathBuf {
    dir.join(format!("wal-{seq:06}.log"))
}
pub(crate) fn segment_path(dir: &Path, id: u64) -> PathBuf {
    dir.join("segments").join(format!("seg-{id:06}"))
}

/// Take a collection's `LOCK` (held until the returned file is dropped).
pub(crate) fn lock(dir: &Path) -> Result<File, StoreError> {
    let lock_path = dir.join("LOCK");
    let lock = File::create(&lock_path).map_err(|e| StoreError::io(&lock_path, e))?;
    if lock.try_lock().is_err() {
        return Err(StoreError::Locked(dir.to_path_buf()));
    }
    Ok(lock)
}

/// Read and parse a collection's `collection.json`.
pub(crate) fn read_collection_file(dir: &Path) -> Result<CollectionFile, StoreError> {
    let cpath = dir.join("collection.json");
    let cbytes = fs::read(&cpath).map_err(|e| StoreError::io(&cpath, e))?;
    serde_json::from_slice(&cbytes).map_err(|e| StoreError::Corrupt {
        path: cpath,
        reason: e.to_string(),
    })
}

/// Read and parse a collection's `MANIFEST.json`.
pub(crate) fn read_manifest(dir: &Path) -> Result<Manifest, StoreError> {
    let mpath = manifest_path(dir);
    let mbytes = fs::read(&mpath).map_err(|e| StoreError::io(&mpath, e))?;
    serde_json::from_slice(&mbytes).map_err(|e| StoreError::Corrupt {
        path: mpath,
        reason: e.to_string(),
    })
}

fn file_name(p: &Path) -> &str {
    p.file_name().and_then(|n| n.to_str()).unwrap_or("")
}

/// Leftovers of interrupted work that the manifest does not name: temporary files of atomic
/// writes (`*.tmp`), unfinished segments (`segments/*.tmp`), segments written by a compaction
/// whose manifest never committed, and logs older or newer than the current one.
pub(crate) fn leftovers(dir: &Path, manifest: &Manifest) -> Vec<PathBuf> {
    let current = wal_path(dir, manifest.wal);
    let mut out = Vec::new();
    for e in fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        let n = file_name(&p);
        if (n.starts_with("wal-") && p != current) || n.ends_with(".tmp") {
            out.push(p);
        }
    }
    let live: BTreeSet<PathBuf> = manifest
        .segments
        .iter()
        .map(|&id| segment_path(dir, id))
        .collect();
    for e in fs::read_dir(dir.join("segments"))
        .into_iter()
        .flatten()
        .flatten()
    {
        let p = e.path();
        if file_name(&p).starts_with("seg-") && !live.contains(&p) {
            out.push(p);
        }
    }
    out.sort();
    out
}

fn remove_path(p: &Path) -> std::io::Result<()> {
    if p.is_dir() {
        fs::remove_dir_all(p)
    } else {
        fs::remove_file(p)
    }
}

pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

impl Collection {
    /// Create a new collection directory.
    pub fn create(dir: &Path, name: &str, schema: Schema) -> Result<Collection, StoreError> {
        if dir.exists() {
            return Err(StoreError::Exists(name.to_string()));
        }
        let tmp = dir.with_extension("creating");
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(|e| StoreError::io(&tmp, e))?;
        }
        if let Err(e) = Self::create_in(&tmp, dir, name, schema) {
            // A failed create (a full disk, most likely) leaves nothing behind.
            let _ = fs::remove_dir_all(&tmp);
            return Err(e);
        }
        if let Some(p) = dir.parent() {
            fsync_dir(p)?;
        }
        Collection::open(dir)
    }

    fn create_in(tmp: &Path, dir: &Path, name: &str, schema: Schema) -> Result<(), StoreError> {
        let mkdir = |p: &Path| -> std::io::Result<()> {
            fault!("collection.create");
            fs::create_dir_all(p)
        };
        mkdir(&tmp.join("segments")).map_err(|e| StoreError::io(tmp, e))?;
        let created_unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let file = CollectionFile {
            name: name.to_string(),
            schema,
            created_unix,
        };
        let json = serde_json::to_vec_pretty(&file)
            .map_err(|e| StoreError::encode("collection.json", e))?;
        write_atomic(&tmp.join("collection.json"), &json)?;
        let manifest = Manifest {
            format: 1,
            ..Default::default()
        };
        let mjson =
            serde_json::to_vec_pretty(&manifest).map_err(|e| StoreError::encode("manifest", e))?;
        write_atomic(&manifest_path(tmp), &mjson)?;
        fs::rename(tmp, dir).map_err(|e| StoreError::io(dir, e))
    }

    /// Open a collection: map its segments and replay its log. Leftovers of interrupted work
    /// (temporary files, uncommitted segments, old logs) are removed first; a torn log tail is
    /// cut; a corrupt log, segment or manifest is refused with an error naming the file.
    pub fn open(dir: &Path) -> Result<Collection, StoreError> {
        let lock = lock(dir)?;
        let cfile = read_collection_file(dir)?;
        let manifest = read_manifest(dir)?;
        for p in leftovers(dir, &manifest) {
            match remove_path(&p) {
                Ok(()) => {
                    tracing::info!(path = %p.display(), "removed a leftover of interrupted work")
                }
                Err(e) => {
                    tracing::warn!(path = %p.display(), error = %e, "could not remove a leftover")
                }
            }
        }
        let mut state = State {
            segments: Vec::new(),
            seg_live: Vec::new(),
            mem: Vec::new(),
            ids: HashMap::new(),
            deleted_since_flush: BTreeSet::new(),
            version: 0,
            mem_epoch: 0,
            last_lsn: manifest.flushed_lsn,
            changes: Vec::new(),
            changes_base: 0,
        };
        for &id in &manifest.segments {
            let seg = Segment::open(&segment_path(dir, id), id)?;
            state.push_segment(Arc::new(seg));
        }
        let (wal, replay) = Wal::open(&wal_path(dir, manifest.wal), manifest.flushed_lsn)?;
        let mut replayed = 0usize;
        for (lsn, op) in replay.ops {
            if lsn > manifest.flushed_lsn {
                state.apply(lsn, op);
                replayed += 1;
            }
        }
        tracing::info!(
            collection = %cfile.name,
            segments = state.segments.len(),
            replayed,
            cut_bytes = replay.truncated_bytes,
            experiences = state.len(),
            "collection opened"
        );
        let next_lsn = state.last_lsn + 1;
        Ok(Collection {
            name: cfile.name,
            schema: Arc::new(cfile.schema),
            dir: dir.to_path_buf(),
            writer: Mutex::new(Writer {
                wal,
                manifest,
                next_lsn,
            }),
            state: RwLock::new(state),
            compact_rows: DEFAULT_COMPACT_ROWS,
            compact_wal_bytes: DEFAULT_COMPACT_WAL_BYTES,
            _lock: lock,
        })
    }

    pub fn set_compaction(&mut self, rows: usize, wal_bytes: u64) {
        self.compact_rows = rows.max(1);
        self.compact_wal_bytes = wal_bytes.max(1);
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Run `f` while no write can commit, with the current log, its length and the last LSN:
    /// the log's first `len` bytes then hold exactly the writes up to that LSN (a snapshot's cut).
    pub(crate) fn with_writes_paused<T>(&self, f: impl FnOnce(&Path, u64, u64) -> T) -> T {
        let w = self.writer.lock();
        let lsn = self.state.read().last_lsn;
        f(w.wal.path(), w.wal.bytes(), lsn)
    }

    /// Read access to the current state.
    pub fn read(&self) -> parking_lot::RwLockReadGuard<'_, State> {
        self.state.read()
    }

    fn log_and_apply(&self, op: Op) -> Result<u64, StoreError> {
        let body = wal::encode(&op)?;
        let mut w = self.writer.lock();
        self.append_and_apply(&mut w, &body, op)
    }

    /// Log `op` (encoded as `body`) and apply it, with the writer lock held.
    fn append_and_apply(&self, w: &mut Writer, body: &[u8], op: Op) -> Result<u64, StoreError> {
        let lsn = w.next_lsn;
        w.wal.append(lsn, body)?;
        w.next_lsn += 1;
        self.state.write().apply(lsn, op);
        let (mem_rows, wal_bytes) = (self.state.read().mem_live_rows(), w.wal.bytes());
        if mem_rows >= self.compact_rows || wal_bytes >= self.compact_wal_bytes {
            if let Err(e) = self.compact_locked(w) {
                // The write itself is durable in the log; compaction retries on the next write.
                tracing::error!(collection = %self.name, error = %e, "compaction failed");
            }
        }
        Ok(lsn)
    }

    /// Durably upsert a validated batch. Returns the batch's LSN.
    pub fn upsert(&self, exps: Vec<Experience>) -> Result<u64, StoreError> {
        if exps.is_empty() {
            return Ok(self.read().last_lsn);
        }
        self.log_and_apply(Op::Upsert(exps))
    }

    /// Durably delete ids; returns the ids that existed (only those are logged).
    pub fn delete(&self, ids: &[String]) -> Result<Vec<String>, StoreError> {
        let present: Vec<String> = {
            let s = self.read();
            ids.iter()
                .filter(|id| s.get(id).is_some())
                .cloned()
                .collect()
        };
        if !present.is_empty() {
            self.log_and_apply(Op::Delete(present.clone()))?;
        }
        Ok(present)
    }

    /// Durably delete the live experiences `select` names in the state it is shown. The choice
    /// and the delete happen under the writer lock, so no write lands in between: a row replaced
    /// after the choice is never deleted by it. Returns the ids deleted (live ones, each once).
    pub fn delete_where(
        &self,
        select: impl FnOnce(&State) -> Vec<String>,
    ) -> Result<Vec<String>, StoreError> {
        let mut w = self.writer.lock();
        let ids = {
            let s = self.state.read();
            let mut seen = std::collections::HashSet::new();
            let mut ids = select(&s);
            ids.retain(|id| s.get(id).is_some() && seen.insert(id.clone()));
            ids
        };
        if !ids.is_empty() {
            let op = Op::Delete(ids.clone());
            let body = wal::encode(&op)?;
            self.append_and_apply(&mut w, &body, op)?;
        }
        Ok(ids)
    }

    pub fn get(&self, id: &str) -> Option<Experience> {
        self.read().get(id).map(|r| r.to_experience())
    }

    /// Move the memory tail into a new segment and start a fresh log.
    pub fn compact(&self) -> Result<bool, StoreError> {
        let mut w = self.writer.lock();
        self.compact_locked(&mut w)
    }

    fn compact_locked(&self, w: &mut Writer) -> Result<bool, StoreError> {
        let (rows, deleted, flushed_lsn) = {
            let s = self.state.read();
            if s.mem.is_empty() && s.deleted_since_flush.is_empty() {
                return Ok(false);
            }
            let rows: Vec<(u32, Arc<Experience>, u64)> = s
                .mem
                .iter()
                .enumerate()
                .filter_map(|(i, m)| m.as_ref().map(|m| (i as u32, m.exp.clone(), m.lsn)))
                .collect();
            (
                rows,
                s.deleted_since_flush.iter().cloned().collect::<Vec<_>>(),
                s.last_lsn,
            )
        };
        let seg_id = w.manifest.segments.last().map_or(1, |l| l + 1);
        let seg_dir = segment_path(&self.dir, seg_id);
        let new_wal_seq = w.manifest.wal + 1;
        let new_wal_path = wal_path(&self.dir, new_wal_seq);
        // Neither is named by the manifest, so both can only be leftovers of a failed attempt.
        for p in [&seg_dir, &new_wal_path] {
            if p.exists() {
                remove_path(p).map_err(|e| StoreError::io(p, e))?;
            }
        }
        // Until the manifest commits, a failure removes what this attempt wrote: on a full disk
        // the space comes back and the next write retries.
        let abandon = |e: StoreError| {
            let _ = remove_path(&seg_dir);
            let _ = fs::remove_file(&new_wal_path);
            e
        };
        let modalities: BTreeMap<String, usize> = self
            .schema
            .modalities
            .iter()
            .map(|(k, v)| (k.clone(), v.dim))
            .collect();
        let row_in: Vec<RowIn<'_>> = rows
            .iter()
            .map(|(_, e, lsn)| RowIn { exp: e, lsn: *lsn })
            .collect();
        segment::write(
            &seg_dir,
            &row_in,
            &deleted,
            &modalities,
            self.schema.predicate_words(),
        )?;
        let seg = Arc::new(Segment::open(&seg_dir, seg_id).map_err(abandon)?);
        let (new_wal, _) = Wal::open(&new_wal_path, flushed_lsn).map_err(abandon)?;
        let mut manifest = w.manifest.clone();
        manifest.segments.push(seg_id);
        manifest.wal = new_wal_seq;
        manifest.flushed_lsn = flushed_lsn;
        let mjson = serde_json::to_vec_pretty(&manifest)
            .map_err(|e| abandon(StoreError::encode("manifest", e)))?;
        // The manifest rename is the commit point: before it the old log and segments rule.
        let keep_old_wal = match replace_file(&manifest_path(&self.dir), &mjson) {
            Ok(()) => false,
            Err(ReplaceError {
                renamed: false,
                error,
            }) => return Err(abandon(error)),
            Err(ReplaceError {
                renamed: true,
                error,
            }) => {
                // Committed, but the rename may not be durable yet: keep the old log until the
                // next open finds the new manifest (it then removes the old log itself).
                tracing::warn!(collection = %self.name, error = %error, "manifest renamed but its directory fsync failed; keeping the old log");
                true
            }
        };
        let old_wal = std::mem::replace(&mut w.wal, new_wal);
        w.manifest = manifest;
        {
            let mut s = self.state.write();
            s.mem.clear();
            s.deleted_since_flush.clear();
            s.mem_epoch += 1;
            s.push_segment(seg);
        }
        if !keep_old_wal {
            let _ = fs::remove_file(old_wal.path());
        }
        tracing::info!(collection = %self.name, segment = seg_id, rows = rows.len(), deleted = deleted.len(), "compacted");
        Ok(true)
    }

    pub fn stats(&self) -> CollectionStats {
        let w = self.writer.lock();
        let s = self.read();
        CollectionStats {
            experiences: s.len(),
            segments: s.segments.len(),
            segment_rows: s.segments.iter().map(|x| x.rows()).sum(),
            memory_rows: s.mem_live_rows(),
            wal_bytes: w.wal.bytes(),
            last_lsn: s.last_lsn,
        }
    }
}
