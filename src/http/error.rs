//! The one JSON error envelope of the REST API, `{"error": {"code", "message", "field",
//! "index"}}`, and the one mapping from every layer's errors to a status and a code.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

use safeauto_collection::generation::GenerationError;
use safeauto_collection::jobs::JobError;
use safeauto_collection::milvus::MilvusBackendError;
use safeauto_collection::models::ModelError;
use safeauto_collection::service::LifecycleError;
use safeauto_collection::train::TrainError;
use safeauto_collection::{CollectionError, SearchError};
use safeauto_drive::{DriveServiceError, PolicyTrainError, VerifyServiceError};
use safeauto_pipeline::policy::PolicyFileError;
use safeauto_storage::aliases::AliasError;
use safeauto_storage::snapshot::SnapshotError;
use safeauto_storage::{DropError, FieldError, SchemaError, StoreError};

use safeauto_pipeline::DriveErrorKind;

use crate::api::collections::CreateError;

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

    /// A server-side failure: the whole chain of causes in the message.
    fn internal(code: &'static str, e: &dyn std::error::Error) -> Self {
        ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, code, chain(e), None)
    }
}

/// An error and its causes, joined.
pub fn chain(e: &dyn std::error::Error) -> String {
    safeauto_collection::generation::chain(e)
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
            "unsupported_by_backend" | "unsupported_filter" => StatusCode::UNPROCESSABLE_ENTITY,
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
            StoreError::StorageFull { .. } => ApiError::new(
                StatusCode::INSUFFICIENT_STORAGE,
                "insufficient_storage",
                e.client_message(),
                None,
            ),
            StoreError::Io { .. }
            | StoreError::Corrupt { .. }
            | StoreError::WalCorrupt { .. }
            | StoreError::Encode { .. } => ApiError::internal("storage_error", &e),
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

impl From<CreateError> for ApiError {
    fn from(e: CreateError) -> Self {
        match e {
            CreateError::Field(f) => f.into(),
            CreateError::Schema(s) => s.into(),
        }
    }
}

impl From<ModelError> for ApiError {
    fn from(e: ModelError) -> Self {
        match e {
            ModelError::InvalidId(_) => ApiError::new(
                StatusCode::BAD_REQUEST,
                "invalid_value",
                e.to_string(),
                Some("model"),
            ),
            ModelError::Unknown { .. } => ApiError::new(
                StatusCode::BAD_REQUEST,
                "unknown_model",
                e.to_string(),
                Some("model"),
            ),
            ModelError::Store(s) => s.into(),
            ModelError::Load { .. } | ModelError::Save { .. } => {
                ApiError::internal("model_error", &e)
            }
        }
    }
}

impl From<JobError> for ApiError {
    fn from(e: JobError) -> Self {
        let field = match e {
            JobError::NotFound(_) => "id",
            JobError::NotFoundFor { .. } => "job",
        };
        ApiError::new(
            StatusCode::NOT_FOUND,
            "job_not_found",
            e.to_string(),
            Some(field),
        )
    }
}

impl From<CollectionError> for ApiError {
    fn from(e: CollectionError) -> Self {
        match e {
            CollectionError::Store(s) => s.into(),
            CollectionError::Field(f) => f.into(),
            CollectionError::Schema(s) => s.into(),
            CollectionError::Search(e) => match *e {
                SearchError::Field(f) => f.into(),
                e @ SearchError::DeadlineExceeded { .. } => ApiError::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "deadline_exceeded",
                    format!("{e} (--query-timeout-s)"),
                    None,
                ),
                e => ApiError::internal("embedding_failed", &e),
            },
            CollectionError::Generation(e) => match *e {
                e @ GenerationError::Empty => {
                    ApiError::new(StatusCode::CONFLICT, "conflict", e.to_string(), None)
                }
                GenerationError::Store(s) => s.into(),
                e => ApiError::internal("index_error", &e),
            },
            CollectionError::Model(m) => (*m).into(),
            CollectionError::Train(e) => match *e {
                TrainError::Invalid(f) => f.into(),
                TrainError::Model(m) => m.into(),
                e @ TrainError::Cancelled(_) => {
                    ApiError::new(StatusCode::CONFLICT, "conflict", chain(&e), None)
                }
                e @ TrainError::Failed(_) => ApiError::internal("train_failed", &e),
                e @ TrainError::Collapsed(_) => ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "train_diverged",
                    e.to_string(),
                    None,
                ),
                ref e2 @ TrainError::TooLarge { field, .. } => ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "job_too_large",
                    e2.to_string(),
                    Some(field),
                ),
            },
            CollectionError::Job(j) => j.into(),
            e @ CollectionError::ExperienceNotFound { .. } => ApiError::new(
                StatusCode::NOT_FOUND,
                "experience_not_found",
                e.to_string(),
                Some("id"),
            ),
            CollectionError::Milvus(e) => milvus_error(&e),
            e @ CollectionError::NotEmbedded { .. } => ApiError::new(
                StatusCode::CONFLICT,
                "unsupported_by_backend",
                e.to_string(),
                None,
            ),
            // Its message is client-safe (paths relative to the data directory); its source
            // chain is not, so it is not rendered with `chain`.
            e @ CollectionError::Unavailable { .. } => ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "collection_unavailable",
                e.to_string(),
                Some("collection"),
            ),
        }
    }
}

impl From<SnapshotError> for ApiError {
    fn from(e: SnapshotError) -> Self {
        let msg = e.to_string();
        match e {
            SnapshotError::Store(s) => s.into(),
            SnapshotError::InvalidName(_) => ApiError::new(
                StatusCode::BAD_REQUEST,
                "invalid_name",
                msg,
                Some("snapshot"),
            ),
            SnapshotError::NotFound { .. } => ApiError::new(
                StatusCode::NOT_FOUND,
                "snapshot_not_found",
                msg,
                Some("snapshot"),
            ),
            SnapshotError::Exists(_) => {
                ApiError::new(StatusCode::CONFLICT, "snapshot_exists", msg, Some("name"))
            }
            SnapshotError::Corrupt(_) => ApiError::new(
                StatusCode::BAD_REQUEST,
                "invalid_snapshot",
                msg,
                Some("body"),
            ),
            SnapshotError::TooLarge(_) => ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "snapshot_too_large",
                msg,
                Some("body"),
            ),
            // The message names a server path: the client learns only that it may retry.
            SnapshotError::Changed(_) => ApiError::new(
                StatusCode::CONFLICT,
                "conflict",
                "a file of the collection changed while the snapshot was written; try again",
                None,
            ),
        }
    }
}

impl From<AliasError> for ApiError {
    fn from(e: AliasError) -> Self {
        let msg = e.to_string();
        match e {
            AliasError::Store(s) => s.into(),
            AliasError::InvalidName(_) => {
                ApiError::new(StatusCode::BAD_REQUEST, "invalid_name", msg, Some("alias"))
            }
            AliasError::NotFound(_) => {
                ApiError::new(StatusCode::NOT_FOUND, "alias_not_found", msg, Some("alias"))
            }
            AliasError::ShadowsCollection(_) => ApiError::new(
                StatusCode::CONFLICT,
                "alias_shadows_collection",
                msg,
                Some("alias"),
            ),
            AliasError::NoCollection { .. } => ApiError::new(
                StatusCode::NOT_FOUND,
                "collection_not_found",
                msg,
                Some("collection"),
            ),
        }
    }
}

impl From<LifecycleError> for ApiError {
    fn from(e: LifecycleError) -> Self {
        match e {
            LifecycleError::Collection(c) => c.into(),
            LifecycleError::Alias(a) => a.into(),
            LifecycleError::Snapshot(s) => s.into(),
            LifecycleError::Drop(DropError::Store(s)) => s.into(),
            LifecycleError::Drop(d @ DropError::Aliased { .. }) => ApiError::new(
                StatusCode::CONFLICT,
                "collection_aliased",
                d.to_string(),
                Some("collection"),
            ),
            LifecycleError::Drop(d @ DropError::Open(_)) => {
                ApiError::new(StatusCode::CONFLICT, "collection_busy", d.to_string(), None)
            }
            e @ LifecycleError::IsAlias(_) => ApiError::new(
                StatusCode::CONFLICT,
                "collection_is_alias",
                e.to_string(),
                Some("collection"),
            ),
            e @ LifecycleError::Busy { .. } => {
                ApiError::new(StatusCode::CONFLICT, "collection_busy", e.to_string(), None)
            }
        }
    }
}

/// A Milvus backend's failure. The status tells the client what it may do (503: retry later,
/// 504: the backend is slow, 502: it answered with an error); the code names the backend and
/// the message the address and operation (`milvus at http://...: search: unavailable: ...`).
/// A batch that failed part-way is never a success: rolled back, it carries its cause's status;
/// in doubt, it is a 503 whose retry (the same batch again) converges.
fn milvus_error(e: &MilvusBackendError) -> ApiError {
    use safeauto_milvus::ErrorKind as K;
    let (status, code) = match e {
        MilvusBackendError::Taken { .. } => (StatusCode::CONFLICT, "milvus_collection_exists"),
        MilvusBackendError::Busy { .. }
        | MilvusBackendError::Cancelled { .. }
        | MilvusBackendError::Empty { .. } => (StatusCode::CONFLICT, "conflict"),
        MilvusBackendError::Runtime(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
        MilvusBackendError::Client(_) | MilvusBackendError::Abandoned { .. } => {
            match e.client().map(|c| c.kind()) {
                Some(K::Unavailable) => (StatusCode::SERVICE_UNAVAILABLE, "milvus_unavailable"),
                Some(K::Timeout) => (StatusCode::GATEWAY_TIMEOUT, "milvus_timeout"),
                Some(K::InDoubt) => (StatusCode::SERVICE_UNAVAILABLE, "milvus_batch_in_doubt"),
                // The service's collection exists; its Milvus collection does not.
                Some(K::NotFound) => (StatusCode::BAD_GATEWAY, "milvus_collection_missing"),
                Some(K::Invalid) => (StatusCode::UNPROCESSABLE_ENTITY, "milvus_invalid"),
                Some(K::Server) | None => (StatusCode::BAD_GATEWAY, "milvus_error"),
            }
        }
    };
    ApiError::new(status, code, chain(e), None)
}

impl From<VerifyServiceError> for ApiError {
    fn from(e: VerifyServiceError) -> Self {
        match e {
            VerifyServiceError::Field(f) => f.into(),
            e @ VerifyServiceError::NoRules(_) => {
                ApiError::new(StatusCode::BAD_REQUEST, "no_rules", e.to_string(), None)
            }
            e @ (VerifyServiceError::Rules(_)
            | VerifyServiceError::Engine(_)
            | VerifyServiceError::Combine(_)) => ApiError::internal("mln_rules", &e),
        }
    }
}

impl From<DriveServiceError> for ApiError {
    fn from(e: DriveServiceError) -> Self {
        match e {
            DriveServiceError::Collection(c) => c.into(),
            e @ DriveServiceError::Unusable { .. } => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "unusable_experience",
                e.to_string(),
                None,
            ),
            e @ DriveServiceError::Unsupported(_) => ApiError::new(
                StatusCode::BAD_REQUEST,
                "unsupported_schema",
                e.to_string(),
                None,
            ),
            e @ DriveServiceError::Rules(_) => ApiError::internal("mln_rules", &e),
        }
    }
}

impl From<PolicyTrainError> for ApiError {
    /// Loading a policy for a drive: none trained is a state of the collection (409); an id
    /// that is not one, or names no file, is the caller's (400 naming `policy`).
    fn from(e: PolicyTrainError) -> Self {
        match e {
            e @ PolicyTrainError::NoPolicy(_) => ApiError::new(
                StatusCode::CONFLICT,
                "no_policy",
                e.to_string(),
                Some("mllm"),
            ),
            PolicyTrainError::File(f @ PolicyFileError::BadId(_)) => ApiError::new(
                StatusCode::BAD_REQUEST,
                "invalid_value",
                f.to_string(),
                Some("policy"),
            ),
            PolicyTrainError::File(PolicyFileError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::NotFound =>
            {
                // The message names no server path.
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "unknown_policy",
                    "the collection has no policy with this id",
                    Some("policy"),
                )
            }
            e @ PolicyTrainError::WrongDataset { .. } => ApiError::new(
                StatusCode::BAD_REQUEST,
                "invalid_value",
                e.to_string(),
                Some("policy"),
            ),
            PolicyTrainError::Drive(d) => d.into(),
            e => ApiError::internal("policy_error", &e),
        }
    }
}

/// The status and code of a drive that failed inside a stage (its body also carries the trace).
pub fn drive_failure(kind: DriveErrorKind) -> (StatusCode, &'static str) {
    match kind {
        DriveErrorKind::MllmTimeout => (StatusCode::GATEWAY_TIMEOUT, "mllm_timeout"),
        DriveErrorKind::MllmFailed => (StatusCode::BAD_GATEWAY, "mllm_failed"),
        DriveErrorKind::InvalidInput => (StatusCode::BAD_REQUEST, "invalid_value"),
        DriveErrorKind::Verification => (StatusCode::INTERNAL_SERVER_ERROR, "verify_failed"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safeauto_milvus::MilvusError;

    fn status_of(e: MilvusError) -> (u16, &'static str, String) {
        let a = ApiError::from(CollectionError::from(e));
        (a.status.as_u16(), a.code, a.message)
    }

    fn unavailable() -> MilvusError {
        MilvusError::Unavailable {
            url: "http://127.0.0.1:1".into(),
            op: "upsert",
            message: "connection refused".into(),
            source: None,
        }
    }

    #[test]
    fn milvus_failures_are_specific_gateway_errors_naming_the_backend() {
        let (s, c, m) = status_of(unavailable());
        assert_eq!((s, c), (503, "milvus_unavailable"));
        assert!(m.contains("milvus at http://127.0.0.1:1: upsert"), "{m}");
        let timeout = MilvusError::Timeout {
            url: "http://m:19530".into(),
            op: "search",
            after: std::time::Duration::from_secs(10),
        };
        assert_eq!(status_of(timeout).0, 504);
        let server = MilvusError::Server {
            url: "http://m:19530".into(),
            op: "search",
            code: 65535,
            message: "boom".into(),
            retryable: false,
        };
        assert_eq!(status_of(server).1, "milvus_error");
        // A rolled-back batch reports its cause and says nothing was kept.
        let rolled = MilvusError::BatchRolledBack {
            rows: 5,
            source: Box::new(unavailable()),
        };
        let (s, c, m) = status_of(rolled);
        assert_eq!((s, c), (503, "milvus_unavailable"));
        assert!(m.contains("rolled back"), "{m}");
        let doubt = MilvusError::BatchInDoubt {
            rows: 5,
            reason: "a request timed out".into(),
            ids: vec!["a".into()],
            source: Box::new(unavailable()),
        };
        let (s, c, m) = status_of(doubt);
        assert_eq!((s, c), (503, "milvus_batch_in_doubt"));
        assert!(m.contains("may hold new or old rows"), "{m}");
    }
}
