//! `GET /v1/collections/{c}/export`: the collection as an Arrow IPC stream, sent batch by batch
//! as it is read (bounded memory whatever the collection's size).

use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::Response;
use futures::StreamExt;
use tokio::sync::mpsc;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::api::export::ExportParams;
use crate::data::columnar::{Export, ExportError};
use crate::http::error::ApiError;
use crate::http::extract::{Path, Query};
use crate::http::openapi::{CollectionPath, Error};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(export))
}

/// What the writer thread hands the response: bytes, or why the export stopped.
enum Piece {
    Data(Bytes),
    Failed(ExportError),
}

/// Bytes written by the IPC writer, handed to the response body at each flush; a send fails
/// once the client has gone, which stops the export.
struct ChannelWriter {
    tx: mpsc::Sender<Piece>,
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
            .blocking_send(Piece::Data(chunk))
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

#[utoipa::path(get, path = "/v1/collections/{c}/export", operation_id = "export",
    tag = "experiences", summary = "Every experience as an Arrow IPC stream, sent batch by batch",
    params(CollectionPath, ExportParams),
    responses(
        (status = 200, description = "An Arrow IPC stream: id, one FixedSizeList<float32> column per modality, predicates, text, payload (and embedding)",
            body = Vec<u8>, content_type = "application/vnd.apache.arrow.stream"),
        (status = 400, description = "A bad query parameter; the body names it", body = Error),
        (status = 409, description = "The backend does not export", body = Error),
    ))]
async fn export(
    State(st): State<AppState>,
    Path(c): Path<String>,
    Query(q): Query<ExportParams>,
) -> Result<Response, ApiError> {
    let svc = st.svc.clone();
    let export = blocking(move || {
        let coll = svc.backend(&c)?;
        coll.require_reads()?;
        let opts = q.options(coll.schema())?;
        Export::new(coll, &opts).map_err(|e| failed(&e))
    })
    .await?;
    let (tx, mut rx) = mpsc::channel::<Piece>(4);
    tokio::task::spawn_blocking(move || {
        let w = ChannelWriter {
            tx: tx.clone(),
            buf: Vec::new(),
        };
        if let Err(e) = export.write_ipc(w, |_| {}) {
            let _ = tx.blocking_send(Piece::Failed(e));
        }
    });
    // The status goes out with the first batch, so an export that fails before any row is
    // written (an embedding that cannot be computed) is answered with its error, not a 200
    // whose body is cut short.
    let first = match rx.recv().await {
        Some(Piece::Data(b)) => Some(b),
        Some(Piece::Failed(e)) => return Err(failed(&e)),
        None => None,
    };
    let rest = futures::stream::unfold(rx, |mut rx| async move {
        let chunk = match rx.recv().await? {
            Piece::Data(b) => Ok(b),
            Piece::Failed(e) => {
                tracing::warn!(error = %failed(&e).message, "export stopped");
                // The status is sent already: an error chunk cuts the body short, so the
                // client sees an incomplete stream rather than a complete-looking one.
                Err(std::io::Error::other(e.to_string()))
            }
        };
        Some((chunk, rx))
    });
    let stream = futures::stream::iter(first.map(Ok::<_, std::io::Error>)).chain(rest);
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
