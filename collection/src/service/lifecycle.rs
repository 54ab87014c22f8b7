//! Collection lifecycle: dropping collections, aliases, snapshots and restores.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use safeauto_storage::aliases::AliasError;
use safeauto_storage::snapshot::{
    self, RestoreLimits, SnapshotError, SnapshotInfo, SnapshotManifest,
};
use safeauto_storage::{DropError, StoreError};

use super::Service;
use crate::embedded::Collection;
use crate::error::CollectionError;
use crate::milvus::MilvusCollection;

/// How long a drop waits for in-flight requests and cancelled jobs on the collection to end.
pub const DROP_WAIT: Duration = Duration::from_secs(10);

#[derive(Debug, thiserror::Error)]
pub enum LifecycleError {
    #[error(transparent)]
    Collection(#[from] CollectionError),
    #[error(transparent)]
    Alias(#[from] AliasError),
    #[error(transparent)]
    Drop(#[from] DropError),
    #[error(transparent)]
    Snapshot(#[from] SnapshotError),
    #[error("{0:?} is an alias: delete the alias (DELETE /v1/aliases/{0}) or drop the collection it names")]
    IsAlias(String),
    /// Something still uses the collection; nothing was changed.
    #[error("collection {collection:?} is busy: {reason}; try again")]
    Busy { collection: String, reason: String },
}

impl From<StoreError> for LifecycleError {
    fn from(e: StoreError) -> Self {
        LifecycleError::Collection(e.into())
    }
}

/// Takes a name off the service's dropping set when the drop ends, however it ends.
struct Dropping<'a> {
    svc: &'a Service,
    name: String,
}

impl Drop for Dropping<'_> {
    fn drop(&mut self) {
        self.svc.dropping.lock().remove(&self.name);
    }
}

fn wait_until(deadline: Instant, mut done: impl FnMut() -> bool) -> bool {
    while !done() {
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    true
}

fn unix_millis() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis())
        .unwrap_or(0)
}

impl Service {
    /// The collection a name means: the one an alias names, else the name itself.
    pub fn resolve(&self, name: &str) -> String {
        self.db
            .aliases()
            .resolve(name)
            .unwrap_or_else(|| name.to_string())
    }

    /// Every alias and the collection it names.
    pub fn aliases(&self) -> BTreeMap<String, String> {
        self.db.aliases().list()
    }

    /// Point `alias` at `collection` in one step (queries through it switch at once); returns
    /// the collection it named before.
    pub fn put_alias(
        &self,
        alias: &str,
        collection: &str,
    ) -> Result<Option<String>, LifecycleError> {
        if self.dropping.lock().contains(collection) {
            return Err(StoreError::NotFound(collection.to_string()).into());
        }
        Ok(self.db.put_alias(alias, collection)?)
    }

    /// Remove an alias; returns the collection it named.
    pub fn delete_alias(&self, alias: &str) -> Result<String, LifecycleError> {
        Ok(self.db.delete_alias(alias)?)
    }

    /// Drop a collection: new requests see it gone at once, its jobs are cancelled, and its
    /// files are removed once the requests and jobs that hold it have finished (refused as
    /// [`LifecycleError::Busy`], changing nothing, if they do not within [`DROP_WAIT`]).
    /// Refused while an alias names it.
    pub fn drop_collection(&self, name: &str) -> Result<(), LifecycleError> {
        if self.db.aliases().resolve(name).is_some() {
            return Err(LifecycleError::IsAlias(name.to_string()));
        }
        let aliases = self.db.aliases().pointing_at(name);
        if !aliases.is_empty() {
            return Err(DropError::Aliased {
                collection: name.to_string(),
                aliases,
            }
            .into());
        }
        let remote = self.remote_for_drop(name)?;
        let known = remote.is_some()
            || self.collections.read().contains_key(name)
            || self.failed.read().contains_key(name)
            || self.db.list()?.iter().any(|n| n == name);
        if !known {
            return Err(StoreError::NotFound(name.to_string()).into());
        }
        if !self.dropping.lock().insert(name.to_string()) {
            return Err(LifecycleError::Busy {
                collection: name.to_string(),
                reason: "it is being dropped".into(),
            });
        }
        let _guard = Dropping {
            svc: self,
            name: name.to_string(),
        };
        let busy = |reason: String| LifecycleError::Busy {
            collection: name.to_string(),
            reason,
        };
        let deadline = Instant::now() + DROP_WAIT;
        let cancelled = self.jobs.cancel_for(name);
        if !wait_until(deadline, || self.jobs.running_for(name).is_empty()) {
            return Err(busy(format!(
                "job(s) {:?} still running on it",
                self.jobs.running_for(name)
            )));
        }
        if let Some(m) = &remote {
            // The map and `remote` hold it; anything more is a request still running.
            if !wait_until(deadline, || Arc::strong_count(m) <= 2) {
                return Err(busy("requests on it are still running".into()));
            }
            // The remote part goes first: a drop that fails here (Milvus down) changes nothing
            // here and can be asked again; the local directory alone would not find it again.
            m.drop_remote()?;
            self.remote.write().remove(name);
        }
        let open = self.collections.read().get(name).cloned();
        if let Some(c) = &open {
            if !wait_until(deadline, || Arc::strong_count(c) <= 2) {
                return Err(busy("requests on it are still running".into()));
            }
        }
        drop(open);
        let c = self.collections.write().remove(name);
        self.failed.write().remove(name);
        let store = self.db.forget(name);
        let held = c
            .as_ref()
            .map(|c| Arc::downgrade(c.store()))
            .or_else(|| remote.as_ref().map(|m| Arc::downgrade(m.store())))
            .or_else(|| store.as_ref().map(Arc::downgrade));
        drop((c, store, remote));
        if let Some(w) = held {
            // The store's LOCK is released with its last handle.
            if !wait_until(deadline, || w.strong_count() == 0) {
                return Err(busy("its store is still held".into()));
            }
        }
        self.db.drop_collection(name)?;
        tracing::info!(collection = name, cancelled_jobs = cancelled, "dropped");
        Ok(())
    }

    /// The Milvus-backed collection `name` is, opened if it is on disk but not yet open (so its
    /// Milvus collections are never left behind by removing only the directory); `None` for an
    /// embedded one.
    fn remote_for_drop(
        &self,
        name: &str,
    ) -> Result<Option<Arc<MilvusCollection>>, CollectionError> {
        if let Some(m) = self.remote.read().get(name) {
            return Ok(Some(m.clone()));
        }
        if !crate::milvus::is_milvus_dir(&self.db.collection_dir(name)) {
            return Ok(None);
        }
        match self.open_collection(name) {
            Err(CollectionError::NotEmbedded { .. }) => Ok(self.remote.read().get(name).cloned()),
            Err(e) => Err(e),
            Ok(_) => Ok(None),
        }
    }

    fn snapshots_dir(&self, collection: &str) -> PathBuf {
        snapshot::snapshots_dir(self.db.root(), collection)
    }

    /// Snapshot a collection (or the one an alias names) while writes go on.
    pub fn create_snapshot(&self, name: &str) -> Result<SnapshotInfo, LifecycleError> {
        let c = self.collection(name)?;
        let dir = self.snapshots_dir(c.name());
        let stamp = unix_millis();
        let mut snap = format!("{}-{stamp}", c.name());
        if !snapshot::valid_name(&snap) {
            snap = format!("snapshot-{stamp}");
        }
        let base = snap.clone();
        for n in 2.. {
            match c.snapshot(&dir, &snap) {
                Err(SnapshotError::Exists(_)) if n < 100 => snap = format!("{base}-{n}"),
                r => return Ok(r?),
            }
        }
        unreachable!("the loop returns by its hundredth try")
    }

    /// A collection's snapshots, oldest first.
    pub fn snapshots(&self, name: &str) -> Result<Vec<SnapshotInfo>, LifecycleError> {
        let real = self.collection_name(name)?;
        Ok(snapshot::list(&self.snapshots_dir(&real))?)
    }

    /// The `.tar` file of a collection's snapshot.
    pub fn snapshot_file(&self, name: &str, snap: &str) -> Result<PathBuf, LifecycleError> {
        let real = self.collection_name(name)?;
        Ok(snapshot::file(&self.snapshots_dir(&real), &real, snap)?)
    }

    /// Remove a collection's snapshot.
    pub fn delete_snapshot(&self, name: &str, snap: &str) -> Result<(), LifecycleError> {
        let real = self.collection_name(name)?;
        Ok(snapshot::remove(&self.snapshots_dir(&real), &real, snap)?)
    }

    /// Restore a snapshot tar into a new collection `name`. Every member is verified before
    /// the collection exists; a damaged or truncated tar creates nothing.
    pub fn restore_snapshot(
        &self,
        name: &str,
        reader: impl Read,
        limits: RestoreLimits,
    ) -> Result<(Arc<Collection>, SnapshotManifest), LifecycleError> {
        let (store, manifest) = self.db.restore(name, reader, limits)?;
        let c = Arc::new(Collection::open(store, self.conventions.clone())?);
        self.collections.write().insert(name.to_string(), c.clone());
        Ok((c, manifest))
    }

    /// The real name of an existing collection (embedded or not) that `name` means.
    fn collection_name(&self, name: &str) -> Result<String, LifecycleError> {
        let real = self.resolve(name);
        self.backend(&real)?;
        Ok(real)
    }
}
