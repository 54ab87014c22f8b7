//! Typed errors. Every error says which backend (`url`) and which operation failed, so a caller
//! can answer with a specific status (see [`ErrorKind`]) instead of a generic 500.

use std::time::Duration;

use milvus::proto::common::{ErrorCode, Status};

/// What a caller should tell its own client; the HTTP mapping is a suggestion for a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// Milvus is down, refused the connection or said it is not ready (HTTP 503).
    Unavailable,
    /// The call did not finish within its deadline (HTTP 504).
    Timeout,
    /// Milvus answered with an error (HTTP 502).
    Server,
    /// The collection or alias does not exist (HTTP 404).
    NotFound,
    /// The request cannot be expressed or is invalid before it reaches Milvus (HTTP 400/422).
    Invalid,
    /// A batch failed part-way and its effect could not be undone, or may still be applied (a
    /// timed-out request): the collection may hold part of the batch. Re-sending the same batch
    /// is safe (upserts by primary key) and converges to the whole batch (HTTP 503).
    InDoubt,
}

impl ErrorKind {
    /// The HTTP status a service would answer with.
    pub fn http_status(self) -> u16 {
        match self {
            ErrorKind::Unavailable | ErrorKind::InDoubt => 503,
            ErrorKind::Timeout => 504,
            ErrorKind::Server => 502,
            ErrorKind::NotFound => 404,
            ErrorKind::Invalid => 422,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum MilvusError {
    #[error("invalid Milvus url {url:?}")]
    InvalidUrl {
        url: String,
        #[source]
        source: tonic::transport::Error,
    },
    #[error("milvus at {url}: {op}: unavailable: {message}")]
    Unavailable {
        url: String,
        op: &'static str,
        message: String,
        #[source]
        source: Option<Box<tonic::Status>>,
    },
    #[error("milvus at {url}: {op}: no answer within {after:?}")]
    Timeout {
        url: String,
        op: &'static str,
        after: Duration,
    },
    #[error("milvus at {url}: {op}: server error {code}: {message}")]
    Server {
        url: String,
        op: &'static str,
        /// Milvus's error code (`Status.code`, else the legacy `error_code`), or the gRPC code
        /// for errors outside Milvus's own statuses.
        code: i32,
        message: String,
        retryable: bool,
    },
    #[error("milvus at {url}: {op}: collection or alias {name:?} not found")]
    NotFound {
        url: String,
        op: &'static str,
        name: String,
    },
    #[error("milvus at {url}: {op}: unexpected response: {message}")]
    Decode {
        url: String,
        op: &'static str,
        message: String,
    },
    #[error("invalid collection spec: {0}")]
    Spec(String),
    #[error("collection {name:?} exists with another schema: {difference}")]
    SchemaMismatch { name: String, difference: String },
    #[error("row {id:?}: {message}")]
    InvalidRow { id: String, message: String },
    #[error(transparent)]
    Filter(#[from] FilterError),
    /// A batch failed part-way; the rows it had written were restored to their state before the
    /// batch, so the collection is as if the batch never ran.
    #[error("batch of {rows} rows failed and was rolled back")]
    BatchRolledBack {
        rows: usize,
        #[source]
        source: Box<MilvusError>,
    },
    /// A batch failed part-way and its effect is unknown: see [`ErrorKind::InDoubt`].
    #[error("batch of {rows} rows failed part-way ({reason}); {} ids may hold new or old rows", ids.len())]
    BatchInDoubt {
        rows: usize,
        reason: String,
        /// Ids whose rows may have changed.
        ids: Vec<String>,
        #[source]
        source: Box<MilvusError>,
    },
}

impl MilvusError {
    pub fn kind(&self) -> ErrorKind {
        match self {
            MilvusError::Unavailable { .. } => ErrorKind::Unavailable,
            MilvusError::Timeout { .. } => ErrorKind::Timeout,
            MilvusError::Server { .. } | MilvusError::Decode { .. } => ErrorKind::Server,
            MilvusError::NotFound { .. } => ErrorKind::NotFound,
            MilvusError::InvalidUrl { .. }
            | MilvusError::Spec(_)
            | MilvusError::SchemaMismatch { .. }
            | MilvusError::InvalidRow { .. }
            | MilvusError::Filter(_) => ErrorKind::Invalid,
            // The batch left nothing behind: report why it failed.
            MilvusError::BatchRolledBack { source, .. } => source.kind(),
            MilvusError::BatchInDoubt { .. } => ErrorKind::InDoubt,
        }
    }

    /// Whether sending the same request again may succeed (the retry loop uses this).
    pub fn is_retryable(&self) -> bool {
        match self {
            MilvusError::Unavailable { .. } => true,
            MilvusError::Server { retryable, .. } => *retryable,
            _ => false,
        }
    }
}

/// Where a call went and what it was, for error messages.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Call<'a> {
    pub url: &'a str,
    pub op: &'static str,
}

impl Call<'_> {
    pub fn timeout(&self, after: Duration) -> MilvusError {
        MilvusError::Timeout {
            url: self.url.to_string(),
            op: self.op,
            after,
        }
    }

    pub fn decode(&self, message: impl Into<String>) -> MilvusError {
        MilvusError::Decode {
            url: self.url.to_string(),
            op: self.op,
            message: message.into(),
        }
    }

    /// Classify a gRPC-level failure (the request never got a Milvus status back).
    pub fn grpc(&self, status: tonic::Status, after: Duration) -> MilvusError {
        use tonic::Code;
        if is_client_timeout(&status) {
            return self.timeout(after);
        }
        match status.code() {
            Code::DeadlineExceeded => self.timeout(after),
            // Refused connections, resets and "transport error"s arrive as Unavailable or Unknown
            // with a transport source; both are worth another try.
            Code::Unavailable | Code::Cancelled | Code::Unknown => MilvusError::Unavailable {
                url: self.url.to_string(),
                op: self.op,
                message: describe_status(&status),
                source: Some(Box::new(status)),
            },
            code => MilvusError::Server {
                url: self.url.to_string(),
                op: self.op,
                code: code as i32,
                message: describe_status(&status),
                retryable: false,
            },
        }
    }

    /// `Ok(())` for a success status, else the typed error. `name` is the collection or alias the
    /// call addressed, for [`MilvusError::NotFound`]; `budget` the time the attempt had.
    pub fn check(
        &self,
        status: Option<&Status>,
        name: &str,
        budget: Duration,
    ) -> Result<(), MilvusError> {
        let Some(status) = status else {
            return Err(self.decode("response without a status"));
        };
        #[allow(deprecated)]
        let legacy = status.error_code;
        if legacy == ErrorCode::Success as i32 && status.code == 0 {
            return Ok(());
        }
        let reason = status.reason.to_lowercase();
        // Milvus 2.3 sends the legacy error code and the newer `code` (merr: 100 = collection not
        // found); older and newer servers send one or the other.
        let not_found = legacy == ErrorCode::CollectionNotExists as i32
            || status.code == MERR_COLLECTION_NOT_FOUND
            || reason.contains("collection not found")
            || reason.contains("can't find collection");
        // The server stopped work at the deadline we sent along (gRPC `grpc-timeout`).
        if reason.contains("deadline exceeded") {
            return Err(self.timeout(budget));
        }
        if not_found {
            return Err(MilvusError::NotFound {
                url: self.url.to_string(),
                op: self.op,
                name: name.to_string(),
            });
        }
        let transient_legacy = [
            ErrorCode::RateLimit,
            ErrorCode::NotReadyServe,
            ErrorCode::NotReadyCoordActivating,
            ErrorCode::NoReplicaAvailable,
            ErrorCode::NotShardLeader,
            ErrorCode::TimeTickLongDelay,
        ]
        .iter()
        .any(|c| *c as i32 == legacy);
        let transient =
            transient_legacy || MERR_TRANSIENT.contains(&status.code) || status.retriable;
        let code = if status.code != 0 {
            status.code
        } else {
            legacy
        };
        if transient {
            return Err(MilvusError::Unavailable {
                url: self.url.to_string(),
                op: self.op,
                message: format!("code {code}: {}", status.reason),
                source: None,
            });
        }
        Err(MilvusError::Server {
            url: self.url.to_string(),
            op: self.op,
            code,
            message: status.reason.clone(),
            retryable: false,
        })
    }
}

/// Milvus's `merr` codes: 100 collection not found.
const MERR_COLLECTION_NOT_FOUND: i32 = 100;
/// 1 service not ready, 2 service unavailable, 4 request limit exceeded (rate limited).
const MERR_TRANSIENT: [i32; 3] = [1, 2, 4];

/// tonic enforces the request's gRPC deadline itself and reports it as `Cancelled` with a
/// `TimeoutExpired` source.
fn is_client_timeout(status: &tonic::Status) -> bool {
    let mut src = std::error::Error::source(status);
    while let Some(e) = src {
        if e.downcast_ref::<tonic::TimeoutExpired>().is_some() {
            return true;
        }
        src = e.source();
    }
    status.code() == tonic::Code::Cancelled && status.message().contains("Timeout expired")
}

/// The message of a gRPC status and of its source chain ("tcp connect error: Connection refused").
fn describe_status(status: &tonic::Status) -> String {
    let mut out = format!("{:?}: {}", status.code(), status.message());
    let mut src = std::error::Error::source(status);
    while let Some(e) = src {
        out.push_str(": ");
        out.push_str(&e.to_string());
        src = e.source();
    }
    out
}

/// Why a filter cannot be rendered as a Milvus expression.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FilterError {
    #[error("unknown scalar field {0:?}")]
    UnknownField(String),
    #[error("field {field}: {message}")]
    TypeMismatch { field: String, message: String },
    #[error("payload key {0:?} cannot be expressed in a Milvus filter (allowed: printable ASCII except quotes, backslash and brackets)")]
    UnsupportedKey(String),
    #[error("payload path is empty")]
    EmptyPath,
    #[error("value {0} cannot be expressed in a Milvus filter")]
    UnsupportedValue(String),
    #[error("predicate bit {bit} is out of range (the collection has {count} predicates)")]
    PredicateOutOfRange { bit: u16, count: usize },
}
