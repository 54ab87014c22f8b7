//! `/v1/collections/{c}/query` and `/query/batch`.

use std::time::Instant;

use axum::extract::State;
use axum::Json;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::api;
use crate::api::query::{BatchResponse, QueryResponse};
use crate::http::error::ApiError;
use crate::http::extract::{Body, Path};
use crate::http::openapi::{self, CollectionPath, Error};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(query))
        .routes(routes!(query_batch))
}

#[utoipa::path(post, path = "/v1/collections/{c}/query", operation_id = "query",
    tag = "search", summary = "Top-K similar experiences",
    params(CollectionPath),
    request_body(content = openapi::Query, content_type = "application/json"),
    responses(
        (status = 200, description = "The hits, best first", body = QueryResponse),
        (status = 400, description = "A bad query; the body names the field", body = Error),
        (status = 422, description = "A filter the backend cannot apply", body = Error),
        (status = 503, description = "Past the query deadline (--query-timeout-s), or the collection did not open", body = Error),
    ))]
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

#[utoipa::path(post, path = "/v1/collections/{c}/query/batch", operation_id = "query_batch",
    tag = "search", summary = "Several queries in one snapshot (exact batches scored as one GEMM)",
    params(CollectionPath),
    request_body(content = openapi::QueryBatch, content_type = "application/json"),
    responses(
        (status = 200, description = "One answer per query, in order", body = BatchResponse),
        (status = 400, description = "A bad query; the body names it, e.g. queries[3].k", body = Error),
        (status = 413, description = "Too many queries or hits in one batch, or the body is too large", body = Error),
        (status = 422, description = "A filter the backend cannot apply", body = Error),
        (status = 503, description = "Past the query deadline (--query-timeout-s), or the collection did not open", body = Error),
    ))]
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
