//! Dataset schemas: which modalities an experience carries, their dimensions, which may be
//! absent, and the predicate and action vocabularies.
//!
//! The built-in schemas are the files in `schemas/`, compiled into the binary so a server runs
//! without the repository next to it.

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};

/// Errors in a schema document.
#[derive(Debug, thiserror::Error)]
pub enum SchemaError {
    #[error("unknown built-in schema {0:?} (built-ins: bddx, drivelm)")]
    UnknownBuiltin(String),
    #[error("schema is not valid JSON for a schema document: {0}")]
    Parse(#[from] serde_json::Error),
    #[error("schema field `{field}`: {message}")]
    Invalid { field: String, message: String },
}

/// One vector modality (e.g. `video`, `control`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModalitySpec {
    pub dim: usize,
    /// Whether every experience must carry it. Optional modalities may be left out per experience.
    #[serde(default)]
    pub required: bool,
    /// Named channels, for signals laid out channel-major (`control`: speed, curvature, ...).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub channels: Vec<String>,
    /// Time steps per channel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<usize>,
    /// Channels hold (x, y) pairs per step (DriveLM).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub pairs: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layout: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

/// Modality weights of the unified embedding (SafeAuto: 0.4 video, 0.4 control, 0.2 predicates).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FusionWeights {
    #[serde(default = "default_w_video")]
    pub video: f32,
    #[serde(default = "default_w_control")]
    pub control: f32,
    #[serde(default = "default_w_pred")]
    pub predicates: f32,
}
fn default_w_video() -> f32 {
    0.4
}
fn default_w_control() -> f32 {
    0.4
}
fn default_w_pred() -> f32 {
    0.2
}
impl Default for FusionWeights {
    fn default() -> Self {
        FusionWeights {
            video: 0.4,
            control: 0.4,
            predicates: 0.2,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PromptSpec {
    pub format: String,
    pub decimals: usize,
    pub integer_digits: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MlnSpec {
    pub rules: String,
    #[serde(default)]
    pub worlds: Option<String>,
    #[serde(default)]
    pub weights: Option<String>,
}

/// A dataset schema. Modality names are free; `video` and `control` are the conventional ones
/// and the ones the fusion weights name (any other modality gets the `video` weight).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Schema {
    pub name: String,
    #[serde(default)]
    pub description: Option<String>,
    pub modalities: BTreeMap<String, ModalitySpec>,
    #[serde(default)]
    pub predicates: Vec<String>,
    #[serde(default)]
    pub actions: Vec<String>,
    #[serde(default)]
    pub weights: FusionWeights,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prompt: Option<PromptSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mln: Option<MlnSpec>,
}

/// Modality names that experiences may not use because they are other fields of an experience.
const RESERVED: &[&str] = &["id", "predicates", "text", "text_embedding", "payload"];

/// Largest accepted vector dimension: guards memory against an absurd inline schema.
pub const MAX_DIM: usize = 65_536;

impl Schema {
    /// A built-in schema by name (`bddx`, `drivelm`).
    pub fn builtin(name: &str) -> Result<Schema, SchemaError> {
        let text = match name {
            "bddx" => include_str!("../../schemas/bddx.json"),
            "drivelm" => include_str!("../../schemas/drivelm.json"),
            other => return Err(SchemaError::UnknownBuiltin(other.to_string())),
        };
        let schema: Schema = serde_json::from_str(text)?;
        schema.validate()?;
        Ok(schema)
    }

    /// Parse and validate an inline schema document.
    pub fn from_value(v: serde_json::Value) -> Result<Schema, SchemaError> {
        let schema: Schema = serde_json::from_value(v)?;
        schema.validate()?;
        Ok(schema)
    }

    pub fn validate(&self) -> Result<(), SchemaError> {
        let invalid = |field: &str, message: String| SchemaError::Invalid {
            field: field.to_string(),
            message,
        };
        if self.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty".into()));
        }
        if self.modalities.is_empty() {
            return Err(invalid(
                "modalities",
                "at least one modality is needed".into(),
            ));
        }
        for (name, m) in &self.modalities {
            let field = format!("modalities.{name}");
            if RESERVED.contains(&name.as_str()) {
                return Err(invalid(
                    &field,
                    "name is reserved for another experience field".into(),
                ));
            }
            if m.dim == 0 || m.dim > MAX_DIM {
                return Err(invalid(
                    &format!("{field}.dim"),
                    format!("must be 1..={MAX_DIM}, got {}", m.dim),
                ));
            }
            if let Some(steps) = m.steps {
                let per_step = if m.pairs { 2 } else { 1 };
                if !m.channels.is_empty() && m.channels.len() * steps * per_step != m.dim {
                    return Err(invalid(
                        &format!("{field}.dim"),
                        format!(
                            "{} channels x {steps} steps{} = {} but dim is {}",
                            m.channels.len(),
                            if m.pairs { " x 2" } else { "" },
                            m.channels.len() * steps * per_step,
                            m.dim
                        ),
                    ));
                }
            }
        }
        let mut seen = HashMap::new();
        for (i, p) in self.predicates.iter().enumerate() {
            if p.is_empty() {
                return Err(invalid(&format!("predicates[{i}]"), "empty name".into()));
            }
            if let Some(j) = seen.insert(p.as_str(), i) {
                return Err(invalid(
                    &format!("predicates[{i}]"),
                    format!("{p:?} repeats predicates[{j}]"),
                ));
            }
        }
        let w = &self.weights;
        for (f, v) in [
            ("video", w.video),
            ("control", w.control),
            ("predicates", w.predicates),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(invalid(
                    &format!("weights.{f}"),
                    format!("must be a finite number >= 0, got {v}"),
                ));
            }
        }
        Ok(())
    }

    /// Index of a predicate name in the schema's vocabulary.
    pub fn predicate_index(&self, name: &str) -> Option<usize> {
        self.predicates.iter().position(|p| p == name)
    }

    /// Number of u64 words in a packed predicate bitset.
    pub fn predicate_words(&self) -> usize {
        self.predicates.len().div_ceil(64).max(1)
    }

    /// Fusion weight of a modality.
    pub fn weight_of(&self, modality: &str) -> f32 {
        match modality {
            "control" => self.weights.control,
            _ => self.weights.video,
        }
    }

    /// Modalities in a stable order (BTreeMap order).
    pub fn modality_names(&self) -> impl Iterator<Item = &str> {
        self.modalities.keys().map(String::as_str)
    }
}

/// The scenario text SafeAuto's ranking loss uses: action + " " + lower-cased justification
/// (the `text` of a BDD-X experience, as the payload conventions and the generators write it).
pub fn scenario_text(action: &str, justification: &str) -> String {
    format!("{} {}", action.trim(), justification.trim().to_lowercase())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_match_the_paper_tables() {
        let b = Schema::builtin("bddx").unwrap();
        assert_eq!(b.modalities["video"].dim, 1024);
        assert!(!b.modalities["video"].required);
        assert_eq!(b.modalities["control"].dim, 28);
        assert!(b.modalities["control"].required);
        assert_eq!(b.predicates.len(), 20);
        assert_eq!(b.actions.len(), 16);
        assert_eq!(
            b.predicates.iter().filter(|p| p.starts_with("HCS")).count(),
            8
        );
        let d = Schema::builtin("drivelm").unwrap();
        assert_eq!(d.modalities["control"].dim, 42);
        assert_eq!(d.predicates.len(), 29);
        assert_eq!(
            d.actions,
            ["Normal", "Fast", "Slow", "Stop", "Left", "Right", "Straight"]
        );
        assert!(matches!(
            Schema::builtin("nope"),
            Err(SchemaError::UnknownBuiltin(_))
        ));
    }

    #[test]
    fn inline_schema_errors_name_the_field() {
        let bad = serde_json::json!({"name": "x", "modalities": {"control": {"dim": 28, "channels": ["a","b"], "steps": 7}}});
        match Schema::from_value(bad) {
            Err(SchemaError::Invalid { field, .. }) => assert_eq!(field, "modalities.control.dim"),
            other => panic!("expected invalid dim, got {other:?}"),
        }
        let dup = serde_json::json!({"name": "x", "modalities": {"c": {"dim": 2}}, "predicates": ["A", "A"]});
        match Schema::from_value(dup) {
            Err(SchemaError::Invalid { field, .. }) => assert_eq!(field, "predicates[1]"),
            other => panic!("expected duplicate predicate, got {other:?}"),
        }
        let reserved = serde_json::json!({"name": "x", "modalities": {"payload": {"dim": 2}}});
        assert!(Schema::from_value(reserved).is_err());
    }
}
