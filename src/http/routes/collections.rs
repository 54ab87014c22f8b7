//! `/v1/collections`: create, list, describe, compact.

use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use safeauto_collection::{CollectionInfo, CollectionStatus};

use crate::api;
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::openapi::{self, CollectionPath, Error};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_collection, list_collections))
        .routes(routes!(get_collection))
        .routes(routes!(compact))
}

#[derive(Serialize, ToSchema)]
pub struct CollectionList {
    /// Every collection on disk, served or not.
    pub collections: Vec<String>,
    #[schema(value_type = Vec<openapi::CollectionStatusDoc>)]
    /// Each one's state; one that does not serve carries its error and the file at fault
    /// (relative to the data directory).
    pub status: Vec<CollectionStatus>,
}

#[derive(Serialize, ToSchema)]
pub struct Compacted {
    /// Whether there was a log to compact.
    pub compacted: bool,
}

#[utoipa::path(post, path = "/v1/collections", operation_id = "create_collection",
    tag = "collections", summary = "Create a collection from a built-in or inline schema",
    request_body(content = openapi::CreateCollection, content_type = "application/json"),
    responses(
        (status = 201, description = "Created", body = openapi::CollectionInfoDoc),
        (status = 400, description = "A bad name, schema or backend; the body names the field", body = Error),
        (status = 409, description = "The collection exists", body = Error),
        (status = 503, description = "The backend is unavailable", body = Error),
    ))]
async fn create_collection(
    State(st): State<AppState>,
    body: Body,
) -> Result<(StatusCode, Json<CollectionInfo>), ApiError> {
    let (name, schema, backend) = api::collections::parse_create(body.json()?)?;
    let svc = st.svc.clone();
    let info = blocking(move || Ok(svc.create_with(&name, schema, &backend)?.info()?)).await?;
    Ok((StatusCode::CREATED, Json(info)))
}

#[utoipa::path(get, path = "/v1/collections", operation_id = "list_collections",
    tag = "collections", summary = "List collections, served or not, with their state",
    responses((status = 200, description = "Every collection on disk", body = CollectionList)))]
async fn list_collections(State(st): State<AppState>) -> Json<CollectionList> {
    let status = st.svc.statuses();
    Json(CollectionList {
        collections: status.iter().map(|s| s.name.clone()).collect(),
        status,
    })
}

#[utoipa::path(get, path = "/v1/collections/{c}", operation_id = "get_collection",
    tag = "collections", summary = "Schema, counts, embedder and storage state of a collection",
    params(CollectionPath),
    responses(
        (status = 200, description = "The collection", body = openapi::CollectionInfoDoc),
    ))]
async fn get_collection(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<Json<CollectionInfo>, ApiError> {
    let svc = st.svc.clone();
    Ok(Json(blocking(move || Ok(svc.backend(&c)?.info()?)).await?))
}

#[utoipa::path(post, path = "/v1/collections/{c}/compact", operation_id = "compact",
    tag = "collections", summary = "Compact the write-ahead log into a segment",
    params(CollectionPath),
    request_body(content = serde_json::Value, content_type = "application/json",
        description = "Ignored; like every POST it must be sent as application/json (`{}`), which closes cross-site requests"),
    responses(
        (status = 200, description = "Compacted", body = Compacted),
        (status = 409, description = "The backend does not compact", body = Error),
    ))]
async fn compact(
    State(st): State<AppState>,
    Path(c): Path<String>,
    // Not read, but bounded like every body (413 past --max-body-mb).
    _body: Body,
) -> Result<Json<Compacted>, ApiError> {
    let svc = st.svc.clone();
    let compacted = blocking(move || Ok(svc.backend(&c)?.compact()?)).await?;
    Ok(Json(Compacted { compacted }))
}
