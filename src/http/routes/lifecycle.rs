//! `DELETE /v1/collections/{c}` and `/v1/aliases`: dropping collections, naming them.

use axum::extract::State;
use axum::routing::{delete, get, put};
use axum::{Json, Router};

use crate::api::lifecycle::{parse_put_alias, Alias, AliasList, AliasSet, Dropped};
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/collections/{c}", delete(drop_collection))
        .route("/v1/aliases", get(list_aliases))
        .route("/v1/aliases/{a}", put(put_alias).delete(delete_alias))
}

async fn drop_collection(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<Json<Dropped>, ApiError> {
    let svc = st.svc.clone();
    blocking(move || {
        svc.drop_collection(&c)?;
        Ok(Json(Dropped { dropped: c }))
    })
    .await
}

async fn list_aliases(State(st): State<AppState>) -> Json<AliasList> {
    Json(AliasList::new(st.svc.aliases()))
}

async fn put_alias(
    State(st): State<AppState>,
    Path(a): Path<String>,
    body: Body,
) -> Result<Json<AliasSet>, ApiError> {
    let collection = parse_put_alias(body.json()?)?;
    let svc = st.svc.clone();
    blocking(move || {
        let previous = svc.put_alias(&a, &collection)?;
        Ok(Json(AliasSet {
            alias: a,
            collection,
            previous,
        }))
    })
    .await
}

async fn delete_alias(
    State(st): State<AppState>,
    Path(a): Path<String>,
) -> Result<Json<Alias>, ApiError> {
    let svc = st.svc.clone();
    blocking(move || {
        let collection = svc.delete_alias(&a)?;
        Ok(Json(Alias {
            alias: a,
            collection,
        }))
    })
    .await
}
