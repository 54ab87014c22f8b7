//! `/v1/collections/{c}/payload-index`: declare (PUT) and drop (DELETE `.../{field}`) payload
//! indexes.

use axum::extract::State;
use axum::routing::{delete, put};
use axum::{Json, Router};

use safeauto_collection::Collection;

use crate::api;
use crate::api::payload_index::PayloadIndexResponse;
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/collections/{c}/payload-index", put(create))
        .route(
            "/v1/collections/{c}/payload-index/{field}",
            delete(drop_index),
        )
}

async fn create(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<PayloadIndexResponse>, ApiError> {
    let spec = api::payload_index::parse(body.json()?)?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.collection(&c)?;
        let field = spec.field.clone();
        let changed = coll.create_payload_index(spec)?;
        Ok(answer(&coll, field, changed))
    })
    .await?;
    Ok(Json(r))
}

async fn drop_index(
    State(st): State<AppState>,
    Path((c, field)): Path<(String, String)>,
) -> Result<Json<PayloadIndexResponse>, ApiError> {
    let field = api::payload_index::check_field(&field, "field")?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.collection(&c)?;
        let changed = coll.drop_payload_index(&field)?;
        Ok(answer(&coll, field, changed))
    })
    .await?;
    Ok(Json(r))
}

fn answer(coll: &Collection, field: String, changed: bool) -> PayloadIndexResponse {
    PayloadIndexResponse {
        field,
        changed,
        payload_indexes: coll.payload_indexes(),
    }
}
