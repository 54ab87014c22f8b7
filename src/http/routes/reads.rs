//! `/v1/collections/{c}/experiences/{get,scroll,count,delete}`: reads by id and by filter, and
//! deletes by ids or by filter, each within one snapshot of the collection.

use axum::extract::State;
use axum::Json;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::api::collections::ExperienceOut;
use crate::api::reads::{
    self, CountBody, CountResponse, DeleteBody, DeleteResponse, GetBody, GetResponse, ScrollBody,
    ScrollResponse,
};
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::openapi::{CollectionPath, Error};
use crate::http::routes::points::{self, Deleted};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(get_many, get_named_get, delete_named_get))
        .routes(routes!(scroll, get_named_scroll, delete_named_scroll))
        .routes(routes!(count, get_named_count, delete_named_count))
        .routes(routes!(delete, get_named_delete, delete_named_delete))
}

/// `GET` and `DELETE` of `.../experiences/<verb>`: the experience whose id is `<verb>`. The
/// POST routes of these four paths shadow `.../experiences/{id}` for those ids; the by-id
/// methods stay, each documented on its own path.
macro_rules! by_id {
    ($get:ident, $delete:ident, $path:literal, $id:literal, $get_op:literal, $delete_op:literal) => {
        #[utoipa::path(get, path = $path, operation_id = $get_op, tag = "experiences",
            summary = "Fetch the experience whose id is this path's last segment (the POST on this path is a read of many)",
            params(CollectionPath),
            responses(
                (status = 200, description = "The experience in the ingest format", body = serde_json::Value),
                (status = 404, description = "No such collection or experience", body = Error),
            ))]
        async fn $get(
            st: State<AppState>,
            Path(c): Path<String>,
        ) -> Result<Json<ExperienceOut>, ApiError> {
            points::get_experience(st, Path((c, $id.to_string()))).await
        }

        #[utoipa::path(delete, path = $path, operation_id = $delete_op, tag = "experiences",
            summary = "Delete the experience whose id is this path's last segment (durable before the answer)",
            params(CollectionPath),
            responses(
                (status = 200, description = "Deleted", body = Deleted),
                (status = 404, description = "No such collection or experience", body = Error),
            ))]
        async fn $delete(
            st: State<AppState>,
            Path(c): Path<String>,
        ) -> Result<Json<Deleted>, ApiError> {
            points::delete_experience(st, Path((c, $id.to_string()))).await
        }
    };
}

by_id!(
    get_named_get,
    delete_named_get,
    "/v1/collections/{c}/experiences/get",
    "get",
    "get_experience_named_get",
    "delete_experience_named_get"
);
by_id!(
    get_named_scroll,
    delete_named_scroll,
    "/v1/collections/{c}/experiences/scroll",
    "scroll",
    "get_experience_named_scroll",
    "delete_experience_named_scroll"
);
by_id!(
    get_named_count,
    delete_named_count,
    "/v1/collections/{c}/experiences/count",
    "count",
    "get_experience_named_count",
    "delete_experience_named_count"
);
by_id!(
    get_named_delete,
    delete_named_delete,
    "/v1/collections/{c}/experiences/delete",
    "delete",
    "get_experience_named_delete",
    "delete_experience_named_delete"
);

#[utoipa::path(post, path = "/v1/collections/{c}/experiences/get", operation_id = "get_experiences",
    tag = "experiences", summary = "Fetch up to 10,000 experiences by id, in one snapshot",
    params(CollectionPath),
    request_body(content = GetBody, content_type = "application/json"),
    responses(
        (status = 200, description = "The experiences found, and the ids that are not in the collection", body = GetResponse),
        (status = 400, description = "A bad id list; the body names the field", body = Error),
        (status = 409, description = "The backend does not serve this read", body = Error),
    ))]
async fn get_many(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<GetResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.backend(&c)?;
        let rows = coll.require_reads()?;
        let (ids, p) = reads::parse_get(&body.bytes)?;
        Ok(GetResponse::new(rows.get_many(&ids, p), coll.schema(), p))
    })
    .await?;
    Ok(Json(r))
}

#[utoipa::path(post, path = "/v1/collections/{c}/experiences/scroll", operation_id = "scroll",
    tag = "experiences", summary = "Page through the live experiences in id order, optionally filtered",
    params(CollectionPath),
    request_body(content = ScrollBody, content_type = "application/json"),
    responses(
        (status = 200, description = "One page; send `next_offset` back as `offset` for the next (null: done)", body = ScrollResponse),
        (status = 400, description = "A bad limit, offset or filter; the body names the field", body = Error),
        (status = 409, description = "The backend does not scroll", body = Error),
    ))]
async fn scroll(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<ScrollResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.backend(&c)?;
        let rows = coll.require_reads()?;
        let req = reads::parse_scroll(&body.bytes, coll.schema())?;
        Ok(ScrollResponse::new(
            rows.scroll(&req),
            coll.schema(),
            req.projection,
        ))
    })
    .await?;
    Ok(Json(r))
}

#[utoipa::path(post, path = "/v1/collections/{c}/experiences/count", operation_id = "count",
    tag = "experiences", summary = "Count the live experiences a filter selects (exact)",
    params(CollectionPath),
    request_body(content = CountBody, content_type = "application/json"),
    responses(
        (status = 200, description = "The count", body = CountResponse),
        (status = 400, description = "A bad filter; the body names the field", body = Error),
        (status = 409, description = "The backend does not count", body = Error),
    ))]
async fn count(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<CountResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let count = blocking(move || {
        let coll = svc.backend(&c)?;
        let rows = coll.require_reads()?;
        let f = reads::parse_count(&body.bytes, coll.schema())?;
        Ok(rows.count_matching(&f))
    })
    .await?;
    Ok(Json(CountResponse { count }))
}

#[utoipa::path(post, path = "/v1/collections/{c}/experiences/delete", operation_id = "delete_experiences",
    tag = "experiences", summary = "Delete by ids or by filter (durable before the answer)",
    params(CollectionPath),
    request_body(content = DeleteBody, content_type = "application/json"),
    responses(
        (status = 200, description = "How many were deleted", body = DeleteResponse),
        (status = 400, description = "Neither or both of ids and filter, an empty filter, or a bad one; the body names the field", body = Error),
        (status = 409, description = "The backend does not delete by filter", body = Error),
    ))]
async fn delete(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<DeleteResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let deleted = blocking(move || {
        let coll = svc.backend(&c)?;
        let rows = coll.require_reads()?;
        let sel = reads::parse_delete(&body.bytes, coll.schema())?;
        Ok(rows.delete_selected(&sel)?)
    })
    .await?;
    Ok(Json(DeleteResponse { deleted }))
}
