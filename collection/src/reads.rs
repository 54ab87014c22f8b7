//! What only some backends serve: reads by many ids and by filter, deletes by filter, the rows an
//! export or a policy's training walks, and payload indexes. A backend offers them through
//! [`Backend::reads`](crate::Backend::reads); one that does not is answered
//! [`CollectionError::NotEmbedded`] before any of them runs, so the caller never has to know
//! which backend stores the collection.

use std::sync::Arc;

use safeauto_storage::{Experience, RowRef};

use crate::embedded::{
    Collection, DeleteSelector, GetMany, PayloadIndexInfo, Projection, ScrollPage, ScrollRequest,
};
use crate::embedder::{EmbedError, Embedder};
use crate::error::CollectionError;
use crate::search::payload_index::PayloadIndexSpec;
use crate::search::Filter;

/// Reads and deletes beyond the by-id ones every backend serves; each answers within one
/// snapshot of the collection.
pub trait Reads: Send + Sync {
    /// The experiences with these ids, in the order asked; ids not there are listed as missing.
    fn get_many(&self, ids: &[String], p: Projection) -> GetMany;
    /// One page of live experiences that pass the filter, in id order from `req.offset`.
    fn scroll(&self, req: &ScrollRequest) -> ScrollPage;
    /// How many live experiences pass the filter (exact).
    fn count_matching(&self, filter: &Filter) -> usize;
    /// Durably delete the selected experiences; returns how many were deleted.
    fn delete_selected(&self, sel: &DeleteSelector) -> Result<usize, CollectionError>;
    /// Live experiences (what a policy's training walks).
    fn live_count(&self) -> usize;
    /// Every live experience, in the store's deterministic order.
    fn live_experiences(&self) -> Vec<Experience>;
    /// The ids of the live rows `keep` selects, in the store's deterministic order.
    fn select_ids(&self, keep: &mut dyn FnMut(&RowRef<'_>) -> bool) -> Vec<String>;
    /// Hands `f` the rows of `ids` that are still live, read under one short snapshot (a row
    /// deleted since the ids were listed is left out).
    fn with_rows(&self, ids: &[String], f: &mut dyn FnMut(&[RowRef<'_>]));
    /// The embedder queries use now (`None`: the schema has nothing to embed).
    fn embedder(&self) -> Result<Option<Arc<dyn Embedder>>, EmbedError>;
    /// Declare a payload index (or change its type); returns whether the list changed.
    fn create_payload_index(&self, spec: PayloadIndexSpec) -> Result<bool, CollectionError>;
    /// Drop a payload index; returns whether there was one.
    fn drop_payload_index(&self, field: &str) -> Result<bool, CollectionError>;
    fn payload_indexes(&self) -> Vec<PayloadIndexInfo>;
}

impl Reads for Collection {
    fn get_many(&self, ids: &[String], p: Projection) -> GetMany {
        Collection::get_many(self, ids, p)
    }
    fn scroll(&self, req: &ScrollRequest) -> ScrollPage {
        Collection::scroll(self, req)
    }
    fn count_matching(&self, filter: &Filter) -> usize {
        Collection::count_matching(self, filter)
    }
    fn delete_selected(&self, sel: &DeleteSelector) -> Result<usize, CollectionError> {
        Collection::delete_selected(self, sel)
    }
    fn live_count(&self) -> usize {
        self.store().read().live().count()
    }
    fn live_experiences(&self) -> Vec<Experience> {
        let state = self.store().read();
        state.live().map(|(_, row)| row.to_experience()).collect()
    }
    fn select_ids(&self, keep: &mut dyn FnMut(&RowRef<'_>) -> bool) -> Vec<String> {
        self.store()
            .read()
            .live()
            .filter(|(_, r)| keep(r))
            .map(|(_, r)| r.id().to_string())
            .collect()
    }
    fn with_rows(&self, ids: &[String], f: &mut dyn FnMut(&[RowRef<'_>])) {
        let state = self.store().read();
        let rows: Vec<RowRef<'_>> = ids.iter().filter_map(|id| state.get(id)).collect();
        f(&rows)
    }
    fn embedder(&self) -> Result<Option<Arc<dyn Embedder>>, EmbedError> {
        Collection::embedder(self)
    }
    fn create_payload_index(&self, spec: PayloadIndexSpec) -> Result<bool, CollectionError> {
        Collection::create_payload_index(self, spec)
    }
    fn drop_payload_index(&self, field: &str) -> Result<bool, CollectionError> {
        Collection::drop_payload_index(self, field)
    }
    fn payload_indexes(&self) -> Vec<PayloadIndexInfo> {
        Collection::payload_indexes(self)
    }
}
