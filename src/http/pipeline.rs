//! REST routes of the downstream stages: `/verify`, `/prompt`, `/drive`.
//!
//! The MLLM is chosen when the server starts ([`PipelineConfig`], an axum extension), never per
//! request: a request naming an arbitrary URL would turn the server into an open proxy.

use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::{Extension, Json, Router};
use serde_json::{json, Value};

use safeauto_pipeline::Mllm;

use super::error::ApiError;
use super::{AppState, RawBody};
use crate::drive::{self, build_mllm, DriveRequest, DriveServiceError, MllmChoice};
use crate::verify::{self, VerifyRequest, VerifyServiceError};

/// What the pipeline routes drive with.
#[derive(Clone)]
pub struct PipelineConfig {
    pub mllm: Arc<dyn Mllm>,
}

impl PipelineConfig {
    pub fn new(choice: &MllmChoice) -> Result<PipelineConfig, safeauto_pipeline::MllmError> {
        Ok(PipelineConfig {
            mllm: build_mllm(choice)?,
        })
    }
}

impl Default for PipelineConfig {
    /// The built-in retrieval policy: needs no model.
    fn default() -> Self {
        PipelineConfig {
            mllm: Arc::new(safeauto_pipeline::RetrievalPolicy::default()),
        }
    }
}

/// Routes merged into the main router.
pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/collections/{c}/verify", post(verify_route))
        .route("/v1/collections/{c}/prompt", post(prompt_route))
        .route("/v1/collections/{c}/drive", post(drive_route))
}

impl From<VerifyServiceError> for ApiError {
    fn from(e: VerifyServiceError) -> Self {
        match e {
            VerifyServiceError::Field(f) => f.into(),
            e @ VerifyServiceError::NoRules(_) => {
                ApiError::new(StatusCode::BAD_REQUEST, "no_rules", e.to_string(), None)
            }
            VerifyServiceError::Rules(m) => {
                ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "mln_rules", m, None)
            }
        }
    }
}

impl From<DriveServiceError> for ApiError {
    fn from(e: DriveServiceError) -> Self {
        match e {
            DriveServiceError::Service(s) => s.into(),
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
            DriveServiceError::Rules(m) => {
                ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "mln_rules", m, None)
            }
        }
    }
}

/// Runs blocking pipeline work (retrieval scans) off the async workers.
async fn blocking<T: Send + 'static, E: Into<ApiError> + Send + 'static>(
    f: impl FnOnce() -> Result<T, E> + Send + 'static,
) -> Result<T, ApiError> {
    match tokio::task::spawn_blocking(f).await {
        Ok(r) => r.map_err(Into::into),
        Err(e) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            format!("worker failed: {e}"),
            None,
        )),
    }
}

async fn verify_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: RawBody,
) -> Result<Json<Value>, ApiError> {
    let req = VerifyRequest::parse(&body.json()?)?;
    let engine = st.svc.engine(&c)?;
    let r = verify::verify(&engine.coll.schema, &req)?;
    Ok(Json(json!(r)))
}

async fn prepared(
    st: &AppState,
    c: String,
    body: &RawBody,
) -> Result<(DriveRequest, drive::Prepared), ApiError> {
    let req = DriveRequest::parse(&body.json()?)?;
    let svc = st.svc.clone();
    let r = req.clone();
    let p = blocking(move || drive::prepare(&svc, &c, &r)).await?;
    Ok((req, p))
}

async fn prompt_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: RawBody,
) -> Result<Json<Value>, ApiError> {
    let (_, p) = prepared(&st, c, &body).await?;
    Ok(Json(json!(drive::prompt(&p)?)))
}

async fn drive_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    cfg: Option<Extension<PipelineConfig>>,
    body: RawBody,
) -> Result<Response, ApiError> {
    let (req, p) = prepared(&st, c, &body).await?;
    let mllm = cfg
        .map(|Extension(c)| c.mllm)
        .unwrap_or_else(|| PipelineConfig::default().mllm);
    match drive::drive(&p, mllm.as_ref(), &req.options).await? {
        Ok(outcome) => Ok(Json(json!(outcome)).into_response()),
        Err(e) => {
            use safeauto_pipeline::DriveErrorKind as K;
            let (status, code) = match e.kind() {
                K::MllmTimeout => (StatusCode::GATEWAY_TIMEOUT, "mllm_timeout"),
                K::MllmFailed => (StatusCode::BAD_GATEWAY, "mllm_failed"),
                K::InvalidInput => (StatusCode::BAD_REQUEST, "invalid_value"),
                K::Verification => (StatusCode::INTERNAL_SERVER_ERROR, "verify_failed"),
            };
            tracing::warn!(stage = ?e.stage, error = %e, "drive failed");
            let body = json!({
                "error": {"code": code, "message": e.to_string(), "field": null, "index": null,
                          "stage": e.stage},
                "trace": e.trace_so_far,
            });
            Ok((status, Json(body)).into_response())
        }
    }
}
