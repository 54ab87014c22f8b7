//! Where a collection's experiences live: the embedded store of this process, or a Milvus
//! cluster. A collection chooses when it is created; the service hands out a [`Backend`], so the
//! REST handlers, the CLI and the drive pipeline work on either.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use safeauto_index::{BuildProgress, IndexParams};
use safeauto_storage::{CollectionStats, Experience, Schema, ValidBatch};

pub use crate::backend_types::{BackendInfo, BackendSpec, IndexOutcome};
use crate::conventions::PayloadConventions;
use crate::embedded::{Collection, CollectionInfo};
use crate::error::CollectionError;
use crate::reads::Reads;
use crate::search::{Query, QueryResult};
use crate::train::{TrainOutcome, TrainRequest};

/// The operations the service needs of a collection, whatever stores it. Writes are all or
/// nothing and acknowledged only once the next query sees them.
pub trait Backend: Send + Sync {
    fn name(&self) -> &str;
    fn schema(&self) -> &Arc<Schema>;
    fn conventions(&self) -> &dyn PayloadConventions;
    /// Store a validated batch, all or nothing; returns how many were written.
    fn upsert(&self, batch: ValidBatch) -> Result<usize, CollectionError>;
    fn get(&self, id: &str) -> Result<Experience, CollectionError>;
    /// Delete one experience; an id that is not there is an error.
    fn delete(&self, id: &str) -> Result<(), CollectionError>;
    fn query(&self, q: &Query) -> Result<QueryResult, CollectionError>;
    /// Answer `qs` under one snapshot; past `deadline` the work stops with
    /// [`SearchError::DeadlineExceeded`](crate::SearchError::DeadlineExceeded).
    fn query_batch(
        &self,
        qs: &[Query],
        deadline: Option<Instant>,
    ) -> Result<Vec<QueryResult>, CollectionError>;
    /// Live experiences.
    fn count(&self) -> Result<usize, CollectionError>;
    fn info(&self) -> Result<CollectionInfo, CollectionError>;
    /// Fold what the backend buffers into its long-term form; false when there was nothing to do.
    fn compact(&self) -> Result<bool, CollectionError>;
    /// The index parameters the backend refuses, before a build job starts.
    fn precheck_index(&self, _params: &IndexParams) -> Result<(), CollectionError> {
        Ok(())
    }
    /// Build (or refresh) the collection's ANN index.
    fn build_index(
        &self,
        params: &IndexParams,
        progress: &mut dyn FnMut(BuildProgress),
    ) -> Result<IndexOutcome, CollectionError>;
    /// The checks that fail before a training job starts, the run's memory estimate against
    /// `budget` bytes among them.
    fn precheck_train(&self, req: &TrainRequest, budget: u64) -> Result<(), CollectionError>;
    /// Train a projector; with `req.activate` queries use it once this returns.
    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
        cancel: &AtomicBool,
    ) -> Result<TrainOutcome, CollectionError>;
    /// Choose the embedder queries use: `baseline` or a model id; returns its name.
    fn use_embedder(&self, model: &str) -> Result<String, CollectionError>;
    fn models(&self) -> Vec<String>;
    /// The collection's local directory (schema, models); a Milvus-backed one keeps no
    /// experiences there.
    fn dir(&self) -> &Path;
    /// Reads by many ids and by filter, deletes by filter, export and payload indexes, where
    /// the backend serves them; `None` where it does not (see [`Backend::require_reads`]).
    fn reads(&self) -> Option<&dyn Reads> {
        None
    }
    /// [`Backend::reads`], or the error a caller answers when the backend does not serve them.
    fn require_reads(&self) -> Result<&dyn Reads, CollectionError> {
        self.reads().ok_or_else(|| CollectionError::NotEmbedded {
            collection: self.name().to_string(),
            what: "this operation",
        })
    }
    /// The local store's counters (experiences, segments, log bytes), for a backend that keeps
    /// its experiences in this process; `None` for one that keeps them elsewhere.
    fn store_stats(&self) -> Option<CollectionStats> {
        None
    }
}

impl Backend for Collection {
    fn name(&self) -> &str {
        Collection::name(self)
    }
    fn schema(&self) -> &Arc<Schema> {
        Collection::schema(self)
    }
    fn conventions(&self) -> &dyn PayloadConventions {
        Collection::conventions(self)
    }
    fn upsert(&self, batch: ValidBatch) -> Result<usize, CollectionError> {
        Collection::upsert(self, batch)
    }
    fn get(&self, id: &str) -> Result<Experience, CollectionError> {
        Collection::get(self, id)
    }
    fn delete(&self, id: &str) -> Result<(), CollectionError> {
        Collection::delete(self, id)
    }
    fn query(&self, q: &Query) -> Result<QueryResult, CollectionError> {
        Ok(Collection::query(self, q)?)
    }
    fn query_batch(
        &self,
        qs: &[Query],
        deadline: Option<Instant>,
    ) -> Result<Vec<QueryResult>, CollectionError> {
        Ok(Collection::query_batch_until(self, qs, deadline)?)
    }
    fn count(&self) -> Result<usize, CollectionError> {
        Ok(self.store().read().len())
    }
    fn info(&self) -> Result<CollectionInfo, CollectionError> {
        Collection::info(self)
    }
    fn compact(&self) -> Result<bool, CollectionError> {
        Collection::compact(self)
    }
    fn build_index(
        &self,
        params: &IndexParams,
        progress: &mut dyn FnMut(BuildProgress),
    ) -> Result<IndexOutcome, CollectionError> {
        Collection::build_index(self, params, progress).map(IndexOutcome::Embedded)
    }
    fn precheck_train(&self, req: &TrainRequest, budget: u64) -> Result<(), CollectionError> {
        Collection::precheck_train_within(self, req, budget).map(|_| ())
    }
    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
        cancel: &AtomicBool,
    ) -> Result<TrainOutcome, CollectionError> {
        Collection::train(self, req, progress, cancel)
    }
    fn use_embedder(&self, model: &str) -> Result<String, CollectionError> {
        Collection::use_embedder(self, model)
    }
    fn models(&self) -> Vec<String> {
        Collection::models(self)
    }
    fn dir(&self) -> &Path {
        self.store().dir()
    }
    fn reads(&self) -> Option<&dyn Reads> {
        Some(self)
    }
    fn store_stats(&self) -> Option<CollectionStats> {
        Some(self.store().stats())
    }
}
