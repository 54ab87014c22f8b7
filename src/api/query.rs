//! Query bodies (`POST .../query`, `.../query/batch`) and their answers.

use std::fmt;

use serde::de::{DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize};
use serde_json::{Map, Value};

use safeauto_collection::search::{FilterReport, MAX_K};
use safeauto_collection::{Answered, Filter, Query, QueryResult};
use safeauto_storage::experience::{check_vector, join, predicate_bits};
use safeauto_storage::{FieldError, Schema};

use super::decode::{self, int_or, IntParam};
use super::filter::{ConditionBody, GroupBody};

/// Most queries in one batch request.
pub const MAX_BATCH_QUERIES: usize = 10_000;
/// Largest HNSW beam a query may ask for.
pub const MAX_EF: u64 = 100_000;
/// Most hits one batch request may ask for in all (the sum of its queries' `k`): each hit
/// carries its payload, so this bounds the answer's memory.
pub const MAX_BATCH_HITS: usize = 50_000;
/// Most ids in `filter.exclude_ids`.
pub const MAX_EXCLUDE_IDS: usize = 10_000;
/// Most fields in `filter.exclude_payload`.
pub const MAX_EXCLUDE_PAYLOAD: usize = 64;
/// Most names in `predicates` or `filter.must_have`.
pub const MAX_PREDICATE_NAMES: usize = 1_024;

fn at_most(field: String, len: usize, max: usize) -> Result<(), FieldError> {
    if len > max {
        return Err(FieldError::new(
            "too_many",
            field,
            format!("{len} entries; at most {max}"),
        ));
    }
    Ok(())
}

/// The filter of a query: which rows it may return.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilterBody {
    pub exclude_ids: Option<Vec<String>>,
    /// Drop hits whose payload field equals the value.
    pub exclude_payload: Option<Map<String, Value>>,
    /// Predicates every hit must have.
    pub must_have: Option<Vec<String>>,
    /// Conditions every hit meets (see [`super::filter`]).
    pub must: Option<Vec<ConditionBody>>,
    /// Conditions of which every hit meets at least one.
    pub should: Option<Vec<ConditionBody>>,
    /// Conditions no hit meets.
    pub must_not: Option<Vec<ConditionBody>>,
}

impl FilterBody {
    /// Check the filter's limits and predicate names; `at` is the filter's own JSON path
    /// (`filter`, `queries[3].filter`).
    pub fn into_filter(self, schema: &Schema, path: &str) -> Result<Filter, FieldError> {
        let at = |f: &str| join(path, f);
        at_most(
            at("exclude_ids"),
            self.exclude_ids.as_ref().map_or(0, Vec::len),
            MAX_EXCLUDE_IDS,
        )?;
        at_most(
            at("exclude_payload"),
            self.exclude_payload.as_ref().map_or(0, Map::len),
            MAX_EXCLUDE_PAYLOAD,
        )?;
        at_most(
            at("must_have"),
            self.must_have.as_ref().map_or(0, Vec::len),
            MAX_PREDICATE_NAMES,
        )?;
        let must_have = self
            .must_have
            .as_deref()
            .map(|m| predicate_bits(m, &at("must_have"), schema))
            .transpose()?;
        Ok(Filter {
            exclude_ids: self.exclude_ids.unwrap_or_default(),
            exclude_payload: self
                .exclude_payload
                .unwrap_or_default()
                .into_iter()
                .collect(),
            must_have,
            cond: super::filter::convert(
                GroupBody {
                    must: self.must.as_deref(),
                    should: self.should.as_deref(),
                    must_not: self.must_not.as_deref(),
                },
                path,
                schema,
            )?,
        })
    }
}

/// A query as sent: modality vectors under the schema's modality names, plus the fixed fields.
#[derive(Debug, Clone, Default)]
pub struct QueryBody {
    pub vectors: Vec<(String, Option<Vec<f32>>)>,
    pub predicates: Option<Vec<String>>,
    pub k: Option<IntParam>,
    pub exact: Option<bool>,
    pub ef: Option<IntParam>,
    pub filter: Option<FilterBody>,
    pub with_vectors: Option<bool>,
    pub unknown: Vec<String>,
}

/// Deserialises a query for a schema.
#[derive(Clone, Copy)]
pub struct QuerySeed<'a>(pub &'a Schema);

impl<'de> DeserializeSeed<'de> for QuerySeed<'_> {
    type Value = QueryBody;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<QueryBody, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for QuerySeed<'_> {
    type Value = QueryBody;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a query object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<QueryBody, A::Error> {
        let mut q = QueryBody::default();
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                "predicates" => q.predicates = map.next_value()?,
                "k" => q.k = map.next_value()?,
                "exact" => q.exact = map.next_value()?,
                "ef" => q.ef = map.next_value()?,
                "filter" => q.filter = map.next_value()?,
                "with_vectors" => q.with_vectors = map.next_value()?,
                m if self.0.modalities.contains_key(m) => {
                    let v = map.next_value()?;
                    q.vectors.push((key, v));
                }
                _ => {
                    map.next_value::<IgnoredAny>()?;
                    q.unknown.push(key);
                }
            }
        }
        Ok(q)
    }
}

impl QueryBody {
    /// Check the query against the schema; `prefix` is its JSON path (`queries[3]` in a batch,
    /// empty for a single query).
    pub fn into_query(self, schema: &Schema, prefix: &str) -> Result<Query, FieldError> {
        let at = |f: &str| join(prefix, f);
        if let Some(k) = self.unknown.first() {
            return Err(FieldError::new(
                "unknown_field",
                at(k),
                "unknown query field",
            ));
        }
        let mut given: std::collections::BTreeMap<String, Option<Vec<f32>>> =
            self.vectors.into_iter().collect();
        let mut vectors = Vec::with_capacity(schema.modalities.len());
        for (name, spec) in &schema.modalities {
            let v = given.remove(name).flatten();
            if let Some(v) = &v {
                check_vector(v, &at(name), Some(spec.dim))?;
            }
            vectors.push(v);
        }
        if let Some(p) = &self.predicates {
            at_most(at("predicates"), p.len(), MAX_PREDICATE_NAMES)?;
        }
        let filter = self
            .filter
            .map(|f| f.into_filter(schema, &at("filter")))
            .transpose()?
            .unwrap_or_default();
        let predicates = self
            .predicates
            .as_deref()
            .map(|p| predicate_bits(p, &at("predicates"), schema))
            .transpose()?;
        if vectors.iter().all(Option::is_none) && predicates.is_none() {
            return Err(FieldError::new(
                "empty_query",
                if prefix.is_empty() { "$" } else { prefix },
                format!(
                    "a query needs at least one of {:?} or predicates",
                    schema.modality_names().collect::<Vec<_>>()
                ),
            ));
        }
        let k = int_or(&self.k, &at("k"), 10, 1, MAX_K as u64)? as usize;
        let ef = self
            .ef
            .as_ref()
            .map(|p| p.check(&at("ef"), 1, MAX_EF))
            .transpose()?
            .map(|e| e as usize);
        Ok(Query {
            vectors,
            predicates,
            k,
            exact: self.exact.unwrap_or(false),
            ef,
            filter,
            with_vectors: self.with_vectors.unwrap_or(false),
        })
    }
}

/// `POST .../query`.
pub fn parse(bytes: &[u8], schema: &Schema) -> Result<Query, FieldError> {
    decode::object_seed(QuerySeed(schema), bytes)?.into_query(schema, "")
}

struct BatchSeed<'a>(&'a Schema);

impl<'de> DeserializeSeed<'de> for BatchSeed<'_> {
    type Value = (Option<Vec<QueryBody>>, Vec<String>);
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for BatchSeed<'_> {
    type Value = (Option<Vec<QueryBody>>, Vec<String>);

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("{\"queries\": [...]}")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let (mut queries, mut unknown) = (None, Vec::new());
        while let Some(key) = map.next_key::<String>()? {
            if key == "queries" {
                queries = Some(map.next_value_seed(QueriesSeed(self.0))?);
            } else {
                map.next_value::<IgnoredAny>()?;
                unknown.push(key);
            }
        }
        Ok((queries, unknown))
    }
}

struct QueriesSeed<'a>(&'a Schema);

impl<'de> DeserializeSeed<'de> for QueriesSeed<'_> {
    type Value = Vec<QueryBody>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Vec<QueryBody>, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for QueriesSeed<'_> {
    type Value = Vec<QueryBody>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of queries")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<QueryBody>, A::Error> {
        let mut out = Vec::new();
        while let Some(q) = seq.next_element_seed(QuerySeed(self.0))? {
            out.push(q);
        }
        Ok(out)
    }
}

/// `POST .../query/batch`: `{"queries": [...]}`; errors name `queries[i].field`.
pub fn parse_batch(bytes: &[u8], schema: &Schema) -> Result<Vec<Query>, FieldError> {
    let (queries, unknown) = decode::object_seed(BatchSeed(schema), bytes)?;
    if let Some(k) = unknown.first() {
        return Err(FieldError::new("unknown_field", k.clone(), "unknown field"));
    }
    let queries = queries.ok_or_else(|| {
        FieldError::new("missing_field", "queries", "expected {\"queries\": [...]}")
    })?;
    if queries.len() > MAX_BATCH_QUERIES {
        return Err(FieldError::new(
            "batch_too_large",
            "queries",
            format!("at most {MAX_BATCH_QUERIES} queries per batch"),
        ));
    }
    let queries: Vec<Query> = queries
        .into_iter()
        .enumerate()
        .map(|(i, q)| q.into_query(schema, &format!("queries[{i}]")))
        .collect::<Result<_, _>>()?;
    let hits: usize = queries.iter().map(|q| q.k).sum();
    if hits > MAX_BATCH_HITS {
        return Err(FieldError::new(
            "batch_too_large",
            "queries",
            format!(
                "{} queries ask for {hits} hits in all (the sum of k); at most {MAX_BATCH_HITS} per batch",
                queries.len()
            ),
        ));
    }
    Ok(queries)
}

/// One hit as the API returns it; with `with_vectors`, the stored vectors ride in the payload
/// as `_<modality>`.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct HitOut {
    pub id: String,
    /// Cosine similarity of the unified embeddings.
    pub score: f32,
    pub predicates: Vec<String>,
    /// The experience's payload (free JSON).
    #[schema(value_type = Object)]
    pub payload: Map<String, Value>,
}

/// A query's answer as the API returns it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct QueryResponse {
    pub hits: Vec<HitOut>,
    pub took_ms: f64,
    /// The embedder that scored the query (`baseline` or a trained model id).
    pub embedder: String,
    /// Whether the answer is exact.
    pub exact: bool,
    /// Rows scored.
    pub scanned: usize,
    /// How it was answered: `scan`, `index`, `index_exact` or `milvus`.
    #[schema(value_type = String)]
    pub answered: Answered,
    /// The index generation that answered, if any.
    pub generation: Option<u64>,
    /// How the general filter was evaluated (only with `must` / `should` / `must_not`).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<crate::api::doc_schemas::FilterReportDoc>)]
    pub filter: Option<FilterReport>,
}

impl From<QueryResult> for QueryResponse {
    fn from(r: QueryResult) -> Self {
        QueryResponse {
            hits: r
                .hits
                .into_iter()
                .map(|h| {
                    let mut payload = h.payload;
                    for (m, v) in h.vectors.into_iter().flatten() {
                        payload.insert(format!("_{m}"), Value::from(v));
                    }
                    HitOut {
                        id: h.id,
                        score: h.score,
                        predicates: h.predicates,
                        payload,
                    }
                })
                .collect(),
            took_ms: r.took_ms,
            embedder: r.embedder,
            exact: r.exact,
            scanned: r.scanned,
            answered: r.answered,
            generation: r.generation,
            filter: r.filter,
        }
    }
}

/// The batch answer.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct BatchResponse {
    pub results: Vec<QueryResponse>,
    pub took_ms: f64,
}
