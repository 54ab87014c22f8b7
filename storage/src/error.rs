//! The store's errors. Every variant that touches a file names it.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is corrupt: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("collection {0:?} already exists")]
    Exists(String),
    #[error("collection {0:?} does not exist")]
    NotFound(String),
    #[error("invalid collection name {0:?}: use 1-64 characters of [A-Za-z0-9_-]")]
    InvalidName(String),
    #[error("{0} is in use by another process (its LOCK file is held)")]
    Locked(PathBuf),
    #[error("record of {0} bytes is larger than the log accepts")]
    TooLarge(usize),
    #[error("encoding {what} failed")]
    Encode {
        what: &'static str,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

impl StoreError {
    pub fn encode(
        what: &'static str,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> StoreError {
        StoreError::Encode {
            what,
            source: Box::new(source),
        }
    }

    pub fn io(path: &Path, source: std::io::Error) -> StoreError {
        StoreError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
