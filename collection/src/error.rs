//! The collection layer's error: each cause keeps its own typed error as its source.

use std::sync::Arc;

use safeauto_storage::{FieldError, SchemaError, StoreError};

use crate::backend_types::MilvusBackendError;
use crate::generation::GenerationError;
use crate::jobs::JobError;
use crate::models::ModelError;
use crate::search::SearchError;
use crate::status::CollectionStatus;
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
    Search(Box<SearchError>),
    #[error(transparent)]
    Generation(Box<GenerationError>),
    #[error(transparent)]
    Model(Box<ModelError>),
    #[error(transparent)]
    Train(Box<TrainError>),
    #[error(transparent)]
    Job(#[from] JobError),
    #[error("experience {id:?} not found in collection {collection:?}")]
    ExperienceNotFound { collection: String, id: String },
    /// A Milvus-backed collection's backend failed; its kind decides the status.
    #[error(transparent)]
    Milvus(Box<MilvusBackendError>),
    #[error("collection {collection:?} is stored in Milvus; {what} needs the embedded store")]
    NotEmbedded {
        collection: String,
        what: &'static str,
    },
    /// The collection is on disk but did not open (its files are damaged, or opening failed);
    /// the others serve. The message is safe to show a client (paths relative to the data
    /// directory); `source` keeps the original error with full paths for logs.
    #[error("collection {:?} is {}: {}", status.name, status.state.as_str(), status.error.as_deref().unwrap_or("not open"))]
    Unavailable {
        status: Box<CollectionStatus>,
        #[source]
        source: Arc<CollectionError>,
    },
}

// The large causes travel boxed, so every `Result` of the layer stays small.
macro_rules! boxed_from {
    ($($variant:ident($t:ty)),*) => {$(
        impl From<$t> for CollectionError {
            fn from(e: $t) -> Self {
                CollectionError::$variant(Box::new(e))
            }
        }
    )*};
}

boxed_from!(
    Search(SearchError),
    Generation(GenerationError),
    Model(ModelError),
    Train(TrainError)
);

impl From<safeauto_milvus::MilvusError> for CollectionError {
    fn from(e: safeauto_milvus::MilvusError) -> Self {
        CollectionError::Milvus(Box::new(e.into()))
    }
}

impl From<MilvusBackendError> for CollectionError {
    fn from(e: MilvusBackendError) -> Self {
        CollectionError::Milvus(Box::new(e))
    }
}
