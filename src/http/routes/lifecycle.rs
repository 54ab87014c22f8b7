//! `DELETE /v1/collections/{c}` and `/v1/aliases`: dropping collections, naming them.

use axum::extract::State;
use axum::Json;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::api::lifecycle::{parse_put_alias, Alias, AliasList, AliasSet, Dropped, PutAlias};
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::openapi::{AliasPath, CollectionPath, Error};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(drop_collection))
        .routes(routes!(list_aliases))
        .routes(routes!(put_alias, delete_alias))
}

#[utoipa::path(delete, path = "/v1/collections/{c}", operation_id = "drop_collection",
    tag = "collections",
    summary = "Drop a collection: new requests get 404 at once, its jobs are cancelled, its files go once in-flight requests are done",
    params(CollectionPath),
    responses(
        (status = 200, description = "Dropped", body = Dropped),
        (status = 409, description = "An alias names it (`collection_aliased`), requests did not finish within 10 s (`collection_busy`)", body = Error),
        (status = 502, description = "A Milvus-backed collection: Milvus refused to drop its collections (nothing changed here; ask again)", body = Error),
        (status = 503, description = "The collection did not open, or (Milvus-backed) Milvus is unreachable: nothing changed, ask again", body = Error),
    ))]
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

#[utoipa::path(get, path = "/v1/aliases", operation_id = "list_aliases", tag = "collections",
    summary = "Every alias and the collection it names",
    responses((status = 200, description = "The aliases", body = AliasList)))]
async fn list_aliases(State(st): State<AppState>) -> Json<AliasList> {
    Json(AliasList::new(st.svc.aliases()))
}

#[utoipa::path(put, path = "/v1/aliases/{a}", operation_id = "put_alias", tag = "collections",
    summary = "Create an alias or move it to another collection in one step",
    params(AliasPath),
    request_body(content = PutAlias, content_type = "application/json"),
    responses(
        (status = 200, description = "The alias, the collection it names now and the one before", body = AliasSet),
        (status = 400, description = "A bad alias or collection name; the body names the field", body = Error),
        (status = 404, description = "No such collection", body = Error),
        (status = 409, description = "The alias would shadow a collection", body = Error),
    ))]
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

#[utoipa::path(delete, path = "/v1/aliases/{a}", operation_id = "delete_alias", tag = "collections",
    summary = "Remove an alias (the collection stays)",
    params(AliasPath),
    responses(
        (status = 200, description = "The alias removed and the collection it named", body = Alias),
        (status = 400, description = "A bad alias name", body = Error),
        (status = 404, description = "No such alias", body = Error),
    ))]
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
