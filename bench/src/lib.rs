//! safeauto-bench: the measurements and campaigns of safeauto-db, out of the product's library
//! crates and CLI. `safeauto-db bench ...` parses a [`BenchCmd`] and hands it to [`run`] with its
//! [`Harness`] (what a bench needs of the binary: opening a database as it serves one, its HTTP
//! server, its Arrow encoding); the ANN harness over the index crate ([`ann`]) is a library the
//! examples and criterion benches use too.
//!
//! Servers run in-process on a loopback port over a temporary database (the crash campaign runs
//! the binary's own `serve` as a child); request loops are bounded in count.

pub mod ann;
pub mod common;
pub mod crash;
mod disk_ceiling;
pub mod error;
pub mod filter;
pub mod harness;
pub mod http;
pub mod milvus;
pub mod output;
pub mod pdce;
pub mod recall;
pub mod snapshot;

use std::sync::Arc;

use clap::Subcommand;

pub use error::BenchError;
pub use harness::{Harness, Server};
pub use recall::IndexFlags;

#[derive(Subcommand, Debug)]
pub enum BenchCmd<I: IndexFlags> {
    /// Crash campaign: kill -9 a child `serve` at random moments of ingest, overwrite, delete,
    /// compaction and index build; after each restart every acknowledged write must be there and
    /// identical and no unacknowledged batch partly visible.
    #[command(after_help = "Example: safeauto-db bench crash --trials 100 --json")]
    Crash(crash::CrashArgs),
    /// ANN recall@k vs exact, QPS, p50/p99, build time, index size, open time, cold/warm first
    /// query, exact scan vs memory bandwidth; peers (hnswlib, FAISS) in the same run with --python.
    #[command(after_help = "Example: safeauto-db bench recall --source lowrank --n 100000 --json")]
    Recall(Box<recall::RecallArgs<I>>),
    /// Snapshot create and restore time of a collection of synthetic experiences, against
    /// `cp -r`, `tar` and reading the files once, in the same run.
    Snapshot(snapshot::BenchSnapshotArgs),
    /// Filtered ANN recall@k vs exact and latency for filters keeping 50%, 10%, 1%, 0.1% of rows.
    Filter(filter::BenchFilterArgs),
    /// Ingest throughput over HTTP (BDD-X-shaped with video) for each body format, each into a
    /// fresh server in the same run, and exact-query latency.
    #[command(
        after_help = "Example: safeauto-db bench ingest --n 100000 --format json,arrow --json"
    )]
    Ingest {
        /// Experiences to ingest.
        #[arg(long, default_value_t = 100_000)]
        n: usize,
        /// Body formats to time, one after the other.
        #[arg(
            long,
            value_enum,
            value_delimiter = ',',
            default_value = "json,ndjson,arrow"
        )]
        format: Vec<http::IngestFormat>,
        /// Experiences per request.
        #[arg(long, default_value_t = 1000)]
        batch: usize,
        /// Concurrent ingest connections.
        #[arg(long, default_value_t = 1)]
        concurrency: usize,
        /// Exact queries to time after ingest.
        #[arg(long, default_value_t = 200)]
        queries: usize,
        /// Leave out the video modality.
        #[arg(long)]
        no_video: bool,
        /// Seed of the synthetic data.
        #[arg(long, default_value_t = 42)]
        seed: u64,
        /// Print the machine-readable report (JSON) instead of the human one.
        #[arg(long)]
        json: bool,
    },
    /// REST top-K query throughput and latency at several concurrency levels.
    #[command(
        after_help = "Example: safeauto-db bench http --n 100000 --no-video --concurrency 1,8,32 --json"
    )]
    Http {
        /// Experiences to ingest.
        #[arg(long, default_value_t = 100_000)]
        n: usize,
        /// Concurrent clients to measure at, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8,32")]
        concurrency: Vec<usize>,
        /// Requests per concurrency level.
        #[arg(long, default_value_t = 2000)]
        requests: usize,
        /// Hits per query.
        #[arg(long, default_value_t = 10)]
        k: usize,
        /// Leave out the video modality.
        #[arg(long)]
        no_video: bool,
        /// Send `exact: true`.
        #[arg(long)]
        exact: bool,
        /// Skip building the HNSW index generation (queries then scan).
        #[arg(long)]
        no_index: bool,
        /// Seed of the synthetic data.
        #[arg(long, default_value_t = 42)]
        seed: u64,
        #[command(flatten)]
        milvus: common::MilvusArgs,
        /// Print the machine-readable report (JSON) instead of the human one.
        #[arg(long)]
        json: bool,
    },
}

/// Run one bench with the binary's [`Harness`]; it prints its report (`--json`: JSON).
pub fn run<I: IndexFlags>(cmd: BenchCmd<I>, h: Arc<dyn Harness>) -> Result<(), BenchError> {
    if let BenchCmd::Recall(a) = cmd {
        return recall::run(&*h, *a);
    }
    // A blocking HTTP client driving a child process: no async runtime.
    if let BenchCmd::Snapshot(a) = cmd {
        return snapshot::run(&*h, a);
    }
    if let BenchCmd::Crash(a) = cmd {
        return crash::run(&*h, a);
    }
    if let BenchCmd::Filter(a) = cmd {
        return filter::run(&*h, a);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| BenchError::Other(format!("tokio runtime: {e}")))?;
    rt.block_on(async move {
        match cmd {
            BenchCmd::Ingest {
                n,
                format,
                batch,
                concurrency,
                queries,
                no_video,
                seed,
                json,
            } => {
                http::bench_ingest(
                    &*h,
                    &format,
                    n,
                    batch,
                    concurrency,
                    queries,
                    !no_video,
                    seed,
                    json,
                )
                .await
            }
            BenchCmd::Http {
                n,
                concurrency,
                requests,
                k,
                no_video,
                exact,
                // The Milvus run always indexes: Milvus serves searches from its index.
                no_index: _,
                seed,
                milvus,
                json,
            } if milvus.wanted() => {
                milvus::http(
                    h.clone(),
                    &milvus,
                    n,
                    &concurrency,
                    requests,
                    k,
                    !no_video,
                    exact,
                    seed,
                    json,
                )
                .await
            }
            BenchCmd::Http {
                n,
                concurrency,
                requests,
                k,
                no_video,
                exact,
                no_index,
                seed,
                json,
                ..
            } => {
                http::bench_http(
                    &*h,
                    n,
                    &concurrency,
                    requests,
                    k,
                    !no_video,
                    exact,
                    !no_index,
                    seed,
                    json,
                )
                .await
            }
            BenchCmd::Recall(_)
            | BenchCmd::Crash(_)
            | BenchCmd::Snapshot(_)
            | BenchCmd::Filter(_) => Ok(()),
        }
    })
}
