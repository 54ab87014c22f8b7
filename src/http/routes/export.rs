//! `GET /v1/collections/{c}/export`: the collection as an Arrow IPC stream, sent batch by batch
//! as it is read (bounded memory whatever the collection's size).

use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::Response;
use axum::routing::get;
use axum::Router;
use tokio::sync::mpsc;

use crate::api::export::ExportParams;
use crate::data::columnar::{Export, ExportError};
use crate::http::error::ApiError;
use crate::http::extract::{Path, Query};
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    Router::new().route("/v1/collections/{c}/export", get(export))
}

type Chunk = Result<Bytes, std::io::Error>;

/// Bytes written by the IPC writer, handed to the response body at each flush; a send fails
/// once the client has gone, which stops the export.
struct ChannelWriter {
    tx: mpsc::Sender<Chunk>,
    buf: Vec<u8>,
}

impl std::io::Write for ChannelWriter {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(b);
        Ok(b.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = Bytes::from(std::mem::take(&mut self.buf));
        self.tx
            .blocking_send(Ok(chunk))
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::BrokenPipe, "client went away"))
    }
}

fn failed(e: &ExportError) -> ApiError {
    let cause = std::error::Error::source(e).map_or(String::new(), |s| format!(": {s}"));
    ApiError::new(
        StatusCode::INTERNAL_SERVER_ERROR,
        "export_failed",
        format!("{e}{cause}"),
        None,
    )
}

async fn export(
    State(st): State<AppState>,
    Path(c): Path<String>,
    Query(q): Query<ExportParams>,
) -> Result<Response, ApiError> {
    let svc = st.svc.clone();
    let export = blocking(move || {
        let coll = svc.collection(&c)?;
        let opts = q.options(coll.schema())?;
        Export::new(coll, &opts).map_err(|e| failed(&e))
    })
    .await?;
    let (tx, rx) = mpsc::channel::<Chunk>(4);
    tokio::task::spawn_blocking(move || {
        let w = ChannelWriter {
            tx: tx.clone(),
            buf: Vec::new(),
        };
        if let Err(e) = export.write_ipc(w, |_| {}) {
            tracing::warn!(error = %failed(&e).message, "export stopped");
            // The status is sent already: an error chunk cuts the body short, so the client
            // sees an incomplete stream rather than a complete-looking one.
            let _ = tx.blocking_send(Err(std::io::Error::other(e.to_string())));
        }
    });
    let stream = futures::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|chunk| (chunk, rx))
    });
    Response::builder()
        .header(header::CONTENT_TYPE, "application/vnd.apache.arrow.stream")
        .body(Body::from_stream(stream))
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                e.to_string(),
                None,
            )
        })
}
