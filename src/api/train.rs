//! Training requests and the embedder choice.

use serde::Deserialize;

use safeauto_collection::TrainRequest;
use safeauto_storage::FieldError;

use super::decode;

/// `POST .../train`: a [`TrainRequest`]; an empty body means the defaults. Every shape error is
/// `invalid_value` naming the field.
pub fn parse(bytes: &[u8]) -> Result<TrainRequest, FieldError> {
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Ok(TrainRequest::default());
    }
    decode::object::<TrainRequest>(bytes).map_err(|mut e| {
        if e.code != "malformed_json" {
            e.code = "invalid_value";
            e.message = format!("train request: {}", e.message);
        }
        e
    })
}

/// `PUT .../embedder`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UseEmbedder {
    /// `baseline` or a model id of the collection.
    pub model: String,
}

pub fn parse_use_embedder(bytes: &[u8]) -> Result<UseEmbedder, FieldError> {
    decode::object(bytes)
}
