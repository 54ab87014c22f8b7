//! Request extractors: the body (bytes and encoding, read within the body timeout) and path
//! parameters, with axum's plain-text rejections turned into the JSON error envelope.

use std::time::Duration;

use axum::body::{Bytes, HttpBody};
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::{header, StatusCode};
use axum::RequestExt;
use bytes::BytesMut;
use futures::StreamExt;
use serde::de::DeserializeOwned;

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

/// A request body not read yet, for a handler that reads it as it arrives (ingest).
pub struct BodyStream {
    body: axum::body::Body,
    pub encoding: Encoding,
    timeout: Duration,
    /// The announced length (Content-Length), at most the body limit.
    pub size_hint: usize,
}

fn unsupported(ct: &str) -> ApiError {
    ApiError::new(
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
        format!("content type {ct:?}: send application/json, application/x-ndjson or application/vnd.apache.arrow.stream"),
        Some("content-type"),
    )
}

/// The answer for a body that failed to arrive: over the limit (axum's `DefaultBodyLimit`,
/// through `with_limited_body`), or cut off. The texts are axum's own extractors'.
fn unreadable(e: axum::Error) -> ApiError {
    let over_limit = {
        let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(&e);
        std::iter::from_fn(|| {
            let c = cause?;
            cause = c.source();
            Some(c)
        })
        .any(|c| c.is::<http_body_util::LengthLimitError>())
    };
    let text = format!("Failed to buffer the request body: {e}");
    if over_limit {
        ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "body_too_large", text, None)
    } else {
        ApiError::new(StatusCode::BAD_REQUEST, "unreadable_body", text, None)
    }
}

impl FromRequest<AppState> for BodyStream {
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
        let body = req.into_limited_body();
        // Exact only for a Content-Length within the limit; a chunked body announces nothing.
        let size_hint = usize::try_from(body.size_hint().exact().unwrap_or(0)).unwrap_or(0);
        Ok(BodyStream {
            body,
            encoding,
            timeout: state.limits.body_timeout,
            size_hint,
        })
    }
}

impl BodyStream {
    /// Hand each piece of the body to `f` as it arrives; the whole body within the body timeout.
    pub async fn read(self, mut f: impl FnMut(&[u8])) -> Result<(), ApiError> {
        let mut pieces = self.body.into_data_stream();
        let read = async {
            while let Some(piece) = pieces.next().await {
                f(&piece.map_err(unreadable)?);
            }
            Ok(())
        };
        match tokio::time::timeout(self.timeout, read).await {
            Ok(r) => r,
            Err(_) => Err(ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "request_timeout",
                format!(
                    "the body did not arrive within {:.3} s (--body-timeout-s)",
                    self.timeout.as_secs_f64()
                ),
                None,
            )),
        }
    }
}

impl FromRequest<AppState> for Body {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        let stream = BodyStream::from_request(req, state).await?;
        let encoding = stream.encoding;
        let mut bytes = BytesMut::with_capacity(stream.size_hint);
        stream.read(|piece| bytes.extend_from_slice(piece)).await?;
        Ok(Body {
            bytes: bytes.freeze(),
            encoding,
        })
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
}

impl From<Encoding> for api::ingest::BodyFormat {
    fn from(e: Encoding) -> Self {
        match e {
            Encoding::Json => api::ingest::BodyFormat::Json,
            Encoding::Ndjson => api::ingest::BodyFormat::Ndjson,
            Encoding::Arrow => api::ingest::BodyFormat::Arrow,
        }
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
