//! The one error type of the crate. Every variant names the file (and section or field) it is about,
//! so a service log line is enough to find the broken artefact.

use std::path::PathBuf;

/// Errors returned by building, opening, verifying and managing index generations.
#[derive(Debug, thiserror::Error)]
pub enum IndexError {
    /// An operating-system I/O call failed.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file does not start with the index magic bytes: it is not an index file at all.
    #[error("{path}: not a safeauto index file (bad magic)")]
    BadMagic { path: PathBuf },
    /// The file was written by an incompatible format version.
    #[error("{path}: unsupported format version {found} (this build reads {supported})")]
    UnsupportedVersion {
        path: PathBuf,
        found: u32,
        supported: u32,
    },
    /// The file is shorter than its header or section table says: a torn or truncated write.
    #[error("{path}: truncated: section {section} needs bytes {start}..{end} but the file has {file_len}")]
    Truncated {
        path: PathBuf,
        section: &'static str,
        start: u64,
        end: u64,
        file_len: u64,
    },
    /// A section's CRC-32 does not match its bytes.
    #[error("{path}: checksum mismatch in section {section} (stored {stored:#010x}, computed {computed:#010x})")]
    Checksum {
        path: PathBuf,
        section: &'static str,
        stored: u32,
        computed: u32,
    },
    /// The bytes are structurally invalid (wrong size, bad alignment, out-of-range row, bad JSON).
    #[error("{path}: corrupt section {section}: {detail}")]
    Corrupt {
        path: PathBuf,
        section: &'static str,
        detail: String,
    },
    /// Caller input to `build` is inconsistent.
    #[error("invalid input: {field}: {detail}")]
    InvalidInput { field: &'static str, detail: String },
    /// The generation manifest of an index directory is unreadable.
    #[error("{path}: bad manifest: {detail}")]
    Manifest { path: PathBuf, detail: String },
}

impl IndexError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        IndexError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn invalid(field: &'static str, detail: impl Into<String>) -> Self {
        IndexError::InvalidInput {
            field,
            detail: detail.into(),
        }
    }
}
