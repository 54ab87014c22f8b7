//! Observed-predicate truth values for one query, before they are checked against an engine.

use crate::error::MlnError;

/// Named truth values of observed predicates; the engine treats unnamed ones as false and rejects
/// unknown names, naming `field` (the request field or file the evidence came from).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Evidence {
    values: Vec<(String, bool)>,
    field: String,
}

impl Evidence {
    /// From a JSON object `{"StopSign": true, ...}` or an array of the true names.
    pub fn from_json(v: &serde_json::Value) -> Result<Evidence, MlnError> {
        let bad = |message: String| MlnError::BadInput {
            field: "evidence".into(),
            message,
        };
        let values = match v {
            serde_json::Value::Object(m) => m
                .iter()
                .map(|(k, v)| match v {
                    serde_json::Value::Bool(b) => Ok((k.clone(), *b)),
                    serde_json::Value::Number(n) if n.as_u64() == Some(0) => Ok((k.clone(), false)),
                    serde_json::Value::Number(n) if n.as_u64() == Some(1) => Ok((k.clone(), true)),
                    other => Err(bad(format!(
                        "`{k}` must be true/false (or 0/1), got {other}"
                    ))),
                })
                .collect::<Result<Vec<_>, _>>()?,
            serde_json::Value::Array(a) => a
                .iter()
                .map(|v| match v {
                    serde_json::Value::String(s) => Ok((s.clone(), true)),
                    other => Err(bad(format!(
                        "array entries must be predicate names, got {other}"
                    ))),
                })
                .collect::<Result<Vec<_>, _>>()?,
            other => {
                return Err(bad(format!(
                    "expected an object of predicate -> bool or an array of names, got {other}"
                )))
            }
        };
        Ok(Evidence {
            values,
            field: "evidence".into(),
        })
    }

    /// The listed observed predicates are true, every other one false.
    pub fn from_true_names<S: AsRef<str>>(names: &[S]) -> Evidence {
        Evidence {
            values: names
                .iter()
                .map(|n| (n.as_ref().to_string(), true))
                .collect(),
            field: "evidence".into(),
        }
    }

    /// Names the request field (or file:line) used in error messages.
    pub fn with_field(mut self, field: &str) -> Evidence {
        self.field = field.into();
        self
    }

    pub fn push(&mut self, name: &str, value: bool) {
        self.values.push((name.into(), value));
    }

    pub fn values(&self) -> &[(String, bool)] {
        &self.values
    }

    pub fn field(&self) -> &str {
        &self.field
    }
}
