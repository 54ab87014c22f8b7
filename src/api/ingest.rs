//! Ingest bodies: `{"experiences": [...]}` (JSON) or one experience per line (NDJSON). A batch
//! is validated whole before anything is written: every item or nothing.

use std::fmt;

use serde::de::{DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::Deserializer;

use safeauto_storage::experience::{
    draft_from_str, validate, DecodeError, DraftSeed, ExperienceDraft,
};
use safeauto_storage::{Experience, FieldError, Schema};

use super::decode;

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
    if drafts.len() > MAX_BATCH {
        return Err(FieldError::new(
            "batch_too_large",
            "experiences",
            format!(
                "{} experiences in one batch; the limit is {MAX_BATCH}",
                drafts.len()
            ),
        ));
    }
    let batch: Vec<Experience> = drafts
        .into_iter()
        .enumerate()
        .map(|(i, d)| validate(d, &format!("experiences[{i}]"), schema))
        .collect::<Result<_, _>>()?;
    reject_duplicate_ids(&batch)?;
    Ok(batch)
}

/// One id twice in a batch is refused: with last-wins, a batch of 2 would store 1 and the
/// client would never learn which of its two experiences it lost.
fn reject_duplicate_ids(batch: &[Experience]) -> Result<(), FieldError> {
    let mut seen = std::collections::HashMap::with_capacity(batch.len());
    for (i, e) in batch.iter().enumerate() {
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
    let text = std::str::from_utf8(bytes)
        .map_err(|e| FieldError::new("malformed_json", "$", format!("body is not UTF-8: {e}")))?;
    let mut drafts = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let at = format!("experiences[{}]", drafts.len());
        match draft_from_str(line, &at, schema) {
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
