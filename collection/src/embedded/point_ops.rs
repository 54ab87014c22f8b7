//! Writes and reads by id.

use safeauto_storage::{Experience, ValidBatch};

use super::Collection;
use crate::error::CollectionError;

impl Collection {
    /// Durably store a validated batch (all or nothing); returns how many were written.
    pub fn upsert(&self, batch: ValidBatch) -> Result<usize, CollectionError> {
        let n = batch.len();
        self.store.upsert(batch.into_inner())?;
        Ok(n)
    }

    /// One experience by id.
    pub fn get(&self, id: &str) -> Result<Experience, CollectionError> {
        self.store
            .get(id)
            .ok_or_else(|| CollectionError::ExperienceNotFound {
                collection: self.name().to_string(),
                id: id.to_string(),
            })
    }

    /// Durably delete one experience; an id that is not there is an error.
    pub fn delete(&self, id: &str) -> Result<(), CollectionError> {
        if self.store.delete(&[id.to_string()])?.is_empty() {
            return Err(CollectionError::ExperienceNotFound {
                collection: self.name().to_string(),
                id: id.to_string(),
            });
        }
        Ok(())
    }

    /// Fold the log into a segment; false when there was nothing to fold.
    pub fn compact(&self) -> Result<bool, CollectionError> {
        Ok(self.store.compact()?)
    }
}
