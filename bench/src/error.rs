//! The bench crate's error: what a measurement run can fail with.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The service refused or failed an operation (create, upsert, query, index build...).
    #[error(transparent)]
    Collection(#[from] safeauto_collection::CollectionError),
    /// A file or directory the run reads or writes.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A flag or input file the run cannot use.
    #[error("{0}")]
    Input(String),
    /// The crash campaign found a lost or altered write; the report was printed.
    #[error("{0}")]
    Damaged(String),
    /// Anything else a run can fail with: a helper process, the runtime, the server, the peer.
    #[error("{0}")]
    Other(String),
}

impl BenchError {
    pub fn io(path: &std::path::Path, source: std::io::Error) -> BenchError {
        BenchError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// The storage layer's errors reach a bench as the collection layer reports them.
macro_rules! via_collection {
    ($($t:ty),*) => {$(
        impl From<$t> for BenchError {
            fn from(e: $t) -> Self { BenchError::Collection(e.into()) }
        }
    )*};
}
via_collection!(
    safeauto_storage::StoreError,
    safeauto_storage::FieldError,
    safeauto_storage::SchemaError
);

/// A lifecycle failure (snapshot, restore) with the layer's own message.
impl From<safeauto_collection::service::LifecycleError> for BenchError {
    fn from(e: safeauto_collection::service::LifecycleError) -> Self {
        use safeauto_collection::service::LifecycleError as L;
        match e {
            L::Collection(c) => BenchError::Collection(c),
            e => BenchError::Other(safeauto_collection::generation::chain(&e)),
        }
    }
}
