//! What `GET /v1/collections/{c}` says about a collection.

use serde::Serialize;

use safeauto_storage::{CollectionStats, Schema};

use super::Collection;
use crate::error::CollectionError;

#[derive(Debug, Clone, Serialize)]
pub struct CollectionInfo {
    pub name: String,
    pub schema: Schema,
    #[serde(flatten)]
    pub stats: CollectionStats,
    pub embedder: String,
    /// The current index generation, if one was built.
    pub index: Option<IndexInfo>,
    /// Why the collection's index generation could not be used (corrupt, truncated, an older
    /// format), if so: queries scan exactly until the next `build-index`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub index_set_aside: Option<String>,
    /// Live rows not in the index generation (scanned exactly by every query).
    pub unindexed: usize,
    /// Trained projector models of the collection.
    pub models: Vec<String>,
    /// Declared payload indexes.
    pub payload_indexes: Vec<super::payload_index_ops::PayloadIndexInfo>,
    /// Where the experiences live.
    pub backend: crate::backend_types::BackendInfo,
}

/// The current index generation.
#[derive(Debug, Clone, Serialize)]
pub struct IndexInfo {
    pub generation: u64,
    pub rows: usize,
    pub dim: usize,
    pub file_bytes: u64,
    pub embedder: String,
    pub build_lsn: u64,
    pub tombstones: usize,
    pub meta: safeauto_index::IndexMeta,
}

impl Collection {
    pub fn info(&self) -> Result<CollectionInfo, CollectionError> {
        // An embedder that cannot be fitted or run is reported, not fatal to the report.
        let embedder = match self.embedder() {
            Ok(Some(e)) => e.name(),
            _ => "none".into(),
        };
        Ok(CollectionInfo {
            name: self.name().to_string(),
            schema: (**self.schema()).clone(),
            stats: self.store.stats(),
            embedder,
            index: self.generation().map(|g| IndexInfo {
                generation: g.number,
                rows: g.index.len(),
                dim: g.index.dim(),
                file_bytes: g.index.file_bytes(),
                embedder: g.embedder.name(),
                build_lsn: g.build_lsn,
                tombstones: g.tombstones(&self.store.read()),
                meta: g.index.meta().clone(),
            }),
            index_set_aside: self.index_set_aside(),
            unindexed: self.unindexed_rows(),
            models: self.models(),
            payload_indexes: self.payload_indexes(),
            backend: crate::backend_types::BackendInfo::Embedded,
        })
    }
}
