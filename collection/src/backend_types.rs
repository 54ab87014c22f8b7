//! What describes a collection's backend, and what its operations report: the create-time
//! spec, the info and index reports, and the Milvus backend's errors. Plain data, below the
//! `Backend` trait, the error type and the jobs that use it.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use safeauto_milvus::{ClientConfig, Consistency, MilvusError};
use safeauto_storage::FieldError;

use crate::generation::BuildSummary;

/// The backend a collection is created with (`"backend"` of `POST /v1/collections`). Absent:
/// the embedded store.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BackendSpec {
    #[default]
    Embedded,
    Milvus(MilvusSpec),
}

/// What `GET /v1/collections/{c}` says about the backend.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BackendInfo {
    Embedded,
    Milvus(MilvusInfo),
}

/// What a finished index build reports.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum IndexOutcome {
    Embedded(BuildSummary),
    Milvus(MilvusIndexSummary),
}

/// How to reach the Milvus cluster that stores a collection (`"backend": {"kind": "milvus", ...}`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MilvusSpec {
    /// The proxy's gRPC address, `http://host:19530`.
    pub url: String,
    /// Shards (write channels) of each generation, 1..=16.
    #[serde(default = "default_shards")]
    pub shards: u32,
    /// The Milvus alias the collection is served under (default `safeauto_<name>`, `-` as `_`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collection: Option<String>,
    /// `session` (default): this process's acknowledged writes are visible to its next read;
    /// `strong`: every process's are (needed with several service replicas; one time tick per
    /// read).
    #[serde(default)]
    pub consistency: ReadConsistency,
    /// Deadline of one data call in milliseconds, retries included.
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: u64,
}

fn default_shards() -> u32 {
    1
}
fn default_timeout_ms() -> u64 {
    10_000
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReadConsistency {
    #[default]
    Session,
    Strong,
}

impl MilvusSpec {
    pub fn new(url: impl Into<String>) -> MilvusSpec {
        MilvusSpec {
            url: url.into(),
            shards: 1,
            collection: None,
            consistency: ReadConsistency::Session,
            timeout_ms: default_timeout_ms(),
        }
    }

    /// Check the spec; errors name the field under `backend`.
    pub fn check(&self) -> Result<(), FieldError> {
        let bad = |f: &str, m: String| FieldError::new("invalid_value", format!("backend.{f}"), m);
        let rest = self
            .url
            .strip_prefix("http://")
            .or_else(|| self.url.strip_prefix("https://"));
        if !rest.is_some_and(|r| !r.is_empty() && !r.contains(char::is_whitespace)) {
            return Err(bad(
                "url",
                format!("{:?}: expected http://host:port", self.url),
            ));
        }
        if !(1..=safeauto_milvus::MAX_SHARDS).contains(&self.shards) {
            return Err(bad(
                "shards",
                format!(
                    "expected 1..={}, got {}",
                    safeauto_milvus::MAX_SHARDS,
                    self.shards
                ),
            ));
        }
        if !(100..=600_000).contains(&self.timeout_ms) {
            return Err(bad(
                "timeout_ms",
                format!("expected 100..=600000, got {}", self.timeout_ms),
            ));
        }
        if let Some(c) = &self.collection {
            if !valid_milvus_name(c) {
                return Err(bad(
                    "collection",
                    format!("{c:?}: a Milvus name is 1-200 characters of [A-Za-z0-9_], not starting with a digit"),
                ));
            }
        }
        Ok(())
    }

    /// The alias the collection `name` is served under.
    pub fn alias_for(&self, name: &str) -> String {
        self.collection
            .clone()
            .unwrap_or_else(|| format!("safeauto_{}", name.replace('-', "_")))
    }

    /// The alias for a new collection `name`, refused when it has a generation's shape
    /// (`<alias>_g<n>`): it could be another collection's next generation, which that collection
    /// would create over it, and drop with its own.
    pub fn new_alias(&self, name: &str) -> Result<String, FieldError> {
        let alias = self.alias_for(name);
        if generation_shaped(&alias) {
            let field = if self.collection.is_some() {
                "backend.collection"
            } else {
                "name"
            };
            return Err(FieldError::new(
                "invalid_value",
                field,
                format!(
                    "{alias:?} ends like a generation's Milvus name (<alias>_g<n>); choose another"
                ),
            ));
        }
        Ok(alias)
    }

    pub(crate) fn client_config(&self) -> ClientConfig {
        ClientConfig {
            timeout: Duration::from_millis(self.timeout_ms),
            consistency: match self.consistency {
                ReadConsistency::Session => Consistency::Session,
                ReadConsistency::Strong => Consistency::Strong,
            },
            ..ClientConfig::default()
        }
    }
}

/// Milvus names: `[A-Za-z_][A-Za-z0-9_]*`, short enough for the `_g<n>` generation suffix.
fn valid_milvus_name(s: &str) -> bool {
    let mut chars = s.chars();
    chars
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && s.len() <= 200
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// Whether `name` is generation `<alias>_g<n>` of `alias`.
pub(crate) fn is_generation_of(name: &str, alias: &str) -> bool {
    name.strip_prefix(alias)
        .and_then(|rest| rest.strip_prefix("_g"))
        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
}

/// Whether `name` is some alias's generation name.
fn generation_shaped(name: &str) -> bool {
    name.rsplit_once("_g")
        .is_some_and(|(alias, _)| !alias.is_empty() && is_generation_of(name, alias))
}

/// Why a Milvus-backed operation failed.
#[derive(Debug, thiserror::Error)]
pub enum MilvusBackendError {
    #[error(transparent)]
    Client(#[from] MilvusError),
    #[error(
        "milvus at {url}: {name:?} already exists in Milvus (choose another backend.collection)"
    )]
    Taken { url: String, name: String },
    #[error("collection {collection:?}: a re-embedding is already running")]
    Busy { collection: String },
    #[error("collection {collection:?}: re-embedding into {generation:?} was cancelled")]
    Cancelled {
        collection: String,
        generation: String,
    },
    /// A write during a re-embedding reached the current generation but not the new one, so the
    /// new one is incomplete and was thrown away.
    #[error("collection {collection:?}: re-embedding into {generation:?} abandoned: a write could not be copied to it")]
    Abandoned {
        collection: String,
        generation: String,
        #[source]
        source: Box<MilvusError>,
    },
    #[error("collection {collection:?} has no experiences yet")]
    Empty { collection: String },
    #[error("the Milvus client runtime failed: {0}")]
    Runtime(String),
}

impl MilvusBackendError {
    /// The client error underneath, if any (it decides the status a caller sees).
    pub fn client(&self) -> Option<&MilvusError> {
        match self {
            MilvusBackendError::Client(e) => Some(e),
            MilvusBackendError::Abandoned { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// What `GET /v1/collections/{c}` says about a Milvus backend.
#[derive(Debug, Clone, Serialize)]
pub struct MilvusInfo {
    pub url: String,
    /// The alias the collection is served under.
    pub collection: String,
    /// The Milvus collection behind the alias, if the first batch created one.
    pub generation: Option<String>,
    pub dim: Option<usize>,
    pub shards: u32,
    pub consistency: ReadConsistency,
    pub index: Option<MilvusIndexInfo>,
    /// Rows the baseline's statistics were fitted on.
    pub fitted_rows: Option<usize>,
    /// The baseline's statistics have drifted: the next `build-index` re-embeds.
    pub refit_due: bool,
    /// A re-embedding into this generation is under way.
    pub reembedding: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct MilvusIndexInfo {
    pub m: u32,
    pub ef_construction: u32,
    pub indexed_rows: i64,
    pub total_rows: i64,
    pub pending_rows: i64,
}

/// What `build-index` did on a Milvus-backed collection.
#[derive(Debug, Clone, Serialize)]
pub struct MilvusIndexSummary {
    pub backend: &'static str,
    pub generation: String,
    pub rows: i64,
    pub dim: usize,
    pub embedder: String,
    pub m: u32,
    pub ef_construction: u32,
    /// The statistics had drifted, so everything was re-embedded into a new generation.
    pub reembedded: bool,
    pub seconds: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(collection: Option<&str>) -> MilvusSpec {
        serde_json::from_value(serde_json::json!({
            "url": "http://127.0.0.1:1",
            "collection": collection,
        }))
        .unwrap()
    }

    #[test]
    fn an_alias_shaped_like_a_generation_is_refused() {
        let named = |s: &MilvusSpec, name: &str| s.new_alias(name).map_err(|e| e.field);
        let default = spec(None);
        assert_eq!(named(&default, "fleet").as_deref(), Ok("safeauto_fleet"));
        assert_eq!(named(&default, "a_g1"), Err("name".to_string()));
        assert_eq!(named(&default, "a-g12"), Err("name".to_string()));
        // safeauto_g1: generation 1 of a collection served as "safeauto".
        assert_eq!(named(&default, "g1"), Err("name".to_string()));
        // Not a generation's shape: no digits, or letters after them.
        for ok in ["a_g", "a_gx", "ag1", "a_g1x"] {
            assert!(named(&default, ok).is_ok(), "{ok}");
        }
        assert_eq!(
            named(&spec(Some("fleet_g2")), "x"),
            Err("backend.collection".to_string())
        );
        assert!(is_generation_of("safeauto_a_g3", "safeauto_a"));
        assert!(!is_generation_of("safeauto_a_g3_g1", "safeauto_a"));
        assert!(!is_generation_of("safeauto_ab_g3", "safeauto_a"));
    }
}
