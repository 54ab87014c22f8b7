//! Serving while the collections open. Opening a data directory replays every collection's log,
//! which takes as long as the logs are big; a server that binds only afterwards looks dead to a
//! supervisor. [`start_opening`] binds first: during the open `/healthz` and `/livez` answer 200,
//! `/readyz` 503 `starting`, every other route 503 `starting` (with `Retry-After`); once the
//! open is done the full API serves on the same listener.

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};

use axum::extract::Request;
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::{Json, Router};
use tower::ServiceExt;

use safeauto_collection::{CollectionError, Service};

use super::error::ApiError;
use super::{app, healthz, serve_on, RunningServer, ServeTask, ServerConfig};

#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("opening the data directory")]
    Open(#[source] CollectionError),
    /// The opening thread panicked.
    #[error("opening the data directory failed: {0}")]
    Lost(String),
}

/// A bound server whose collections are still opening.
pub struct Opening {
    pub addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: ServeTask,
    opened: tokio::sync::oneshot::Receiver<std::thread::Result<Result<Service, CollectionError>>>,
    full: Arc<OnceLock<Router>>,
    cfg: ServerConfig,
}

fn starting_readyz() -> Response {
    let body = serde_json::json!({"status": "starting", "failed": []});
    (StatusCode::SERVICE_UNAVAILABLE, Json(body)).into_response()
}

fn starting() -> Response {
    let mut r = ApiError::new(
        StatusCode::SERVICE_UNAVAILABLE,
        "starting",
        "the server is opening its collections (replaying their logs); retry shortly",
        None,
    )
    .into_response();
    r.headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
    r
}

/// What answers until the open is done: only the probes, which need no key. One fallback, so
/// the probes stay the documented routes rather than a second registration of them.
fn starting_router() -> Router {
    Router::new().fallback(|req: Request| async move {
        match (req.method() == Method::GET, req.uri().path()) {
            (true, "/healthz" | "/livez") => healthz().await.into_response(),
            (true, "/readyz") => starting_readyz(),
            _ => starting(),
        }
    })
}

/// Bind `addr` now and open the service with `open` on a thread of its own; the full API serves
/// once [`Opening::ready`] has the service.
pub async fn start_opening<F>(
    addr: SocketAddr,
    cfg: ServerConfig,
    open: F,
) -> Result<Opening, StartError>
where
    F: FnOnce() -> Result<Service, CollectionError> + Send + 'static,
{
    let full: Arc<OnceLock<Router>> = Arc::new(OnceLock::new());
    let starting = starting_router();
    let switch = {
        let full = full.clone();
        Router::new().fallback_service(tower::service_fn(move |req: Request| {
            let r = full.get().cloned().unwrap_or_else(|| starting.clone());
            r.oneshot(req)
        }))
    };
    let (addr, stop, task) = serve_on(addr, &cfg, switch).await?;
    let (tx, opened) = tokio::sync::oneshot::channel();
    // A thread, not the blocking pool: a stop during a long open must not wait for it.
    std::thread::Builder::new()
        .name("open-collections".into())
        .spawn(move || {
            let _ = tx.send(std::panic::catch_unwind(std::panic::AssertUnwindSafe(open)));
        })?;
    tracing::info!(%addr, "opening collections");
    Ok(Opening {
        addr,
        stop: Some(stop),
        task,
        opened,
        full,
        cfg,
    })
}

impl Opening {
    /// Wait for the open; then the full API serves. On failure the server is stopped.
    pub async fn ready(mut self) -> Result<RunningServer, StartError> {
        let svc = match (&mut self.opened).await {
            Ok(Ok(Ok(svc))) => Arc::new(svc),
            failed => {
                if let Some(tx) = self.stop.take() {
                    let _ = tx.send(());
                }
                let _ = self.task.await;
                return Err(match failed {
                    Ok(Ok(Err(e))) => StartError::Open(e),
                    Ok(Err(panic)) => StartError::Lost(
                        panic
                            .downcast_ref::<&str>()
                            .map(|s| s.to_string())
                            .or_else(|| panic.downcast_ref::<String>().cloned())
                            .unwrap_or_else(|| "the opening thread panicked".into()),
                    ),
                    _ => StartError::Lost("the opening thread ended without an answer".into()),
                });
            }
        };
        let _ = self.full.set(app(svc.clone(), self.cfg.clone()));
        tracing::info!(addr = %self.addr, collections = svc.names().len(), "ready");
        Ok(RunningServer {
            addr: self.addr,
            svc,
            stop: self.stop.take(),
            task: self.task,
        })
    }
}
