//! Creating collections, and experiences as the API returns them.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use safeauto_collection::BackendSpec;
use safeauto_storage::experience::predicate_names;
use safeauto_storage::{Experience, FieldError, Schema, SchemaError};

use super::decode;

/// `POST /v1/collections`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateCollection {
    pub name: Option<String>,
    /// A built-in schema name (`bddx`, `drivelm`) or an inline schema document.
    pub schema: Option<Value>,
    /// Where the experiences live: absent or `{"kind": "embedded"}`, or
    /// `{"kind": "milvus", "url": "http://host:19530", "shards": 2, ...}`.
    pub backend: Option<BackendSpec>,
}

/// Why a create request is refused before the store sees it.
#[derive(Debug, thiserror::Error)]
pub enum CreateError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error(transparent)]
    Schema(#[from] SchemaError),
}

/// The collection name, schema and backend of a create body.
pub fn parse_create(bytes: &[u8]) -> Result<(String, Schema, BackendSpec), CreateError> {
    let body: CreateCollection = decode::object(bytes)?;
    let name = body
        .name
        .ok_or_else(|| FieldError::new("missing_field", "name", "a string name is required"))?;
    let schema = match body.schema {
        Some(Value::String(s)) => Schema::builtin(&s)?,
        Some(o @ Value::Object(_)) => Schema::from_value(o)?,
        _ => {
            return Err(FieldError::new(
                "missing_field",
                "schema",
                "schema: a built-in name (\"bddx\", \"drivelm\") or an inline schema object",
            )
            .into())
        }
    };
    let backend = body.backend.unwrap_or_default();
    if let BackendSpec::Milvus(m) = &backend {
        m.check()?;
    }
    Ok((name, schema, backend))
}

/// An experience as `GET .../experiences/{id}` returns it: the ingest format.
#[derive(Debug, Serialize)]
pub struct ExperienceOut {
    pub id: String,
    #[serde(flatten)]
    pub vectors: BTreeMap<String, Vec<f32>>,
    pub predicates: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub text: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub text_embedding: Option<Vec<f32>>,
    /// Absent only where a read asked `with_payload: false`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub payload: Option<Value>,
}

impl ExperienceOut {
    pub fn new(e: Experience, schema: &Schema) -> ExperienceOut {
        Self::projected(e, schema, true)
    }

    /// `e` as a read returns it, its payload only `with_payload`.
    pub fn projected(e: Experience, schema: &Schema, with_payload: bool) -> ExperienceOut {
        let payload = with_payload.then(|| serde_json::from_str(&e.payload).unwrap_or(Value::Null));
        ExperienceOut {
            predicates: predicate_names(&e.predicates, schema),
            id: e.id,
            vectors: e.vectors,
            text: e.text,
            text_embedding: e.text_embedding,
            payload,
        }
    }
}
