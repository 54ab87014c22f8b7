//! The database: a data directory's collections, opened once and shared, and the background jobs
//! that build their indexes and train their projectors.

mod lifecycle;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use parking_lot::{Mutex, RwLock};

use safeauto_index::{IndexError, IndexParams};
use safeauto_storage::{CompactionPolicy, Database, Schema, StoreError};

use crate::backend::{Backend, BackendSpec};
use crate::conventions::{Opaque, PayloadConventions};
use crate::embedded::Collection;
use crate::error::CollectionError;
use crate::generation::{chain, GenerationError};
use crate::jobs::{JobKind, JobOutput, JobStatus, Jobs};
use crate::milvus::{self, MilvusCollection};
use crate::models::ModelError;
use crate::status::{CollectionState, CollectionStatus};
use crate::train::TrainRequest;

pub use lifecycle::{LifecycleError, DROP_WAIT};

fn not_embedded(name: &str) -> CollectionError {
    CollectionError::NotEmbedded {
        collection: name.to_string(),
        what: "this operation",
    }
}

pub struct Service {
    db: Database,
    conventions: Arc<dyn PayloadConventions>,
    collections: RwLock<BTreeMap<String, Arc<Collection>>>,
    /// Collections whose experiences live in Milvus.
    remote: RwLock<BTreeMap<String, Arc<MilvusCollection>>>,
    /// Collections on disk that failed to open, with why; the others serve.
    failed: RwLock<BTreeMap<String, Failure>>,
    /// Collections being dropped: lookups answer "not found" from the start of the drop.
    dropping: Mutex<BTreeSet<String>>,
    pub jobs: Jobs,
    /// Bytes one training job may hold (its estimate is checked before it starts).
    job_memory_budget: AtomicU64,
}

/// The default job memory budget: 4 GiB.
pub const DEFAULT_JOB_MEMORY: u64 = 4 << 30;

struct Failure {
    status: CollectionStatus,
    /// The error as it happened (full paths, for logs and `source()`).
    error: Arc<CollectionError>,
}

fn store_state(s: &StoreError) -> (CollectionState, Option<PathBuf>) {
    let state = if s.is_corrupt() {
        CollectionState::Corrupt
    } else {
        CollectionState::Unavailable
    };
    (state, s.path().map(Path::to_path_buf))
}

fn index_state(i: &IndexError) -> (CollectionState, Option<PathBuf>) {
    match i {
        IndexError::BadMagic { path }
        | IndexError::UnsupportedVersion { path, .. }
        | IndexError::Truncated { path, .. }
        | IndexError::Checksum { path, .. }
        | IndexError::Corrupt { path, .. }
        | IndexError::Manifest { path, .. } => (CollectionState::Corrupt, Some(path.clone())),
        IndexError::Io { path, .. } => (CollectionState::Unavailable, Some(path.clone())),
        _ => (CollectionState::Unavailable, None),
    }
}

/// Whether an open failure says the data is damaged, and the file it names. The layer's
/// wrappers are transparent (their `source()` skips the wrapped error), so they are matched.
fn diagnose(e: &CollectionError) -> (CollectionState, Option<PathBuf>) {
    match e {
        CollectionError::Store(s) => store_state(s),
        CollectionError::Generation(g) => match &**g {
            GenerationError::Store(s) => store_state(s),
            GenerationError::Dir(i) | GenerationError::Build(i) | GenerationError::Commit(i) => {
                index_state(i)
            }
            GenerationError::Sidecar { path, .. } => {
                (CollectionState::Unavailable, Some(path.clone()))
            }
            GenerationError::SidecarFormat { path, .. } => {
                (CollectionState::Corrupt, Some(path.clone()))
            }
            GenerationError::Embedder(m) => model_state(m),
            _ => (CollectionState::Unavailable, None),
        },
        CollectionError::Model(m) => model_state(m),
        _ => (CollectionState::Unavailable, None),
    }
}

fn model_state(m: &ModelError) -> (CollectionState, Option<PathBuf>) {
    match m {
        ModelError::Store(s) => store_state(s),
        ModelError::Load { .. } | ModelError::Unknown { .. } => (CollectionState::Corrupt, None),
        _ => (CollectionState::Unavailable, None),
    }
}

impl Failure {
    fn unavailable(&self) -> CollectionError {
        CollectionError::Unavailable {
            status: Box::new(self.status.clone()),
            source: self.error.clone(),
        }
    }
}

impl Service {
    /// Open a database directory and every collection in it (replaying their logs), with
    /// payloads that mean nothing to the service.
    pub fn open(dir: &Path) -> Result<Service, CollectionError> {
        Service::open_with(dir, Arc::new(Opaque))
    }

    /// Open a database directory with a dataset's payload conventions, and every collection in
    /// it. A collection that fails to open does not stop the others: it is recorded with its
    /// state and error ([`Service::statuses`]) and [`Service::collection`] answers
    /// [`CollectionError::Unavailable`] for it. Only the directory itself failing (its lock
    /// held by another process, no permission) fails the whole open.
    pub fn open_with(
        dir: &Path,
        conventions: Arc<dyn PayloadConventions>,
    ) -> Result<Service, CollectionError> {
        Self::open_with_compaction(dir, conventions, CompactionPolicy::default())
    }

    /// [`Service::open_with`] with every embedded collection compacting by `compaction`.
    pub fn open_with_compaction(
        dir: &Path,
        conventions: Arc<dyn PayloadConventions>,
        compaction: CompactionPolicy,
    ) -> Result<Service, CollectionError> {
        let svc = Service {
            db: Database::open_with(dir, compaction)?,
            conventions,
            collections: RwLock::new(BTreeMap::new()),
            remote: RwLock::new(BTreeMap::new()),
            failed: RwLock::new(BTreeMap::new()),
            dropping: Mutex::new(BTreeSet::new()),
            jobs: Jobs::default(),
            job_memory_budget: AtomicU64::new(DEFAULT_JOB_MEMORY),
        };
        for name in svc.db.list()? {
            // A failure is recorded (and logged) by `collection`; the rest go on opening.
            let _ = svc.backend(&name);
        }
        Ok(svc)
    }

    /// Create a collection on the backend `backend` names.
    pub fn create_with(
        &self,
        name: &str,
        schema: Schema,
        backend: &BackendSpec,
    ) -> Result<Arc<dyn Backend>, CollectionError> {
        match backend {
            BackendSpec::Embedded => Ok(self.create(name, schema)?),
            BackendSpec::Milvus(spec) => {
                let c = Arc::new(MilvusCollection::create(
                    &self.db,
                    name,
                    schema,
                    spec,
                    self.conventions.clone(),
                )?);
                self.remote.write().insert(name.to_string(), c.clone());
                Ok(c)
            }
        }
    }

    /// A collection by name or alias, whatever stores it (opened on first use if it is on disk
    /// but not yet open).
    pub fn backend(&self, name: &str) -> Result<Arc<dyn Backend>, CollectionError> {
        let name = &self.resolve(name);
        if self.dropping.lock().contains(name) {
            return Err(StoreError::NotFound(name.to_string()).into());
        }
        if let Some(c) = self.remote.read().get(name) {
            return Ok(c.clone());
        }
        match self.collection(name) {
            Err(CollectionError::NotEmbedded { .. }) => self
                .remote
                .read()
                .get(name)
                .map(|c| c.clone() as Arc<dyn Backend>)
                .ok_or_else(|| safeauto_storage::StoreError::NotFound(name.to_string()).into()),
            r => Ok(r?),
        }
    }

    /// The data directory.
    pub fn root(&self) -> &Path {
        self.db.root()
    }

    /// Create a collection.
    pub fn create(&self, name: &str, schema: Schema) -> Result<Arc<Collection>, CollectionError> {
        let store = self.db.create(name, schema)?;
        let c = Arc::new(Collection::open(store, self.conventions.clone())?);
        self.collections.write().insert(name.to_string(), c.clone());
        Ok(c)
    }

    /// An embedded collection by name or alias (opened on first use if it is on disk but not yet open);
    /// a Milvus-backed one is [`CollectionError::NotEmbedded`]. One that failed to open answers
    /// [`CollectionError::Unavailable`] until [`Service::reopen`] succeeds.
    pub fn collection(&self, name: &str) -> Result<Arc<Collection>, CollectionError> {
        let name = &self.resolve(name);
        if self.dropping.lock().contains(name) {
            return Err(StoreError::NotFound(name.to_string()).into());
        }
        if let Some(c) = self.collections.read().get(name) {
            return Ok(c.clone());
        }
        if self.remote.read().contains_key(name) {
            return Err(not_embedded(name));
        }
        if let Some(f) = self.failed.read().get(name) {
            return Err(f.unavailable());
        }
        self.open_collection(name)
    }

    /// Try again to open a collection that failed to open (after `repair`, or once a disk is
    /// back); an open collection is returned as it is.
    pub fn reopen(&self, name: &str) -> Result<Arc<Collection>, CollectionError> {
        if let Some(c) = self.collections.read().get(name) {
            return Ok(c.clone());
        }
        self.failed.write().remove(name);
        self.open_collection(name)
    }

    fn open_collection(&self, name: &str) -> Result<Arc<Collection>, CollectionError> {
        let opened = self
            .db
            .get(name)
            .map_err(CollectionError::from)
            .and_then(|store| {
                if milvus::is_milvus_dir(store.dir()) {
                    let mut remote = self.remote.write();
                    if !remote.contains_key(name) {
                        let c = MilvusCollection::open(store, self.conventions.clone())?;
                        remote.insert(name.to_string(), Arc::new(c));
                    }
                    return Err(not_embedded(name));
                }
                Collection::open(store, self.conventions.clone())
            });
        match opened {
            Err(e @ CollectionError::NotEmbedded { .. }) => Err(e),
            Ok(c) => {
                let c = Arc::new(c);
                let mut open = self.collections.write();
                Ok(open.entry(name.to_string()).or_insert(c).clone())
            }
            Err(CollectionError::Store(StoreError::NotFound(n))) => {
                Err(CollectionError::Store(StoreError::NotFound(n)))
            }
            Err(e) => {
                let f = self.failure(name, e);
                tracing::error!(collection = name, state = f.status.state.as_str(), error = %chain(f.error.as_ref()), "collection not opened; the others serve");
                let err = f.unavailable();
                self.failed.write().insert(name.to_string(), f);
                Err(err)
            }
        }
    }

    fn failure(&self, name: &str, e: CollectionError) -> Failure {
        let (state, file) = diagnose(&e);
        let root = self.db.root();
        // Paths in messages become relative to the data directory: a client never sees where
        // the server keeps its data.
        let prefix = format!("{}/", root.display());
        Failure {
            status: CollectionStatus {
                name: name.to_string(),
                state,
                error: Some(chain(&e).replace(&prefix, "")),
                file: file.map(|p| safeauto_storage::check::relative(root, &p)),
            },
            error: Arc::new(e),
        }
    }

    /// Every collection on disk this service knows, open or not, sorted by name.
    pub fn statuses(&self) -> Vec<CollectionStatus> {
        let mut v: Vec<CollectionStatus> = self
            .collections
            .read()
            .keys()
            .map(|n| CollectionStatus {
                name: n.clone(),
                state: CollectionState::Open,
                error: None,
                file: None,
            })
            .collect();
        v.extend(self.remote.read().keys().map(|n| CollectionStatus {
            name: n.clone(),
            state: CollectionState::Open,
            error: None,
            file: None,
        }));
        v.extend(self.failed.read().values().map(|f| f.status.clone()));
        v.sort_by(|a, b| a.name.cmp(&b.name));
        v
    }

    /// The collections that failed to open (empty when every collection serves).
    pub fn failed(&self) -> Vec<CollectionStatus> {
        self.failed
            .read()
            .values()
            .map(|f| f.status.clone())
            .collect()
    }

    /// Set the memory budget of one training job, in bytes.
    pub fn set_job_memory_budget(&self, bytes: u64) {
        self.job_memory_budget.store(bytes, Ordering::Relaxed);
    }

    pub fn job_memory_budget(&self) -> u64 {
        self.job_memory_budget.load(Ordering::Relaxed)
    }

    /// Names of the open collections, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.collections.read().keys().cloned().collect();
        v.extend(self.remote.read().keys().cloned());
        v.sort();
        v
    }

    /// Remove retired index generations that no query holds any more; returns how many.
    pub fn gc_indexes(&self) -> usize {
        self.collections
            .read()
            .values()
            .map(|c| c.gc_indexes())
            .sum()
    }

    /// Start building an index generation of a collection in the background.
    pub fn start_index_job(
        &self,
        name: &str,
        params: IndexParams,
    ) -> Result<JobStatus, CollectionError> {
        // Jobs are recorded under the collection's own name, whatever alias started them.
        let name = &self.resolve(name);
        let c = self.backend(name)?;
        c.precheck_index(&params)?;
        Ok(self.jobs.spawn(JobKind::Index, name, move |h| {
            let mut progress = |p: safeauto_index::BuildProgress| {
                h.progress(
                    p.done as f64 / p.total.max(1) as f64,
                    format!("{:?} {}/{}", p.phase, p.done, p.total),
                );
            };
            c.build_index(&params, &mut progress)
                .map(JobOutput::Index)
                .map_err(|e| chain(&e))
        }))
    }

    /// Check a training request (a 4xx now, not a failed job later), then train in the
    /// background.
    pub fn start_train_job(
        &self,
        name: &str,
        req: TrainRequest,
    ) -> Result<JobStatus, CollectionError> {
        // Jobs are recorded under the collection's own name, whatever alias started them.
        let name = &self.resolve(name);
        let c = self.backend(name)?;
        c.precheck_train(&req, self.job_memory_budget())?;
        Ok(self.jobs.spawn(JobKind::Train, name, move |h| {
            let cancel = h.cancel_flag();
            let mut progress = |p: safeauto_embed::EpochProgress| {
                h.progress(
                    p.epoch as f64 / p.epochs.max(1) as f64,
                    format!(
                        "epoch {}/{} loss {:.5} ({:.0} examples/s)",
                        p.epoch, p.epochs, p.loss, p.examples_per_s
                    ),
                );
            };
            c.train(&req, &mut progress, &cancel)
                .map(JobOutput::Train)
                .map_err(|e| chain(&e))
        }))
    }
}
