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
    /// Rows whose score was computed.
    pub scanned: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error("embedding failed: {0}")]
    Embed(#[from] EmbedError),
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
                return Err(FieldError::new("unknown_field", key.clone(), "unknown query field"));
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
                    _ => Err(FieldError::new("invalid_value", key, format!("expected an integer in 1..={max}, got {x}"))),
                },
            }
        };
        let k = uint("k", 10, MAX_K)?;
        let ef = obj_field(v, "ef").map(|_| uint("ef", 64, 100_000)).transpose()?;
        let boolean = |key: &str| -> Result<bool, FieldError> {
            match obj_field(v, key) {
                None => Ok(false),
                Some(Value::Bool(b)) => Ok(*b),
                Some(_) => Err(FieldError::new("invalid_type", key, "expected true or false")),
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
                if !matches!(key.as_str(), "exclude_ids" | "exclude_payload" | "must_have") {
                    return Err(FieldError::new("unknown_field", format!("filter.{key}"), "unknown filter field"));
                }
            }
            if let Some(ids) = obj_field(f, "exclude_ids") {
                let arr = ids
                    .as_array()
                    .ok_or_else(|| FieldError::new("invalid_type", "filter.exclude_ids", "expected an array of ids"))?;
                for (i, id) in arr.iter().enumerate() {
                    let s = id.as_str().ok_or_else(|| {
                        FieldError::new("invalid_type", format!("filter.exclude_ids[{i}]"), "expected a string id")
                    })?;
                    filter.exclude_ids.push(s.to_string());
                }
            }
            if let Some(p) = obj_field(f, "exclude_payload") {
                let po = p.as_object().ok_or_else(|| {
                    FieldError::new("invalid_type", "filter.exclude_payload", "expected an object of field: value")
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

/// Cached unified embeddings of a collection.
struct Cache {
    embedder: Option<Arc<dyn Embedder>>,
    /// Refit the baseline statistics as the collection changes.
    refit: bool,
    fitted_rows: usize,
    segs: HashMap<u64, Arc<Vec<f32>>>,
    mem_epoch: u64,
    mem: Vec<f32>,
}

impl Cache {
    fn fresh(&self, s: &State) -> bool {
        let Some(e) = &self.embedder else { return false };
        if self.refit {
            let drift = (s.len() as f64 - self.fitted_rows as f64).abs();
            if self.fitted_rows == 0 || drift > REFIT_FRACTION * self.fitted_rows as f64 {
                return false;
            }
        }
        self.mem_epoch == s.mem_epoch
            && self.mem.len() == s.mem_rows() * e.dim()
            && s.segments.iter().all(|seg| self.segs.contains_key(&seg.id))
    }

    fn refresh(&mut self, schema: &Schema, s: &State) -> Result<(), EmbedError> {
        let stale_fit = self.refit && {
            let drift = (s.len() as f64 - self.fitted_rows as f64).abs();
            self.fitted_rows == 0 || drift > REFIT_FRACTION * self.fitted_rows as f64
        };
        if self.embedder.is_none() || stale_fit {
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
            let b = Baseline::fit(schema, &inputs);
            self.fitted_rows = b.fitted_rows;
            self.embedder = Some(Arc::new(b));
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
            if self.segs.contains_key(&seg.id) {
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

/// The query side of one collection.
pub struct QueryEngine {
    pub coll: Arc<Collection>,
    cache: RwLock<Cache>,
}

impl QueryEngine {
    pub fn new(coll: Arc<Collection>) -> QueryEngine {
        QueryEngine {
            coll,
            cache: RwLock::new(Cache {
                embedder: None,
                refit: true,
                fitted_rows: 0,
                segs: HashMap::new(),
                mem_epoch: 0,
                mem: Vec::new(),
            }),
        }
    }

    /// Use a fixed embedder (a trained projector) instead of the refitting baseline.
    pub fn set_embedder(&self, e: Option<Arc<dyn Embedder>>) {
        let mut c = self.cache.write();
        c.refit = e.is_none();
        c.embedder = e;
        c.fitted_rows = 0;
        c.segs.clear();
        c.mem.clear();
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

    /// The current embedder (fitting it if needed).
    pub fn embedder(&self) -> Result<Arc<dyn Embedder>, EmbedError> {
        let s = self.coll.read();
        let c = self.cache_for(&s)?;
        c.embedder
            .clone()
            .ok_or_else(|| EmbedError::Model("no embedder".into()))
    }

    /// Run a query.
    pub fn query(&self, q: &Query) -> Result<QueryResult, QueryError> {
        let t0 = Instant::now();
        let schema = self.coll.schema.clone();
        let s = self.coll.read();
        let cache = self.cache_for(&s)?;
        let Some(emb) = cache.embedder.clone() else {
            return Ok(QueryResult {
                hits: vec![],
                took_ms: 0.0,
                embedder: "none".into(),
                exact: true,
                scanned: 0,
            });
        };
        let qv: Vec<Option<&[f32]>> = q.vectors.iter().map(|v| v.as_deref()).collect();
        let mut qe = Vec::new();
        emb.embed_into(
            &[EmbedInput {
                vectors: &qv,
                predicates: q.predicates.as_deref(),
            }],
            &mut qe,
        )?;
        let dim = emb.dim();
        let excluded: HashSet<Loc> = q.filter.exclude_ids.iter().filter_map(|id| s.loc(id)).collect();
        let must = q.filter.must_have.as_deref();
        let passes_bits = |bits: &[u64]| {
            must.is_none_or(|m| m.iter().enumerate().all(|(i, w)| bits.get(i).copied().unwrap_or(0) & w == *w))
        };
        let mut cands: Vec<(f32, Loc)> = Vec::new();
        for (si, seg) in s.segments.iter().enumerate() {
            let Some(m) = cache.segs.get(&seg.id) else { continue };
            cands.reserve(seg.rows());
            // Score every row in one tight pass over the matrix, then apply the filters.
            let scores: Vec<f32> = m.chunks_exact(dim.max(1)).map(|row| dot(&qe, row)).collect();
            for (r, &score) in scores.iter().enumerate() {
                if !s.seg_row_live(si, r) || (must.is_some() && !passes_bits(seg.predicates(r))) {
                    continue;
                }
                let loc = Loc::Seg { seg: si as u32, row: r as u32 };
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
            if !passes_bits(row.predicates()) || excluded.contains(&loc) {
                continue;
            }
            if let Some(v) = cache.mem.get(i * dim..(i + 1) * dim) {
                cands.push((dot(&qe, v), loc));
            }
        }
        let scanned = cands.len();
        let hits = select_top(&s, &schema, cands, q);
        Ok(QueryResult {
            hits,
            took_ms: t0.elapsed().as_secs_f64() * 1e3,
            embedder: emb.name(),
            exact: true,
            scanned,
        })
    }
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
            if q
                .filter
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
