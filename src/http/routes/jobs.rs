//! Background work: index builds, projector and policy training, the embedder choice, and the
//! job registry.

use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::{get, post, put};
use axum::{Json, Router};
use serde::Serialize;

use std::sync::Arc;

use safeauto_collection::{JobKind, JobStatus};
use safeauto_drive::CollectionRetriever;
use safeauto_storage::FieldError;

use crate::api;
use crate::data::bddx::Bddx;
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/collections/{c}/index", post(start_index))
        .route("/v1/collections/{c}/train", post(start_train))
        .route("/v1/collections/{c}/train/{job}", get(train_status))
        .route("/v1/collections/{c}/train-policy", post(start_train_policy))
        .route(
            "/v1/collections/{c}/train-policy/{job}",
            get(train_policy_status),
        )
        .route("/v1/collections/{c}/embedder", put(use_embedder))
        .route("/v1/jobs", get(list_jobs))
        .route("/v1/jobs/{id}", get(get_job).delete(cancel_job))
}

#[derive(Serialize)]
pub struct JobList {
    pub jobs: Vec<JobStatus>,
}

#[derive(Serialize)]
pub struct Cancelling {
    pub cancelling: u64,
}

#[derive(Serialize)]
pub struct EmbedderChoice {
    pub embedder: String,
}

/// A job id from a path segment; `field` names the segment in the error.
fn job_id(id: &str, field: &str) -> Result<u64, FieldError> {
    id.parse().map_err(|_| {
        FieldError::new(
            "invalid_value",
            field,
            format!("job id {id:?} is not a number"),
        )
    })
}

async fn start_index(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<(StatusCode, Json<JobStatus>), ApiError> {
    let params = api::index::parse(body.json()?)?;
    let job = st.svc.start_index_job(&c, params)?;
    Ok((StatusCode::ACCEPTED, Json(job)))
}

async fn start_train(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<(StatusCode, Json<JobStatus>), ApiError> {
    let req = api::train::parse(body.json()?)?;
    let svc = st.svc.clone();
    // The precheck reads every row: blocking work.
    let job = blocking(move || Ok(svc.start_train_job(&c, req)?)).await?;
    Ok((StatusCode::ACCEPTED, Json(job)))
}

async fn start_train_policy(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<(StatusCode, Json<JobStatus>), ApiError> {
    let config = api::train::parse_policy(body.json()?)?;
    let svc = st.svc.clone();
    // The precheck counts the collection's rows: blocking work.
    let job = blocking(move || {
        let retriever = CollectionRetriever {
            collection: svc.collection(&c)?,
            reader: Arc::new(Bddx),
        };
        Ok(safeauto_drive::start_policy_job(&svc, retriever, config)?)
    })
    .await?;
    Ok((StatusCode::ACCEPTED, Json(job)))
}

async fn use_embedder(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<EmbedderChoice>, ApiError> {
    let req = api::train::parse_use_embedder(body.json()?)?;
    let svc = st.svc.clone();
    let embedder = blocking(move || Ok(svc.backend(&c)?.use_embedder(&req.model)?)).await?;
    Ok(Json(EmbedderChoice { embedder }))
}

async fn list_jobs(State(st): State<AppState>) -> Json<JobList> {
    Json(JobList {
        jobs: st.svc.jobs.list(),
    })
}

async fn get_job(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobStatus>, ApiError> {
    Ok(Json(st.svc.jobs.get(job_id(&id, "id")?)?))
}

/// A job of `kind` on collection `c`, `job` from the path.
fn job_of(st: &AppState, kind: JobKind, c: &str, job: &str) -> Result<Json<JobStatus>, ApiError> {
    Ok(Json(st.svc.jobs.get_for(
        job_id(job, "job")?,
        kind,
        &st.svc.resolve(c),
    )?))
}

async fn train_status(
    State(st): State<AppState>,
    Path((c, job)): Path<(String, String)>,
) -> Result<Json<JobStatus>, ApiError> {
    job_of(&st, JobKind::Train, &c, &job)
}

async fn train_policy_status(
    State(st): State<AppState>,
    Path((c, job)): Path<(String, String)>,
) -> Result<Json<JobStatus>, ApiError> {
    job_of(&st, JobKind::TrainPolicy, &c, &job)
}

async fn cancel_job(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Cancelling>, ApiError> {
    let id = job_id(&id, "id")?;
    st.svc.jobs.cancel(id)?;
    Ok(Json(Cancelling { cancelling: id }))
}
