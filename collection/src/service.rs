//! The database: a data directory's collections, opened once and shared, and the background jobs
//! that build their indexes and train their projectors.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use parking_lot::RwLock;

use safeauto_index::IndexParams;
use safeauto_storage::{Database, Schema};

use crate::backend::{Backend, BackendSpec};
use crate::collection::Collection;
use crate::conventions::{Opaque, PayloadConventions};
use crate::error::CollectionError;
use crate::generation::chain;
use crate::jobs::{JobKind, JobOutput, JobStatus, Jobs};
use crate::milvus::{self, MilvusCollection};
use crate::train::TrainRequest;

pub struct Service {
    db: Database,
    conventions: Arc<dyn PayloadConventions>,
    collections: RwLock<BTreeMap<String, Arc<Collection>>>,
    /// Collections whose experiences live in Milvus.
    remote: RwLock<BTreeMap<String, Arc<MilvusCollection>>>,
    pub jobs: Jobs,
}

impl Service {
    /// Open a database directory and every collection in it (replaying their logs), with
    /// payloads that mean nothing to the service.
    pub fn open(dir: &Path) -> Result<Service, CollectionError> {
        Service::open_with(dir, Arc::new(Opaque))
    }

    /// Open a database directory with a dataset's payload conventions.
    pub fn open_with(
        dir: &Path,
        conventions: Arc<dyn PayloadConventions>,
    ) -> Result<Service, CollectionError> {
        let svc = Service {
            db: Database::open(dir)?,
            conventions,
            collections: RwLock::new(BTreeMap::new()),
            remote: RwLock::new(BTreeMap::new()),
            jobs: Jobs::default(),
        };
        for name in svc.db.list()? {
            svc.backend(&name)?;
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

    /// A collection by name, whatever stores it (opened on first use if it is on disk but not
    /// yet open).
    pub fn backend(&self, name: &str) -> Result<Arc<dyn Backend>, CollectionError> {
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

    /// Create a collection.
    pub fn create(&self, name: &str, schema: Schema) -> Result<Arc<Collection>, CollectionError> {
        let store = self.db.create(name, schema)?;
        let c = Arc::new(Collection::open(store, self.conventions.clone())?);
        self.collections.write().insert(name.to_string(), c.clone());
        Ok(c)
    }

    /// An embedded collection by name (opened on first use if it is on disk but not yet open);
    /// a Milvus-backed one is [`CollectionError::NotEmbedded`].
    pub fn collection(&self, name: &str) -> Result<Arc<Collection>, CollectionError> {
        if let Some(c) = self.collections.read().get(name) {
            return Ok(c.clone());
        }
        let not_embedded = || CollectionError::NotEmbedded {
            collection: name.to_string(),
            what: "this operation",
        };
        if self.remote.read().contains_key(name) {
            return Err(not_embedded());
        }
        let store = self.db.get(name)?;
        if milvus::is_milvus_dir(store.dir()) {
            let mut remote = self.remote.write();
            if !remote.contains_key(name) {
                let c = MilvusCollection::open(store, self.conventions.clone())?;
                remote.insert(name.to_string(), Arc::new(c));
            }
            return Err(not_embedded());
        }
        let mut open = self.collections.write();
        if let Some(c) = open.get(name) {
            return Ok(c.clone());
        }
        let c = Arc::new(Collection::open(store, self.conventions.clone())?);
        open.insert(name.to_string(), c.clone());
        Ok(c)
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
        let c = self.backend(name)?;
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
        let c = self.backend(name)?;
        c.precheck_train(&req)?;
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
