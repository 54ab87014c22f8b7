//! The service's operations on a Milvus-backed collection.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use safeauto_index::{BuildProgress, IndexParams};
use safeauto_milvus::{Expr, Fields, SearchParams};
use safeauto_storage::{CollectionStats, Experience, FieldError, Schema, ValidBatch};

use super::bridge::run;
use super::generations::SAMPLE_ROWS;
use super::rows::{self, STORED};
use super::{Generation, MilvusBackendError, MilvusCollection, MilvusIndexInfo, MilvusInfo};
use crate::backend::{Backend, BackendInfo, IndexOutcome};
use crate::conventions::PayloadConventions;
use crate::embedded::{Collection, CollectionInfo};
use crate::error::CollectionError;
use crate::models;
use crate::search::{Answered, FilterReport, Query, QueryResult, SearchError, DEFAULT_EF};
use crate::train::{self, TrainOutcome, TrainRequest, TrainShape};

/// The beam of an `exact` query. Milvus searches its HNSW index only, so an exact query searches
/// it wide and its answer says `exact: false`.
pub const EXACT_EF: usize = 2048;

/// One Milvus search request: queries that share k, beam, fields and filter.
struct Group {
    params: SearchParams,
    queries: Vec<usize>,
    vectors: Vec<Vec<f32>>,
}

impl MilvusCollection {
    fn not_found(&self, id: &str) -> CollectionError {
        CollectionError::ExperienceNotFound {
            collection: self.store.name.clone(),
            id: id.to_string(),
        }
    }

    /// Queries under their JSON paths (`at(i)`), answered by as few searches as their shapes
    /// allow, run concurrently.
    fn search(
        &self,
        qs: &[Query],
        at: impl Fn(usize) -> String,
        deadline: Option<Instant>,
    ) -> Result<Vec<QueryResult>, CollectionError> {
        let t0 = Instant::now();
        let Some(g) = self.current() else {
            return Ok(qs.iter().map(|_| QueryResult::empty()).collect());
        };
        let spec = g.coll.spec();
        let mut groups: BTreeMap<(usize, usize, bool, String), Group> = BTreeMap::new();
        for (i, q) in qs.iter().enumerate() {
            let v = Collection::embed_query(g.embedder.as_ref(), q).map_err(SearchError::from)?;
            let filter = rows::filter_expr(&q.filter, spec, &at(i))?;
            let ef = if q.exact {
                EXACT_EF
            } else {
                q.ef.unwrap_or(DEFAULT_EF)
            }
            .max(q.k);
            // Rendering cannot fail here: `filter_expr` rendered it already.
            let key = (
                q.k,
                ef,
                q.with_vectors,
                filter.render(spec).unwrap_or_default(),
            );
            let group = groups.entry(key).or_insert_with(|| Group {
                params: SearchParams {
                    k: q.k,
                    ef: Some(ef),
                    filter,
                    fields: Fields {
                        raw: q.with_vectors,
                        ..Fields::HIT
                    },
                },
                queries: vec![],
                vectors: vec![],
            });
            group.queries.push(i);
            group.vectors.push(v);
        }
        let coll = g.coll.clone();
        let groups: Vec<Group> = groups.into_values().collect();
        let work = async move {
            let tasks: Vec<_> = groups
                .into_iter()
                .map(|grp| {
                    let c = coll.clone();
                    tokio::spawn(async move {
                        let hits = c.search(&grp.vectors, &grp.params).await?;
                        Ok::<_, safeauto_milvus::MilvusError>((grp.queries, grp.params, hits))
                    })
                })
                .collect();
            let mut out = Vec::with_capacity(tasks.len());
            for t in tasks {
                match t.await {
                    Ok(r) => out.push(r?),
                    Err(e) => return Err(MilvusBackendError::Runtime(e.to_string())),
                }
            }
            Ok(out)
        };
        // Past the deadline the searches are dropped, not left running for a caller that left.
        let answered = run(async move {
            match deadline {
                Some(d) => tokio::time::timeout_at(d.into(), work)
                    .await
                    .ok()
                    .transpose(),
                None => work.await.map(Some),
            }
        })?
        .ok_or(SearchError::DeadlineExceeded {
            done: 0,
            total: qs.len(),
        })?;
        let schema = self.schema().clone();
        let took_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut out: Vec<Option<QueryResult>> = qs.iter().map(|_| None).collect();
        for (queries, params, hits) in answered {
            for (i, hits) in queries.into_iter().zip(hits) {
                out[i] = Some(QueryResult {
                    hits: hits
                        .into_iter()
                        .map(|h| rows::to_hit(h, &schema, params.fields.raw))
                        .collect(),
                    took_ms,
                    embedder: g.embedder.name(),
                    exact: false,
                    scanned: 0,
                    answered: Answered::Milvus,
                    generation: Some(g.number),
                    // Milvus 2.3 has no index on JSON fields: it reads every payload key named.
                    filter: qs[i].filter.cond.as_ref().map(|c| FilterReport {
                        unindexed_fields: c.keys().into_iter().collect(),
                    }),
                });
            }
        }
        Ok(out
            .into_iter()
            .map(|r| r.unwrap_or_else(QueryResult::empty))
            .collect())
    }

    /// Write to the generation being filled too, if a re-embedding is under way. A failure
    /// there abandons the re-embedding, not the write (which the current generation has).
    fn also_pending(&self, batch: &[Experience], lsns: &[u64]) {
        let mut guard = self.pending.lock();
        let Some(p) = guard.as_mut().filter(|p| p.failed.is_none()) else {
            return;
        };
        let g = p.generation.clone();
        let r = rows::to_rows(
            batch,
            g.embedder.as_ref(),
            self.schema(),
            g.coll.spec(),
            |i| lsns[i],
        )
        .map_err(|e| safeauto_milvus::MilvusError::Spec(e.to_string()))
        .and_then(|rows| {
            let c = g.coll.clone();
            run(async move { c.upsert(&rows, |_, _| {}).await }).map_err(into_client)
        });
        if let Err(e) = r {
            tracing::warn!(collection = %self.store.name, error = %e, "a write could not be copied to the generation being filled");
            p.failed = Some(e);
        }
    }

    fn also_pending_delete(&self, id: &str) {
        let mut guard = self.pending.lock();
        let Some(p) = guard.as_mut().filter(|p| p.failed.is_none()) else {
            return;
        };
        let (c, ids) = (p.generation.coll.clone(), vec![id.to_string()]);
        if let Err(e) = run(async move { c.delete(&ids).await }) {
            p.failed = Some(into_client(e));
        }
    }

    pub(crate) fn generation_or_empty(&self) -> Result<Arc<Generation>, CollectionError> {
        self.current().ok_or_else(|| {
            MilvusBackendError::Empty {
                collection: self.store.name.clone(),
            }
            .into()
        })
    }
}

/// The client error of a backend error (the runtime's own failures become server errors).
fn into_client(e: MilvusBackendError) -> safeauto_milvus::MilvusError {
    match e {
        MilvusBackendError::Client(c) => c,
        other => safeauto_milvus::MilvusError::Spec(other.to_string()),
    }
}

impl Backend for MilvusCollection {
    fn name(&self) -> &str {
        &self.store.name
    }

    fn schema(&self) -> &Arc<Schema> {
        &self.store.schema
    }

    fn conventions(&self) -> &dyn PayloadConventions {
        self.conventions.as_ref()
    }

    fn upsert(&self, batch: ValidBatch) -> Result<usize, CollectionError> {
        if batch.is_empty() {
            return Ok(0);
        }
        let batch = batch.as_slice();
        let _w = self.writes.lock();
        let g = match self.current() {
            Some(g) => g,
            None => self.first_generation(batch)?,
        };
        let lsns: Vec<u64> = batch.iter().map(|_| rows::next_lsn(&self.lsn)).collect();
        let rows = rows::to_rows(
            batch,
            g.embedder.as_ref(),
            self.schema(),
            g.coll.spec(),
            |i| lsns[i],
        )?;
        let c = g.coll.clone();
        run(async move { c.upsert(&rows, |_, _| {}).await })?;
        self.also_pending(batch, &lsns);
        self.refit_if_small_and_drifted();
        Ok(batch.len())
    }

    fn get(&self, id: &str) -> Result<Experience, CollectionError> {
        let Some(g) = self.current() else {
            return Err(self.not_found(id));
        };
        let (c, ids) = (g.coll.clone(), vec![id.to_string()]);
        let row = run(async move { c.get(&ids, STORED).await })?
            .into_iter()
            .next();
        row.map(|r| rows::to_experience(r, self.schema()))
            .ok_or_else(|| self.not_found(id))
    }

    fn delete(&self, id: &str) -> Result<(), CollectionError> {
        let _w = self.writes.lock();
        let Some(g) = self.current() else {
            return Err(self.not_found(id));
        };
        let (c, ids) = (g.coll.clone(), vec![id.to_string()]);
        if run(async move { c.delete(&ids).await })?.is_empty() {
            return Err(self.not_found(id));
        }
        self.also_pending_delete(id);
        self.refit_if_small_and_drifted();
        Ok(())
    }

    fn query(&self, q: &Query) -> Result<QueryResult, CollectionError> {
        let mut r = self.search(std::slice::from_ref(q), |_| String::new(), None)?;
        Ok(r.pop().unwrap_or_else(QueryResult::empty))
    }

    fn query_batch(
        &self,
        qs: &[Query],
        deadline: Option<Instant>,
    ) -> Result<Vec<QueryResult>, CollectionError> {
        self.search(qs, |i| format!("queries[{i}]"), deadline)
    }

    fn count(&self) -> Result<usize, CollectionError> {
        match self.current() {
            None => Ok(0),
            Some(g) => self.count_of(&g),
        }
    }

    fn info(&self) -> Result<CollectionInfo, CollectionError> {
        let g = self.current();
        let (experiences, index) = match &g {
            None => (0, None),
            Some(g) => {
                let c = g.coll.clone();
                let (n, p) = run(async move {
                    let n = c.count(&Expr::All).await?;
                    Ok::<_, safeauto_milvus::MilvusError>((n, c.index_progress().await?))
                })?;
                let spec = g.coll.spec();
                (
                    n as usize,
                    Some(MilvusIndexInfo {
                        m: spec.index.m,
                        ef_construction: spec.index.ef_construction,
                        indexed_rows: p.indexed_rows,
                        total_rows: p.total_rows,
                        pending_rows: p.pending_rows,
                    }),
                )
            }
        };
        let refit_due = g.as_ref().is_some_and(|g| {
            g.embedder.name() == "baseline"
                && super::generations::drifted(experiences, g.fitted_rows)
        });
        let pending = self
            .pending
            .lock()
            .as_ref()
            .map(|p| p.generation.coll.name().to_string());
        Ok(CollectionInfo {
            name: self.store.name.clone(),
            schema: (*self.store.schema).clone(),
            stats: CollectionStats {
                experiences,
                segments: 0,
                segment_rows: 0,
                memory_rows: 0,
                wal_bytes: 0,
                last_lsn: self.lsn.load(Ordering::Relaxed),
            },
            embedder: g.as_ref().map_or("none".into(), |g| g.embedder.name()),
            index: None,
            index_set_aside: None,
            unindexed: index
                .as_ref()
                .map_or(0, |i| usize::try_from(i.pending_rows).unwrap_or(0)),
            models: self.models(),
            payload_indexes: Vec::new(),
            backend: BackendInfo::Milvus(MilvusInfo {
                url: self.spec.url.clone(),
                collection: self.alias.clone(),
                generation: g.as_ref().map(|g| g.coll.name().to_string()),
                dim: g.as_ref().map(|g| g.coll.spec().dim),
                shards: self.spec.shards,
                consistency: self.spec.consistency,
                index,
                fitted_rows: g.as_ref().map(|g| g.fitted_rows),
                refit_due,
                reembedding: pending,
            }),
        })
    }

    fn compact(&self) -> Result<bool, CollectionError> {
        // Milvus compacts its segments itself.
        Ok(false)
    }

    fn precheck_index(&self, params: &IndexParams) -> Result<(), CollectionError> {
        if params.quantization != safeauto_index::Quantization::None {
            return Err(FieldError::new(
                "unsupported_by_backend",
                "quantization",
                "milvus: quantised copies are an embedded-index feature; Milvus indexes f32 vectors",
            )
            .into());
        }
        Ok(())
    }

    fn build_index(
        &self,
        params: &IndexParams,
        progress: &mut dyn FnMut(BuildProgress),
    ) -> Result<IndexOutcome, CollectionError> {
        self.precheck_index(params)?;
        self.index(params, progress).map(IndexOutcome::Milvus)
    }

    fn precheck_train(&self, req: &TrainRequest, budget: u64) -> Result<(), CollectionError> {
        train::check_config(self.schema(), req)?;
        let rows = self.count()?;
        train::check_count(rows)?;
        // Training reads at most a sample back; the text dimension is known only once it has.
        let shape = TrainShape {
            rows: rows.min(SAMPLE_ROWS),
            text_dim: train::known_text_dim(req),
        };
        train::check_memory(self.schema(), req, shape, budget)?;
        Ok(())
    }

    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
        cancel: &AtomicBool,
    ) -> Result<TrainOutcome, CollectionError> {
        train::check_config(self.schema(), req)?;
        train::check_count(self.count()?)?;
        self.train_projector(req, progress, cancel)
    }

    fn use_embedder(&self, model: &str) -> Result<String, CollectionError> {
        self.choose_embedder(model)
    }

    fn models(&self) -> Vec<String> {
        models::list(&self.store)
    }

    fn dir(&self) -> &std::path::Path {
        self.store.dir()
    }
}
