//! The REST API (axum). Handlers are thin: they read the transport (bodies, content types, path
//! parameters), run the collection or drive call on the blocking pool (fsync and scans are
//! blocking work) and map errors to the JSON envelope of [`error::ApiError`].
//!
//! [`start`] is the one way a server comes up: `serve`, the benches and the tests all use it.

pub mod auth;
pub mod error;
pub mod extract;
pub mod guard;
pub mod metrics;
pub mod openapi;
pub mod routes;
mod serve;
mod startup;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::{Json, Router};
use serde::Serialize;
use serde_json::Value;
use utoipa::{OpenApi, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use safeauto_collection::Service;

pub use auth::{ApiKey, ApiKeys};
use error::ApiError;
pub use guard::{AllowedHosts, Limits};
use metrics::{Metrics, RequestLabels, RouteLabels};
pub use routes::pipeline::PipelineConfig;
pub use startup::{start_opening, Opening, StartError};

/// Default request body limit. One 1024-d experience is ~12 KB of JSON, so this holds ~5k.
pub const DEFAULT_MAX_BODY: usize = 64 << 20;

#[derive(Clone)]
pub struct AppState {
    pub svc: Arc<Service>,
    pub metrics: Arc<Metrics>,
    pub pipeline: PipelineConfig,
    pub limits: Limits,
    pub keys: Arc<ApiKeys>,
}

/// How a server is configured.
#[derive(Clone)]
pub struct ServerConfig {
    /// Largest accepted request body, in bytes.
    pub max_body: usize,
    /// The MLLM `/drive` uses.
    pub pipeline: PipelineConfig,
    /// Timeouts, the connection cap and the Host allow-list.
    pub limits: Limits,
    /// The API keys (none: every route is open).
    pub keys: ApiKeys,
    /// Serve a non-loopback address without keys (refused otherwise).
    pub allow_unauthenticated: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            max_body: DEFAULT_MAX_BODY,
            pipeline: PipelineConfig::default(),
            limits: Limits::default(),
            keys: ApiKeys::none(),
            allow_unauthenticated: false,
        }
    }
}

/// Run blocking work (fsync, scans, parsing large bodies) off the async workers.
pub(crate) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    match tokio::task::spawn_blocking(f).await {
        Ok(r) => r,
        Err(e) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            format!("worker failed: {e}"),
            None,
        )),
    }
}

#[derive(Serialize, ToSchema)]
pub struct Health {
    /// Always `ok`.
    status: &'static str,
}

#[utoipa::path(get, path = "/healthz", operation_id = "healthz", tag = "operations",
    summary = "Liveness probe",
    responses((status = 200, description = "The process serves", body = Health)))]
async fn healthz() -> Json<Health> {
    Json(Health { status: "ok" })
}

#[utoipa::path(get, path = "/livez", operation_id = "livez", tag = "operations",
    summary = "Liveness probe (the same answer as /healthz)",
    responses((status = 200, description = "The process serves", body = Health)))]
async fn livez() -> Json<Health> {
    healthz().await
}

/// `/readyz`: `ready`, `starting` while the collections open, or `degraded` with the collections
/// that do not serve.
#[derive(Serialize, ToSchema)]
pub struct Readiness {
    /// `ready`, `starting` or `degraded`.
    #[schema(pattern = "^(ready|starting|degraded)$")]
    status: &'static str,
    #[schema(value_type = Vec<openapi::CollectionStatusDoc>)]
    failed: Vec<safeauto_collection::CollectionStatus>,
}

/// Ready when every collection on disk serves; otherwise 503 naming the ones that do not.
#[utoipa::path(get, path = "/readyz", operation_id = "readyz", tag = "operations",
    summary = "Readiness: 503 naming the collections that failed to open",
    responses(
        (status = 200, description = "Every collection serves", body = Readiness),
        (status = 503, description = "Still opening the collections (`starting`; every other route but the probes answers 503 `starting` meanwhile), or some collections do not serve (`degraded`)", body = Readiness),
    ))]
async fn readyz(State(st): State<AppState>) -> Response {
    let failed = st.svc.failed();
    let status = if failed.is_empty() {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    let body = Readiness {
        status: if failed.is_empty() {
            "ready"
        } else {
            "degraded"
        },
        failed,
    };
    (status, Json(body)).into_response()
}

/// The content type of `/metrics` (Prometheus scrapes OpenMetrics).
const METRICS_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

#[utoipa::path(get, path = "/metrics", operation_id = "metrics", tag = "operations",
    summary = "Prometheus metrics (OpenMetrics text exposition)",
    responses((status = 200, description = "The metrics", body = String,
        content_type = "application/openmetrics-text; version=1.0.0; charset=utf-8")))]
async fn metrics_text(State(st): State<AppState>) -> Response {
    let body = st.metrics.render(&st.svc);
    ([(header::CONTENT_TYPE, METRICS_TYPE)], body).into_response()
}

#[utoipa::path(get, path = "/openapi.json", operation_id = "openapi", tag = "operations",
    summary = "This document",
    responses((status = 200, description = "The OpenAPI 3.1 document", body = serde_json::Value)))]
async fn openapi_json() -> Json<&'static Value> {
    Json(openapi::document())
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
    let took = t0.elapsed().as_secs_f64();
    // The one log line of a request: no path parameters, query strings or headers (keys).
    tracing::info!(
        target: "safeauto_db::request",
        method = %method,
        route = %route,
        status = resp.status().as_u16(),
        latency_ms = took * 1e3,
        "request"
    );
    st.metrics
        .latency
        .get_or_create(&RouteLabels {
            method: method.clone(),
            route: route.clone(),
        })
        .observe(took);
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

/// Every route of the API with its documentation (see [`openapi`]). `state` is what the query
/// routes' deadline reads; without it the same routes are built for their document alone.
pub fn api(state: Option<&AppState>) -> OpenApiRouter<AppState> {
    let search = routes::search::routes();
    let search = match state {
        Some(st) => search.route_layer(middleware::from_fn_with_state(st.clone(), guard::deadline)),
        None => search,
    };
    OpenApiRouter::with_openapi(openapi::ApiDoc::openapi())
        .routes(routes!(healthz))
        .routes(routes!(livez))
        .routes(routes!(readyz))
        .routes(routes!(metrics_text))
        .routes(routes!(openapi_json))
        .merge(routes::collections::routes())
        .merge(routes::points::routes())
        .merge(routes::reads::routes())
        .merge(routes::export::routes())
        .merge(search)
        .merge(routes::jobs::routes())
        .merge(routes::payload_index::routes())
        .merge(routes::pipeline::routes())
        .merge(routes::lifecycle::routes())
        .merge(routes::snapshots::routes())
}

/// The router with every route of the API.
pub fn router(state: AppState, max_body: usize) -> Router {
    let (app, _) = api(Some(&state)).split_for_parts();
    app.fallback(not_found)
        .layer(middleware::from_fn(guard::content_type))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            auth::require_key,
        ))
        .layer(middleware::from_fn_with_state(state.clone(), guard::hosts))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            guard::relative_paths,
        ))
        .layer(middleware::from_fn(guard::envelope))
        .layer(middleware::from_fn_with_state(state.clone(), track))
        .layer(DefaultBodyLimit::max(max_body))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}

/// A server running on a tokio runtime.
pub struct RunningServer {
    pub addr: SocketAddr,
    pub svc: Arc<Service>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl RunningServer {
    /// `http://<addr>`.
    pub fn base_url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Stop accepting, let in-flight requests finish (within the shutdown grace), and wait for
    /// the server to end.
    pub async fn stop(mut self) -> std::io::Result<()> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        self.wait().await
    }

    /// Wait for the server to end (after [`RunningServer::stop`] or a failure).
    pub async fn wait(self) -> std::io::Result<()> {
        match self.task.await {
            Ok(r) => r,
            Err(e) => Err(std::io::Error::other(e)),
        }
    }

    /// A sender that stops the server when used or dropped, for callers that stop it from
    /// elsewhere (a signal handler).
    pub fn take_stop(&mut self) -> Option<tokio::sync::oneshot::Sender<()>> {
        self.stop.take()
    }
}

/// The API's router over an opened service.
fn app(svc: Arc<Service>, cfg: ServerConfig) -> Router {
    // Before the API serves, so no upload can be in progress (a few directory entries at most).
    routes::snapshots::remove_stale_uploads(svc.root());
    let state = AppState {
        svc,
        metrics: Arc::new(Metrics::new()),
        pipeline: cfg.pipeline,
        limits: cfg.limits,
        keys: Arc::new(cfg.keys),
    };
    router(state, cfg.max_body)
}

type ServeTask = tokio::task::JoinHandle<std::io::Result<()>>;

/// Bind `addr` (an open non-loopback address only with consent) and run the accept loop over
/// `app`: the bound address, the stop sender and the loop's task.
async fn serve_on(
    addr: SocketAddr,
    cfg: &ServerConfig,
    app: Router,
) -> std::io::Result<(SocketAddr, tokio::sync::oneshot::Sender<()>, ServeTask)> {
    auth::check_bind(&addr, &cfg.keys, cfg.allow_unauthenticated)?;
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let addr = listener.local_addr()?;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(serve::accept_loop(listener, app, cfg.limits.clone(), rx));
    tracing::info!(%addr, api_keys = cfg.keys.enabled(), "listening");
    Ok((addr, tx, task))
}

/// Bind `addr` and serve the API over `svc` until stopped.
pub async fn start(
    svc: Arc<Service>,
    addr: SocketAddr,
    cfg: ServerConfig,
) -> std::io::Result<RunningServer> {
    let (addr, tx, task) = serve_on(addr, &cfg, app(svc.clone(), cfg.clone())).await?;
    Ok(RunningServer {
        addr,
        svc,
        stop: Some(tx),
        task,
    })
}
