//! `/v1/collections/{c}/experiences`: ingest (JSON or NDJSON), get and delete by id.

use axum::extract::State;
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Serialize;

use crate::api::collections::ExperienceOut;
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::metrics::CollectionLabels;
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/collections/{c}/experiences", post(ingest))
        .route(
            "/v1/collections/{c}/experiences/{id}",
            get(get_experience).delete(delete_experience),
        )
}

#[derive(Serialize)]
pub struct Accepted {
    pub accepted: usize,
}

#[derive(Serialize)]
pub struct Deleted {
    pub deleted: String,
}

async fn ingest(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<Accepted>, ApiError> {
    let svc = st.svc.clone();
    let name = c.clone();
    // Parsing a large body is CPU work too: off the async workers with the write.
    let accepted = blocking(move || {
        let coll = svc.backend(&name)?;
        let batch = body.experiences(coll.schema())?;
        Ok(coll.upsert(batch)?)
    })
    .await?;
    st.metrics
        .ingested
        .get_or_create(&CollectionLabels { collection: c })
        .inc_by(accepted as u64);
    Ok(Json(Accepted { accepted }))
}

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

pub(super) async fn delete_experience(
    State(st): State<AppState>,
    Path((c, id)): Path<(String, String)>,
) -> Result<Json<Deleted>, ApiError> {
    let svc = st.svc.clone();
    let idc = id.clone();
    blocking(move || Ok(svc.backend(&c)?.delete(&idc)?)).await?;
    Ok(Json(Deleted { deleted: id }))
}
