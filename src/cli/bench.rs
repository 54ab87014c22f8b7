//! `safeauto-db bench ...`: the measurements live in the safeauto-bench crate; this hands them
//! what they need of the binary (its [`Harness`]): databases opened with the BDD-X payload
//! conventions, the REST server, the Arrow ingest encoding and the restore limits.

use std::path::Path;
use std::sync::Arc;

use futures::future::BoxFuture;
use safeauto_bench::{Harness, IndexFlags, Server};
use safeauto_collection::{CollectionError, Service};
use safeauto_index::IndexParams;
use safeauto_storage::snapshot::RestoreLimits;
use safeauto_storage::{RowRef, Schema};

use super::index::IndexArgs;

/// The bench subcommands, with `build-index`'s flags for `bench recall`.
pub type BenchCmd = safeauto_bench::BenchCmd<IndexArgs>;

impl IndexFlags for IndexArgs {
    fn params(&self) -> IndexParams {
        IndexArgs::params(self)
    }
}

struct Binary;

struct Running(crate::http::RunningServer);

impl Server for Running {
    fn base_url(&self) -> String {
        self.0.base_url()
    }

    fn stop(self: Box<Self>) -> BoxFuture<'static, std::io::Result<()>> {
        Box::pin(self.0.stop())
    }
}

impl Harness for Binary {
    fn open(&self, dir: &Path) -> Result<Service, CollectionError> {
        crate::data::open(dir)
    }

    fn serve(
        &self,
        svc: Arc<Service>,
        max_body: usize,
    ) -> BoxFuture<'static, std::io::Result<Box<dyn Server>>> {
        let cfg = crate::http::ServerConfig {
            max_body,
            ..crate::http::ServerConfig::default()
        };
        let addr = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
        Box::pin(async move {
            let running = crate::http::start(svc, addr, cfg).await?;
            Ok(Box::new(Running(running)) as Box<dyn Server>)
        })
    }

    fn arrow_batch(
        &self,
        rows: &[RowRef<'_>],
        schema: &Schema,
    ) -> Result<arrow_array::RecordBatch, Box<dyn std::error::Error + Send + Sync>> {
        Ok(crate::data::columnar::batch(rows, schema, None)?)
    }

    fn restore_limits(&self) -> RestoreLimits {
        crate::api::snapshots::restore_limits()
    }
}

pub fn run(cmd: BenchCmd) -> Result<(), super::CliError> {
    Ok(safeauto_bench::run(cmd, Arc::new(Binary))?)
}
