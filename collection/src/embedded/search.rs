//! Queries: one, or a batch under one snapshot (a single query is a batch of one).

use std::collections::{BTreeSet, HashMap};
use std::time::Instant;

use safeauto_index::RowFilter;
use safeauto_storage::State;

use super::filter_rows::generation_rows;
use super::Collection;
use crate::embedder::{EmbedError, EmbedInput, Embedder};
use crate::generation::Generation;
use crate::search::scan::{scan_cache, select_top};
use crate::search::{Answered, Filter, FilterReport, Query, QueryResult, SearchError, DEFAULT_EF};

impl Collection {
    pub(crate) fn embed_query(emb: &dyn Embedder, q: &Query) -> Result<Vec<f32>, EmbedError> {
        let qv: Vec<Option<&[f32]>> = q.vectors.iter().map(|v| v.as_deref()).collect();
        let mut qe = Vec::new();
        emb.embed_into(
            &[EmbedInput {
                vectors: &qv,
                predicates: q.predicates.as_deref(),
            }],
            &mut qe,
        )?;
        Ok(qe)
    }

    /// Run a query.
    pub fn query(&self, q: &Query) -> Result<QueryResult, SearchError> {
        self.query_batch(std::slice::from_ref(q))
            // One result per query: the empty fallback only keeps this total.
            .map(|v| v.into_iter().next().unwrap_or_else(QueryResult::empty))
    }

    /// Run several queries under one snapshot. Exact, unfiltered queries against an index
    /// generation are scored together as one matrix product.
    pub fn query_batch(&self, qs: &[Query]) -> Result<Vec<QueryResult>, SearchError> {
        self.query_batch_until(qs, None)
    }

    /// [`Collection::query_batch`] that stops between queries once `deadline` has passed, so a
    /// caller that gave up does not leave the work running.
    pub fn query_batch_until(
        &self,
        qs: &[Query],
        deadline: Option<Instant>,
    ) -> Result<Vec<QueryResult>, SearchError> {
        let late = |done: usize| -> Result<(), SearchError> {
            match deadline {
                Some(d) if Instant::now() >= d => Err(SearchError::DeadlineExceeded {
                    done,
                    total: qs.len(),
                }),
                _ => Ok(()),
            }
        };
        let t0 = Instant::now();
        let schema = self.store.schema.clone();
        let s = self.store.read();
        let cache = self.cache_for(&s)?;
        let Some(emb) = cache.embedder.clone() else {
            return Ok(qs.iter().map(|_| QueryResult::empty()).collect());
        };
        let embedded: Vec<Vec<f32>> = qs
            .iter()
            .map(|q| Self::embed_query(emb.as_ref(), q))
            .collect::<Result<_, _>>()?;
        late(0)?;
        let generation = self.generation();
        // Batched exact scoring of the index's matrix for the queries that allow it.
        let mut batched: HashMap<usize, Vec<safeauto_index::Hit>> = HashMap::new();
        if let Some(g) = &generation {
            let plain: Vec<usize> = (0..qs.len())
                .filter(|&i| qs[i].exact && qs[i].filter.is_empty())
                .collect();
            if plain.len() > 1 {
                let live = g.live_filter(&s);
                let kmax = plain.iter().map(|&i| qs[i].k).max().unwrap_or(1);
                let mut flat = Vec::with_capacity(plain.len() * emb.dim());
                for &i in &plain {
                    flat.extend_from_slice(&embedded[i]);
                }
                let res = g
                    .index
                    .exact_batch(&flat, plain.len(), kmax, Some(&live))
                    .map_err(SearchError::Index)?;
                for (&i, hits) in plain.iter().zip(res) {
                    batched.insert(i, hits);
                }
            }
        }
        let mut out = Vec::with_capacity(qs.len());
        for (i, q) in qs.iter().enumerate() {
            late(i)?;
            let tq = Instant::now();
            let qe = &embedded[i];
            // Filter keys no payload index answered; without a generation every row is scanned.
            let mut unindexed = std::collections::BTreeSet::new();
            if generation.is_none() {
                if let Some(c) = &q.filter.cond {
                    unindexed = cache.tail.unanswered(c);
                }
            }
            let (mut cands, answered) = match &generation {
                None => (Vec::new(), Answered::Scan),
                Some(g) => {
                    let hits = match batched.remove(&i) {
                        Some(h) => h,
                        None => {
                            let filter = self.index_filter(&s, g, &q.filter, &mut unindexed);
                            if q.exact {
                                g.index.exact(qe, q.k, Some(&filter))
                            } else {
                                g.index
                                    .search(qe, q.k, q.ef.unwrap_or(DEFAULT_EF), Some(&filter))
                            }
                            .map_err(SearchError::Index)?
                        }
                    };
                    let cands = hits
                        .into_iter()
                        .filter_map(|h| {
                            g.index
                                .id(h.row)
                                .and_then(|id| s.loc(id))
                                .map(|l| (h.score, l))
                        })
                        .collect();
                    (
                        cands,
                        if q.exact {
                            Answered::IndexExact
                        } else {
                            Answered::Index
                        },
                    )
                }
            };
            let indexed = cands.len();
            let min_lsn = generation.as_ref().map_or(0, |g| g.build_lsn);
            let tail = q
                .filter
                .cond
                .as_ref()
                .and_then(|c| cache.tail.candidates(&s, c));
            cands.extend(scan_cache(
                &cache,
                &s,
                qe,
                emb.dim(),
                min_lsn,
                &q.filter,
                tail.as_ref(),
            ));
            let scanned = cands.len() - indexed;
            let hits = select_top(&s, &schema, cands, q);
            out.push(QueryResult {
                hits,
                took_ms: (tq.elapsed()
                    + if i == 0 {
                        tq.duration_since(t0)
                    } else {
                        Default::default()
                    })
                .as_secs_f64()
                    * 1e3,
                embedder: emb.name(),
                exact: q.exact || generation.is_none(),
                scanned,
                answered,
                generation: generation.as_ref().map(|g| g.number),
                filter: q.filter.cond.as_ref().map(|_| FilterReport {
                    unindexed_fields: unindexed.into_iter().collect(),
                }),
            });
        }
        Ok(out)
    }

    /// The rows of the index generation a query may return.
    fn index_filter(
        &self,
        s: &State,
        g: &Generation,
        f: &Filter,
        unindexed: &mut BTreeSet<String>,
    ) -> RowFilter {
        let mut filter = g.live_filter(s);
        for id in &f.exclude_ids {
            if let Some(r) = g.index.row_of(id) {
                filter.deny(r);
            }
        }
        if let Some(must) = &f.must_have {
            for r in 0..g.index.len() as u32 {
                if filter.contains(r) && !g.has_predicates(r, must) {
                    filter.deny(r);
                }
            }
        }
        for (field, value) in &f.exclude_payload {
            for r in g.rows_with_payload(s, field, value) {
                filter.deny(r);
            }
        }
        if let Some(c) = f.cond.as_ref().filter(|c| !c.is_empty()) {
            filter = generation_rows(g, s, &filter, c, unindexed);
        }
        filter
    }
}
