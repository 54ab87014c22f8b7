//! Export parameters, shared by `GET /v1/collections/{c}/export` (its query string) and the
//! `export` command.

use serde::Deserialize;

use safeauto_storage::experience::{join, predicate_bits};
use safeauto_storage::{FieldError, Schema};

use super::decode;
use super::query::FilterBody;
use crate::data::columnar::ExportOptions;

/// Most rows in one exported record batch.
pub const MAX_BATCH_ROWS: usize = 65_536;

#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct ExportParams {
    /// Add the unified embedding column.
    pub with_embedding: Option<bool>,
    /// Comma-separated predicate names every exported row must have.
    pub predicates: Option<String>,
    /// Rows per record batch (default 4096).
    #[param(minimum = 1, maximum = 65536)]
    pub batch_size: Option<usize>,
    /// A filter as a query takes it, as JSON text (URL-encoded in a query string), e.g.
    /// `{"must": [{"key": "payload.video_id", "match": {"value": "v1"}}]}`.
    #[param(max_length = 65536)]
    pub filter: Option<String>,
}

/// Longest filter text an export takes.
pub const MAX_FILTER_BYTES: usize = 64 << 10;

impl ExportParams {
    pub fn options(&self, schema: &Schema) -> Result<ExportOptions, FieldError> {
        let must_have = match self.predicates.as_deref().map(str::trim) {
            None | Some("") => None,
            Some(p) => {
                let names: Vec<String> = p.split(',').map(|s| s.trim().to_string()).collect();
                Some(predicate_bits(&names, "predicates", schema)?)
            }
        };
        let batch_rows = match self.batch_size {
            None => ExportOptions::default().batch_rows,
            Some(n) if (1..=MAX_BATCH_ROWS).contains(&n) => n,
            Some(n) => {
                return Err(FieldError::new(
                    "invalid_value",
                    "batch_size",
                    format!("expected 1..={MAX_BATCH_ROWS}, got {n}"),
                ))
            }
        };
        let filter = match self.filter.as_deref().map(str::trim) {
            None | Some("") => None,
            Some(text) if text.len() > MAX_FILTER_BYTES => {
                return Err(FieldError::new(
                    "too_large",
                    "filter",
                    format!("a filter is at most {MAX_FILTER_BYTES} bytes of JSON"),
                ))
            }
            Some(text) => {
                let body: FilterBody = decode::object(text.as_bytes()).map_err(|e| {
                    let field = match e.field.as_str() {
                        "" => "filter".to_string(),
                        f => join("filter", f),
                    };
                    FieldError::new(e.code, field, e.message)
                })?;
                Some(body.into_filter(schema, "filter")?)
            }
        };
        Ok(ExportOptions {
            with_embedding: self.with_embedding.unwrap_or(false),
            must_have,
            filter,
            batch_rows,
        })
    }
}
