//! The REST API (axum). Handlers are thin: they read the transport (bodies, content types, path
//! parameters), run the service call on the blocking pool (fsync and scans are blocking work) and
//! map errors to the JSON envelope of [`error::ApiError`].

pub mod error;
pub mod metrics;
pub mod openapi;
pub mod pipeline;
pub mod train;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Path, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::{json, Value};

use crate::schema::Schema;
use crate::service::{Service, ServiceError};
use error::ApiError;
use metrics::{Metrics, RequestLabels, RouteLabels};

/// Default request body limit. One 1024-d experience is ~12 KB of JSON, so this holds ~5k.
pub const DEFAULT_MAX_BODY: usize = 64 << 20;

#[derive(Clone)]
pub struct AppState {
    pub svc: Arc<Service>,
    pub metrics: Arc<Metrics>,
}

/// A request body read in full, with rejections mapped to the JSON error envelope.
pub struct RawBody {
    pub bytes: Bytes,
    pub ndjson: bool,
}

impl<S: Send + Sync> FromRequest<S> for RawBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("application/json")
            .to_ascii_lowercase();
        let ndjson = ct.starts_with("application/x-ndjson") || ct.starts_with("application/jsonl");
        if !ndjson && !ct.starts_with("application/json") {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!("content type {ct:?}: send application/json or application/x-ndjson"),
                None,
            ));
        }
        let bytes = Bytes::from_request(req, state).await.map_err(|r| {
            if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::new(
                    StatusCode::PAYLOAD_TOO_LARGE,
                    "body_too_large",
                    r.body_text(),
                    None,
                )
            } else {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "unreadable_body",
                    r.body_text(),
                    None,
                )
            }
        })?;
        Ok(RawBody { bytes, ndjson })
    }
}

impl RawBody {
    pub fn json(&self) -> Result<Value, ApiError> {
        if self.ndjson {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "this endpoint takes application/json",
                None,
            ));
        }
        serde_json::from_slice(&self.bytes).map_err(|e| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "malformed_json",
                format!("body is not valid JSON: {e}"),
                Some("$"),
            )
        })
    }

    /// The experiences of an ingest body: `{"experiences": [...]}` or NDJSON lines.
    pub fn experiences(&self) -> Result<Vec<Value>, ApiError> {
        if !self.ndjson {
            let mut v = self.json()?;
            let Some(obj) = v.as_object_mut() else {
                return Err(ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "invalid_type",
                    "expected {\"experiences\": [...]}",
                    Some("$"),
                ));
            };
            if let Some(k) = obj.keys().find(|k| k.as_str() != "experiences") {
                return Err(ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "unknown_field",
                    "unknown field",
                    Some(k),
                ));
            }
            return match obj.remove("experiences") {
                Some(Value::Array(a)) => Ok(a),
                Some(_) => Err(ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "invalid_type",
                    "expected an array",
                    Some("experiences"),
                )),
                None => Err(ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "missing_field",
                    "required",
                    Some("experiences"),
                )),
            };
        }
        let text = std::str::from_utf8(&self.bytes).map_err(|e| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "malformed_json",
                format!("body is not UTF-8: {e}"),
                Some("$"),
            )
        })?;
        let mut out = Vec::new();
        for (ln, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let v: Value = serde_json::from_str(line).map_err(|e| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "malformed_json",
                    format!("line {}: not valid JSON: {e}", ln + 1),
                    Some(&format!("experiences[{}]", out.len())),
                )
            })?;
            out.push(v);
        }
        Ok(out)
    }
}

/// Run blocking service work off the async workers.
pub(crate) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ServiceError> + Send + 'static,
) -> Result<T, ApiError> {
    match tokio::task::spawn_blocking(f).await {
        Ok(r) => r.map_err(ApiError::from),
        Err(e) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            format!("worker failed: {e}"),
            None,
        )),
    }
}

async fn healthz() -> Json<Value> {
    Json(json!({"status": "ok"}))
}

async fn metrics_text(State(st): State<AppState>) -> Response {
    let body = st.metrics.render(&st.svc);
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        body,
    )
        .into_response()
}

async fn openapi_json() -> Json<Value> {
    Json(openapi::document())
}

async fn create_collection(
    State(st): State<AppState>,
    body: RawBody,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let v = body.json()?;
    let obj = v.as_object().ok_or_else(|| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            "invalid_type",
            "expected an object",
            Some("$"),
        )
    })?;
    if let Some(k) = obj
        .keys()
        .find(|k| !matches!(k.as_str(), "name" | "schema"))
    {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "unknown_field",
            "unknown field",
            Some(k),
        ));
    }
    let name = obj
        .get("name")
        .and_then(Value::as_str)
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "missing_field",
                "a string name is required",
                Some("name"),
            )
        })?
        .to_string();
    let schema = match obj.get("schema") {
        Some(Value::String(s)) => Schema::builtin(s)?,
        Some(o @ Value::Object(_)) => Schema::from_value(o.clone())?,
        _ => {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "missing_field",
                "schema: a built-in name (\"bddx\", \"drivelm\") or an inline schema object",
                Some("schema"),
            ))
        }
    };
    let svc = st.svc.clone();
    let info = blocking(move || {
        svc.create(&name, schema)?;
        svc.info(&name)
    })
    .await?;
    Ok((StatusCode::CREATED, Json(json!(info))))
}

async fn list_collections(State(st): State<AppState>) -> Json<Value> {
    Json(json!({"collections": st.svc.names()}))
}

async fn get_collection(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let svc = st.svc.clone();
    let info = blocking(move || svc.info(&c)).await?;
    Ok(Json(json!(info)))
}

async fn ingest(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: RawBody,
) -> Result<Json<Value>, ApiError> {
    let items = body.experiences()?;
    let svc = st.svc.clone();
    let name = c.clone();
    let n = blocking(move || svc.ingest(&name, &items)).await?;
    st.metrics
        .ingested
        .get_or_create(&metrics::CollectionLabels { collection: c })
        .inc_by(n as u64);
    Ok(Json(json!({"accepted": n})))
}

async fn get_experience(
    State(st): State<AppState>,
    Path((c, id)): Path<(String, String)>,
) -> Result<Json<Value>, ApiError> {
    let svc = st.svc.clone();
    Ok(Json(blocking(move || svc.get(&c, &id)).await?))
}

async fn delete_experience(
    State(st): State<AppState>,
    Path((c, id)): Path<(String, String)>,
) -> Result<Json<Value>, ApiError> {
    let svc = st.svc.clone();
    let idc = id.clone();
    blocking(move || svc.delete(&c, &idc)).await?;
    Ok(Json(json!({"deleted": id})))
}

async fn query(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: RawBody,
) -> Result<Json<Value>, ApiError> {
    let v = body.json()?;
    let svc = st.svc.clone();
    let r = blocking(move || svc.query(&c, &v)).await?;
    Ok(Json(json!(r)))
}

async fn query_batch(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: RawBody,
) -> Result<Json<Value>, ApiError> {
    let v = body.json()?;
    let queries = match v.get("queries") {
        Some(Value::Array(a)) => a.clone(),
        _ => {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "missing_field",
                "expected {\"queries\": [...]}",
                Some("queries"),
            ))
        }
    };
    if queries.len() > 10_000 {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "batch_too_large",
            "at most 10000 queries per batch",
            Some("queries"),
        ));
    }
    let svc = st.svc.clone();
    let t0 = Instant::now();
    let r = blocking(move || svc.query_batch(&c, &queries)).await?;
    Ok(Json(
        json!({"results": r, "took_ms": t0.elapsed().as_secs_f64() * 1e3}),
    ))
}

async fn start_index(
    State(st): State<AppState>,
    Path(c): Path<String>,
    body: RawBody,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let v = if body.bytes.is_empty() {
        json!({})
    } else {
        body.json()?
    };
    let params = crate::service::parse_index_params(&v)?;
    st.svc.engine(&c)?; // 404 before a job is started
    let svc = st.svc.clone();
    let name = c.clone();
    let job = st.svc.jobs.spawn("index", &c, move |h| {
        let mut progress = |p: safeauto_index::BuildProgress| {
            h.progress(
                p.done as f64 / p.total.max(1) as f64,
                format!("{:?} {}/{}", p.phase, p.done, p.total),
            );
        };
        svc.build_index(&name, &params, &mut progress)
            .map(|s| json!(s))
            .map_err(|e| e.to_string())
    });
    Ok((StatusCode::ACCEPTED, Json(json!(job))))
}

async fn list_jobs(State(st): State<AppState>) -> Json<Value> {
    Json(json!({"jobs": st.svc.jobs.list()}))
}

/// A job id from a path segment; `field` names the segment in the error.
pub(crate) fn job_id(id: &str, field: &str) -> Result<u64, ApiError> {
    id.parse().map_err(|_| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            "invalid_value",
            format!("job id {id:?} is not a number"),
            Some(field),
        )
    })
}

async fn get_job(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let id = job_id(&id, "id")?;
    st.svc.jobs.get(id).map(|j| Json(json!(j))).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "job_not_found",
            format!("no job {id}"),
            Some("id"),
        )
    })
}

async fn cancel_job(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let id = job_id(&id, "id")?;
    if !st.svc.jobs.cancel(id) {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "job_not_found",
            format!("no job {id}"),
            Some("id"),
        ));
    }
    Ok(Json(json!({"cancelling": id})))
}

async fn compact(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let svc = st.svc.clone();
    let did = blocking(move || svc.compact(&c)).await?;
    Ok(Json(json!({"compacted": did})))
}

async fn not_found() -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "route_not_found",
        "no such route; see GET /openapi.json",
        None,
    )
}

async fn track(
    State(st): State<AppState>,
    matched: Option<MatchedPath>,
    req: Request,
    next: Next,
) -> Response {
    let method = req.method().to_string();
    let route = matched
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let t0 = Instant::now();
    let resp = next.run(req).await;
    st.metrics
        .latency
        .get_or_create(&RouteLabels {
            method: method.clone(),
            route: route.clone(),
        })
        .observe(t0.elapsed().as_secs_f64());
    st.metrics
        .requests
        .get_or_create(&RequestLabels {
            method,
            route,
            status: resp.status().as_u16(),
        })
        .inc();
    resp
}

/// The router with every route of the API (the pipeline routes drive with the retrieval policy).
pub fn router(state: AppState, max_body: usize) -> Router {
    router_with(state, max_body, pipeline::PipelineConfig::default())
}

/// The router, with the MLLM the pipeline routes drive with.
pub fn router_with(state: AppState, max_body: usize, pipe: pipeline::PipelineConfig) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics_text))
        .route("/openapi.json", get(openapi_json))
        .route(
            "/v1/collections",
            post(create_collection).get(list_collections),
        )
        .route("/v1/collections/{c}", get(get_collection))
        .route("/v1/collections/{c}/experiences", post(ingest))
        .route(
            "/v1/collections/{c}/experiences/{id}",
            get(get_experience).delete(delete_experience),
        )
        .route("/v1/collections/{c}/query", post(query))
        .route("/v1/collections/{c}/query/batch", post(query_batch))
        .route("/v1/collections/{c}/index", post(start_index))
        .route("/v1/collections/{c}/compact", post(compact))
        .route("/v1/jobs", get(list_jobs))
        .route("/v1/jobs/{id}", get(get_job).delete(cancel_job))
        .merge(pipeline::routes())
        .merge(train::routes())
        .fallback(not_found)
        .layer(axum::Extension(pipe))
        .layer(middleware::from_fn_with_state(state.clone(), track))
        .layer(DefaultBodyLimit::max(max_body))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

/// Serve until `shutdown` resolves.
pub async fn serve(
    svc: Arc<Service>,
    addr: SocketAddr,
    max_body: usize,
    pipe: pipeline::PipelineConfig,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let state = AppState {
        svc,
        metrics: Arc::new(Metrics::new()),
    };
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    tracing::info!(%local, "listening");
    // Tests and scripts read this line to learn the port when binding to :0.
    println!("listening on http://{local}");
    axum::serve(listener, router_with(state, max_body, pipe))
        .with_graceful_shutdown(shutdown)
        .await
}
