//! Experiences as the service accepts them, and their validation against a schema.
//!
//! Validation works on `serde_json::Value` rather than a derived struct so that every error can
//! name the exact field (`experiences[3].control`) and say what was expected.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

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
}

fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// Parse a JSON array of exactly `dim` finite numbers (`dim = None`: any non-empty length).
pub fn parse_vector(v: &Value, field: &str, dim: Option<usize>) -> Result<Vec<f32>, FieldError> {
    let arr = v
        .as_array()
        .ok_or_else(|| FieldError::new("invalid_type", field, "expected an array of numbers"))?;
    match dim {
        Some(d) if arr.len() != d => {
            return Err(FieldError::new(
                "dimension_mismatch",
                field,
                format!("expected {d} numbers, got {}", arr.len()),
            ))
        }
        None if arr.is_empty() || arr.len() > MAX_DIM => {
            return Err(FieldError::new(
                "dimension_mismatch",
                field,
                format!("expected 1..={MAX_DIM} numbers, got {}", arr.len()),
            ))
        }
        _ => {}
    }
    let mut out = Vec::with_capacity(arr.len());
    for (i, x) in arr.iter().enumerate() {
        let f = x.as_f64().ok_or_else(|| {
            FieldError::new(
                "invalid_type",
                format!("{field}[{i}]"),
                format!("expected a number, got {x}"),
            )
        })?;
        let f32v = f as f32;
        // f64 values beyond f32's range become infinite on the cast: reject them like NaN/inf.
        if !f32v.is_finite() {
            return Err(FieldError::new(
                "non_finite",
                format!("{field}[{i}]"),
                format!("{f} is not a finite 32-bit float"),
            ));
        }
        out.push(f32v);
    }
    Ok(out)
}

/// Parse a list of predicate names into a bitset, rejecting names the schema does not know.
pub fn parse_predicates(v: &Value, field: &str, schema: &Schema) -> Result<Vec<u64>, FieldError> {
    let arr = v.as_array().ok_or_else(|| {
        FieldError::new(
            "invalid_type",
            field,
            "expected an array of predicate names",
        )
    })?;
    let mut bits = vec![0u64; schema.predicate_words()];
    for (i, p) in arr.iter().enumerate() {
        let name = p.as_str().ok_or_else(|| {
            FieldError::new(
                "invalid_type",
                format!("{field}[{i}]"),
                "expected a predicate name (string)",
            )
        })?;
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

/// Validate an experience id.
pub fn parse_id(v: Option<&Value>, field: &str) -> Result<String, FieldError> {
    let v = v.ok_or_else(|| FieldError::new("missing_field", field, "required"))?;
    let id = v
        .as_str()
        .ok_or_else(|| FieldError::new("invalid_type", field, "expected a string id"))?;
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
    Ok(id.to_string())
}

/// Validate one experience object. `prefix` is its JSON path (e.g. `experiences[3]`).
pub fn parse_experience(
    v: &Value,
    prefix: &str,
    schema: &Schema,
) -> Result<Experience, FieldError> {
    let obj = v.as_object().ok_or_else(|| {
        FieldError::new(
            "invalid_type",
            if prefix.is_empty() { "$" } else { prefix },
            "expected an experience object",
        )
    })?;
    for key in obj.keys() {
        let known = matches!(
            key.as_str(),
            "id" | "predicates" | "text" | "text_embedding" | "payload"
        ) || schema.modalities.contains_key(key);
        if !known {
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
    }
    let id = parse_id(obj.get("id"), &join(prefix, "id"))?;
    let mut vectors = BTreeMap::new();
    for (name, spec) in &schema.modalities {
        match obj.get(name) {
            Some(Value::Null) | None if spec.required => {
                return Err(FieldError::new(
                    "missing_field",
                    join(prefix, name),
                    format!("modality {name:?} is required by schema {:?}", schema.name),
                ))
            }
            Some(Value::Null) | None => {}
            Some(val) => {
                vectors.insert(
                    name.clone(),
                    parse_vector(val, &join(prefix, name), Some(spec.dim))?,
                );
            }
        }
    }
    let predicates = match obj.get("predicates") {
        None | Some(Value::Null) => vec![0; schema.predicate_words()],
        Some(p) => parse_predicates(p, &join(prefix, "predicates"), schema)?,
    };
    let text = match obj.get("text") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(_) => {
            return Err(FieldError::new(
                "invalid_type",
                join(prefix, "text"),
                "expected a string",
            ))
        }
    };
    let text_embedding = match obj.get("text_embedding") {
        None | Some(Value::Null) => None,
        Some(t) => Some(parse_vector(t, &join(prefix, "text_embedding"), None)?),
    };
    let payload = match obj.get("payload") {
        None | Some(Value::Null) => "{}".to_string(),
        Some(p @ Value::Object(_)) => p.to_string(),
        Some(_) => {
            return Err(FieldError::new(
                "invalid_type",
                join(prefix, "payload"),
                "expected a JSON object",
            ))
        }
    };
    Ok(Experience {
        id,
        vectors,
        predicates,
        text,
        text_embedding,
        payload,
    })
}

impl Experience {
    /// The experience as the JSON the REST API returns.
    pub fn to_json(&self, schema: &Schema) -> Value {
        let mut obj = serde_json::Map::new();
        obj.insert("id".into(), Value::String(self.id.clone()));
        for (name, v) in &self.vectors {
            obj.insert(name.clone(), serde_json::json!(v));
        }
        obj.insert(
            "predicates".into(),
            serde_json::json!(predicate_names(&self.predicates, schema)),
        );
        if let Some(t) = &self.text {
            obj.insert("text".into(), Value::String(t.clone()));
        }
        if let Some(t) = &self.text_embedding {
            obj.insert("text_embedding".into(), serde_json::json!(t));
        }
        obj.insert(
            "payload".into(),
            serde_json::from_str(&self.payload).unwrap_or(Value::Null),
        );
        Value::Object(obj)
    }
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
}
