//! Request extractors: the body (bytes and encoding, read within the body timeout) and path
//! parameters, with axum's plain-text rejections turned into the JSON error envelope.

use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::{header, StatusCode};
use serde::de::DeserializeOwned;

use safeauto_storage::{Experience, Schema};

use super::error::ApiError;
use super::AppState;
use crate::api;

/// How a body is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Json,
    Ndjson,
    /// An Arrow IPC stream (ingest only).
    Arrow,
}

/// A request body read in full.
pub struct Body {
    pub bytes: Bytes,
    pub encoding: Encoding,
}

fn unsupported(ct: &str) -> ApiError {
    ApiError::new(
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
        format!("content type {ct:?}: send application/json, application/x-ndjson or application/vnd.apache.arrow.stream"),
        Some("content-type"),
    )
}

impl FromRequest<AppState> for Body {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        // No content type is not JSON: a browser's no-cors request sends none.
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_ascii_lowercase();
        let encoding =
            if ct.starts_with("application/x-ndjson") || ct.starts_with("application/jsonl") {
                Encoding::Ndjson
            } else if ct.starts_with("application/json") {
                Encoding::Json
            } else if ct.starts_with("application/vnd.apache.arrow.stream") {
                Encoding::Arrow
            } else {
                return Err(unsupported(&ct));
            };
        let limit = state.limits.body_timeout;
        let read = tokio::time::timeout(limit, Bytes::from_request(req, state)).await;
        let bytes = match read {
            Err(_) => {
                return Err(ApiError::new(
                    StatusCode::REQUEST_TIMEOUT,
                    "request_timeout",
                    format!(
                        "the body did not arrive within {:.3} s (--body-timeout-s)",
                        limit.as_secs_f64()
                    ),
                    None,
                ))
            }
            Ok(r) => r.map_err(|r| {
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
            })?,
        };
        Ok(Body { bytes, encoding })
    }
}

impl Body {
    /// The bytes of a JSON body (NDJSON and Arrow are only for ingest).
    pub fn json(&self) -> Result<&[u8], ApiError> {
        if self.encoding != Encoding::Json {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "this endpoint takes application/json",
                Some("content-type"),
            ));
        }
        Ok(&self.bytes)
    }

    /// The validated experiences of an ingest body.
    pub fn experiences(&self, schema: &Schema) -> Result<Vec<Experience>, ApiError> {
        Ok(match self.encoding {
            Encoding::Json => api::ingest::from_json(&self.bytes, schema),
            Encoding::Ndjson => api::ingest::from_ndjson(&self.bytes, schema),
            Encoding::Arrow => api::ingest::from_arrow(&self.bytes, schema),
        }?)
    }
}

/// Path parameters; a segment that is not valid UTF-8 once decoded is a 400 with the envelope.
pub struct Path<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for Path<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|p| Path(p.0))
            .map_err(|r| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "invalid_path",
                    r.body_text(),
                    Some("path"),
                )
            })
    }
}

/// A query string; one that does not deserialise is a 400 `invalid_query` with the envelope.
pub struct Query<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for Query<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        axum::extract::Query::<T>::from_request_parts(parts, state)
            .await
            .map(|q| Query(q.0))
            .map_err(|r| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "invalid_query",
                    r.body_text(),
                    Some("query"),
                )
            })
    }
}
