//! Payload indexes: declare, drop, report. The list lives in the collection directory; the
//! current index generation builds each declared index over its rows (at build, at open, and
//! when one is declared), and filters on those fields read the index instead of payloads.

use serde::Serialize;

use safeauto_storage::FieldError;

use super::Collection;
use crate::error::CollectionError;
use crate::search::payload_index::{self, PayloadIndexKind, PayloadIndexSpec, MAX_PAYLOAD_INDEXES};

/// A payload index as `GET /v1/collections/{c}` reports it.
#[derive(Debug, Clone, Serialize)]
pub struct PayloadIndexInfo {
    pub field: String,
    #[serde(rename = "type")]
    pub kind: PayloadIndexKind,
    /// (value, row) entries built over the current index generation; `None` without one (the
    /// rows are then all in the tail, which filters check row by row).
    pub generation_entries: Option<usize>,
}

impl Collection {
    /// Declare a payload index (or change its type); persisted before it is built. Returns
    /// whether the list changed.
    pub fn create_payload_index(&self, spec: PayloadIndexSpec) -> Result<bool, CollectionError> {
        {
            let mut specs = self.payload_indexes.write();
            if specs.contains(&spec) {
                return Ok(false);
            }
            let mut next = specs.clone();
            match next.iter_mut().find(|s| s.field == spec.field) {
                Some(s) => s.kind = spec.kind,
                None => {
                    if next.len() >= MAX_PAYLOAD_INDEXES {
                        return Err(FieldError::new(
                            "too_many",
                            "field",
                            format!("at most {MAX_PAYLOAD_INDEXES} payload indexes per collection"),
                        )
                        .into());
                    }
                    next.push(spec);
                }
            }
            payload_index::save(self.store.dir(), &next)?;
            *specs = next;
        }
        self.sync_generation_payload_indexes();
        Ok(true)
    }

    /// Drop the payload index of `field`; returns whether there was one.
    pub fn drop_payload_index(&self, field: &str) -> Result<bool, CollectionError> {
        {
            let mut specs = self.payload_indexes.write();
            if !specs.iter().any(|s| s.field == field) {
                return Ok(false);
            }
            let next: Vec<PayloadIndexSpec> =
                specs.iter().filter(|s| s.field != field).cloned().collect();
            payload_index::save(self.store.dir(), &next)?;
            *specs = next;
        }
        self.sync_generation_payload_indexes();
        Ok(true)
    }

    /// The declared payload indexes and what the current generation holds of each.
    pub fn payload_indexes(&self) -> Vec<PayloadIndexInfo> {
        let built = self
            .generation()
            .map(|g| g.payload_index_entries())
            .unwrap_or_default();
        let has_generation = self.generation().is_some();
        self.payload_indexes
            .read()
            .iter()
            .map(|s| PayloadIndexInfo {
                field: s.field.clone(),
                kind: s.kind,
                generation_entries: has_generation
                    .then(|| built.get(&s.field).copied().unwrap_or(0)),
            })
            .collect()
    }

    fn sync_generation_payload_indexes(&self) {
        if let Some(g) = self.generation() {
            g.sync_payload_indexes(&self.store.read(), &self.payload_indexes.read());
        }
    }
}
