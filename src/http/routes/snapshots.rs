//! `/v1/collections/{c}/snapshots`: create, list, download, delete, and restore an upload.

use std::io::Read;

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::http::{header, StatusCode};
use axum::response::Response;
use axum::Json;
use futures::StreamExt;
use tokio::io::AsyncWriteExt;
use tokio::sync::mpsc;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use safeauto_storage::snapshot::SnapshotInfo;

use crate::api::snapshots::{
    restore_limits, Restored, SnapshotDeleted, SnapshotList, UploadParams, MAX_UPLOAD_BYTES, TAR,
};
use crate::http::error::ApiError;
use crate::http::extract::{Path, Query};
use crate::http::openapi::{self, CollectionPath, Error, SnapshotPath};
use crate::http::{blocking, AppState};

pub fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_snapshot, list_snapshots))
        .routes(routes!(upload))
        .routes(routes!(download, delete_snapshot))
}

/// Where uploads are spooled before they are checked and restored.
fn spool_dir(root: &std::path::Path) -> std::path::PathBuf {
    root.join("snapshots").join(".uploads")
}

/// Remove the spooled uploads an earlier run left when it stopped mid-upload. Called before the
/// API serves: this process holds the data directory's lock, so no upload is in progress.
pub fn remove_stale_uploads(root: &std::path::Path) {
    let dir = spool_dir(root);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return;
    };
    for p in entries.flatten().map(|e| e.path()) {
        let spooled = p
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("upload-") && n.ends_with(".tar"));
        if !spooled {
            continue;
        }
        match std::fs::remove_file(&p) {
            Ok(()) => tracing::info!(file = %p.display(), "removed an upload an earlier run left"),
            Err(e) => {
                tracing::warn!(file = %p.display(), error = %e, "could not remove a stale upload")
            }
        }
    }
}

fn internal(e: impl std::fmt::Display) -> ApiError {
    ApiError::new(
        StatusCode::INTERNAL_SERVER_ERROR,
        "internal",
        e.to_string(),
        None,
    )
}

#[utoipa::path(post, path = "/v1/collections/{c}/snapshots", operation_id = "create_snapshot",
    tag = "snapshots", summary = "Take a snapshot (one tar) while writes go on",
    params(CollectionPath),
    request_body(content = serde_json::Value, content_type = "application/json",
        description = "Ignored; like every POST it must be sent as application/json (`{}`)"),
    responses(
        (status = 201, description = "The snapshot", body = openapi::SnapshotInfoDoc),
        (status = 409, description = "A file changed while it was written (retry), a snapshot of that name exists, or the backend does not snapshot", body = Error),
    ))]
async fn create_snapshot(
    State(st): State<AppState>,
    Path(c): Path<String>,
    // Not read, but bounded like every body (413 past --max-body-mb).
    _body: crate::http::extract::Body,
) -> Result<(StatusCode, Json<SnapshotInfo>), ApiError> {
    let svc = st.svc.clone();
    let info = blocking(move || Ok(svc.create_snapshot(&c)?)).await?;
    Ok((StatusCode::CREATED, Json(info)))
}

#[utoipa::path(get, path = "/v1/collections/{c}/snapshots", operation_id = "list_snapshots",
    tag = "snapshots", summary = "The collection's snapshots",
    params(CollectionPath),
    responses(
        (status = 200, description = "The snapshots, oldest first", body = SnapshotList),
    ))]
async fn list_snapshots(
    State(st): State<AppState>,
    Path(c): Path<String>,
) -> Result<Json<SnapshotList>, ApiError> {
    let svc = st.svc.clone();
    let snapshots = blocking(move || Ok(svc.snapshots(&c)?)).await?;
    Ok(Json(SnapshotList { snapshots }))
}

#[utoipa::path(delete, path = "/v1/collections/{c}/snapshots/{name}", operation_id = "delete_snapshot",
    tag = "snapshots", summary = "Remove a snapshot",
    params(SnapshotPath),
    responses(
        (status = 200, description = "Removed", body = SnapshotDeleted),
        (status = 400, description = "A bad snapshot name", body = Error),
        (status = 404, description = "No such collection or snapshot", body = Error),
    ))]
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
#[utoipa::path(get, path = "/v1/collections/{c}/snapshots/{name}", operation_id = "download_snapshot",
    tag = "snapshots", summary = "Download a snapshot (a tar, streamed)",
    params(SnapshotPath),
    responses(
        (status = 200, description = "The tar: the collection's files under `collection/`, then SNAPSHOT.json with the LSN and each member's size and CRC-32",
            body = Vec<u8>, content_type = "application/x-tar"),
        (status = 400, description = "A bad snapshot name", body = Error),
        (status = 404, description = "No such collection or snapshot", body = Error),
    ))]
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
#[utoipa::path(post, path = "/v1/collections/{c}/snapshots/upload", operation_id = "restore_snapshot",
    tag = "snapshots",
    summary = "Restore an uploaded snapshot into a new collection (every member checked before it appears)",
    params(CollectionPath, UploadParams),
    request_body(content = Vec<u8>, content_type = "application/x-tar",
        description = "A tar as `GET .../snapshots/{name}` sends it"),
    responses(
        (status = 201, description = "Restored", body = Restored),
        (status = 400, description = "A damaged or incomplete snapshot (`invalid_snapshot`), or a bad name; nothing is created", body = Error),
        (status = 408, description = "The upload stalled", body = Error),
        (status = 409, description = "The collection exists", body = Error),
        (status = 413, description = "Larger than 64 GiB", body = Error),
        (status = 415, description = "Not application/x-tar", body = Error),
    ))]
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
    let spool_dir = spool_dir(st.svc.root());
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
