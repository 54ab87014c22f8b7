//! Export parameters, shared by `GET /v1/collections/{c}/export` (its query string) and the
//! `export` command.

use serde::Deserialize;

use safeauto_storage::experience::predicate_bits;
use safeauto_storage::{FieldError, Schema};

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
}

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
        Ok(ExportOptions {
            with_embedding: self.with_embedding.unwrap_or(false),
            must_have,
            batch_rows,
        })
    }
}
