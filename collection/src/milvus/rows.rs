//! Experiences as Milvus rows, filters as Milvus expressions, hits as the service's hits.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};

use serde_json::Value;

use safeauto_milvus::filter::{CmpOp, PathSeg};
use safeauto_milvus::{
    CollectionSpec, Expr, Field, Fields, Literal, Row, Scalar, ScalarKind, MAX_ARRAY, MAX_VARCHAR,
};
use safeauto_storage::experience::{join, predicate_names};
use safeauto_storage::{Experience, FieldError, Schema};

use crate::conventions::{parse_payload, Payload};
use crate::embedder::{Baseline, EmbedError, EmbedInput, Embedder};
use crate::search::filter::{Cond, Group, PayloadKey, Scalar as FilterScalar};
use crate::search::{Filter, Hit};

/// Where an experience's `text_embedding` rides in the Milvus payload (its dimension is free,
/// Milvus columns are not). Underscore keys are the service's, as `with_vectors` output.
pub(crate) const TEXT_EMBEDDING_KEY: &str = "_text_embedding";

/// Every stored field but the embedding: what re-embedding and `get` read.
pub(crate) const STORED: Fields = Fields {
    embedding: false,
    ..Fields::ALL
};

/// Milvus fields next to the modalities and scalars (id, embedding, predicates, payload, text,
/// has_text, lsn), against Milvus's limit of 64.
const FIXED_FIELDS: usize = 7;
const MAX_FIELDS: usize = 64;

/// Whether Milvus can hold collections of this schema; errors name the schema field.
pub(crate) fn check_schema(schema: &Schema, scalars: &[&str]) -> Result<(), FieldError> {
    let unsupported = |field: String, m: String| {
        FieldError::new("unsupported_by_backend", field, format!("milvus: {m}"))
    };
    for (name, m) in &schema.modalities {
        if m.dim > MAX_ARRAY {
            return Err(unsupported(
                format!("schema.modalities.{name}.dim"),
                format!(
                    "raw modalities are kept as float arrays of at most {MAX_ARRAY} values, {name} has {}",
                    m.dim
                ),
            ));
        }
    }
    if schema.predicates.len() > MAX_ARRAY {
        return Err(unsupported(
            "schema.predicates".into(),
            format!("at most {MAX_ARRAY} predicates"),
        ));
    }
    if FIXED_FIELDS + scalars.len() + schema.modalities.len() > MAX_FIELDS {
        return Err(unsupported(
            "schema.modalities".into(),
            format!(
                "at most {} modalities",
                MAX_FIELDS - FIXED_FIELDS - scalars.len()
            ),
        ));
    }
    Ok(())
}

/// The Milvus collection of one generation.
pub(crate) fn collection_spec(
    schema: &Schema,
    dim: usize,
    shards: u32,
    scalars: &[&str],
) -> CollectionSpec {
    let mut spec = CollectionSpec::new(dim, schema.predicates.len()).shards(shards);
    for s in scalars {
        spec = spec.scalar(
            *s,
            ScalarKind::VarChar {
                max_len: MAX_VARCHAR,
            },
        );
    }
    for (name, m) in &schema.modalities {
        spec = spec.raw(name.clone(), m.dim);
    }
    spec
}

fn bit_indices(bits: &[u64], n: usize) -> Vec<u16> {
    (0..n.min(usize::from(u16::MAX)))
        .filter(|i| {
            bits.get(i / 64)
                .is_some_and(|w| w & (1u64 << (i % 64)) != 0)
        })
        .map(|i| i as u16)
        .collect()
}

fn bits_of(indices: &[u16], schema: &Schema) -> Vec<u64> {
    let mut bits = vec![0u64; schema.predicate_words()];
    for &i in indices {
        if let Some(w) = bits.get_mut(usize::from(i) / 64) {
            *w |= 1u64 << (i % 64);
        }
    }
    bits
}

/// Experiences as an embedder's inputs, given to `f` (the embedded store builds the same ones
/// from its stored rows).
fn with_inputs<R>(schema: &Schema, exps: &[Experience], f: impl FnOnce(&[EmbedInput]) -> R) -> R {
    let vectors: Vec<Vec<Option<&[f32]>>> = exps
        .iter()
        .map(|e| {
            schema
                .modality_names()
                .map(|m| e.vectors.get(m).map(Vec::as_slice))
                .collect()
        })
        .collect();
    let inputs: Vec<EmbedInput> = exps
        .iter()
        .zip(&vectors)
        .map(|(e, v)| EmbedInput {
            vectors: v,
            predicates: Some(&e.predicates),
        })
        .collect();
    f(&inputs)
}

/// The unified embeddings of experiences (`exps.len() x dim`).
pub(crate) fn embed(
    emb: &dyn Embedder,
    schema: &Schema,
    exps: &[Experience],
) -> Result<Vec<f32>, EmbedError> {
    let mut out = Vec::with_capacity(exps.len() * emb.dim());
    with_inputs(schema, exps, |inputs| emb.embed_into(inputs, &mut out))?;
    Ok(out)
}

/// The baseline's statistics fitted on experiences.
pub(crate) fn fit_baseline(schema: &Schema, exps: &[Experience]) -> Baseline {
    with_inputs(schema, exps, |inputs| Baseline::fit(schema, inputs))
}

/// The next log sequence number: increasing within the process and across restarts (it starts
/// from the clock, in microseconds).
pub(crate) fn next_lsn(counter: &AtomicU64) -> u64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0);
    let mut prev = counter.load(Ordering::Relaxed);
    loop {
        let next = now.max(prev + 1);
        match counter.compare_exchange_weak(prev, next, Ordering::AcqRel, Ordering::Relaxed) {
            Ok(_) => return next,
            Err(p) => prev = p,
        }
    }
}

/// Rows of a validated batch with embeddings from `emb`; `lsns` gives each row's sequence
/// number. A row Milvus cannot hold (payload over 64 KiB, a reserved payload key) is a 400
/// naming `experiences[i]`, before anything is sent.
pub(crate) fn to_rows(
    batch: &[Experience],
    emb: &dyn Embedder,
    schema: &Schema,
    spec: &CollectionSpec,
    mut lsns: impl FnMut(usize) -> u64,
) -> Result<Vec<Row>, crate::error::CollectionError> {
    let flat = embed(emb, schema, batch).map_err(crate::search::SearchError::from)?;
    let dim = emb.dim().max(1);
    batch
        .iter()
        .zip(flat.chunks_exact(dim))
        .enumerate()
        .map(|(i, (e, v))| {
            let at = format!("experiences[{i}]");
            let row = to_row(e, v.to_vec(), spec, lsns(i), &at)?;
            row.validate(spec).map_err(|err| {
                FieldError::new("unsupported_by_backend", at.clone(), err.to_string())
            })?;
            Ok(row)
        })
        .collect()
}

fn to_row(
    e: &Experience,
    embedding: Vec<f32>,
    spec: &CollectionSpec,
    lsn: u64,
    at: &str,
) -> Result<Row, FieldError> {
    let mut payload = parse_payload(&e.payload);
    if payload.contains_key(TEXT_EMBEDDING_KEY) {
        return Err(FieldError::new(
            "unsupported_by_backend",
            join(&join(at, "payload"), TEXT_EMBEDDING_KEY),
            format!("milvus: the payload key {TEXT_EMBEDDING_KEY:?} is reserved"),
        ));
    }
    let scalars = spec
        .scalars
        .iter()
        .map(|s| {
            let v = payload.get(&s.name).and_then(Value::as_str).unwrap_or("");
            (s.name.clone(), Scalar::Str(v.to_string()))
        })
        .collect();
    if let Some(t) = &e.text_embedding {
        payload.insert(TEXT_EMBEDDING_KEY.into(), Value::from(t.clone()));
    }
    let mut row = Row::new(e.id.clone(), embedding);
    row.predicates = bit_indices(&e.predicates, spec.predicates);
    row.scalars = scalars;
    row.payload = Value::Object(payload);
    row.text = e.text.clone();
    row.raw = e.vectors.clone();
    row.lsn = lsn;
    Ok(row)
}

/// The payload of a stored row without the service's own keys, and its text embedding.
fn split_payload(v: Value) -> (Payload, Option<Vec<f32>>) {
    let mut payload = match v {
        Value::Object(m) => m,
        _ => Payload::new(),
    };
    let te = payload
        .remove(TEXT_EMBEDDING_KEY)
        .and_then(|t| serde_json::from_value(t).ok());
    (payload, te)
}

/// A stored row as the experience that was written.
pub(crate) fn to_experience(row: Row, schema: &Schema) -> Experience {
    let (payload, text_embedding) = split_payload(row.payload);
    Experience {
        id: row.id,
        vectors: row
            .raw
            .into_iter()
            .filter(|(m, _)| schema.modalities.contains_key(m))
            .collect(),
        predicates: bits_of(&row.predicates, schema),
        text: row.text,
        text_embedding,
        payload: Value::Object(payload).to_string(),
    }
}

/// A search hit as the service reports it.
pub(crate) fn to_hit(h: safeauto_milvus::Hit, schema: &Schema, with_vectors: bool) -> Hit {
    let (payload, _) = split_payload(h.row.payload);
    let bits = bits_of(&h.row.predicates, schema);
    Hit {
        id: h.id,
        score: h.score,
        predicates: predicate_names(&bits, schema),
        payload,
        vectors: with_vectors.then(|| {
            h.row
                .raw
                .into_iter()
                .filter(|(m, _)| schema.modalities.contains_key(m))
                .collect::<BTreeMap<_, _>>()
        }),
    }
}

/// A query's filter as a Milvus expression. Errors are 400s naming the filter field under `at`
/// (`queries[3]` in a batch): a payload value Milvus cannot compare (null, arrays, objects) or a
/// key it cannot address.
pub(crate) fn filter_expr(f: &Filter, spec: &CollectionSpec, at: &str) -> Result<Expr, FieldError> {
    let mut e = Expr::All;
    if let Some(g) = f.cond.as_ref().filter(|g| !g.is_empty()) {
        e = e.and(group_expr(g, spec, &join(at, "filter"))?);
    }
    if !f.exclude_ids.is_empty() {
        e = e.and(Expr::exclude_ids(&f.exclude_ids));
    }
    if let Some(bits) = &f.must_have {
        let need = bit_indices(bits, spec.predicates);
        if !need.is_empty() {
            e = e.and(Expr::HasAll(need));
        }
    }
    for (key, value) in &f.exclude_payload {
        let field = join(at, &format!("filter.exclude_payload.{key}"));
        let unsupported = |m: String| {
            FieldError::new("unsupported_filter", field.clone(), format!("milvus: {m}"))
        };
        // The scalar copy holds "" where the payload has no string, so only a non-empty string
        // may use it; everything else compares the payload itself.
        let same = match value {
            Value::String(s) if !s.is_empty() && spec.scalars.iter().any(|c| c.name == *key) => {
                Expr::eq(Field::scalar(key.clone()), s.as_str())
            }
            v => Expr::eq(
                Field::Payload(vec![PathSeg::Key(key.clone())]),
                Literal::from_json(v).map_err(|err| unsupported(err.to_string()))?,
            ),
        };
        // `payload["k"] != v` is true where the key is missing: such rows stay, as embedded.
        e = e.and(same.not());
        e.render(spec).map_err(|err| unsupported(err.to_string()))?;
    }
    e.render(spec).map_err(|err| {
        FieldError::new("unsupported_filter", join(at, "filter"), err.to_string())
    })?;
    Ok(e)
}

/// A `must` / `should` / `must_not` group as a Milvus expression, read as the embedded store reads
/// it (`search::filter`). Each condition is rendered on its own first, so an error names it
/// (`filter.must[2]`).
fn group_expr(g: &Group, spec: &CollectionSpec, at: &str) -> Result<Expr, FieldError> {
    let list = |conds: &[Cond], name: &str| -> Result<Vec<Expr>, FieldError> {
        conds
            .iter()
            .enumerate()
            .map(|(i, c)| cond_expr(c, spec, &join(at, &format!("{name}[{i}]"))))
            .collect()
    };
    let mut parts = list(&g.must, "must")?;
    if !g.should.is_empty() {
        parts.push(Expr::Or(list(&g.should, "should")?));
    }
    // Milvus makes a comparison on a key a row lacks false, so `not` keeps such rows, as a
    // payload scan does.
    parts.extend(list(&g.must_not, "must_not")?.into_iter().map(Expr::not));
    Ok(Expr::And(parts))
}

fn scalar_literal(s: &FilterScalar) -> Literal {
    match s {
        FilterScalar::Keyword(k) => Literal::Str(k.clone()),
        FilterScalar::Integer(i) => Literal::Int(*i),
        FilterScalar::Bool(b) => Literal::Bool(*b),
    }
}

fn cond_expr(c: &Cond, spec: &CollectionSpec, at: &str) -> Result<Expr, FieldError> {
    let path = |key: &PayloadKey| {
        Field::Payload(key.path.iter().map(|k| PathSeg::Key(k.clone())).collect())
    };
    let e = match c {
        Cond::Group(g) => return group_expr(g, spec, at),
        // The value itself, or (an array field) one of its elements.
        Cond::Match { key, value } => {
            let lit = scalar_literal(value);
            Expr::Or(vec![
                Expr::eq(path(key), lit.clone()),
                Expr::JsonContains(path(key), lit),
            ])
        }
        Cond::MatchAny { key, any } => {
            let lits: Vec<Literal> = any.iter().map(scalar_literal).collect();
            Expr::Or(vec![
                Expr::In(path(key), lits.clone()),
                Expr::JsonContainsAny(path(key), lits),
            ])
        }
        Cond::Range { key, bounds } => {
            let mut parts = Vec::new();
            for (op, b) in [
                (CmpOp::Gt, bounds.gt),
                (CmpOp::Ge, bounds.gte),
                (CmpOp::Lt, bounds.lt),
                (CmpOp::Le, bounds.lte),
            ] {
                if let Some(x) = b {
                    parts.push(Expr::Cmp(path(key), op, Literal::Float(x)));
                }
            }
            Expr::And(parts)
        }
        Cond::Predicate { bits, .. } => Expr::HasAll(bit_indices(bits, spec.predicates)),
        Cond::HasId(ids) => {
            let mut ids: Vec<&String> = ids.iter().collect();
            ids.sort();
            Expr::has_id(&ids)
        }
    };
    e.render(spec)
        .map_err(|err| FieldError::new("unsupported_filter", at, format!("milvus: {err}")))?;
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn bddx() -> Schema {
        Schema::builtin("bddx").unwrap()
    }

    fn exp(payload: Value, te: Option<Vec<f32>>) -> Experience {
        let s = bddx();
        let mut e = safeauto_storage::experience::parse_experience(
            &json!({"id": "e1", "control": vec![0.5; 28], "predicates": ["HCSStop", "StopSign"],
                    "text": "t", "payload": payload}),
            "",
            &s,
        )
        .unwrap();
        e.text_embedding = te;
        e
    }

    #[test]
    fn an_experience_survives_the_row_round_trip() {
        let s = bddx();
        let spec = collection_spec(&s, 4, 1, &["video_id"]);
        let e = exp(json!({"video_id": "v1", "n": 2}), Some(vec![0.25, -1.0]));
        let row = to_row(&e, vec![0.0; 4], &spec, 7, "experiences[0]").unwrap();
        assert_eq!(row.scalars["video_id"], Scalar::Str("v1".into()));
        assert_eq!(row.raw["control"].len(), 28);
        row.validate(&spec).unwrap();
        assert_eq!(to_experience(row, &s), e);
    }

    #[test]
    fn the_reserved_payload_key_is_refused_with_its_path() {
        let s = bddx();
        let spec = collection_spec(&s, 4, 1, &[]);
        let e = exp(json!({"_text_embedding": [1]}), None);
        let err = to_row(&e, vec![0.0; 4], &spec, 1, "experiences[3]").unwrap_err();
        assert_eq!(err.field, "experiences[3].payload._text_embedding");
    }

    #[test]
    fn filters_use_the_scalar_copy_only_for_non_empty_strings() {
        let s = bddx();
        let spec = collection_spec(&s, 4, 1, &["video_id"]);
        let f = |k: &str, v: Value| Filter {
            exclude_payload: vec![(k.to_string(), v)],
            ..Filter::default()
        };
        let r = |f: &Filter| filter_expr(f, &spec, "").unwrap().render(&spec).unwrap();
        assert!(r(&f("video_id", json!("v\" or 1==1"))).contains("s_video_id"));
        assert!(r(&f("video_id", json!(""))).contains("payload[\"video_id\"]"));
        assert!(r(&f("video_id", json!(3))).contains("payload[\"video_id\"]"));
        let err = filter_expr(&f("video_id", json!(null)), &spec, "queries[2]").unwrap_err();
        assert_eq!(
            (err.code, err.field.as_str()),
            (
                "unsupported_filter",
                "queries[2].filter.exclude_payload.video_id"
            )
        );
        let err = filter_expr(&f("a\"b", json!(1)), &spec, "").unwrap_err();
        assert_eq!(err.field, "filter.exclude_payload.a\"b");
    }

    #[test]
    fn schemas_milvus_cannot_hold_are_refused() {
        let s = Schema::from_value(
            json!({"name": "big", "modalities": {"x": {"dim": 5000, "required": true}}}),
        )
        .unwrap();
        let err = check_schema(&s, &[]).unwrap_err();
        assert_eq!(err.field, "schema.modalities.x.dim");
        check_schema(&bddx(), &["video_id"]).unwrap();
    }
}
