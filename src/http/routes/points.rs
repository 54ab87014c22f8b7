//! `/v1/collections/{c}/experiences`: ingest (JSON or NDJSON), get and delete by id.

use axum::extract::State;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::api::collections::ExperienceOut;
use crate::api::ingest::Reader;
use crate::http::error::ApiError;
use crate::http::extract::{BodyStream, Path};
use crate::http::metrics::CollectionLabels;
use crate::http::openapi::{self, CollectionPath, Error, ExperiencePath};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(ingest))
        .routes(routes!(get_experience, delete_experience))
}

#[derive(Serialize, ToSchema)]
pub struct Accepted {
    /// Experiences written (the whole batch).
    pub accepted: usize,
}

#[derive(Serialize, ToSchema)]
pub struct Deleted {
    /// The id deleted.
    pub deleted: String,
}

#[utoipa::path(post, path = "/v1/collections/{c}/experiences", operation_id = "ingest",
    tag = "experiences",
    summary = "Ingest a batch (JSON, NDJSON or an Arrow IPC stream); all-or-nothing; answered once durable",
    params(CollectionPath),
    request_body(content(
        (openapi::IngestExperiences = "application/json"),
        (String = "application/x-ndjson"),
        (String = "application/vnd.apache.arrow.stream"),
    ), description = "JSON `{\"experiences\": [...]}`, one experience per line (NDJSON), or an Arrow IPC stream: id, one FixedSizeList<float32> column per modality, predicates, text, payload"),
    responses(
        (status = 200, description = "Durable", body = Accepted),
        (status = 400, description = "A bad experience; the body names it, e.g. experiences[3].control; nothing is written", body = Error),
        (status = 413, description = "The body or the batch is too large", body = Error),
        (status = 415, description = "Not JSON, NDJSON or Arrow", body = Error),
        (status = 503, description = "The collection did not open, or its backend is unavailable", body = Error),
    ))]
async fn ingest(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: BodyStream,
) -> Result<Json<Accepted>, ApiError> {
    let (svc, name) = (st.svc.clone(), c.clone());
    // A collection not open yet is opened here, replaying its log: off the async workers.
    let coll = match blocking(move || Ok(svc.backend(&name)?)).await {
        Ok(coll) => coll,
        Err(e) => {
            // Read anyway, so a body over the limit or too slow answers first, as elsewhere.
            body.read(|_| {}).await?;
            return Err(e);
        }
    };
    // Rows are read on the pool while the rest of the body arrives.
    let mut reader = Reader::new(coll.schema().clone(), body.encoding.into(), body.size_hint);
    body.read(|piece| reader.push(piece)).await?;
    // The last rows and the durable write block: off the async workers.
    let accepted = blocking(move || Ok(coll.upsert(reader.finish()?)?)).await?;
    st.metrics
        .ingested
        .get_or_create(&CollectionLabels { collection: c })
        .inc_by(accepted as u64);
    Ok(Json(Accepted { accepted }))
}

#[utoipa::path(get, path = "/v1/collections/{c}/experiences/{id}", operation_id = "get_experience",
    tag = "experiences", summary = "Fetch one experience in the ingest format",
    params(ExperiencePath),
    responses(
        (status = 200, description = "The experience: id, one field per modality, predicates, text, payload", body = serde_json::Value),
        (status = 404, description = "No such collection or experience", body = Error),
    ))]
pub(super) async fn get_experience(
    State(st): State<AppState>,
    Path((c, id)): Path<(String, String)>,
) -> Result<Json<ExperienceOut>, ApiError> {
    let svc = st.svc.clone();
    Ok(Json(
        blocking(move || {
            let coll = svc.backend(&c)?;
            Ok(ExperienceOut::new(coll.get(&id)?, coll.schema()))
        })
        .await?,
    ))
}

#[utoipa::path(delete, path = "/v1/collections/{c}/experiences/{id}", operation_id = "delete_experience",
    tag = "experiences", summary = "Delete one experience (durable before the answer)",
    params(ExperiencePath),
    responses(
        (status = 200, description = "Deleted", body = Deleted),
        (status = 404, description = "No such collection or experience", body = Error),
    ))]
pub(super) async fn delete_experience(
    State(st): State<AppState>,
    Path((c, id)): Path<(String, String)>,
) -> Result<Json<Deleted>, ApiError> {
    let svc = st.svc.clone();
    let idc = id.clone();
    blocking(move || Ok(svc.backend(&c)?.delete(&idc)?)).await?;
    Ok(Json(Deleted { deleted: id }))
}
