//! From body bytes to typed values, with errors that name the field.

use serde::de::{DeserializeOwned, DeserializeSeed};
use serde::Deserialize;
use serde_json::Value;

use safeauto_storage::experience::{deserialize_tracked, DecodeError};
use safeauto_storage::FieldError;

/// The error for a body that is not JSON.
pub fn malformed(e: &serde_json::Error) -> FieldError {
    FieldError::new(
        "malformed_json",
        "$",
        format!("body is not valid JSON: {e}"),
    )
}

fn finish<T>(r: Result<T, DecodeError>) -> Result<T, FieldError> {
    r.map_err(|e| match e {
        DecodeError::Syntax(s) => malformed(&s),
        DecodeError::Shape(f) => f,
    })
}

/// serde also reads a struct from a JSON array, field by field: a body must be an object.
fn require_object(bytes: &[u8]) -> Result<(), FieldError> {
    match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
        Some(b'{') => Ok(()),
        // Let the parser say what is wrong with something that is not JSON at all.
        Some(b'[' | b'"' | b'-' | b'0'..=b'9' | b't' | b'f' | b'n') => {
            match serde_json::from_slice::<serde::de::IgnoredAny>(bytes) {
                Ok(_) => Err(FieldError::new(
                    "invalid_type",
                    "$",
                    "expected a JSON object",
                )),
                Err(e) => Err(malformed(&e)),
            }
        }
        _ => serde_json::from_slice::<serde::de::IgnoredAny>(bytes)
            .map(|_| ())
            .map_err(|e| malformed(&e)),
    }
}

/// Deserialise a JSON object body into `T`.
pub fn object<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, FieldError> {
    require_object(bytes)?;
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let v = finish(
        serde_path_to_error::deserialize(&mut de).map_err(|e| DecodeError::from_serde(e, "")),
    )?;
    de.end().map_err(|e| malformed(&e))?;
    Ok(v)
}

/// Deserialise a JSON object body with a seed (a deserialiser that carries the schema).
pub fn object_seed<'de, S: DeserializeSeed<'de>>(
    seed: S,
    bytes: &'de [u8],
) -> Result<S::Value, FieldError> {
    require_object(bytes)?;
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let v = finish(deserialize_tracked(seed, &mut de).map_err(|e| DecodeError::from_serde(e, "")))?;
    de.end().map_err(|e| malformed(&e))?;
    Ok(v)
}

/// An integer parameter the API range-checks itself, so that any JSON that is not an integer
/// in range (a string, a fraction, a negative number) is the same `invalid_value` naming the
/// field.
#[derive(Debug, Clone, Deserialize)]
#[serde(transparent)]
pub struct IntParam(Value);

impl IntParam {
    pub fn check(&self, field: &str, lo: u64, hi: u64) -> Result<u64, FieldError> {
        match self.0.as_u64() {
            Some(n) if (lo..=hi).contains(&n) => Ok(n),
            _ => Err(FieldError::new(
                "invalid_value",
                field,
                format!("expected an integer in {lo}..={hi}, got {}", self.0),
            )),
        }
    }
}

/// An optional integer parameter with a default.
pub fn int_or(
    p: &Option<IntParam>,
    field: &str,
    default: u64,
    lo: u64,
    hi: u64,
) -> Result<u64, FieldError> {
    p.as_ref().map_or(Ok(default), |p| p.check(field, lo, hi))
}
