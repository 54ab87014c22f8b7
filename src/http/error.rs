//! The one JSON error envelope of the REST API: `{"error": {"code", "message", "field", "index"}}`.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

use crate::experience::FieldError;
use crate::query::QueryError;
use crate::schema::SchemaError;
use crate::service::ServiceError;
use crate::store::StoreError;

#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub field: Option<String>,
}

impl ApiError {
    pub fn new(
        status: StatusCode,
        code: &'static str,
        message: impl Into<String>,
        field: Option<&str>,
    ) -> Self {
        ApiError {
            status,
            code,
            message: message.into(),
            field: field.map(str::to_string),
        }
    }
}

/// `experiences[3].control` -> 3
fn batch_index(field: &str) -> Option<usize> {
    let rest = field.strip_prefix("experiences[")?;
    rest[..rest.find(']')?].parse().ok()
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() {
            tracing::error!(code = self.code, message = %self.message, "request failed");
        }
        let index = self.field.as_deref().and_then(batch_index);
        let body = json!({"error": {"code": self.code, "message": self.message, "field": self.field, "index": index}});
        (self.status, Json(body)).into_response()
    }
}

impl From<FieldError> for ApiError {
    fn from(e: FieldError) -> Self {
        let status = match e.code {
            "batch_too_large" => StatusCode::PAYLOAD_TOO_LARGE,
            _ => StatusCode::BAD_REQUEST,
        };
        ApiError {
            status,
            code: e.code,
            message: e.to_string(),
            field: Some(e.field),
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        let msg = e.to_string();
        match e {
            StoreError::NotFound(_) => ApiError::new(
                StatusCode::NOT_FOUND,
                "collection_not_found",
                msg,
                Some("collection"),
            ),
            StoreError::Exists(_) => {
                ApiError::new(StatusCode::CONFLICT, "collection_exists", msg, Some("name"))
            }
            StoreError::InvalidName(_) => {
                ApiError::new(StatusCode::BAD_REQUEST, "invalid_name", msg, Some("name"))
            }
            StoreError::Locked(_) => {
                ApiError::new(StatusCode::CONFLICT, "collection_locked", msg, None)
            }
            StoreError::TooLarge(_) => {
                ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "body_too_large", msg, None)
            }
            StoreError::Io { .. } | StoreError::Corrupt { .. } | StoreError::Encode(_) => {
                ApiError::new(
                    StatusCode::INTERNAL_SERVER_ERROR,
                    "storage_error",
                    msg,
                    None,
                )
            }
        }
    }
}

impl From<SchemaError> for ApiError {
    fn from(e: SchemaError) -> Self {
        let msg = e.to_string();
        match e {
            SchemaError::Invalid { field, .. } => ApiError {
                status: StatusCode::BAD_REQUEST,
                code: "invalid_schema",
                message: msg,
                field: Some(format!("schema.{field}")),
            },
            SchemaError::UnknownBuiltin(_) => ApiError::new(
                StatusCode::BAD_REQUEST,
                "unknown_schema",
                msg,
                Some("schema"),
            ),
            SchemaError::Parse(_) => ApiError::new(
                StatusCode::BAD_REQUEST,
                "invalid_schema",
                msg,
                Some("schema"),
            ),
        }
    }
}

impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> Self {
        match e {
            ServiceError::Store(s) => s.into(),
            ServiceError::Field(f) => f.into(),
            ServiceError::Schema(s) => s.into(),
            ServiceError::Query(QueryError::Field(f)) => f.into(),
            ServiceError::Query(q @ (QueryError::Embed(_) | QueryError::Index(_))) => {
                ApiError::new(
                    StatusCode::INTERNAL_SERVER_ERROR,
                    "embedding_failed",
                    q.to_string(),
                    None,
                )
            }
            e @ ServiceError::ExperienceNotFound { .. } => ApiError::new(
                StatusCode::NOT_FOUND,
                "experience_not_found",
                e.to_string(),
                Some("id"),
            ),
            ServiceError::Conflict(m) => ApiError::new(StatusCode::CONFLICT, "conflict", m, None),
            ServiceError::Internal(m) => {
                ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", m, None)
            }
        }
    }
}
