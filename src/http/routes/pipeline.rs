//! The downstream stages: `/verify`, `/prompt`, `/drive`.
//!
//! The MLLM is chosen when the server starts ([`PipelineConfig`]), never per request: a request
//! naming an arbitrary URL would turn the server into an open proxy.

use std::sync::Arc;

use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::{Json, Router};
use serde_json::json;

use safeauto_drive::{
    build_mllm, prepare, prompt, CollectionRetriever, DriveRequest, MllmChoice, Prepared,
    PromptResponse, VerifyResponse,
};
use safeauto_pipeline::Mllm;

use crate::api;
use crate::data::bddx::Bddx;
use crate::http::error::{drive_failure, ApiError};
use crate::http::extract::{Body, Path};
use crate::http::{blocking, AppState};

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

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/collections/{c}/verify", post(verify_route))
        .route("/v1/collections/{c}/prompt", post(prompt_route))
        .route("/v1/collections/{c}/drive", post(drive_route))
}

async fn verify_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<VerifyResponse>, ApiError> {
    let req = api::drive::parse_verify(body.json()?)?;
    let coll = st.svc.backend(&c)?;
    Ok(Json(safeauto_drive::rules::verify(coll.schema(), &req)?))
}

/// Parse a drive body against the collection and retrieve (blocking: it scans).
async fn prepared(
    st: &AppState,
    c: String,
    body: Body,
) -> Result<(DriveRequest, Prepared), ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    blocking(move || {
        let coll = svc.backend(&c)?;
        // A schema that cannot drive says so before its body is judged against it.
        safeauto_drive::drive::supported(coll.schema())?;
        let req = api::drive::parse_drive(&body.bytes, coll.schema())?;
        let retriever = CollectionRetriever {
            collection: coll,
            reader: Arc::new(Bddx),
        };
        let p = prepare(&retriever, &req)?;
        Ok((req, p))
    })
    .await
}

async fn prompt_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<PromptResponse>, ApiError> {
    let (_, p) = prepared(&st, c, body).await?;
    Ok(Json(prompt(&p)?))
}

async fn drive_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Response, ApiError> {
    let (req, p) = prepared(&st, c, body).await?;
    let mllm = st.pipeline.mllm.clone();
    match safeauto_drive::drive::drive(&p, mllm.as_ref(), &req.options).await? {
        Ok(outcome) => Ok(Json(outcome).into_response()),
        Err(e) => {
            let (status, code) = drive_failure(e.kind());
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
