//! Whether one stored row passes a [`Filter`]: the row-level test that reads by filter (scroll,
//! count, delete) apply to every live row they visit. Queries apply the same conditions in bulk
//! (a bitset over the index generation, the scan's cheap checks); this is their one-row form.

use safeauto_storage::{Loc, RowRef, State};

use super::Filter;
use crate::conventions::{parse_payload, PayloadConventions};

impl Filter {
    /// Does `row` (found at `loc` in `state`) pass every condition of the filter?
    pub fn matches(
        &self,
        _state: &State,
        _loc: Loc,
        row: &RowRef<'_>,
        _conv: &dyn PayloadConventions,
    ) -> bool {
        if let Some(must) = &self.must_have {
            let bits = row.predicates();
            let has_all = must
                .iter()
                .enumerate()
                .all(|(i, w)| bits.get(i).copied().unwrap_or(0) & w == *w);
            if !has_all {
                return false;
            }
        }
        // Linear in the list (at most 10,000 ids); the payload parse below costs more.
        if !self.exclude_ids.is_empty() && self.exclude_ids.iter().any(|id| id == row.id()) {
            return false;
        }
        if !self.exclude_payload.is_empty() {
            let payload = parse_payload(row.payload());
            if self
                .exclude_payload
                .iter()
                .any(|(f, v)| payload.get(f) == Some(v))
            {
                return false;
            }
        }
        true
    }
}
