//! The store's errors. Every variant that touches a file names it.
//!
//! `Display` names files by their full path (for logs and operators); [`StoreError::client_message`]
//! renders the same error for a remote client, with paths relative to the data directory.

use std::path::{Component, Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file system is full (ENOSPC) or the quota is exhausted (EDQUOT). Nothing was
    /// acknowledged; a write retried once space returns succeeds.
    #[error("no space left on the device writing {path}")]
    StorageFull {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is corrupt: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    /// A log record is damaged where it cannot be an interrupted append: either intact records
    /// follow it, or it is complete but fails its checks. Nothing is cut; the collection stays
    /// closed until the log is repaired (`safeauto-db repair --salvage`).
    #[error(
        "{path} is corrupt at byte {offset}: {reason}; {damaged_bytes} bytes damaged, \
         {intact_before} intact records before and {intact_after} after; nothing was cut"
    )]
    WalCorrupt {
        path: PathBuf,
        offset: u64,
        damaged_bytes: u64,
        reason: String,
        intact_before: usize,
        intact_after: usize,
    },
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

/// Is this I/O error "the device is full" (ENOSPC) or "the quota is used up" (EDQUOT)?
pub fn io_is_storage_full(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    ) || matches!(e.raw_os_error(), Some(28) | Some(122))
}

/// Does this error, or any of its causes, say the device is full? For layers above the store
/// whose own error types wrap an `io::Error` or a [`StoreError`] (index builds, model saves).
pub fn is_storage_full(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut cur = Some(e);
    while let Some(c) = cur {
        if let Some(s) = c.downcast_ref::<StoreError>() {
            if matches!(s, StoreError::StorageFull { .. }) {
                return true;
            }
        }
        if let Some(io) = c.downcast_ref::<std::io::Error>() {
            if io_is_storage_full(io) {
                return true;
            }
        }
        cur = c.source();
    }
    false
}

/// A store path as a client may see it: relative to the data directory
/// (`collections/<name>/...`), or only its file name when it lies outside that layout.
pub fn client_path(path: &Path) -> String {
    let parts: Vec<Component<'_>> = path.components().collect();
    // Every store file lives under `<data>/collections/<name>/`; the rightmost `collections`
    // component with a name after it starts the relative path (a collection itself named
    // `collections` is the one case where the component repeats).
    let is_coll = |c: &Component<'_>| c.as_os_str() == "collections";
    let mut start = None;
    for i in (0..parts.len().saturating_sub(1)).rev() {
        if is_coll(&parts[i]) {
            start = Some(if i > 0 && is_coll(&parts[i - 1]) {
                i - 1
            } else {
                i
            });
            break;
        }
    }
    match start {
        Some(i) => parts[i..]
            .iter()
            .map(|c| c.as_os_str().to_string_lossy())
            .collect::<Vec<_>>()
            .join("/"),
        None => path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    }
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

    /// An I/O failure on `path`; a full device becomes [`StoreError::StorageFull`].
    pub fn io(path: &Path, source: std::io::Error) -> StoreError {
        if io_is_storage_full(&source) {
            StoreError::StorageFull {
                path: path.to_path_buf(),
                source,
            }
        } else {
            StoreError::Io {
                path: path.to_path_buf(),
                source,
            }
        }
    }

    /// The file the error is about, if any (full path).
    pub fn path(&self) -> Option<&Path> {
        match self {
            StoreError::Io { path, .. }
            | StoreError::StorageFull { path, .. }
            | StoreError::Corrupt { path, .. }
            | StoreError::WalCorrupt { path, .. }
            | StoreError::Locked(path) => Some(path),
            _ => None,
        }
    }

    /// Is this damaged data on disk (as opposed to a failing device, a full disk or a bad
    /// request)?
    pub fn is_corrupt(&self) -> bool {
        matches!(
            self,
            StoreError::Corrupt { .. } | StoreError::WalCorrupt { .. }
        )
    }

    /// The message for a remote client: the same facts, paths relative to the data directory,
    /// and no OS error text beyond its kind.
    pub fn client_message(&self) -> String {
        match self {
            StoreError::Io { path, source } => {
                format!("I/O error on {}: {}", client_path(path), source.kind())
            }
            StoreError::StorageFull { path, .. } => {
                format!("no space left on the device writing {}", client_path(path))
            }
            StoreError::Corrupt { path, reason } => {
                format!("{} is corrupt: {reason}", client_path(path))
            }
            StoreError::WalCorrupt {
                path,
                offset,
                damaged_bytes,
                reason,
                intact_before,
                intact_after,
            } => format!(
                "{} is corrupt at byte {offset}: {reason}; {damaged_bytes} bytes damaged, \
                 {intact_before} intact records before and {intact_after} after; nothing was cut",
                client_path(path)
            ),
            StoreError::Locked(path) => format!(
                "{} is in use by another process",
                match client_path(path) {
                    p if p.is_empty() => "the data directory".to_string(),
                    p => p,
                }
            ),
            other => other.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_paths_are_relative_to_the_data_directory() {
        assert_eq!(
            client_path(Path::new(
                "/srv/db/collections/bx/segments/seg-000001/ids.blob"
            )),
            "collections/bx/segments/seg-000001/ids.blob"
        );
        assert_eq!(
            client_path(Path::new(
                "/home/collections/db/collections/bx/wal-000001.log"
            )),
            "collections/bx/wal-000001.log"
        );
        assert_eq!(
            client_path(Path::new("/srv/db/collections/collections/MANIFEST.json")),
            "collections/collections/MANIFEST.json"
        );
        assert_eq!(client_path(Path::new("/srv/db/LOCK")), "LOCK");
    }

    #[test]
    fn a_full_device_is_typed_and_rendered_without_the_server_path() {
        let e = StoreError::io(
            Path::new("/srv/secret/db/collections/bx/wal-000001.log"),
            std::io::Error::from_raw_os_error(28),
        );
        assert!(matches!(e, StoreError::StorageFull { .. }));
        assert!(is_storage_full(&e));
        let msg = e.client_message();
        assert!(!msg.contains("/srv/secret"), "{msg}");
        assert!(msg.contains("collections/bx/wal-000001.log"), "{msg}");
        assert!(e.to_string().contains("/srv/secret"));
        let other = StoreError::io(Path::new("/x"), std::io::Error::other("boom"));
        assert!(!is_storage_full(&other));
    }
}
