//! `/v1/collections/{c}/payload-index`: declare (PUT) and drop (DELETE `.../{field}`) payload
//! indexes.

use axum::extract::State;
use axum::Json;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use safeauto_collection::Reads;

use crate::api;
use crate::api::payload_index::{PayloadIndexBody, PayloadIndexResponse};
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::openapi::{CollectionPath, Error, PayloadIndexPath};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create))
        .routes(routes!(drop_index))
}

#[utoipa::path(put, path = "/v1/collections/{c}/payload-index", operation_id = "create_payload_index",
    tag = "collections",
    summary = "Declare a payload index (keyword, integer or float) that filters use over the index generation",
    params(CollectionPath),
    request_body(content = PayloadIndexBody, content_type = "application/json"),
    responses(
        (status = 200, description = "Whether it changed anything, and the collection's indexes now", body = PayloadIndexResponse),
        (status = 400, description = "A bad field name or type; the body names the field", body = Error),
        (status = 409, description = "The backend has no payload indexes", body = Error),
    ))]
async fn create(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<PayloadIndexResponse>, ApiError> {
    let spec = api::payload_index::parse(body.json()?)?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.backend(&c)?;
        let indexes = coll.require_reads()?;
        let field = spec.field.clone();
        let changed = indexes.create_payload_index(spec)?;
        Ok(answer(indexes, field, changed))
    })
    .await?;
    Ok(Json(r))
}

#[utoipa::path(delete, path = "/v1/collections/{c}/payload-index/{field}", operation_id = "drop_payload_index",
    tag = "collections", summary = "Drop a payload index (filters on the field then check rows one by one)",
    params(PayloadIndexPath),
    responses(
        (status = 200, description = "Whether there was one, and the collection's indexes now", body = PayloadIndexResponse),
        (status = 400, description = "A bad field name", body = Error),
        (status = 409, description = "The backend has no payload indexes", body = Error),
    ))]
async fn drop_index(
    State(st): State<AppState>,
    Path((c, field)): Path<(String, String)>,
) -> Result<Json<PayloadIndexResponse>, ApiError> {
    let field = api::payload_index::check_field(&field, "field")?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.backend(&c)?;
        let indexes = coll.require_reads()?;
        let changed = indexes.drop_payload_index(&field)?;
        Ok(answer(indexes, field, changed))
    })
    .await?;
    Ok(Json(r))
}

fn answer(coll: &dyn Reads, field: String, changed: bool) -> PayloadIndexResponse {
    PayloadIndexResponse {
        field,
        changed,
        payload_indexes: coll.payload_indexes(),
    }
}
