//! Top-K queries over a collection's unified embeddings.
//!
//! Each collection keeps a cache of unified embeddings: one matrix per immutable segment
//! (computed once) and one for the memory tail (extended as rows arrive), so a query costs one
//! pass of dot products over live rows. The baseline embedder's statistics are refitted when the
//! collection has grown or shrunk by more than [`REFIT_FRACTION`] since the last fit; between
//! refits new experiences are embedded with the current statistics.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::time::Instant;

use parking_lot::{RwLock, RwLockReadGuard, RwLockWriteGuard};
use serde::Serialize;
use serde_json::Value;

use safeauto_index::RowFilter;

use crate::ann::Generation;
use crate::embedder::{Baseline, EmbedError, EmbedInput, Embedder};
use crate::experience::{parse_predicates, parse_vector, predicate_names, FieldError};
use crate::schema::Schema;
use crate::store::{Collection, Loc, RowRef, State};

pub const REFIT_FRACTION: f64 = 0.2;
pub const MAX_K: usize = 10_000;

/// Which rows a query may return.
#[derive(Debug, Clone, Default)]
pub struct Filter {
    pub exclude_ids: Vec<String>,
    /// Drop hits whose payload field equals the value.
    pub exclude_payload: Vec<(String, Value)>,
    /// Predicate bits every hit must have.
    pub must_have: Option<Vec<u64>>,
}

/// A parsed query.
#[derive(Debug, Clone)]
pub struct Query {
    /// Per schema modality, in schema order.
    pub vectors: Vec<Option<Vec<f32>>>,
    pub predicates: Option<Vec<u64>>,
    pub k: usize,
    pub exact: bool,
    pub ef: Option<usize>,
    pub filter: Filter,
    pub with_vectors: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Hit {
    pub id: String,
    pub score: f32,
    pub predicates: Vec<String>,
    pub payload: Value,
}

#[derive(Debug, Clone, Serialize)]
pub struct QueryResult {
    pub hits: Vec<Hit>,
    pub took_ms: f64,
    pub embedder: String,
    pub exact: bool,
    /// Rows scored by a scan (the whole collection without an index; the unindexed tail with one).
    pub scanned: usize,
    pub answered: Answered,
    /// The index generation that answered, if any.
    pub generation: Option<u64>,
}

impl QueryResult {
    fn empty() -> QueryResult {
        QueryResult {
            hits: vec![],
            took_ms: 0.0,
            embedder: "none".into(),
            exact: true,
            scanned: 0,
            answered: Answered::Scan,
            generation: None,
        }
    }
}

impl Filter {
    pub fn is_empty(&self) -> bool {
        self.exclude_ids.is_empty() && self.exclude_payload.is_empty() && self.must_have.is_none()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error("embedding failed: {0}")]
    Embed(#[from] EmbedError),
    #[error("index search failed: {0}")]
    Index(safeauto_index::IndexError),
}

fn obj_field<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.get(key).filter(|x| !x.is_null())
}

impl Query {
    /// Parse a query body (see `schemas/query.schema.json`).
    pub fn parse(v: &Value, schema: &Schema) -> Result<Query, FieldError> {
        let obj = v
            .as_object()
            .ok_or_else(|| FieldError::new("invalid_type", "$", "expected a query object"))?;
        for key in obj.keys() {
            let known = matches!(
                key.as_str(),
                "predicates" | "k" | "exact" | "ef" | "filter" | "with_vectors"
            ) || schema.modalities.contains_key(key);
            if !known {
                return Err(FieldError::new(
                    "unknown_field",
                    key.clone(),
                    "unknown query field",
                ));
            }
        }
        let mut vectors = Vec::new();
        for (name, spec) in &schema.modalities {
            vectors.push(match obj_field(v, name) {
                Some(x) => Some(parse_vector(x, name, Some(spec.dim))?),
                None => None,
            });
        }
        let predicates = obj_field(v, "predicates")
            .map(|p| parse_predicates(p, "predicates", schema))
            .transpose()?;
        if vectors.iter().all(Option::is_none) && predicates.is_none() {
            return Err(FieldError::new(
                "empty_query",
                "$",
                format!(
                    "a query needs at least one of {:?} or predicates",
                    schema.modality_names().collect::<Vec<_>>()
                ),
            ));
        }
        let uint = |key: &str, default: usize, max: usize| -> Result<usize, FieldError> {
            match obj_field(v, key) {
                None => Ok(default),
                Some(x) => match x.as_u64() {
                    Some(n) if n >= 1 && n as usize <= max => Ok(n as usize),
                    _ => Err(FieldError::new(
                        "invalid_value",
                        key,
                        format!("expected an integer in 1..={max}, got {x}"),
                    )),
                },
            }
        };
        let k = uint("k", 10, MAX_K)?;
        let ef = obj_field(v, "ef")
            .map(|_| uint("ef", 64, 100_000))
            .transpose()?;
        let boolean = |key: &str| -> Result<bool, FieldError> {
            match obj_field(v, key) {
                None => Ok(false),
                Some(Value::Bool(b)) => Ok(*b),
                Some(_) => Err(FieldError::new(
                    "invalid_type",
                    key,
                    "expected true or false",
                )),
            }
        };
        let exact = boolean("exact")?;
        let with_vectors = boolean("with_vectors")?;
        let mut filter = Filter::default();
        if let Some(f) = obj_field(v, "filter") {
            let fo = f
                .as_object()
                .ok_or_else(|| FieldError::new("invalid_type", "filter", "expected an object"))?;
            for key in fo.keys() {
                if !matches!(
                    key.as_str(),
                    "exclude_ids" | "exclude_payload" | "must_have"
                ) {
                    return Err(FieldError::new(
                        "unknown_field",
                        format!("filter.{key}"),
                        "unknown filter field",
                    ));
                }
            }
            if let Some(ids) = obj_field(f, "exclude_ids") {
                let arr = ids.as_array().ok_or_else(|| {
                    FieldError::new(
                        "invalid_type",
                        "filter.exclude_ids",
                        "expected an array of ids",
                    )
                })?;
                for (i, id) in arr.iter().enumerate() {
                    let s = id.as_str().ok_or_else(|| {
                        FieldError::new(
                            "invalid_type",
                            format!("filter.exclude_ids[{i}]"),
                            "expected a string id",
                        )
                    })?;
                    filter.exclude_ids.push(s.to_string());
                }
            }
            if let Some(p) = obj_field(f, "exclude_payload") {
                let po = p.as_object().ok_or_else(|| {
                    FieldError::new(
                        "invalid_type",
                        "filter.exclude_payload",
                        "expected an object of field: value",
                    )
                })?;
                filter.exclude_payload = po.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
            }
            if let Some(m) = obj_field(f, "must_have") {
                filter.must_have = Some(parse_predicates(m, "filter.must_have", schema)?);
            }
        }
        Ok(Query {
            vectors,
            predicates,
            k,
            exact,
            ef,
            filter,
            with_vectors,
        })
    }
}

/// Modality vectors of a stored row, in schema order.
pub fn row_vectors<'a>(schema: &Schema, row: &RowRef<'a>) -> Vec<Option<&'a [f32]>> {
    schema
        .modality_names()
        .map(|m| match row {
            RowRef::Seg(s, r) => s.vector(m, *r),
            RowRef::Mem(e, _) => e.vectors.get(m).map(Vec::as_slice),
        })
        .collect()
}

/// Dot product with independent accumulators so the compiler vectorises it.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let ca = a.chunks_exact(16);
    let cb = b.chunks_exact(16);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// A row's modality vectors (schema order) and predicate bits.
type RowInputs<'a> = (Vec<Option<&'a [f32]>>, &'a [u64]);

/// Cached unified embeddings of a collection's rows written after `min_lsn` (all rows when no
/// index generation covers them).
struct Cache {
    embedder: Option<Arc<dyn Embedder>>,
    /// Refit the baseline statistics as the collection changes.
    refit: bool,
    fitted_rows: usize,
    /// Rows up to this LSN are in the index generation and need no cached embedding.
    min_lsn: u64,
    segs: HashMap<u64, Arc<Vec<f32>>>,
    mem_epoch: u64,
    mem: Vec<f32>,
}

impl Cache {
    fn empty() -> Cache {
        Cache {
            embedder: None,
            refit: true,
            fitted_rows: 0,
            min_lsn: 0,
            segs: HashMap::new(),
            mem_epoch: 0,
            mem: Vec::new(),
        }
    }

    fn stale_fit(&self, s: &State) -> bool {
        self.refit && {
            let drift = (s.len() as f64 - self.fitted_rows as f64).abs();
            self.fitted_rows == 0 || drift > REFIT_FRACTION * self.fitted_rows as f64
        }
    }

    fn fresh(&self, s: &State) -> bool {
        let Some(e) = &self.embedder else {
            return false;
        };
        !self.stale_fit(s)
            && self.mem_epoch == s.mem_epoch
            && self.mem.len() == s.mem_rows() * e.dim()
            && s.segments
                .iter()
                .all(|seg| seg.meta.max_lsn <= self.min_lsn || self.segs.contains_key(&seg.id))
    }

    fn refresh(&mut self, schema: &Schema, s: &State) -> Result<(), EmbedError> {
        if self.embedder.is_none() || self.stale_fit(s) {
            self.embedder = Some(Arc::new(fit_baseline(schema, s)));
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

/// Fit the baseline statistics on every live row.
pub fn fit_baseline(schema: &Schema, s: &State) -> Baseline {
    let rows: Vec<RowInputs<'_>> = s
        .live()
        .map(|(_, r)| {
            let preds = match &r {
                RowRef::Seg(seg, i) => seg.predicates(*i),
                RowRef::Mem(e, _) => e.predicates.as_slice(),
            };
            (row_vectors(schema, &r), preds)
        })
        .collect();
    let inputs: Vec<EmbedInput> = rows
        .iter()
        .map(|(v, p)| EmbedInput {
            vectors: v,
            predicates: Some(p),
        })
        .collect();
    Baseline::fit(schema, &inputs)
}

/// How a query was answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Answered {
    /// Exact scan of the cached embeddings (no index generation).
    Scan,
    /// The index generation's HNSW graph (or its own exact fallback) plus a scan of the tail.
    Index,
    /// Exact scan of the index generation's vectors plus the tail.
    IndexExact,
}

/// The query side of one collection.
pub struct QueryEngine {
    pub coll: Arc<Collection>,
    cache: RwLock<Cache>,
    generation: arc_swap::ArcSwapOption<Generation>,
    /// A fixed embedder (a trained projector) chosen for this collection, if any.
    model: RwLock<Option<Arc<dyn Embedder>>>,
    /// Why the on-disk generation was unusable at open; cleared by the next install.
    set_aside: RwLock<Option<String>>,
}

impl QueryEngine {
    pub fn new(coll: Arc<Collection>) -> QueryEngine {
        QueryEngine {
            coll,
            cache: RwLock::new(Cache::empty()),
            generation: arc_swap::ArcSwapOption::empty(),
            model: RwLock::new(None),
            set_aside: RwLock::new(None),
        }
    }

    pub fn note_index_set_aside(&self, why: Option<String>) {
        *self.set_aside.write() = why;
    }

    pub fn index_set_aside(&self) -> Option<String> {
        self.set_aside.read().clone()
    }

    /// Use a fixed embedder (a trained projector) instead of the refitting baseline, or go back
    /// to the baseline with `None`. Queries use it at once: an index generation built with another
    /// embedder is set aside (kept on disk) and queries scan exactly until the next build.
    pub fn set_embedder(&self, e: Option<Arc<dyn Embedder>>) {
        *self.model.write() = e.clone();
        if let Some(g) = self.generation() {
            let same = match &e {
                Some(m) => m.name() == g.embedder.name(),
                None => g.embedder.name() == "baseline",
            };
            if same {
                return;
            }
            self.generation.store(None);
        }
        let mut c = self.cache.write();
        *c = Cache::empty();
        c.refit = e.is_none();
        c.embedder = e;
    }

    /// The embedder chosen for new index builds: the model if set, else a fresh baseline fit.
    pub fn embedder_for_build(&self) -> Arc<dyn Embedder> {
        if let Some(m) = self.model.read().clone() {
            return m;
        }
        let s = self.coll.read();
        Arc::new(fit_baseline(&self.coll.schema, &s))
    }

    /// Make a generation current: queries embed with its embedder and scan only its tail.
    pub fn install(&self, g: Generation) {
        let g = Arc::new(g);
        let mut c = self.cache.write();
        *c = Cache::empty();
        c.refit = false;
        c.embedder = Some(g.embedder.clone());
        c.min_lsn = g.build_lsn;
        self.generation.store(Some(g));
        drop(c);
        *self.set_aside.write() = None;
    }

    pub fn generation(&self) -> Option<Arc<Generation>> {
        self.generation.load_full()
    }

    fn cache_for(&self, s: &State) -> Result<RwLockReadGuard<'_, Cache>, EmbedError> {
        {
            let c = self.cache.read();
            if c.fresh(s) {
                return Ok(c);
            }
        }
        let mut c = self.cache.write();
        if !c.fresh(s) {
            c.refresh(&self.coll.schema, s)?;
        }
        Ok(RwLockWriteGuard::downgrade(c))
    }

    /// The embedder queries use now (fitting the baseline if needed).
    pub fn embedder(&self) -> Result<Arc<dyn Embedder>, EmbedError> {
        let s = self.coll.read();
        let c = self.cache_for(&s)?;
        c.embedder
            .clone()
            .ok_or_else(|| EmbedError::Model("no embedder".into()))
    }

    /// Rows written after the current generation's build (all rows without one).
    pub fn unindexed_rows(&self) -> usize {
        let s = self.coll.read();
        match self.generation() {
            Some(g) => s.live().filter(|(_, r)| r.lsn() > g.build_lsn).count(),
            None => s.len(),
        }
    }

    fn embed_query(emb: &dyn Embedder, q: &Query) -> Result<Vec<f32>, EmbedError> {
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
    pub fn query(&self, q: &Query) -> Result<QueryResult, QueryError> {
        self.query_batch(std::slice::from_ref(q))
            .map(|mut v| v.remove(0))
    }

    /// Run several queries under one snapshot. Exact, unfiltered queries against an index
    /// generation are scored together as one matrix product.
    pub fn query_batch(&self, qs: &[Query]) -> Result<Vec<QueryResult>, QueryError> {
        let t0 = Instant::now();
        let schema = self.coll.schema.clone();
        let s = self.coll.read();
        let cache = self.cache_for(&s)?;
        let Some(emb) = cache.embedder.clone() else {
            return Ok(qs.iter().map(|_| QueryResult::empty()).collect());
        };
        let embedded: Vec<Vec<f32>> = qs
            .iter()
            .map(|q| Self::embed_query(emb.as_ref(), q))
            .collect::<Result<_, _>>()?;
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
                    .map_err(QueryError::Index)?;
                for (&i, hits) in plain.iter().zip(res) {
                    batched.insert(i, hits);
                }
            }
        }
        let mut out = Vec::with_capacity(qs.len());
        for (i, q) in qs.iter().enumerate() {
            let tq = Instant::now();
            let qe = &embedded[i];
            let (mut cands, answered) = match &generation {
                None => (Vec::new(), Answered::Scan),
                Some(g) => {
                    let hits = match batched.remove(&i) {
                        Some(h) => h,
                        None => {
                            let filter = self.index_filter(&s, g, &q.filter);
                            if q.exact {
                                g.index.exact(qe, q.k, Some(&filter))
                            } else {
                                g.index
                                    .search(qe, q.k, q.ef.unwrap_or(DEFAULT_EF), Some(&filter))
                            }
                            .map_err(QueryError::Index)?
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
            cands.extend(scan_cache(&cache, &s, qe, emb.dim(), min_lsn, &q.filter));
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
            });
        }
        Ok(out)
    }

    /// The rows of the index generation a query may return.
    fn index_filter(&self, s: &State, g: &Generation, f: &Filter) -> RowFilter {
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
        filter
    }
}

/// Default HNSW beam width when a query names none.
pub const DEFAULT_EF: usize = 64;

/// Exact scores of cached rows written after `min_lsn` that pass the cheap filters.
fn scan_cache(
    cache: &Cache,
    s: &State,
    qe: &[f32],
    dim: usize,
    min_lsn: u64,
    f: &Filter,
) -> Vec<(f32, Loc)> {
    let excluded: HashSet<Loc> = f.exclude_ids.iter().filter_map(|id| s.loc(id)).collect();
    let must = f.must_have.as_deref();
    let passes_bits = |bits: &[u64]| {
        must.is_none_or(|m| {
            m.iter()
                .enumerate()
                .all(|(i, w)| bits.get(i).copied().unwrap_or(0) & w == *w)
        })
    };
    let mut cands: Vec<(f32, Loc)> = Vec::new();
    for (si, seg) in s.segments.iter().enumerate() {
        let Some(m) = cache.segs.get(&seg.id) else {
            continue;
        };
        cands.reserve(seg.rows());
        // Score every row in one tight pass over the matrix, then apply the filters.
        let scores: Vec<f32> = m.chunks_exact(dim.max(1)).map(|row| dot(qe, row)).collect();
        for (r, &score) in scores.iter().enumerate() {
            if !s.seg_row_live(si, r) || (min_lsn > 0 && seg.lsn_of(r) <= min_lsn) {
                continue;
            }
            if must.is_some() && !passes_bits(seg.predicates(r)) {
                continue;
            }
            let loc = Loc::Seg {
                seg: si as u32,
                row: r as u32,
            };
            if !excluded.is_empty() && excluded.contains(&loc) {
                continue;
            }
            cands.push((score, loc));
        }
    }
    for i in 0..s.mem_rows() {
        if !s.mem_live(i) {
            continue;
        }
        let loc = Loc::Mem(i as u32);
        let Some(row) = s.row(loc) else { continue };
        if (min_lsn > 0 && row.lsn() <= min_lsn)
            || !passes_bits(row.predicates())
            || excluded.contains(&loc)
        {
            continue;
        }
        if let Some(v) = cache.mem.get(i * dim..(i + 1) * dim) {
            cands.push((dot(qe, v), loc));
        }
    }
    cands
}

/// Highest-scoring candidates that pass the payload filter, best first. Payload checks are
/// lazy: only candidates that could make the top K are parsed.
fn select_top(s: &State, schema: &Schema, mut cands: Vec<(f32, Loc)>, q: &Query) -> Vec<Hit> {
    let mut hits = Vec::with_capacity(q.k);
    let mut start = 0;
    let mut window = (q.k + 16).min(cands.len());
    while hits.len() < q.k && start < cands.len() {
        let rest = &mut cands[start..];
        let w = window.min(rest.len());
        if w < rest.len() {
            rest.select_nth_unstable_by(w, |a, b| b.0.total_cmp(&a.0));
        }
        rest[..w].sort_by(|a, b| b.0.total_cmp(&a.0));
        for &(score, loc) in &rest[..w] {
            let Some(row) = s.row(loc) else { continue };
            let payload: Value = serde_json::from_str(row.payload()).unwrap_or(Value::Null);
            if q.filter
                .exclude_payload
                .iter()
                .any(|(f, v)| payload.get(f) == Some(v))
            {
                continue;
            }
            let mut payload = payload;
            if q.with_vectors {
                if let Value::Object(o) = &mut payload {
                    for (m, v) in schema.modality_names().zip(row_vectors(schema, &row)) {
                        if let Some(v) = v {
                            o.insert(format!("_{m}"), serde_json::json!(v));
                        }
                    }
                }
            }
            hits.push(Hit {
                id: row.id().to_string(),
                score,
                predicates: predicate_names(row.predicates(), schema),
                payload,
            });
            if hits.len() == q.k {
                break;
            }
        }
        start += w;
        window *= 4;
    }
    hits
}
