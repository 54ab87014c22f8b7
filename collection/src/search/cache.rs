//! Cached unified embeddings of a collection's rows.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;

use safeauto_storage::{Loc, RowRef, Schema, State};

use super::payload_index::PayloadIndexSpec;
use super::tail_index::TailIndexes;
use super::REFIT_FRACTION;
use crate::embedder::{row_vectors, Baseline, EmbedError, EmbedInput, Embedder};

/// Cached unified embeddings of a collection's rows written after `min_lsn` (all rows when no
/// index generation covers them).
pub(crate) struct Cache {
    pub(crate) embedder: Option<Arc<dyn Embedder>>,
    /// Refit the baseline statistics as the collection changes.
    pub(crate) refit: bool,
    pub(crate) fitted_rows: usize,
    /// Rows up to this LSN are in the index generation and need no cached embedding.
    pub(crate) min_lsn: u64,
    pub(crate) segs: HashMap<u64, Arc<Vec<f32>>>,
    pub(crate) mem_epoch: u64,
    pub(crate) mem: Vec<f32>,
    /// The declared payload indexes over the same rows.
    pub(crate) tail: TailIndexes,
}

impl Cache {
    pub(crate) fn empty() -> Cache {
        Cache {
            embedder: None,
            refit: true,
            fitted_rows: 0,
            min_lsn: 0,
            segs: HashMap::new(),
            mem_epoch: 0,
            mem: Vec::new(),
            tail: TailIndexes::empty(),
        }
    }

    fn stale_fit(&self, s: &State) -> bool {
        self.refit && {
            let drift = (s.len() as f64 - self.fitted_rows as f64).abs();
            self.fitted_rows == 0 || drift > REFIT_FRACTION * self.fitted_rows as f64
        }
    }

    pub(crate) fn fresh(&self, s: &State, specs: &[PayloadIndexSpec]) -> bool {
        let Some(e) = &self.embedder else {
            return false;
        };
        !self.stale_fit(s)
            && self.tail.fresh(s, specs, self.min_lsn)
            && self.mem_epoch == s.mem_epoch
            && self.mem.len() == s.mem_rows() * e.dim()
            && s.segments
                .iter()
                .all(|seg| seg.meta.max_lsn <= self.min_lsn || self.segs.contains_key(&seg.id))
    }

    pub(crate) fn refresh(
        &mut self,
        schema: &Schema,
        s: &State,
        specs: &[PayloadIndexSpec],
    ) -> Result<(), EmbedError> {
        self.tail.refresh(s, specs, self.min_lsn);
        if self.embedder.is_none() || self.stale_fit(s) {
            self.embedder = Some(Arc::new(Baseline::fit_live(schema, s)));
            self.fitted_rows = s.len();
            self.refit = true;
            self.segs.clear();
            self.mem.clear();
        }
        let Some(e) = self.embedder.clone() else {
            return Ok(());
        };
        let live_segs: HashSet<u64> = s.segments.iter().map(|x| x.id).collect();
        self.segs.retain(|id, _| live_segs.contains(id));
        for seg in &s.segments {
            if seg.meta.max_lsn <= self.min_lsn || self.segs.contains_key(&seg.id) {
                continue;
            }
            let rows: Vec<Vec<Option<&[f32]>>> = (0..seg.rows())
                .map(|r| row_vectors(schema, &RowRef::Seg(seg, r)))
                .collect();
            let inputs: Vec<EmbedInput> = rows
                .iter()
                .enumerate()
                .map(|(r, v)| EmbedInput {
                    vectors: v,
                    predicates: Some(seg.predicates(r)),
                })
                .collect();
            let mut m = Vec::new();
            e.embed_into(&inputs, &mut m)?;
            self.segs.insert(seg.id, Arc::new(m));
        }
        if self.mem_epoch != s.mem_epoch {
            self.mem.clear();
            self.mem_epoch = s.mem_epoch;
        }
        let done = self.mem.len() / e.dim().max(1);
        let mut rows = Vec::new();
        for i in done..s.mem_rows() {
            // Dead tail rows still get a (zero) slot so row numbers line up.
            match s.row(Loc::Mem(i as u32)) {
                Some(r) => rows.push((row_vectors(schema, &r), r.predicates().to_vec())),
                None => rows.push((vec![None; schema.modalities.len()], vec![])),
            }
        }
        let inputs: Vec<EmbedInput> = rows
            .iter()
            .map(|(v, p)| EmbedInput {
                vectors: v,
                predicates: (!p.is_empty()).then_some(p.as_slice()),
            })
            .collect();
        e.embed_into(&inputs, &mut self.mem)?;
        Ok(())
    }
}
