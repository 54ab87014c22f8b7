//! The collection layer's error: each cause keeps its own typed error as its source.

use safeauto_storage::{FieldError, SchemaError, StoreError};

use crate::generation::GenerationError;
use crate::jobs::JobError;
use crate::models::ModelError;
use crate::search::SearchError;
use crate::train::TrainError;

#[derive(Debug, thiserror::Error)]
pub enum CollectionError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error(transparent)]
    Schema(#[from] SchemaError),
    #[error(transparent)]
    Search(#[from] SearchError),
    #[error(transparent)]
    Generation(#[from] GenerationError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Job(#[from] JobError),
    #[error("experience {id:?} not found in collection {collection:?}")]
    ExperienceNotFound { collection: String, id: String },
}
