//! `/v1/collections/{c}/snapshots`: create, list, download, delete, and restore an upload.

use std::io::Read;

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::http::{header, StatusCode};
use axum::response::Response;
use axum::routing::{get, post};
use axum::{Json, Router};
use futures::StreamExt;
use tokio::io::AsyncWriteExt;
use tokio::sync::mpsc;

use safeauto_storage::snapshot::SnapshotInfo;

use crate::api::snapshots::{
    restore_limits, Restored, SnapshotDeleted, SnapshotList, UploadParams, MAX_UPLOAD_BYTES, TAR,
};
use crate::http::error::ApiError;
use crate::http::extract::{Path, Query};
use crate::http::{blocking, AppState};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route(
            "/v1/collections/{c}/snapshots",
            post(create_snapshot).get(list_snapshots),
        )
        .route("/v1/collections/{c}/snapshots/upload", post(upload))
        .route(
            "/v1/collections/{c}/snapshots/{name}",
            get(download).delete(delete_snapshot),
        )
}

fn internal(e: impl std::fmt::Display) -> ApiError {
    ApiError::new(
        StatusCode::INTERNAL_SERVER_ERROR,
        "internal",
        e.to_string(),
        None,
    )
}

async fn create_snapshot(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<(StatusCode, Json<SnapshotInfo>), ApiError> {
    let svc = st.svc.clone();
    let info = blocking(move || Ok(svc.create_snapshot(&c)?)).await?;
    Ok((StatusCode::CREATED, Json(info)))
}

async fn list_snapshots(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<Json<SnapshotList>, ApiError> {
    let svc = st.svc.clone();
    let snapshots = blocking(move || Ok(svc.snapshots(&c)?)).await?;
    Ok(Json(SnapshotList { snapshots }))
}

async fn delete_snapshot(
    State(st): State<AppState>,
    Path((c, name)): Path<(String, String)>,
) -> Result<Json<SnapshotDeleted>, ApiError> {
    let svc = st.svc.clone();
    blocking(move || {
        svc.delete_snapshot(&c, &name)?;
        Ok(Json(SnapshotDeleted { deleted: name }))
    })
    .await
}

type Chunk = Result<Bytes, std::io::Error>;

/// The tar, read in chunks on the blocking pool and sent as they are read.
async fn download(
    State(st): State<AppState>,
    Path((c, name)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let svc = st.svc.clone();
    let snap = name.clone();
    let (file, len) = blocking(move || {
        let path = svc.snapshot_file(&c, &snap)?;
        let f = std::fs::File::open(&path).map_err(internal)?;
        let len = f.metadata().map_err(internal)?.len();
        Ok((f, len))
    })
    .await?;
    let (tx, rx) = mpsc::channel::<Chunk>(4);
    tokio::task::spawn_blocking(move || {
        let mut f = file;
        loop {
            let mut buf = vec![0u8; 1 << 20];
            match f.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    buf.truncate(n);
                    // A failed send: the client went away.
                    if tx.blocking_send(Ok(Bytes::from(buf))).is_err() {
                        break;
                    }
                }
                Err(e) => {
                    let _ = tx.blocking_send(Err(e));
                    break;
                }
            }
        }
    });
    let stream = futures::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|chunk| (chunk, rx))
    });
    Response::builder()
        .header(header::CONTENT_TYPE, TAR)
        .header(header::CONTENT_LENGTH, len)
        .header(
            header::CONTENT_DISPOSITION,
            format!("attachment; filename=\"{name}.tar\""),
        )
        .body(Body::from_stream(stream))
        .map_err(internal)
}

/// Restore an uploaded tar into a new collection (`?name=`, else `{c}`). The body is spooled
/// to a file under the data directory (bounded by [`MAX_UPLOAD_BYTES`]), then verified and
/// restored; a damaged upload creates nothing.
async fn upload(
    State(st): State<AppState>,
    Path(c): Path<String>,
    Query(q): Query<UploadParams>,
    req: Request,
) -> Result<(StatusCode, Json<Restored>), ApiError> {
    let ct = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !ct.to_ascii_lowercase().starts_with(TAR) {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("content type {ct:?}: a snapshot upload is {TAR}"),
            Some("content-type"),
        ));
    }
    let name = q.name.unwrap_or(c);
    if !safeauto_storage::collection::valid_name(&name) {
        return Err(safeauto_storage::StoreError::InvalidName(name).into());
    }
    let spool_dir = st.svc.root().join("snapshots").join(".uploads");
    tokio::fs::create_dir_all(&spool_dir)
        .await
        .map_err(internal)?;
    let spool = tempfile::Builder::new()
        .prefix("upload-")
        .suffix(".tar")
        .tempfile_in(&spool_dir)
        .map_err(internal)?
        .into_temp_path();
    let mut out = tokio::fs::File::create(&spool).await.map_err(internal)?;
    let mut body = req.into_body().into_data_stream();
    let mut bytes = 0u64;
    let idle = st.limits.body_timeout;
    loop {
        let next = tokio::time::timeout(idle, body.next()).await.map_err(|_| {
            ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "request_timeout",
                format!(
                    "the upload stalled for {:.3} s (--body-timeout-s)",
                    idle.as_secs_f64()
                ),
                None,
            )
        })?;
        let Some(chunk) = next else { break };
        let chunk = chunk.map_err(|e| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "unreadable_body",
                e.to_string(),
                None,
            )
        })?;
        bytes += chunk.len() as u64;
        if bytes > MAX_UPLOAD_BYTES {
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "snapshot_too_large",
                format!("a snapshot upload is at most {MAX_UPLOAD_BYTES} bytes"),
                Some("body"),
            ));
        }
        out.write_all(&chunk).await.map_err(internal)?;
    }
    out.flush().await.map_err(internal)?;
    drop(out);
    let svc = st.svc.clone();
    let restored = blocking(move || {
        let f = std::fs::File::open(&spool).map_err(internal)?;
        let r = std::io::BufReader::with_capacity(1 << 20, f);
        let (coll, manifest) = svc.restore_snapshot(&name, r, restore_limits())?;
        // The spool is removed when `spool` drops, here.
        drop(spool);
        let experiences = coll.store().read().len();
        Ok(Restored {
            experiences,
            collection: name,
            from: manifest.collection,
            lsn: manifest.lsn,
            bytes,
        })
    })
    .await?;
    Ok((StatusCode::CREATED, Json(restored)))
}
