//! Ingest bodies: `{"experiences": [...]}` (JSON), one experience per line (NDJSON) or an Arrow
//! IPC stream (columns as in `data::columnar`). A batch is validated whole before anything is
//! written: every item or nothing.
//!
//! JSON and NDJSON bodies are read the fast way first ([`fast`]: rows in parallel, no path
//! tracking); a body that fails it is read again the tracked way, whose error names the field.

use std::fmt;

use serde::de::{DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::Deserializer;

use safeauto_storage::experience::{
    draft_tracked, validate, DecodeError, DraftSeed, ExperienceDraft,
};
use safeauto_storage::{Experience, FieldError, Schema};

use super::decode;
use crate::data::columnar;

mod fast;

/// Most experiences accepted in one batch.
pub const MAX_BATCH: usize = 200_000;

/// The JSON ingest body as sent.
struct IngestDraft {
    experiences: Option<Vec<ExperienceDraft>>,
    unknown: Vec<String>,
}

struct IngestSeed<'a>(&'a Schema);

impl<'de> DeserializeSeed<'de> for IngestSeed<'_> {
    type Value = IngestDraft;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<IngestDraft, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for IngestSeed<'_> {
    type Value = IngestDraft;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("{\"experiences\": [...]}")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<IngestDraft, A::Error> {
        let mut out = IngestDraft {
            experiences: None,
            unknown: vec![],
        };
        while let Some(key) = map.next_key::<String>()? {
            if key == "experiences" {
                out.experiences = Some(map.next_value_seed(ItemsSeed(self.0))?);
            } else {
                map.next_value::<IgnoredAny>()?;
                out.unknown.push(key);
            }
        }
        Ok(out)
    }
}

struct ItemsSeed<'a>(&'a Schema);

impl<'de> DeserializeSeed<'de> for ItemsSeed<'_> {
    type Value = Vec<ExperienceDraft>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Vec<ExperienceDraft>, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for ItemsSeed<'_> {
    type Value = Vec<ExperienceDraft>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of experiences")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<ExperienceDraft>, A::Error> {
        let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(MAX_BATCH));
        while let Some(d) = seq.next_element_seed(DraftSeed { schema: self.0 })? {
            out.push(d);
        }
        Ok(out)
    }
}

/// Validate drafts as one batch; errors name `experiences[i].field`.
pub fn validate_batch(
    drafts: Vec<ExperienceDraft>,
    schema: &Schema,
) -> Result<Vec<Experience>, FieldError> {
    validate_batch_at(drafts, schema, 0)
}

/// Validate drafts that are rows `first..` of a longer input (a file read batch by batch), so
/// errors name the row of the input.
pub fn validate_batch_at(
    drafts: Vec<ExperienceDraft>,
    schema: &Schema,
    first: usize,
) -> Result<Vec<Experience>, FieldError> {
    if drafts.len() > MAX_BATCH {
        return Err(too_large(drafts.len()));
    }
    let batch: Vec<Experience> = drafts
        .into_iter()
        .enumerate()
        .map(|(i, d)| validate(d, &format!("experiences[{}]", first + i), schema))
        .collect::<Result<_, _>>()?;
    reject_duplicate_ids(&batch, first)?;
    Ok(batch)
}

/// One id twice in a batch is refused: with last-wins, a batch of 2 would store 1 and the
/// client would never learn which of its two experiences it lost.
fn reject_duplicate_ids(batch: &[Experience], first: usize) -> Result<(), FieldError> {
    let mut seen = std::collections::HashMap::with_capacity(batch.len());
    for (i, e) in batch.iter().enumerate() {
        let i = first + i;
        if let Some(first) = seen.insert(e.id.as_str(), i) {
            return Err(FieldError::new(
                "duplicate_id",
                format!("experiences[{i}].id"),
                format!(
                    "id {:?} is at experiences[{first}] and experiences[{i}]; an id may appear once per batch",
                    e.id
                ),
            ));
        }
    }
    Ok(())
}

/// A JSON ingest body.
pub fn from_json(bytes: &[u8], schema: &Schema) -> Result<Vec<Experience>, FieldError> {
    if let Some(batch) = fast::json_rows(bytes).and_then(|rows| fast::batch(&rows, schema)) {
        return batch;
    }
    from_json_tracked(bytes, schema)
}

/// A JSON ingest body read with the path tracked: the reference for what is accepted, and what
/// names the field of an error.
fn from_json_tracked(bytes: &[u8], schema: &Schema) -> Result<Vec<Experience>, FieldError> {
    let body = decode::object_seed(IngestSeed(schema), bytes)?;
    if let Some(k) = body.unknown.first() {
        return Err(FieldError::new("unknown_field", k.clone(), "unknown field"));
    }
    let items = body
        .experiences
        .ok_or_else(|| FieldError::new("missing_field", "experiences", "required"))?;
    validate_batch(items, schema)
}

/// An NDJSON ingest body: one experience object per line (blank lines skipped).
pub fn from_ndjson(bytes: &[u8], schema: &Schema) -> Result<Vec<Experience>, FieldError> {
    if let Some(batch) = fast::ndjson_rows(bytes).and_then(|rows| fast::batch(&rows, schema)) {
        return batch;
    }
    from_ndjson_tracked(bytes, schema)
}

/// An NDJSON body read line by line with the path tracked.
fn from_ndjson_tracked(bytes: &[u8], schema: &Schema) -> Result<Vec<Experience>, FieldError> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| FieldError::new("malformed_json", "$", format!("body is not UTF-8: {e}")))?;
    let mut drafts = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let at = format!("experiences[{}]", drafts.len());
        match draft_tracked(line, &at, schema) {
            Ok(d) => drafts.push(d),
            Err(DecodeError::Syntax(e)) => {
                return Err(FieldError::new(
                    "malformed_json",
                    at,
                    format!("line {}: not valid JSON: {e}", ln + 1),
                ))
            }
            Err(DecodeError::Shape(f)) => return Err(f),
        }
    }
    validate_batch(drafts, schema)
}

fn too_large(n: usize) -> FieldError {
    FieldError::new(
        "batch_too_large",
        "experiences",
        format!("{n} experiences in one batch; the limit is {MAX_BATCH}"),
    )
}

/// An Arrow IPC stream ingest body: every record batch of the stream, decoded into drafts
/// (rows numbered across batches), then validated as one batch.
pub fn from_arrow(bytes: &[u8], schema: &Schema) -> Result<Vec<Experience>, FieldError> {
    let malformed = |e: arrow_schema::ArrowError| {
        FieldError::new(
            "malformed_arrow",
            "$",
            format!("body is not a complete Arrow IPC stream: {e}"),
        )
    };
    let reader = arrow_ipc::reader::StreamReader::try_new(std::io::Cursor::new(bytes), None)
        .map_err(malformed)?;
    let mut drafts = Vec::new();
    for batch in reader {
        let batch = batch.map_err(malformed)?;
        if drafts.len() + batch.num_rows() > MAX_BATCH {
            return Err(too_large(drafts.len() + batch.num_rows()));
        }
        let first = drafts.len();
        drafts.extend(columnar::drafts(&batch, schema, first)?);
    }
    validate_batch(drafts, schema)
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;
    use serde_json::{json, Value};

    use super::*;
    use crate::data::synth::{Synth, SynthConfig};

    fn schema() -> Schema {
        Schema::builtin("bddx").unwrap()
    }

    fn rows(n: usize, video: bool) -> Vec<Value> {
        Synth::new(SynthConfig {
            n,
            seed: 7,
            video,
            id_prefix: "t".into(),
        })
        .map(|r| r.to_json())
        .collect()
    }

    fn json_body(rows: &[Value]) -> Vec<u8> {
        json!({ "experiences": rows }).to_string().into_bytes()
    }

    fn ndjson_body(rows: &[Value]) -> Vec<u8> {
        rows.iter()
            .map(|r| format!("{r}\n"))
            .collect::<String>()
            .into_bytes()
    }

    /// Both bodies of `rows` give what the tracked path gives, bit for bit.
    fn same_as_tracked(rows: &[Value]) -> Result<Vec<Experience>, FieldError> {
        let s = schema();
        let (j, nd) = (json_body(rows), ndjson_body(rows));
        let got = from_json(&j, &s);
        assert_eq!(got, from_json_tracked(&j, &s));
        assert_eq!(from_ndjson(&nd, &s), from_ndjson_tracked(&nd, &s));
        // The two formats agree but for where a message says the error is (line and column).
        let named = |r: Result<Vec<Experience>, FieldError>| r.map_err(|e| (e.code, e.field));
        assert_eq!(named(from_ndjson(&nd, &s)), named(got.clone()));
        got
    }

    #[test]
    fn a_valid_batch_reads_the_same_as_the_tracked_path() {
        let batch = same_as_tracked(&rows(300, true)).unwrap();
        assert_eq!(batch.len(), 300);
        assert!(batch.iter().all(|e| e.vectors["video"].len() == 1024));
        // The bits of every number, not only their values (f32 `==` takes -0 for 0).
        let tracked = from_json_tracked(&json_body(&rows(300, true)), &schema()).unwrap();
        for (a, b) in batch.iter().zip(&tracked) {
            for (x, y) in a
                .vectors
                .values()
                .flatten()
                .zip(b.vectors.values().flatten())
            {
                assert_eq!(x.to_bits(), y.to_bits());
            }
        }
    }

    #[test]
    fn an_error_in_row_700_names_row_700() {
        let base = rows(1000, false);
        // (damage done to row 700, the field the error names, its code)
        type Edit = (fn(&mut Value), &'static str, &'static str);
        let edits: [Edit; 5] = [
            (
                |r| r["control"][17] = json!("NaN"),
                "experiences[700].control[17]",
                "invalid_type",
            ),
            (
                |r| r["control"][17] = json!(1e39),
                "experiences[700].control[17]",
                "non_finite",
            ),
            (
                |r| r["control"] = json!(vec![1.0; 27]),
                "experiences[700].control",
                "dimension_mismatch",
            ),
            (
                |r| r["predicates"] = json!(["Nope"]),
                "experiences[700].predicates[0]",
                "unknown_predicate",
            ),
            (
                |r| r["contrl"] = json!([]),
                "experiences[700].contrl",
                "unknown_field",
            ),
        ];
        for (edit, field, code) in edits {
            let mut rows = base.clone();
            edit(&mut rows[700]);
            let err = same_as_tracked(&rows).unwrap_err();
            assert_eq!((err.field.as_str(), err.code), (field, code));
        }
    }

    /// Random damage to a small body: the answer (experiences, or the error with its code, field
    /// and message) is the tracked path's, whichever way the body went.
    #[test]
    fn damaged_bodies_answer_as_the_tracked_path() {
        let s = schema();
        let mut rows = rows(4, false);
        rows[1]["video"] = json!(vec![0.5f32; 1024]);
        let bodies = [json_body(&rows), ndjson_body(&rows)];
        let alphabet = b"0123456789-+.eE,[]{}\": \nnulltrueNaN\\x";
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        let (mut accepted, mut refused) = (0, 0);
        for round in 0..3000 {
            let mut b = bodies[round % 2].clone();
            for _ in 0..rng.random_range(1..4) {
                let at = rng.random_range(0..b.len());
                let c = alphabet[rng.random_range(0..alphabet.len())];
                match rng.random_range(0..3) {
                    0 => b[at] = c,
                    1 => b.insert(at, c),
                    _ => {
                        b.remove(at);
                    }
                }
            }
            let (fast, tracked) = if round % 2 == 0 {
                (from_json(&b, &s), from_json_tracked(&b, &s))
            } else {
                (from_ndjson(&b, &s), from_ndjson_tracked(&b, &s))
            };
            assert_eq!(fast, tracked, "{}", String::from_utf8_lossy(&b));
            if fast.is_ok() {
                accepted += 1;
            } else {
                refused += 1;
            }
        }
        // Both outcomes were exercised.
        assert!(
            accepted > 100 && refused > 100,
            "{accepted} accepted, {refused} refused"
        );
    }
}
