//! Top-K search over a collection's unified embeddings: the query, its filter, the answer.
//!
//! Each collection keeps a cache of unified embeddings ([`cache`]): one matrix per immutable
//! segment (computed once) and one for the memory tail (extended as rows arrive), so a query
//! costs one pass of dot products over live rows ([`scan`]). The baseline embedder's statistics
//! are refitted when the collection has grown or shrunk by more than [`REFIT_FRACTION`] since
//! the last fit; between refits new experiences are embedded with the current statistics. With an
//! index generation, the cache holds only the unindexed tail.

pub(crate) mod cache;
pub mod filter;
pub mod payload_index;
pub(crate) mod scan;
pub(crate) mod tail_index;

use std::collections::BTreeMap;

use serde::Serialize;
use serde_json::Value;

use safeauto_storage::{Experience, FieldError, Schema};

use crate::conventions::Payload;
use crate::embedder::EmbedError;

pub const REFIT_FRACTION: f64 = 0.2;
/// Most hits one query may ask for.
pub const MAX_K: usize = 10_000;
/// Default HNSW beam width when a query names none.
pub const DEFAULT_EF: usize = 64;

/// Which rows a query may return.
#[derive(Debug, Clone, Default)]
pub struct Filter {
    pub exclude_ids: Vec<String>,
    /// Drop hits whose payload field equals the value.
    pub exclude_payload: Vec<(String, Value)>,
    /// Predicate bits every hit must have.
    pub must_have: Option<Vec<u64>>,
    /// The general `must` / `should` / `must_not` conditions, if any.
    pub cond: Option<filter::Group>,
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
    pub payload: Payload,
    /// The stored modality vectors, when the query asked `with_vectors`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vectors: Option<BTreeMap<String, Vec<f32>>>,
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
    /// How the query's general filter was evaluated (absent without one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub filter: Option<FilterReport>,
}

/// How a query's general filter was evaluated.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct FilterReport {
    /// Fields the filter compares that no payload index answered (`payload.weather`): their
    /// conditions read every candidate row's payload. Rows written after the index generation
    /// (and every row without one) are always checked row by row.
    pub unindexed_fields: Vec<String>,
}

impl QueryResult {
    pub(crate) fn empty() -> QueryResult {
        QueryResult {
            hits: vec![],
            took_ms: 0.0,
            embedder: "none".into(),
            exact: true,
            scanned: 0,
            answered: Answered::Scan,
            generation: None,
            filter: None,
        }
    }
}

impl Query {
    /// A query for experiences like `e`: its vectors and predicates, the top `k`, no filter.
    pub fn like(e: &Experience, schema: &Schema, k: usize) -> Query {
        Query {
            vectors: schema
                .modality_names()
                .map(|m| e.vectors.get(m).cloned())
                .collect(),
            predicates: Some(e.predicates.clone()),
            k,
            exact: false,
            ef: None,
            filter: Filter::default(),
            with_vectors: false,
        }
    }
}

impl Filter {
    pub fn is_empty(&self) -> bool {
        self.exclude_ids.is_empty()
            && self.exclude_payload.is_empty()
            && self.must_have.is_none()
            && self.cond.as_ref().is_none_or(filter::Group::is_empty)
    }
}

/// Why a search failed.
#[derive(Debug, thiserror::Error)]
pub enum SearchError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error("embedding the query failed")]
    Embed(#[from] EmbedError),
    #[error("index search failed")]
    Index(#[source] safeauto_index::IndexError),
    /// The batch was stopped at its deadline after `done` of its queries.
    #[error("the deadline passed after {done} of {total} queries")]
    DeadlineExceeded { done: usize, total: usize },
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
    /// A Milvus search (HNSW; `exact` queries search it with a wide beam).
    Milvus,
}
