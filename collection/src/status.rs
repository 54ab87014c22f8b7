//! What a client may see of a collection on disk that is or is not being served.

use serde::Serialize;

/// Whether a collection on disk is served.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CollectionState {
    Open,
    /// A file is damaged (log, segment, manifest, index directory, model): it stays closed until
    /// it is repaired (`safeauto-db check`, `repair --salvage`) and reopened.
    Corrupt,
    /// Opening failed for another reason (an I/O error, a lock held elsewhere).
    Unavailable,
}

impl CollectionState {
    pub fn as_str(self) -> &'static str {
        match self {
            CollectionState::Open => "open",
            CollectionState::Corrupt => "corrupt",
            CollectionState::Unavailable => "unavailable",
        }
    }
}

/// A collection's state as a client may see it: paths are relative to the data directory.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct CollectionStatus {
    pub name: String,
    pub state: CollectionState,
    /// Why it is not open (the error and its causes).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The file at fault, relative to the data directory.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
}
