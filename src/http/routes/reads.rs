//! `/v1/collections/{c}/experiences/{get,scroll,count,delete}`: reads by id and by filter, and
//! deletes by ids or by filter, each within one snapshot of the collection.

use axum::extract::State;
use axum::routing::{post, MethodRouter};
use axum::{Json, Router};

use crate::api::reads::{self, CountResponse, DeleteResponse, GetResponse, ScrollResponse};
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::routes::points;
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    let at = |verb: &str| format!("/v1/collections/{{c}}/experiences/{verb}");
    Router::new()
        .route(&at("get"), also_by_id("get", post(get_many)))
        .route(&at("scroll"), also_by_id("scroll", post(scroll)))
        .route(&at("count"), also_by_id("count", post(count)))
        .route(&at("delete"), also_by_id("delete", post(delete)))
}

/// These paths shadow `GET`/`DELETE .../experiences/{id}` for the ids `get`, `scroll`, `count`
/// and `delete`: those methods still reach the experience of that id.
fn also_by_id(id: &'static str, m: MethodRouter<AppState>) -> MethodRouter<AppState> {
    m.get(move |st: State<AppState>, Path(c): Path<String>| {
        points::get_experience(st, Path((c, id.to_string())))
    })
    .delete(move |st: State<AppState>, Path(c): Path<String>| {
        points::delete_experience(st, Path((c, id.to_string())))
    })
}

async fn get_many(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<GetResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.collection(&c)?;
        let (ids, p) = reads::parse_get(&body.bytes)?;
        Ok(GetResponse::new(coll.get_many(&ids, p), coll.schema(), p))
    })
    .await?;
    Ok(Json(r))
}

async fn scroll(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<ScrollResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.collection(&c)?;
        let req = reads::parse_scroll(&body.bytes, coll.schema())?;
        Ok(ScrollResponse::new(
            coll.scroll(&req),
            coll.schema(),
            req.projection,
        ))
    })
    .await?;
    Ok(Json(r))
}

async fn count(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<CountResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let count = blocking(move || {
        let coll = svc.collection(&c)?;
        let f = reads::parse_count(&body.bytes, coll.schema())?;
        Ok(coll.count_matching(&f))
    })
    .await?;
    Ok(Json(CountResponse { count }))
}

async fn delete(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<DeleteResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let deleted = blocking(move || {
        let coll = svc.collection(&c)?;
        let sel = reads::parse_delete(&body.bytes, coll.schema())?;
        Ok(coll.delete_selected(&sel)?)
    })
    .await?;
    Ok(Json(DeleteResponse { deleted }))
}
