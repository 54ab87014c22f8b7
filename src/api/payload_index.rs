//! `PUT /v1/collections/{c}/payload-index` and `DELETE .../payload-index/{field}`.

use serde::{Deserialize, Serialize};

use safeauto_collection::embedded::PayloadIndexInfo;
use safeauto_collection::search::payload_index::{PayloadIndexKind, PayloadIndexSpec};
use safeauto_storage::FieldError;

use super::decode;

/// Longest payload field name an index may name.
pub const MAX_FIELD_LEN: usize = 256;

/// `{"field": "video_id", "type": "keyword"}`.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PayloadIndexBody {
    /// The payload field (`video_id`, `next.speed`; a leading `payload.` is accepted).
    #[schema(min_length = 1, max_length = 264)]
    pub field: String,
    /// `keyword` (strings), `integer` or `float`.
    #[serde(rename = "type")]
    #[schema(value_type = String, pattern = "^(keyword|integer|float)$")]
    pub kind: PayloadIndexKind,
}

/// The answer to both routes: what changed and the collection's indexes now.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct PayloadIndexResponse {
    pub field: String,
    pub changed: bool,
    #[schema(value_type = Vec<crate::api::doc_schemas::PayloadIndexInfoDoc>)]
    pub payload_indexes: Vec<PayloadIndexInfo>,
}

/// A payload field as an index names it: dotted segments, none empty.
pub fn check_field(field: &str, at: &str) -> Result<String, FieldError> {
    let f = field.strip_prefix("payload.").unwrap_or(field);
    if f.is_empty() || f.len() > MAX_FIELD_LEN || f.split('.').any(str::is_empty) {
        return Err(FieldError::new(
            "invalid_value",
            at,
            format!(
                "expected a payload field name (dotted for nested fields, at most {MAX_FIELD_LEN} bytes), got {field:?}"
            ),
        ));
    }
    Ok(f.to_string())
}

/// Parse the PUT body.
pub fn parse(bytes: &[u8]) -> Result<PayloadIndexSpec, FieldError> {
    let b: PayloadIndexBody = decode::object(bytes)?;
    Ok(PayloadIndexSpec {
        field: check_field(&b.field, "field")?,
        kind: b.kind,
    })
}
