//! Payload indexes over the rows no index generation covers (all rows, without one): one set
//! per immutable segment, built once when the segment first appears (after the compaction that
//! wrote it, or at open), and one for the memory tail, extended as rows arrive. The exact scan
//! reads them to leave out the rows a filter rules out before it scores anything, so a selective
//! filter on an indexed field costs its matching rows, not the collection.
//!
//! Built from the segment's payload column rather than kept on disk: a segment's indexes cost one
//! pass over its payloads, and a file per segment and index would be one more thing for recovery
//! to check against the segment it describes.

use std::collections::{BTreeSet, HashMap};
use std::sync::Arc;

use safeauto_index::RowFilter;
use safeauto_storage::{Loc, RowRef, State};

use super::filter::Group;
use super::payload_index::{candidate_rows, unanswered_keys, IndexedField, PayloadIndexSpec};
use crate::conventions::parse_payload;

/// Field -> its index over one segment's rows (or the memory tail's).
type Fields = HashMap<String, IndexedField>;

pub(crate) struct TailIndexes {
    /// The declared indexes these were built for.
    specs: Vec<PayloadIndexSpec>,
    segs: HashMap<u64, Arc<Fields>>,
    mem_epoch: u64,
    /// Memory-tail rows indexed so far (row numbers restart with each epoch).
    mem_rows: usize,
    mem: Fields,
}

/// For each part of the tail, the rows a filter can keep; a part with no entry (or `mem` of
/// `None`) was not narrowed and every row of it is scored.
pub(crate) struct TailCandidates {
    pub(crate) segs: HashMap<u64, RowFilter>,
    pub(crate) mem: Option<RowFilter>,
}

fn new_fields(specs: &[PayloadIndexSpec]) -> Fields {
    specs
        .iter()
        .map(|sp| (sp.field.clone(), IndexedField::new(sp.kind)))
        .collect()
}

/// Add rows to every field's index, parsing each payload once.
fn add_rows<'a>(
    specs: &[PayloadIndexSpec],
    fields: &mut Fields,
    rows: impl Iterator<Item = (u32, RowRef<'a>)>,
) {
    let keys: Vec<_> = specs
        .iter()
        .map(|sp| (sp.field.as_str(), sp.key()))
        .collect();
    for (r, row) in rows {
        let p = parse_payload(row.payload());
        for (field, key) in &keys {
            if let Some(ix) = fields.get_mut(*field) {
                ix.insert(key, r, &p);
            }
        }
    }
    fields.values_mut().for_each(IndexedField::seal);
}

impl TailIndexes {
    pub(crate) fn empty() -> TailIndexes {
        TailIndexes {
            specs: Vec::new(),
            segs: HashMap::new(),
            mem_epoch: 0,
            mem_rows: 0,
            mem: HashMap::new(),
        }
    }

    /// Whether the indexes cover `s` for `specs` (segments wholly below `min_lsn` are in the
    /// index generation and need none).
    pub(crate) fn fresh(&self, s: &State, specs: &[PayloadIndexSpec], min_lsn: u64) -> bool {
        self.specs == specs
            && (specs.is_empty()
                || (self.mem_epoch == s.mem_epoch
                    && self.mem_rows == s.mem_rows()
                    && s.segments
                        .iter()
                        .all(|seg| seg.meta.max_lsn <= min_lsn || self.segs.contains_key(&seg.id))))
    }

    pub(crate) fn refresh(&mut self, s: &State, specs: &[PayloadIndexSpec], min_lsn: u64) {
        if self.specs != specs {
            *self = TailIndexes::empty();
            self.specs = specs.to_vec();
            self.mem = new_fields(specs);
        }
        if specs.is_empty() {
            return;
        }
        let live: BTreeSet<u64> = s.segments.iter().map(|seg| seg.id).collect();
        self.segs.retain(|id, _| live.contains(id));
        for seg in &s.segments {
            if seg.meta.max_lsn <= min_lsn || self.segs.contains_key(&seg.id) {
                continue;
            }
            let mut fields = new_fields(specs);
            add_rows(
                specs,
                &mut fields,
                (0..seg.rows()).map(|r| (r as u32, RowRef::Seg(seg, r))),
            );
            self.segs.insert(seg.id, Arc::new(fields));
        }
        if self.mem_epoch != s.mem_epoch {
            self.mem_epoch = s.mem_epoch;
            self.mem_rows = 0;
            self.mem = new_fields(specs);
        }
        // Rows dead by now are left out; the scan never returns them anyway.
        let new = (self.mem_rows..s.mem_rows())
            .filter_map(|i| Some((i as u32, s.row(Loc::Mem(i as u32))?)));
        add_rows(specs, &mut self.mem, new);
        self.mem_rows = s.mem_rows();
    }

    /// The tail rows `g` can keep, by what the indexes answer; `None` when no declared index
    /// bears on `g`.
    pub(crate) fn candidates(&self, s: &State, g: &Group) -> Option<TailCandidates> {
        if self.specs.is_empty() || g.is_empty() {
            return None;
        }
        let segs = s
            .segments
            .iter()
            .filter_map(|seg| {
                let fields = self.segs.get(&seg.id)?;
                let f = candidate_rows(g, seg.rows(), &|field| fields.get(field))?;
                Some((seg.id, f))
            })
            .collect();
        let mem = candidate_rows(g, self.mem_rows, &|field| self.mem.get(field));
        Some(TailCandidates { segs, mem })
    }

    /// Payload keys of `g` that no index answers (read from payloads row by row).
    pub(crate) fn unanswered(&self, g: &Group) -> BTreeSet<String> {
        unanswered_keys(g, &self.specs)
    }
}
