//! `/v1/collections`: create, list, describe, compact.

use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Serialize;

use safeauto_collection::{CollectionInfo, CollectionStatus};

use crate::api;
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route(
            "/v1/collections",
            post(create_collection).get(list_collections),
        )
        .route("/v1/collections/{c}", get(get_collection))
        .route("/v1/collections/{c}/compact", post(compact))
}

#[derive(Serialize)]
pub struct CollectionList {
    /// Every collection on disk, served or not.
    pub collections: Vec<String>,
    /// Each one's state; one that does not serve carries its error and the file at fault
    /// (relative to the data directory).
    pub status: Vec<CollectionStatus>,
}

#[derive(Serialize)]
pub struct Compacted {
    pub compacted: bool,
}

async fn create_collection(
    State(st): State<AppState>,
    body: Body,
) -> Result<(StatusCode, Json<CollectionInfo>), ApiError> {
    let (name, schema, backend) = api::collections::parse_create(body.json()?)?;
    let svc = st.svc.clone();
    let info = blocking(move || Ok(svc.create_with(&name, schema, &backend)?.info()?)).await?;
    Ok((StatusCode::CREATED, Json(info)))
}

async fn list_collections(State(st): State<AppState>) -> Json<CollectionList> {
    let status = st.svc.statuses();
    Json(CollectionList {
        collections: status.iter().map(|s| s.name.clone()).collect(),
        status,
    })
}

async fn get_collection(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<Json<CollectionInfo>, ApiError> {
    let svc = st.svc.clone();
    Ok(Json(blocking(move || Ok(svc.backend(&c)?.info()?)).await?))
}

async fn compact(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<Json<Compacted>, ApiError> {
    let svc = st.svc.clone();
    let compacted = blocking(move || Ok(svc.backend(&c)?.compact()?)).await?;
    Ok(Json(Compacted { compacted }))
}
