//! Training projectors and choosing the embedder queries use.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use super::Collection;
use crate::embedder::Embedder;
use crate::error::CollectionError;
use crate::models;
use crate::train::{self, MemoryEstimate, TrainOutcome, TrainRequest, TrainShape};

impl Collection {
    /// Validate a training request against the collection without training: bad input is a
    /// 4xx before a job starts.
    pub fn precheck_train(&self, req: &TrainRequest) -> Result<TrainShape, CollectionError> {
        Ok(train::precheck(&self.store, self.conventions(), req)?)
    }

    /// [`Collection::precheck_train`], then the run's memory estimate against `budget` bytes.
    pub fn precheck_train_within(
        &self,
        req: &TrainRequest,
        budget: u64,
    ) -> Result<MemoryEstimate, CollectionError> {
        let shape = self.precheck_train(req)?;
        Ok(train::check_memory(self.schema(), req, shape, budget)?)
    }

    /// Train a projector on the collection; with `req.activate` it becomes the embedder
    /// queries use.
    pub fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
        cancel: &AtomicBool,
    ) -> Result<TrainOutcome, CollectionError> {
        self.precheck_train(req)?;
        let (model, outcome) =
            train::train(&self.store, self.conventions(), req, progress, cancel)?;
        if req.activate {
            self.set_embedder(Some(Arc::new(model)));
        }
        Ok(outcome)
    }

    /// Choose the embedder queries use: `baseline` or a model id of the collection; returns
    /// the embedder's name.
    pub fn use_embedder(&self, model: &str) -> Result<String, CollectionError> {
        if model == "baseline" {
            models::set_current(&self.store, "baseline")?;
            self.set_embedder(None);
            return Ok("baseline".into());
        }
        let m = models::load(&self.store, model)?;
        models::set_current(&self.store, model)?;
        let name = m.name();
        self.set_embedder(Some(Arc::new(m)));
        Ok(name)
    }

    /// Trained projector models of the collection.
    pub fn models(&self) -> Vec<String> {
        models::list(&self.store)
    }
}
