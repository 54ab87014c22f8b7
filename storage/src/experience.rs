//! Experiences as the service accepts them, and their validation against a schema.
//!
//! A client's experience is first deserialised into an [`ExperienceDraft`] (typed, but not yet
//! checked against the schema: the modality keys of an experience object are the schema's
//! modality names, so the deserialiser is a [`DraftSeed`] that carries the schema), then
//! [`validate`]d into an [`Experience`]. Structural errors (a string where a number belongs) come
//! from serde with the path `serde_path_to_error` tracked; semantic ones (dimensions, predicate
//! names, finite values, id rules) are checked by hand. Both name the exact field
//! (`experiences[3].control[5]`).
//!
//! Tracking the path costs on every element, so text is first read without it
//! ([`draft_fast`]); the tracked parse runs only where that fails, to name the field.

use std::collections::BTreeMap;
use std::fmt;

use serde::de::{DeserializeSeed, IgnoredAny, MapAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize};
use serde_json::{Map, Value};

use crate::schema::{Schema, MAX_DIM};

/// Longest accepted experience id, in bytes.
pub const MAX_ID_LEN: usize = 512;

/// A validated experience. Predicates are a packed bitset in schema order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Experience {
    pub id: String,
    /// Present modalities only, keyed by modality name.
    pub vectors: BTreeMap<String, Vec<f32>>,
    pub predicates: Vec<u64>,
    pub text: Option<String>,
    pub text_embedding: Option<Vec<f32>>,
    /// The payload as JSON text (bincode cannot carry `serde_json::Value`).
    pub payload: String,
}

/// What is wrong with an input, and where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    /// Machine-readable code, e.g. `dimension_mismatch`.
    pub code: &'static str,
    /// JSON path of the offending field, e.g. `experiences[3].control`.
    pub field: String,
    pub message: String,
}

impl FieldError {
    pub fn new(code: &'static str, field: impl Into<String>, message: impl Into<String>) -> Self {
        FieldError {
            code,
            field: field.into(),
            message: message.into(),
        }
    }

    /// The same error one level down: `field` becomes `prefix.field` (`prefix` alone for the
    /// root, `$`).
    pub fn under(mut self, prefix: &str) -> FieldError {
        self.field = if self.field == "$" {
            prefix.to_string()
        } else if self.field.starts_with('[') {
            format!("{prefix}{}", self.field)
        } else {
            join(prefix, &self.field)
        };
        self
    }
}

/// `prefix.name`, or `name` at the root.
pub fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() || prefix == "$" {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// Why a JSON body could not be deserialised.
#[derive(Debug)]
pub enum DecodeError {
    /// Not JSON at all (or truncated, nested too deep, a number out of range).
    Syntax(serde_json::Error),
    /// Valid JSON of the wrong shape, named by field.
    Shape(FieldError),
}

impl DecodeError {
    /// Map a deserialisation failure; `prefix` is the JSON path of the deserialised value.
    pub fn from_serde(e: serde_path_to_error::Error<serde_json::Error>, prefix: &str) -> Self {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if inner.classify() != serde_json::error::Category::Data {
            return DecodeError::Syntax(inner);
        }
        let here = if path == "." {
            prefix.to_string()
        } else if path.starts_with('[') {
            format!("{prefix}{path}")
        } else {
            join(prefix, &path)
        };
        let msg = inner.to_string();
        // serde names a missing field in its message only; the path stops at its parent.
        let (code, field) = if let Some(name) = quoted(&msg, "missing field `") {
            ("missing_field", join(&here, name))
        } else if msg.starts_with("unknown field `") {
            ("unknown_field", here)
        } else if msg.starts_with("invalid type") || msg.starts_with("invalid length") {
            ("invalid_type", here)
        } else {
            ("invalid_value", here)
        };
        let field = if field.is_empty() { "$".into() } else { field };
        DecodeError::Shape(FieldError::new(code, field, msg))
    }
}

fn quoted<'a>(msg: &'a str, start: &str) -> Option<&'a str> {
    let rest = msg.strip_prefix(start)?;
    rest.get(..rest.find('`')?)
}

/// Check a vector: exactly `dim` finite numbers (`dim = None`: any length in 1..=[`MAX_DIM`]).
pub fn check_vector(v: &[f32], field: &str, dim: Option<usize>) -> Result<(), FieldError> {
    match dim {
        Some(d) if v.len() != d => {
            return Err(FieldError::new(
                "dimension_mismatch",
                field,
                format!("expected {d} numbers, got {}", v.len()),
            ))
        }
        None if v.is_empty() || v.len() > MAX_DIM => {
            return Err(FieldError::new(
                "dimension_mismatch",
                field,
                format!("expected 1..={MAX_DIM} numbers, got {}", v.len()),
            ))
        }
        _ => {}
    }
    // Numbers beyond f32's range became infinite when they were read: reject them like NaN/inf.
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(FieldError::new(
            "non_finite",
            format!("{field}[{i}]"),
            "the number is not a finite 32-bit float",
        ));
    }
    Ok(())
}

/// Predicate names -> a bitset, rejecting names the schema does not know (errors name
/// `field[i]`).
pub fn predicate_bits(
    names: &[String],
    field: &str,
    schema: &Schema,
) -> Result<Vec<u64>, FieldError> {
    let mut bits = vec![0u64; schema.predicate_words()];
    for (i, name) in names.iter().enumerate() {
        let idx = schema.predicate_index(name).ok_or_else(|| {
            FieldError::new(
                "unknown_predicate",
                format!("{field}[{i}]"),
                format!("unknown predicate {name:?} for schema {:?}", schema.name),
            )
        })?;
        bits[idx / 64] |= 1u64 << (idx % 64);
    }
    Ok(bits)
}

/// Names of the set bits, in schema order.
pub fn predicate_names(bits: &[u64], schema: &Schema) -> Vec<String> {
    schema
        .predicates
        .iter()
        .enumerate()
        .filter(|(i, _)| {
            bits.get(i / 64)
                .is_some_and(|w| w & (1u64 << (i % 64)) != 0)
        })
        .map(|(_, n)| n.clone())
        .collect()
}

/// Check an experience id: 1..=[`MAX_ID_LEN`] bytes, no control characters.
pub fn check_id(id: &str, field: &str) -> Result<(), FieldError> {
    if id.is_empty() || id.len() > MAX_ID_LEN {
        return Err(FieldError::new(
            "invalid_id",
            field,
            format!("id must be 1..={MAX_ID_LEN} bytes, got {}", id.len()),
        ));
    }
    if id.chars().any(char::is_control) {
        return Err(FieldError::new(
            "invalid_id",
            field,
            "id must not contain control characters",
        ));
    }
    Ok(())
}

/// An experience as a client sent it, typed but not yet checked against the schema.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExperienceDraft {
    pub id: Option<String>,
    /// Modality vectors by name, in the order given; `None` where the client sent `null`.
    pub vectors: Vec<(String, Option<Vec<f32>>)>,
    pub predicates: Option<Vec<String>>,
    pub text: Option<String>,
    pub text_embedding: Option<Vec<f32>>,
    pub payload: Option<Map<String, Value>>,
    /// A payload that is JSON text already (a column of a columnar body): checked to be one
    /// object and stored as sent, so ingest does not build and re-serialise a tree per row.
    /// `payload` wins when both are set.
    pub payload_text: Option<String>,
    /// Keys that are neither a field of an experience nor a modality of the schema.
    pub unknown: Vec<String>,
}

/// Deserialises one experience object for a schema (its modality names are keys of the object).
#[derive(Clone, Copy)]
pub struct DraftSeed<'a> {
    pub schema: &'a Schema,
}

impl<'de> DeserializeSeed<'de> for DraftSeed<'_> {
    type Value = ExperienceDraft;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<ExperienceDraft, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for DraftSeed<'_> {
    type Value = ExperienceDraft;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an experience object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<ExperienceDraft, A::Error> {
        let mut d = ExperienceDraft::default();
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                "id" => d.id = Some(map.next_value()?),
                "predicates" => d.predicates = map.next_value()?,
                "text" => d.text = map.next_value()?,
                "text_embedding" => d.text_embedding = map.next_value()?,
                "payload" => d.payload = map.next_value()?,
                m if self.schema.modalities.contains_key(m) => {
                    let v = map.next_value()?;
                    d.vectors.push((key, v));
                }
                _ => {
                    map.next_value::<IgnoredAny>()?;
                    d.unknown.push(key);
                }
            }
        }
        Ok(d)
    }
}

/// Deepest payload [`draft_fast`] answers for. serde_json stops at 128 levels counted from the
/// root of the text it parses, and a row of a JSON array body sits two levels below the body's
/// root: payloads near the limit are left to the tracked parse of the whole body to decide.
const FAST_PAYLOAD_DEPTH: usize = 100;

fn depth(v: &Value) -> usize {
    match v {
        Value::Array(a) => 1 + a.iter().map(depth).max().unwrap_or(0),
        Value::Object(o) => 1 + o.values().map(depth).max().unwrap_or(0),
        _ => 0,
    }
}

/// Deserialise one experience object from JSON text without tracking the path (tracking wraps
/// every element of every vector). `None` for anything it does not take as it stands (any error,
/// a very deep payload): [`draft_tracked`] then parses the same text, which accepts exactly what
/// this accepts, gives the same draft, and names the field of an error.
pub fn draft_fast(text: &str, schema: &Schema) -> Option<ExperienceDraft> {
    let mut de = serde_json::Deserializer::from_str(text);
    let d = DraftSeed { schema }.deserialize(&mut de).ok()?;
    de.end().ok()?;
    let deep = d
        .payload
        .as_ref()
        .is_some_and(|p| 1 + p.values().map(depth).max().unwrap_or(0) > FAST_PAYLOAD_DEPTH);
    (!deep).then_some(d)
}

/// Run a seed through `serde_path_to_error`, so a failure says where it happened.
pub fn deserialize_tracked<'de, S, D>(
    seed: S,
    d: D,
) -> Result<S::Value, serde_path_to_error::Error<D::Error>>
where
    S: DeserializeSeed<'de>,
    D: Deserializer<'de>,
{
    let mut track = serde_path_to_error::Track::new();
    seed.deserialize(serde_path_to_error::Deserializer::new(d, &mut track))
        .map_err(|e| serde_path_to_error::Error::new(track.path(), e))
}

/// Deserialise one experience object from JSON text; `prefix` is its JSON path. Valid text takes
/// the fast way ([`draft_fast`]); only text that fails it pays for the tracked parse.
pub fn draft_from_str(
    text: &str,
    prefix: &str,
    schema: &Schema,
) -> Result<ExperienceDraft, DecodeError> {
    match draft_fast(text, schema) {
        Some(d) => Ok(d),
        None => draft_tracked(text, prefix, schema),
    }
}

/// [`draft_from_str`] without the fast way: every element's path tracked.
pub fn draft_tracked(
    text: &str,
    prefix: &str,
    schema: &Schema,
) -> Result<ExperienceDraft, DecodeError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let d = deserialize_tracked(DraftSeed { schema }, &mut de)
        .map_err(|e| DecodeError::from_serde(e, prefix))?;
    de.end().map_err(DecodeError::Syntax)?;
    Ok(d)
}

/// Validate a draft against the schema. `prefix` is its JSON path (e.g. `experiences[3]`).
pub fn validate(
    d: ExperienceDraft,
    prefix: &str,
    schema: &Schema,
) -> Result<Experience, FieldError> {
    if let Some(key) = d.unknown.first() {
        return Err(FieldError::new(
            "unknown_field",
            join(prefix, key),
            format!(
                "unknown field; schema {:?} has modalities {:?}",
                schema.name,
                schema.modality_names().collect::<Vec<_>>()
            ),
        ));
    }
    let id =
        d.id.ok_or_else(|| FieldError::new("missing_field", join(prefix, "id"), "required"))?;
    check_id(&id, &join(prefix, "id"))?;
    let mut given: BTreeMap<String, Option<Vec<f32>>> = d.vectors.into_iter().collect();
    let mut vectors = BTreeMap::new();
    for (name, spec) in &schema.modalities {
        match given.remove(name).flatten() {
            Some(v) => {
                check_vector(&v, &join(prefix, name), Some(spec.dim))?;
                vectors.insert(name.clone(), v);
            }
            None if spec.required => {
                return Err(FieldError::new(
                    "missing_field",
                    join(prefix, name),
                    format!("modality {name:?} is required by schema {:?}", schema.name),
                ))
            }
            None => {}
        }
    }
    let predicates = match &d.predicates {
        None => vec![0; schema.predicate_words()],
        Some(p) => predicate_bits(p, &join(prefix, "predicates"), schema)?,
    };
    if let Some(t) = &d.text_embedding {
        check_vector(t, &join(prefix, "text_embedding"), None)?;
    }
    let payload = match (d.payload, d.payload_text) {
        (Some(p), _) => Value::Object(p).to_string(),
        (None, Some(t)) => {
            check_payload_text(&t, &join(prefix, "payload"))?;
            t
        }
        (None, None) => "{}".to_string(),
    };
    Ok(Experience {
        id,
        vectors,
        predicates,
        text: d.text,
        text_embedding: d.text_embedding,
        payload,
    })
}

/// Accepts exactly one JSON object, walking it without building a tree.
struct ObjectOnly;

impl<'de> Visitor<'de> for ObjectOnly {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a JSON object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(())
    }
}

fn check_payload_text(text: &str, field: &str) -> Result<(), FieldError> {
    let mut de = serde_json::Deserializer::from_str(text);
    serde::Deserializer::deserialize_map(&mut de, ObjectOnly)
        .and_then(|()| de.end())
        .map_err(|e| payload_text_error(&e, field))
}

/// Why a payload given as JSON text was refused: not JSON at all, or JSON that is not an object.
pub fn payload_text_error(e: &serde_json::Error, field: &str) -> FieldError {
    let (code, what) = if e.is_syntax() || e.is_eof() {
        ("malformed_json", "not valid JSON")
    } else {
        ("invalid_type", "the payload must be a JSON object")
    };
    FieldError::new(code, field, format!("{what}: {e}"))
}

/// Deserialise and validate one experience given as a JSON value.
pub fn parse_experience(
    v: &Value,
    prefix: &str,
    schema: &Schema,
) -> Result<Experience, FieldError> {
    validate(draft_value(v, prefix, schema)?, prefix, schema)
}

/// Deserialise one experience given as a JSON value, not validated yet.
pub fn draft_value(
    v: &Value,
    prefix: &str,
    schema: &Schema,
) -> Result<ExperienceDraft, FieldError> {
    deserialize_tracked(DraftSeed { schema }, v).map_err(|e| {
        match DecodeError::from_serde(e, prefix) {
            DecodeError::Shape(f) => f,
            // A value is already parsed JSON; kept total rather than unreachable.
            DecodeError::Syntax(s) => FieldError::new("malformed_json", "$", s.to_string()),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn bddx() -> Schema {
        Schema::builtin("bddx").unwrap()
    }

    fn control() -> Vec<f64> {
        (0..28).map(|i| i as f64 * 0.5).collect()
    }

    #[test]
    fn accepts_a_valid_experience_without_video() {
        let e = parse_experience(
            &json!({"id": "a", "control": control(), "predicates": ["SolidRedLight", "HCSStop"], "text": "t", "payload": {"k": 1}}),
            "experiences[0]",
            &bddx(),
        )
        .unwrap();
        assert_eq!(e.vectors.len(), 1);
        assert_eq!(
            predicate_names(&e.predicates, &bddx()),
            ["SolidRedLight", "HCSStop"]
        );
        assert_eq!(e.payload, r#"{"k":1}"#);
    }

    #[test]
    fn each_bad_input_names_its_field() {
        let s = bddx();
        let cases = [
            (
                json!({"control": control()}),
                "experiences[2].id",
                "missing_field",
            ),
            (
                json!({"id": "a"}),
                "experiences[2].control",
                "missing_field",
            ),
            (
                json!({"id": "a", "control": [1.0]}),
                "experiences[2].control",
                "dimension_mismatch",
            ),
            (
                json!({"id": "a", "control": control(), "video": vec![0.0; 3]}),
                "experiences[2].video",
                "dimension_mismatch",
            ),
            (
                json!({"id": "a", "control": control(), "predicates": ["Nope"]}),
                "experiences[2].predicates[0]",
                "unknown_predicate",
            ),
            (
                json!({"id": "a", "control": control(), "contrl": []}),
                "experiences[2].contrl",
                "unknown_field",
            ),
            (
                json!({"id": "", "control": control()}),
                "experiences[2].id",
                "invalid_id",
            ),
            (
                json!({"id": "a", "control": control(), "payload": 3}),
                "experiences[2].payload",
                "invalid_type",
            ),
        ];
        for (v, field, code) in cases {
            let err = parse_experience(&v, "experiences[2]", &s).unwrap_err();
            assert_eq!((err.field.as_str(), err.code), (field, code), "{v}");
        }
        let mut c = control();
        c[5] = 1e300; // finite f64, infinite f32
        let err = parse_experience(&json!({"id": "a", "control": c}), "", &s).unwrap_err();
        assert_eq!((err.field.as_str(), err.code), ("control[5]", "non_finite"));
    }

    fn tracked(text: &str, s: &Schema) -> Result<ExperienceDraft, DecodeError> {
        draft_tracked(text, "", s)
    }

    #[test]
    fn the_fast_draft_is_the_tracked_draft() {
        let s = bddx();
        let video: Vec<f32> = (0..1024).map(|i| (i as f32 * 0.37).sin()).collect();
        let texts = [
            json!({"id": "a", "control": control(), "video": video, "predicates": ["HCSStop"],
                   "text": "t", "payload": {"z": [1, {"y": null}], "a": 0.1}})
            .to_string(),
            // null modality, duplicate keys (the last wins in both), unknown keys kept for
            // validation to name, an empty text embedding, whitespace everywhere.
            r#" { "id" : "b" , "video" : null, "control": [ 1, 2 ], "control": [3],
                 "extra": {"deep": [[]]}, "text_embedding": [ ], "id": "c" } "#
                .to_string(),
            r#"{"control": [1e-50, -0, 123456789012345678901234567890]}"#.to_string(),
        ];
        for t in &texts {
            let fast = draft_fast(t, &s).unwrap_or_else(|| panic!("fast refused {t}"));
            assert_eq!(fast, tracked(t, &s).unwrap(), "{t}");
            assert_eq!(draft_from_str(t, "", &s).unwrap(), fast);
        }
    }

    #[test]
    fn the_fast_draft_leaves_every_structural_error_to_the_tracked_parse() {
        let s = bddx();
        for (t, field) in [
            (r#"{"id": "a", "control": [1, "NaN", 2]}"#, "control[1]"),
            (r#"{"id": "a", "control": [1, null]}"#, "control[1]"),
            (r#"{"id": "a", "video": [[1]]}"#, "video[0]"),
            (r#"{"id": "a", "control": {"x": 1}}"#, "control"),
            (r#"{"id": 3, "control": [1]}"#, "id"),
            (
                r#"{"id": "a", "text_embedding": ["x"]}"#,
                "text_embedding[0]",
            ),
        ] {
            assert!(draft_fast(t, &s).is_none(), "{t}");
            match draft_from_str(t, "", &s) {
                Err(DecodeError::Shape(f)) => assert_eq!(f.field, field, "{t}"),
                other => panic!("{t}: expected a shape error, got {other:?}"),
            }
        }
        // Past f32's range: read as infinity by both, for validation to name.
        let t = r#"{"id": "a", "control": [1, 1e39]}"#;
        let d = draft_fast(t, &s).unwrap();
        assert_eq!(d.vectors[0].1.as_deref(), Some(&[1.0, f32::INFINITY][..]));
        assert_eq!(d, tracked(t, &s).unwrap());
        // A payload close to serde_json's depth limit is left to the tracked parse.
        let deep = format!(
            r#"{{"id": "a", "payload": {{"k": {}1{}}}}}"#,
            "[".repeat(110),
            "]".repeat(110)
        );
        assert!(draft_fast(&deep, &s).is_none(), "{deep}");
        assert!(tracked(&deep, &s).is_ok());
    }

    #[test]
    fn structural_errors_from_text_name_the_element() {
        let s = bddx();
        let mut c: Vec<Value> = control().into_iter().map(Value::from).collect();
        c[3] = json!("NaN");
        let text = json!({"id": "a", "control": c}).to_string();
        match draft_from_str(&text, "experiences[0]", &s) {
            Err(DecodeError::Shape(f)) => {
                assert_eq!(
                    (f.field.as_str(), f.code),
                    ("experiences[0].control[3]", "invalid_type")
                )
            }
            other => panic!("expected a shape error, got {other:?}"),
        }
        assert!(matches!(
            draft_from_str(r#"{"id": "a", "control": [NaN]}"#, "", &s),
            Err(DecodeError::Syntax(_))
        ));
        assert!(matches!(
            draft_from_str(r#"{"id": "a"} trailing"#, "", &s),
            Err(DecodeError::Syntax(_))
        ));
    }
}
