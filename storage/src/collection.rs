//! A collection: a schema, a write-ahead log, immutable segments and an in-memory tail.
//!
//! Durability promise: `upsert`/`delete` return only after their log record is fsync'ed, so an
//! acknowledged write survives a process crash or power loss (given a disk that honours fsync).
//! A batch is one log record and is applied to memory only after it is durable: a rejected or
//! failed batch changes nothing.
//!
//! # Compaction beside writes
//!
//! When the memory tail reaches its row threshold (or the log its byte threshold), the write that
//! crossed it *seals* the current log `wal-N` at its last LSN `L` and opens `wal-(N+1)` (created
//! and its directory fsync'ed) for the writes that follow; it takes the tail's rows and the
//! deletes since the last flush (all with LSN <= L) as the *cut* and is acknowledged without
//! waiting. A background thread writes the cut as a segment, then, under the writer lock, commits
//! the manifest (`segments += [new]`, `wal = N+1`, `flushed_lsn = L`; the manifest rename is the
//! one commit point), lets only the cut's rows leave the memory tail and removes `wal-N`. One
//! compaction runs at a time per collection; while one runs, a writer that finds the tail at
//! twice the row threshold (or the logs at twice the byte threshold) waits for it.
//!
//! So between a seal and its commit a collection has **two logs**: the manifest names `wal-N`
//! and `wal-(N+1)` continues it. Recovery ([`Store::open`]) accepts exactly that:
//! - `wal-N` is replayed (records with LSN <= `flushed_lsn` skipped), then `wal-(N+1)` if it
//!   exists, whose first record must carry an LSN after the last one before it (the last of
//!   `wal-N`, or `flushed_lsn`; written by this store it is the next one); the cut is taken again
//!   from the state after `wal-N` and its compaction resumes in the background;
//! - a log older than `wal-N` is a leftover of a committed compaction and is removed, as is an
//!   empty log beyond `wal-(N+1)`;
//! - a log that does not continue is refused with [`StoreError::Corrupt`] naming it, and nothing
//!   is removed: `wal-(N+1)` without `wal-N`, a non-empty `wal-(N+2)` or later (a gap in the
//!   sequence), or a `wal-(N+1)` whose LSNs overlap those before it;
//! - an unfinished segment (`segments/*.tmp`, or a segment the manifest does not name) is a
//!   leftover, as before.
//!
//! A failed compaction (a full disk) removes the segment it wrote and logs the error; writes go on
//! into the logs, and a later write (or [`Store::compact`]) retries the same cut. If nothing
//! was written to `wal-(N+1)` yet, the seal is undone instead (the empty log is removed).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parking_lot::{Condvar, Mutex, MutexGuard, RwLock};
use serde::{Deserialize, Serialize};

use crate::durable::{fsync_dir, write_atomic};
use crate::error::StoreError;
use crate::experience::Experience;
use crate::faults::fault;
use crate::schema::Schema;
use crate::segment::Segment;
use crate::wal::{self, Op, Wal};

mod compaction;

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
    /// Ids deleted since the last compaction, with the LSN of the delete; written into the next
    /// segment (a compaction in flight clears only those up to its cut).
    deleted_since_flush: BTreeMap<String, u64>,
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
                    self.deleted_since_flush.insert(id, lsn);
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
    /// The log new writes go to.
    wal: Wal,
    /// The sealed log whose cut a compaction is turning into a segment (or will retry).
    sealed: Option<Wal>,
    manifest: Manifest,
    next_lsn: u64,
    /// The compaction of the sealed log, while there is one.
    job: Option<compaction::Job>,
}

/// What a collection shares with its background compaction.
struct Shared {
    name: String,
    schema: Arc<Schema>,
    dir: PathBuf,
    writer: Mutex<Writer>,
    state: RwLock<State>,
    /// Notified (with the writer lock) whenever a compaction attempt ends.
    done: Condvar,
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

pub struct Store {
    pub name: String,
    pub schema: Arc<Schema>,
    shared: Arc<Shared>,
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

/// The sequence number of a log file named `wal-NNNNNN.log`.
fn log_seq(name: &str) -> Option<u64> {
    name.strip_prefix("wal-")?
        .strip_suffix(".log")?
        .parse()
        .ok()
}

fn is_empty_file(p: &Path) -> bool {
    fs::metadata(p).is_ok_and(|m| m.len() == 0)
}

/// Leftovers of interrupted work that the manifest does not name: temporary files of atomic
/// writes (`*.tmp`), unfinished segments (`segments/*.tmp`), segments written by a compaction
/// whose manifest never committed, logs older than the current one (a committed compaction
/// flushed them) and empty logs past the one that continues it. The log after the current one
/// is not a leftover: it holds the writes acknowledged while the current one was compacted.
pub(crate) fn leftovers(dir: &Path, manifest: &Manifest) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        let n = file_name(&p);
        let leftover = n.ends_with(".tmp")
            || (n.starts_with("wal-")
                && match log_seq(n) {
                    Some(seq) => {
                        seq < manifest.wal
                            || (seq > manifest.wal.saturating_add(1) && is_empty_file(&p))
                    }
                    // Not a name this store gives a log.
                    None => true,
                });
        if leftover {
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

/// The logs recovery replays: the one the manifest names and, if a compaction of it was in
/// flight, the one that continues it. A log that cannot continue them (a gap in the sequence)
/// is refused with an error naming it; nothing is removed.
pub(crate) fn live_logs(
    dir: &Path,
    manifest: &Manifest,
) -> Result<(PathBuf, Option<PathBuf>), StoreError> {
    let current = wal_path(dir, manifest.wal);
    let next = wal_path(dir, manifest.wal.saturating_add(1));
    let mut later: Vec<PathBuf> = fs::read_dir(dir)
        .map_err(|e| StoreError::io(dir, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            log_seq(file_name(p)).is_some_and(|seq| seq > manifest.wal.saturating_add(1))
                && !is_empty_file(p)
        })
        .collect();
    later.sort();
    if let Some(p) = later.into_iter().next() {
        return Err(StoreError::Corrupt {
            reason: format!(
                "this log holds records but does not continue the logs of the manifest \
                 (log {} and at most the one after it); refusing to open rather than drop it",
                manifest.wal
            ),
            path: p,
        });
    }
    if !next.exists() {
        return Ok((current, None));
    }
    if !current.exists() {
        return Err(StoreError::Corrupt {
            reason: format!(
                "this log continues log {}, which is missing; refusing to open",
                manifest.wal
            ),
            path: next,
        });
    }
    Ok((current, Some(next)))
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

impl Store {
    /// Create a new collection directory.
    pub fn create(dir: &Path, name: &str, schema: Schema) -> Result<Store, StoreError> {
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
        Store::open(dir)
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
    pub fn open(dir: &Path) -> Result<Store, StoreError> {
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
        let (current, next) = live_logs(dir, &manifest)?;
        let mut state = State {
            segments: Vec::new(),
            seg_live: Vec::new(),
            mem: Vec::new(),
            ids: HashMap::new(),
            deleted_since_flush: BTreeMap::new(),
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
        let (wal, replay) = Wal::open(&current, manifest.flushed_lsn)?;
        let mut replayed = 0usize;
        let mut cut_bytes = replay.truncated_bytes;
        for (lsn, op) in replay.ops {
            if lsn > manifest.flushed_lsn {
                state.apply(lsn, op);
                replayed += 1;
            }
        }
        let (wal, sealed, job) = match next {
            None => (wal, None, None),
            Some(next) => {
                // The current log was sealed for a compaction that did not commit: the state
                // now is the one it was cut from, so the same cut is taken again.
                let cut = compaction::Cut::take(&state, &manifest);
                let (next_wal, replay) = Wal::open(&next, state.last_lsn)?;
                // Its LSNs must follow those before it. (A gap is allowed, as inside one log: a
                // salvage that set damaged records aside leaves one, and reports it.)
                if let Some(&(first, _)) = replay.ops.first() {
                    if first <= state.last_lsn {
                        return Err(StoreError::Corrupt {
                            reason: format!(
                                "this log starts at LSN {first}, but the logs before it reach \
                                 LSN {}: their records overlap",
                                state.last_lsn
                            ),
                            path: next,
                        });
                    }
                }
                cut_bytes += replay.truncated_bytes;
                for (lsn, op) in replay.ops {
                    state.apply(lsn, op);
                    replayed += 1;
                }
                (next_wal, Some(wal), Some(compaction::Job::new(cut)))
            }
        };
        tracing::info!(
            collection = %cfile.name,
            segments = state.segments.len(),
            replayed,
            cut_bytes,
            experiences = state.len(),
            resumed_compaction = job.is_some(),
            "collection opened"
        );
        let next_lsn = state.last_lsn + 1;
        let schema = Arc::new(cfile.schema);
        let shared = Arc::new(Shared {
            name: cfile.name.clone(),
            schema: schema.clone(),
            dir: dir.to_path_buf(),
            writer: Mutex::new(Writer {
                wal,
                sealed,
                manifest,
                next_lsn,
                job,
            }),
            state: RwLock::new(state),
            done: Condvar::new(),
        });
        {
            let mut w = shared.writer.lock();
            if w.job.is_some() {
                Shared::spawn_locked(&shared, &mut w);
            }
        }
        Ok(Store {
            name: cfile.name,
            schema,
            shared,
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
        &self.shared.dir
    }

    /// Run `f` while no write can commit, with every log (the sealed one first while a compaction
    /// is in flight), the length of each and the last LSN: those first bytes of the logs then hold
    /// exactly the writes up to that LSN that no committed segment holds (a snapshot's cut).
    pub(crate) fn with_writes_paused<T>(&self, f: impl FnOnce(&[(PathBuf, u64)], u64) -> T) -> T {
        let w = self.shared.writer.lock();
        let lsn = self.shared.state.read().last_lsn;
        let logs: Vec<(PathBuf, u64)> = w
            .sealed
            .iter()
            .chain(std::iter::once(&w.wal))
            .map(|l| (l.path().to_path_buf(), l.bytes()))
            .collect();
        f(&logs, lsn)
    }

    /// Read access to the current state.
    pub fn read(&self) -> parking_lot::RwLockReadGuard<'_, State> {
        self.shared.state.read()
    }

    /// The writer lock, once the memory tail is within its bound: while a compaction runs and
    /// the tail (or the logs) hold twice what triggers one, a writer waits for it to end.
    fn writer(&self) -> MutexGuard<'_, Writer> {
        let mut w = self.shared.writer.lock();
        while w.job.as_ref().is_some_and(compaction::Job::running) && self.over_bound(&w) {
            self.shared.done.wait(&mut w);
        }
        w
    }

    fn over_bound(&self, w: &Writer) -> bool {
        let logs = w.wal.bytes() + w.sealed.as_ref().map_or(0, Wal::bytes);
        self.read().mem_live_rows() >= self.compact_rows.saturating_mul(2)
            || logs >= self.compact_wal_bytes.saturating_mul(2)
    }

    fn log_and_apply(&self, op: Op) -> Result<u64, StoreError> {
        let body = wal::encode(&op)?;
        let mut w = self.writer();
        self.append_and_apply(&mut w, &body, op)
    }

    /// Log `op` (encoded as `body`) and apply it, with the writer lock held.
    fn append_and_apply(&self, w: &mut Writer, body: &[u8], op: Op) -> Result<u64, StoreError> {
        let lsn = w.next_lsn;
        w.wal.append(lsn, body)?;
        w.next_lsn += 1;
        self.shared.state.write().apply(lsn, op);
        match w.job.as_ref().map(compaction::Job::running) {
            Some(true) => {}
            // A cut whose compaction failed (or was resumed at open and failed): retry it.
            Some(false) => Shared::spawn_locked(&self.shared, w),
            None => {
                let mem_rows = self.read().mem_live_rows();
                if mem_rows >= self.compact_rows || w.wal.bytes() >= self.compact_wal_bytes {
                    match self.shared.seal_locked(w) {
                        Ok(()) => Shared::spawn_locked(&self.shared, w),
                        // The write itself is durable in the log; a later write tries again.
                        Err(e) => {
                            tracing::error!(collection = %self.name, error = %e, "could not seal the log for a compaction")
                        }
                    }
                }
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
        let mut w = self.writer();
        let ids = {
            let s = self.read();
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

    /// Move the memory tail into segments and start a fresh log; returns once every write
    /// acknowledged before the call is in a segment (false: there was nothing to move). Waits
    /// for a compaction in flight, retries one that failed, then seals and compacts the rest on
    /// this thread; writes go on meanwhile.
    pub fn compact(&self) -> Result<bool, StoreError> {
        let mut w = self.shared.writer.lock();
        while w.job.as_ref().is_some_and(compaction::Job::running) {
            self.shared.done.wait(&mut w);
        }
        let mut did = false;
        if w.job.is_some() {
            self.shared.run_here(&mut w)?;
            did = true;
        }
        let pending = {
            let s = self.read();
            !s.mem.is_empty() || !s.deleted_since_flush.is_empty()
        };
        if pending {
            self.shared.seal_locked(&mut w)?;
            self.shared.run_here(&mut w)?;
            did = true;
        }
        Ok(did)
    }

    /// Wait until no compaction is running (one may still wait for a retry after a failure).
    pub fn wait_for_compaction(&self) {
        let mut w = self.shared.writer.lock();
        while w.job.as_ref().is_some_and(compaction::Job::running) {
            self.shared.done.wait(&mut w);
        }
    }

    pub fn stats(&self) -> CollectionStats {
        let w = self.shared.writer.lock();
        let s = self.read();
        CollectionStats {
            experiences: s.len(),
            segments: s.segments.len(),
            segment_rows: s.segments.iter().map(|x| x.rows()).sum(),
            memory_rows: s.mem_live_rows(),
            wal_bytes: w.wal.bytes() + w.sealed.as_ref().map_or(0, Wal::bytes),
            last_lsn: s.last_lsn,
        }
    }
}

impl Drop for Store {
    /// A compaction in flight is waited for: it holds the directory's files until it ends, and a
    /// second open of the directory must not race it. A cut waiting for a retry is left; the next
    /// open replays its sealed log and compacts it.
    fn drop(&mut self) {
        let handle = self
            .shared
            .writer
            .lock()
            .job
            .as_mut()
            .and_then(compaction::Job::take_handle);
        if let Some(h) = handle {
            if h.join().is_err() {
                tracing::error!(collection = %self.name, "the compaction thread panicked");
            }
        }
    }
}
