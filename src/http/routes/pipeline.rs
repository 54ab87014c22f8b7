//! The downstream stages: `/verify`, `/prompt`, `/drive`.
//!
//! The MLLM is chosen when the server starts ([`PipelineConfig`]); a request may pick the
//! built-in retrieval policy or a policy trained on its collection (`"mllm"`, `"policy"`), never
//! a URL: a request naming an arbitrary endpoint would turn the server into an open proxy.

use std::sync::Arc;

use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use safeauto_drive::{
    build_mllm, prepare, CollectionRetriever, DriveRequest, MllmChoice, PolicyCache, Preparation,
    PromptResponse, VerifyResponse,
};
use safeauto_pipeline::Mllm;

use crate::api;
use crate::api::drive::{BackendChoice, MllmName};
use crate::http::error::{drive_failure, ApiError};
use crate::http::extract::{Body, Path};
use crate::http::openapi::{self, CollectionPath, Error};
use crate::http::{blocking, AppState};

/// What the pipeline routes drive with.
#[derive(Clone)]
pub struct PipelineConfig {
    /// The server's back-end, unless `learned` is set.
    pub mllm: Arc<dyn Mllm>,
    /// The retrieval policy a request asks for with `"mllm": "retrieval"` (the server's own when
    /// it runs one, with its vote mode).
    pub retrieval: Arc<dyn Mllm>,
    /// `serve --mllm learned`: each collection drives with its newest trained policy.
    pub learned: bool,
    pub policies: Arc<PolicyCache>,
}

impl PipelineConfig {
    pub fn new(choice: &MllmChoice) -> Result<PipelineConfig, safeauto_pipeline::MllmError> {
        let mllm = build_mllm(choice)?;
        let retrieval = match choice {
            MllmChoice::Retrieval(_) => Arc::clone(&mllm),
            _ => Arc::new(safeauto_pipeline::RetrievalPolicy::default()) as Arc<dyn Mllm>,
        };
        Ok(PipelineConfig {
            mllm,
            retrieval,
            learned: false,
            policies: Arc::default(),
        })
    }

    /// Every collection drives with its newest trained policy unless a request asks otherwise.
    pub fn learned() -> PipelineConfig {
        PipelineConfig {
            learned: true,
            ..PipelineConfig::default()
        }
    }
}

impl Default for PipelineConfig {
    /// The built-in retrieval policy: needs no model.
    fn default() -> Self {
        let mllm: Arc<dyn Mllm> = Arc::new(safeauto_pipeline::RetrievalPolicy::default());
        PipelineConfig {
            retrieval: Arc::clone(&mllm),
            mllm,
            learned: false,
            policies: Arc::default(),
        }
    }
}

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(verify_route))
        .routes(routes!(prompt_route))
        .routes(routes!(drive_route))
}

#[utoipa::path(post, path = "/v1/collections/{c}/verify", operation_id = "verify",
    tag = "pipeline", summary = "MLN verdict on an MLLM's action predicates given the observed predicates",
    params(CollectionPath),
    request_body(content = openapi::Verify, content_type = "application/json"),
    responses(
        (status = 200, description = "The MLN verdict (see the Verify schema's description)", body = serde_json::Value),
        (status = 400, description = "A bad body (unknown predicate, no rules for the schema); the body names the field", body = Error),
    ))]
async fn verify_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<VerifyResponse>, ApiError> {
    let req = api::drive::parse_verify(body.json()?)?;
    let svc = st.svc.clone();
    // Opening a collection not open yet replays its log, and inference is CPU work: both off
    // the async workers.
    let answer = blocking(move || {
        let coll = svc.backend(&c)?;
        Ok(safeauto_drive::verifier::verify(coll.schema(), &req)?)
    })
    .await?;
    Ok(Json(answer))
}

/// Parse a drive body against the collection, choose its back-end (`drives`: `/prompt` asks no
/// back-end) and retrieve (blocking: it scans, and a policy not yet loaded is read from disk).
async fn prepared(
    st: &AppState,
    c: String,
    body: Body,
    drives: bool,
) -> Result<(DriveRequest, Preparation, Arc<dyn Mllm>), ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let pipeline = st.pipeline.clone();
    blocking(move || {
        let coll = svc.backend(&c)?;
        // A schema that cannot drive says so before its body is judged against it.
        safeauto_drive::drive::supported(coll.schema())?;
        let (mut req, choice) = api::drive::parse_drive_call(&body.bytes, coll.schema())?;
        let retriever = CollectionRetriever {
            reader: crate::data::reader_for(coll.schema()),
            collection: coll,
        };
        let mllm = if drives {
            backend(&pipeline, &retriever, &choice, &mut req)?
        } else {
            Arc::clone(&pipeline.mllm)
        };
        let p = prepare(&retriever, &req)?;
        Ok((req, p, mllm))
    })
    .await
}

/// The back-end a drive asked for. The learned policy reads the `k` it was trained with, so
/// the drive retrieves at least that many.
fn backend(
    pipeline: &PipelineConfig,
    retriever: &CollectionRetriever,
    choice: &BackendChoice,
    req: &mut DriveRequest,
) -> Result<Arc<dyn Mllm>, ApiError> {
    let learned = match choice.mllm {
        Some(MllmName::Learned) => true,
        Some(MllmName::Retrieval) => return Ok(Arc::clone(&pipeline.retrieval)),
        None => pipeline.learned,
    };
    if !learned {
        return Ok(Arc::clone(&pipeline.mllm));
    }
    let policy = pipeline.policies.get(retriever, choice.policy.as_deref())?;
    req.options.k = req.options.k.max(policy.config().k);
    Ok(policy as Arc<dyn Mllm>)
}

#[utoipa::path(post, path = "/v1/collections/{c}/prompt", operation_id = "prompt",
    tag = "pipeline", summary = "The retrieval-augmented conversation for a query situation and K",
    params(CollectionPath),
    request_body(content = openapi::Drive, content_type = "application/json"),
    responses(
        (status = 200, description = "{conversation: {turns, videos}, retrieved: [{id, score}]}", body = serde_json::Value),
        (status = 400, description = "A bad situation or option, or a schema that cannot drive; the body names the field", body = Error),
        (status = 422, description = "The situation cannot be used (e.g. no usable control)", body = Error),
    ))]
async fn prompt_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<PromptResponse>, ApiError> {
    let (_, p, _) = prepared(&st, c, body, false).await?;
    Ok(Json(p.prompt()?))
}

#[utoipa::path(post, path = "/v1/collections/{c}/drive", operation_id = "drive",
    tag = "pipeline",
    summary = "Retrieve, ask the MLLM, verify with the MLN (re-prompt), answer with the trace",
    params(CollectionPath),
    request_body(content = openapi::Drive, content_type = "application/json"),
    responses(
        (status = 200, description = "The action and its trace (see the Drive schema's description)", body = serde_json::Value),
        (status = 400, description = "A bad situation, option or policy id; the body names the field", body = Error),
        (status = 409, description = "The learned back-end was asked for and the collection has no trained policy", body = Error),
        (status = 422, description = "The situation cannot be used", body = Error),
        (status = 500, description = "The verification stage failed; error.stage and the trace so far", body = Error),
        (status = 502, description = "The MLLM is down or answered garbage; error.stage and the trace so far", body = Error),
        (status = 504, description = "The MLLM timed out; error.stage and the trace so far", body = Error),
    ))]
async fn drive_route(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Response, ApiError> {
    let (req, p, mllm) = prepared(&st, c, body, true).await?;
    match p.drive(mllm.as_ref(), &req.options).await? {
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
