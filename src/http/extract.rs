//! The request body extractor: the bytes and how they are encoded, with axum's plain-text
//! rejections turned into the JSON error envelope.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, StatusCode};

use safeauto_storage::{Experience, FieldError, Schema};

use super::error::ApiError;
use crate::api;

/// How a body is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Json,
    Ndjson,
}

/// A request body read in full.
pub struct Body {
    pub bytes: Bytes,
    pub encoding: Encoding,
}

impl<S: Send + Sync> FromRequest<S> for Body {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("application/json")
            .to_ascii_lowercase();
        let encoding =
            if ct.starts_with("application/x-ndjson") || ct.starts_with("application/jsonl") {
                Encoding::Ndjson
            } else if ct.starts_with("application/json") {
                Encoding::Json
            } else {
                return Err(ApiError::new(
                    StatusCode::UNSUPPORTED_MEDIA_TYPE,
                    "unsupported_media_type",
                    format!("content type {ct:?}: send application/json or application/x-ndjson"),
                    None,
                ));
            };
        let bytes = Bytes::from_request(req, state).await.map_err(|r| {
            if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::new(
                    StatusCode::PAYLOAD_TOO_LARGE,
                    "body_too_large",
                    r.body_text(),
                    None,
                )
            } else {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "unreadable_body",
                    r.body_text(),
                    None,
                )
            }
        })?;
        Ok(Body { bytes, encoding })
    }
}

impl Body {
    /// The bytes of a JSON body (NDJSON is only for ingest).
    pub fn json(&self) -> Result<&[u8], ApiError> {
        if self.encoding == Encoding::Ndjson {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "this endpoint takes application/json",
                None,
            ));
        }
        Ok(&self.bytes)
    }

    /// The validated experiences of an ingest body.
    pub fn experiences(&self, schema: &Schema) -> Result<Vec<Experience>, FieldError> {
        match self.encoding {
            Encoding::Json => api::ingest::from_json(&self.bytes, schema),
            Encoding::Ndjson => api::ingest::from_ndjson(&self.bytes, schema),
        }
    }
}
