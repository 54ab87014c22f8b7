//! Snapshots: `/v1/collections/{c}/snapshots` and the restore of an uploaded one.

use serde::{Deserialize, Serialize};

use safeauto_storage::snapshot::{RestoreLimits, SnapshotInfo};

/// The content type of a snapshot, uploaded or downloaded.
pub const TAR: &str = "application/x-tar";

/// The most bytes an uploaded snapshot may have (and, for a restore, its members together).
pub const MAX_UPLOAD_BYTES: u64 = 64 << 30;

/// What a restore accepts.
pub fn restore_limits() -> RestoreLimits {
    RestoreLimits {
        max_bytes: MAX_UPLOAD_BYTES,
        ..RestoreLimits::default()
    }
}

/// The query of `POST /v1/collections/{c}/snapshots/upload`.
#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct UploadParams {
    /// The new collection to restore into (default: `{c}` of the path).
    pub name: Option<String>,
}

/// `GET /v1/collections/{c}/snapshots`.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct SnapshotList {
    #[schema(value_type = Vec<crate::api::doc_schemas::SnapshotInfoDoc>)]
    pub snapshots: Vec<SnapshotInfo>,
}

/// The answer of `DELETE .../snapshots/{name}`.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct SnapshotDeleted {
    pub deleted: String,
}

/// The answer of a restore.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Restored {
    /// The collection created.
    pub collection: String,
    /// The collection the snapshot was taken of.
    pub from: String,
    /// The LSN the snapshot was cut at.
    pub lsn: u64,
    pub experiences: usize,
    /// Bytes of the tar read.
    pub bytes: u64,
}
