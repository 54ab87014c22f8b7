//! `/v1/collections/{c}/query` and `/query/batch`.

use std::time::Instant;

use axum::extract::State;
use axum::routing::post;
use axum::{Json, Router};

use crate::api;
use crate::api::query::{BatchResponse, QueryResponse};
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/collections/{c}/query", post(query))
        .route("/v1/collections/{c}/query/batch", post(query_batch))
}

async fn query(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<QueryResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let r = blocking(move || {
        let coll = svc.backend(&c)?;
        let q = api::query::parse(&body.bytes, coll.schema())?;
        Ok(coll.query(&q)?)
    })
    .await?;
    Ok(Json(r.into()))
}

async fn query_batch(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: Body,
) -> Result<Json<BatchResponse>, ApiError> {
    body.json()?;
    let svc = st.svc.clone();
    let t0 = Instant::now();
    // The work stops at the deadline too, not only the wait for it.
    let deadline = t0 + st.limits.query_deadline;
    let results = blocking(move || {
        let coll = svc.backend(&c)?;
        let qs = api::query::parse_batch(&body.bytes, coll.schema())?;
        Ok(coll.query_batch(&qs, Some(deadline))?)
    })
    .await?;
    Ok(Json(BatchResponse {
        results: results.into_iter().map(QueryResponse::from).collect(),
        took_ms: t0.elapsed().as_secs_f64() * 1e3,
    }))
}
