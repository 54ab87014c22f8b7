//! What the benches need from the product binary, which depends on this crate (so this crate
//! cannot depend on it): the binary implements [`Harness`] and passes it to [`crate::run`].

use std::path::Path;
use std::sync::Arc;

use arrow_array::RecordBatch;
use futures::future::BoxFuture;
use safeauto_collection::{CollectionError, Service};
use safeauto_storage::snapshot::RestoreLimits;
use safeauto_storage::{RowRef, Schema};

/// The product pieces a bench drives: opening a database the way the binary serves it, its HTTP
/// server, its Arrow ingest encoding and its restore limits.
pub trait Harness: Send + Sync {
    /// Open (or create) the database directory `dir` with the binary's payload conventions.
    fn open(&self, dir: &Path) -> Result<Service, CollectionError>;

    /// Serve `svc` over the REST API on a free loopback port, accepting request bodies of up to
    /// `max_body` bytes (else the server's defaults).
    fn serve(
        &self,
        svc: Arc<Service>,
        max_body: usize,
    ) -> BoxFuture<'static, std::io::Result<Box<dyn Server>>>;

    /// `rows` as the one Arrow record batch an Arrow ingest body carries.
    fn arrow_batch(
        &self,
        rows: &[RowRef<'_>],
        schema: &Schema,
    ) -> Result<RecordBatch, Box<dyn std::error::Error + Send + Sync>>;

    /// What a restore accepts (the limits `restore` and the snapshot routes apply).
    fn restore_limits(&self) -> RestoreLimits;
}

/// A running server of [`Harness::serve`].
pub trait Server: Send {
    /// `http://<addr>`.
    fn base_url(&self) -> String;

    /// Stop accepting, let in-flight requests finish and wait for the server to end.
    fn stop(self: Box<Self>) -> BoxFuture<'static, std::io::Result<()>>;
}
