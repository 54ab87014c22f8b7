//! Background work: index builds, projector and policy training, the embedder choice, and the
//! job registry.

use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use safeauto_collection::{JobKind, JobStatus};
use safeauto_drive::CollectionRetriever;
use safeauto_storage::FieldError;

use crate::api;
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::openapi::{self, CollectionJobPath, CollectionPath, Error, JobPath, JobStatusDoc};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(start_index))
        .routes(routes!(start_train))
        .routes(routes!(train_status))
        .routes(routes!(start_train_policy))
        .routes(routes!(train_policy_status))
        .routes(routes!(use_embedder))
        .routes(routes!(list_jobs))
        .routes(routes!(get_job, cancel_job))
}

#[derive(Serialize, ToSchema)]
pub struct JobList {
    #[schema(value_type = Vec<JobStatusDoc>)]
    pub jobs: Vec<JobStatus>,
}

#[derive(Serialize, ToSchema)]
pub struct Cancelling {
    /// The id of the job asked to stop.
    pub cancelling: u64,
}

#[derive(Serialize, ToSchema)]
pub struct EmbedderChoice {
    /// The embedder queries now use.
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

#[utoipa::path(post, path = "/v1/collections/{c}/index", operation_id = "start_index",
    tag = "jobs", summary = "Start an index build job (HNSW generation)",
    params(CollectionPath),
    request_body(content = api::index::IndexBody, content_type = "application/json",
        description = "Build parameters; every field is optional (`{}`: the defaults)"),
    responses(
        (status = 202, description = "Started; poll /v1/jobs/{id}", body = JobStatusDoc),
        (status = 400, description = "A bad parameter, or a job too large for --job-memory-mb; the body names the field", body = Error),
        (status = 409, description = "The collection cannot run this job now (empty, busy, or not supported by its backend)", body = Error),
    ))]
async fn start_index(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<(StatusCode, Json<JobStatus>), ApiError> {
    let params = api::index::parse(body.json()?)?;
    let job = st.svc.start_index_job(&c, params)?;
    Ok((StatusCode::ACCEPTED, Json(job)))
}

#[utoipa::path(post, path = "/v1/collections/{c}/train", operation_id = "start_train",
    tag = "jobs",
    summary = "Start a projector training job; every parameter is range-checked and the job's memory estimated before it starts",
    params(CollectionPath),
    request_body(content = openapi::TrainRequest, content_type = "application/json",
        description = "Training parameters; every field is optional (`{}` or an empty body: the defaults)"),
    responses(
        (status = 202, description = "Started; poll /v1/jobs/{id}", body = JobStatusDoc),
        (status = 400, description = "A bad parameter, or a job too large for --job-memory-mb; the body names the field", body = Error),
        (status = 409, description = "The collection cannot run this job now (empty, busy, or not supported by its backend)", body = Error),
        (status = 422, description = "The collection cannot train (e.g. a text encoder that needs texts it lacks)", body = Error),
    ))]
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

#[utoipa::path(post, path = "/v1/collections/{c}/train-policy", operation_id = "start_train_policy",
    tag = "jobs",
    summary = "Start a learned-policy training job, range-checked and its memory estimated before it starts",
    params(CollectionPath),
    request_body(content = openapi::TrainPolicyRequest, content_type = "application/json",
        description = "Training parameters; every field is optional (`{}` or an empty body: the defaults)"),
    responses(
        (status = 202, description = "Started; poll /v1/jobs/{id}", body = JobStatusDoc),
        (status = 400, description = "A bad parameter, or a job too large for --job-memory-mb; the body names the field", body = Error),
        (status = 409, description = "The collection cannot run this job now (empty, busy, or not supported by its backend)", body = Error),
    ))]
async fn start_train_policy(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<(StatusCode, Json<JobStatus>), ApiError> {
    let config = api::train::parse_policy(body.json()?)?;
    let svc = st.svc.clone();
    // The precheck counts the collection's rows: blocking work.
    let job = blocking(move || {
        let collection = svc.backend(&c)?;
        // A backend without these reads is answered before the request is looked at, as every
        // route that needs them is.
        collection.require_reads()?;
        let retriever = CollectionRetriever {
            reader: crate::data::reader_for(collection.schema()),
            collection,
        };
        Ok(safeauto_drive::start_policy_job(&svc, retriever, config)?)
    })
    .await?;
    Ok((StatusCode::ACCEPTED, Json(job)))
}

#[utoipa::path(put, path = "/v1/collections/{c}/embedder", operation_id = "use_embedder",
    tag = "jobs", summary = "Choose the embedder queries use: baseline or a trained model",
    params(CollectionPath),
    request_body(content = api::train::UseEmbedder, content_type = "application/json"),
    responses(
        (status = 200, description = "Switched", body = EmbedderChoice),
        (status = 400, description = "A bad body; the body names the field", body = Error),
        (status = 404, description = "No such collection or model", body = Error),
        (status = 409, description = "Not supported by the collection's backend", body = Error),
    ))]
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

#[utoipa::path(get, path = "/v1/jobs", operation_id = "list_jobs",
    tag = "jobs", summary = "Background jobs (index builds, training)",
    responses((status = 200, description = "Every job since the server started", body = JobList)))]
async fn list_jobs(State(st): State<AppState>) -> Json<JobList> {
    Json(JobList {
        jobs: st.svc.jobs.list(),
    })
}

#[utoipa::path(get, path = "/v1/jobs/{id}", operation_id = "get_job",
    tag = "jobs", summary = "One job's state, progress and result",
    params(JobPath),
    responses(
        (status = 200, description = "The job", body = JobStatusDoc),
        (status = 400, description = "The id is not a number", body = Error),
        (status = 404, description = "No such job", body = Error),
    ))]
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

#[utoipa::path(get, path = "/v1/collections/{c}/train/{job}", operation_id = "train_status",
    tag = "jobs", summary = "A projector training job of the collection",
    params(CollectionJobPath),
    responses(
        (status = 200, description = "The job", body = JobStatusDoc),
        (status = 400, description = "The job id is not a number", body = Error),
        (status = 404, description = "No such job of this kind on this collection", body = Error),
    ))]
async fn train_status(
    State(st): State<AppState>,
    Path((c, job)): Path<(String, String)>,
) -> Result<Json<JobStatus>, ApiError> {
    job_of(&st, JobKind::Train, &c, &job)
}

#[utoipa::path(get, path = "/v1/collections/{c}/train-policy/{job}", operation_id = "train_policy_status",
    tag = "jobs", summary = "A policy training job of the collection",
    params(CollectionJobPath),
    responses(
        (status = 200, description = "The job", body = JobStatusDoc),
        (status = 400, description = "The job id is not a number", body = Error),
        (status = 404, description = "No such job of this kind on this collection", body = Error),
    ))]
async fn train_policy_status(
    State(st): State<AppState>,
    Path((c, job)): Path<(String, String)>,
) -> Result<Json<JobStatus>, ApiError> {
    job_of(&st, JobKind::TrainPolicy, &c, &job)
}

#[utoipa::path(delete, path = "/v1/jobs/{id}", operation_id = "cancel_job",
    tag = "jobs", summary = "Cancel a job",
    params(JobPath),
    responses(
        (status = 200, description = "Asked to stop", body = Cancelling),
        (status = 400, description = "The id is not a number", body = Error),
        (status = 404, description = "No such job", body = Error),
    ))]
async fn cancel_job(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Cancelling>, ApiError> {
    let id = job_id(&id, "id")?;
    st.svc.jobs.cancel(id)?;
    Ok(Json(Cancelling { cancelling: id }))
}
