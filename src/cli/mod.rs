//! The `safeauto-db` command line. Each subcommand is a thin layer over the service and library
//! crates: parse flags, call, print a human report or (`--json`) the machine-readable one.

mod bench;
mod bench_filter;
mod bench_milvus;
mod bench_snapshot;
mod crash;
mod data;
mod demo;
mod demo_ml;
mod disk_ceiling;
mod files;
mod index;
mod lifecycle;
mod pipeline;
mod progress;
mod repair;
mod train;

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

pub use progress::Progress;

#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Collection(#[from] safeauto_collection::CollectionError),
    #[error(transparent)]
    Drive(#[from] safeauto_drive::DriveServiceError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Other(String),
    /// `check` (or `repair`) found damaged files; the report was printed.
    #[error("{0}")]
    Damaged(String),
}

impl CliError {
    pub fn io(path: &std::path::Path, source: std::io::Error) -> CliError {
        CliError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

impl From<safeauto_storage::StoreError> for CliError {
    fn from(e: safeauto_storage::StoreError) -> Self {
        CliError::Collection(e.into())
    }
}

impl From<safeauto_storage::FieldError> for CliError {
    fn from(e: safeauto_storage::FieldError) -> Self {
        CliError::Collection(e.into())
    }
}

impl From<safeauto_storage::SchemaError> for CliError {
    fn from(e: safeauto_storage::SchemaError) -> Self {
        CliError::Collection(e.into())
    }
}

#[derive(Parser, Debug)]
#[command(
    name = "safeauto-db",
    version,
    about = "Multimodal retrieval database for driving experiences, with MLN safety verification (SafeAuto)"
)]
pub struct Cli {
    /// Log filter (tracing EnvFilter syntax), e.g. `info`, `safeauto_db=debug`.
    #[arg(long, global = true, env = "SAFEAUTO_LOG", default_value = "warn")]
    pub log: String,
    #[command(subcommand)]
    pub cmd: Cmd,
}

/// Where the database lives.
#[derive(Args, Debug, Clone)]
pub struct DataDir {
    /// Database directory (created if missing).
    #[arg(long, env = "SAFEAUTO_DATA", default_value = "./safeauto-data")]
    pub data: PathBuf,
}

#[derive(Args, Debug, Clone)]
pub struct JsonFlag {
    /// Print the machine-readable report (JSON) instead of the human one.
    #[arg(long)]
    pub json: bool,
}

/// Timeouts, caps and the Host allow-list of `serve`.
#[derive(Args, Debug, Clone)]
pub struct ServeLimits {
    /// Host names (or IP literals) the server answers for, comma-separated; `*` for any.
    /// Default: the loopback names when bound to a loopback address, any host otherwise.
    #[arg(long)]
    pub allowed_hosts: Option<String>,
    /// Seconds a connection may take to send a request head, counted from when it is accepted
    /// or from the end of its previous answer (so it also closes idle keep-alive connections).
    #[arg(long, default_value_t = 10.0)]
    pub header_timeout_s: f64,
    /// Seconds a request body may take to arrive in full (408 past it).
    #[arg(long, default_value_t = 60.0)]
    pub body_timeout_s: f64,
    /// Seconds a query or batch query may run (503 `deadline_exceeded` past it).
    #[arg(long, default_value_t = 30.0)]
    pub query_timeout_s: f64,
    /// Connections served at once; the next are answered 503 `overloaded` and closed.
    #[arg(long, default_value_t = 512)]
    pub max_connections: usize,
    /// On SIGTERM or SIGINT, seconds to let in-flight requests and jobs finish.
    #[arg(long, default_value_t = 30.0)]
    pub shutdown_grace_s: f64,
    /// Memory budget of one training job, in MiB: a job whose estimate is larger is refused
    /// before it starts.
    #[arg(long, default_value_t = 4096)]
    pub job_memory_mb: u64,
}

fn seconds(flag: &str, s: f64) -> Result<std::time::Duration, CliError> {
    std::time::Duration::try_from_secs_f64(s)
        .ok()
        .filter(|d| !d.is_zero())
        .ok_or_else(|| CliError::Input(format!("--{flag}: expected a positive number of seconds")))
}

impl ServeLimits {
    fn limits(&self, addr: &SocketAddr) -> Result<crate::http::Limits, CliError> {
        use crate::http::AllowedHosts;
        if self.max_connections == 0 {
            return Err(CliError::Input("--max-connections: at least 1".into()));
        }
        Ok(crate::http::Limits {
            allowed_hosts: std::sync::Arc::new(
                self.allowed_hosts
                    .as_deref()
                    .map_or_else(|| AllowedHosts::default_for(addr), AllowedHosts::parse),
            ),
            header_timeout: seconds("header-timeout-s", self.header_timeout_s)?,
            body_timeout: seconds("body-timeout-s", self.body_timeout_s)?,
            query_deadline: seconds("query-timeout-s", self.query_timeout_s)?,
            max_connections: self.max_connections,
            shutdown_grace: seconds("shutdown-grace-s", self.shutdown_grace_s)?,
        })
    }
}

/// Resolves on SIGTERM (how containers, systemd and Kubernetes stop a service) or SIGINT.
async fn stop_signal() -> &'static str {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => tokio::select! {
                _ = term.recv() => "SIGTERM",
                _ = tokio::signal::ctrl_c() => "SIGINT",
            },
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM; only SIGINT stops the server");
                let _ = tokio::signal::ctrl_c().await;
                "SIGINT"
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        "SIGINT"
    }
}

#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// Run the REST API server.
    Serve {
        #[command(flatten)]
        data: DataDir,
        #[arg(long, default_value = "127.0.0.1:7878")]
        addr: SocketAddr,
        /// Largest accepted request body, in MiB.
        #[arg(long, default_value_t = 64)]
        max_body_mb: usize,
        #[command(flatten)]
        limits: ServeLimits,
        /// The MLLM `/drive` uses.
        #[command(flatten)]
        mllm: pipeline::MllmArgs,
    },
    /// Create a collection.
    Create {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        /// A built-in schema (`bddx`, `drivelm`) or the path of a schema JSON file.
        #[arg(long, default_value = "bddx")]
        schema: String,
        #[command(flatten)]
        backend: data::BackendArgs,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Ingest experiences from a JSONL file (one ingest-API experience per line). The whole file
    /// is validated before anything is written.
    Ingest {
        #[command(flatten)]
        data: DataDir,
        #[arg(long)]
        collection: String,
        file: PathBuf,
        /// Experiences per durable batch.
        #[arg(long, default_value_t = 2000)]
        batch: usize,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Import a published dataset format.
    Import {
        #[command(subcommand)]
        format: ImportFormat,
    },
    /// Write a collection to a Parquet file or an Arrow IPC stream file (the columns Arrow
    /// ingest reads), batch by batch.
    Export(files::ExportArgs),
    /// Query a collection.
    Query(data::QueryArgs),
    /// Generate seeded synthetic BDD-X-shaped experiences (JSONL to a file, or straight into a collection).
    Synth(data::SynthArgs),
    /// Compact a collection's log into a segment.
    Compact {
        #[command(flatten)]
        data: DataDir,
        #[arg(long)]
        collection: String,
    },
    /// Build an HNSW index generation over the collection's unified embeddings and make it current.
    BuildIndex {
        #[command(flatten)]
        data: DataDir,
        #[arg(long)]
        collection: String,
        #[command(flatten)]
        index: index::IndexArgs,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Markov Logic Network tools: check, infer, learn, eval.
    Mln {
        #[command(subcommand)]
        cmd: pipeline::MlnCmd,
    },
    /// Drive situations through retrieval, the MLLM and MLN verification; print outcome + trace.
    Drive(pipeline::DriveArgs),
    /// Train the learned driving policy on a collection (saved under its models directory; use
    /// it with `drive --mllm learned` and `eval drive --mllm learned`).
    TrainPolicy(pipeline::TrainPolicyArgs),
    /// Evaluators: parser, drive, control, retrieval.
    Eval {
        #[command(subcommand)]
        what: pipeline::EvalCmd,
    },
    /// Train the SafeAuto ranking projector on a collection (unified embedding mirroring text similarity).
    Train {
        #[command(flatten)]
        data: DataDir,
        #[arg(long)]
        collection: String,
        #[command(flatten)]
        args: train::TrainArgs,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Choose the embedder queries use: `baseline` or a model id.
    UseEmbedder {
        #[command(flatten)]
        data: DataDir,
        #[arg(long)]
        collection: String,
        model: String,
    },
    /// The main job on an embedded default: build a database, ingest, query, print a report.
    Demo(demo::DemoArgs),
    /// Verify every file of a data directory (log records, segment CRCs, manifests, index
    /// generations, models) without changing anything; exit status 1 when a file is damaged.
    Check {
        #[command(flatten)]
        data: DataDir,
        /// Only this collection.
        #[arg(long)]
        collection: Option<String>,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Repair a collection whose log is damaged: `--salvage` keeps every intact record on both
    /// sides of the damage, moves the damaged bytes aside into `<collection>/salvage/` and says
    /// which acknowledged records were lost. Runs beside a server that could not open the
    /// collection (which then reopens it); refused while a process has it open.
    Repair {
        #[command(flatten)]
        data: DataDir,
        #[arg(long)]
        collection: String,
        #[arg(long)]
        salvage: bool,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Drop a collection: its files are removed once nothing uses it (refused while an alias
    /// names it).
    Drop(lifecycle::DropArgs),
    /// Snapshot a collection into one `.tar` with a checksum manifest.
    Snapshot(lifecycle::SnapshotArgs),
    /// Restore a snapshot tar into a new collection (verified in full before it is created).
    Restore(lifecycle::RestoreArgs),
    /// Measurements (all report JSON with --json).
    Bench {
        #[command(subcommand)]
        what: bench::BenchCmd,
    },
}

#[derive(Subcommand, Debug)]
pub enum ImportFormat {
    /// A Parquet file, read by record batches (columns as Arrow ingest reads them; `--video
    /// COL` etc. map other names). Every row is validated before the first is written.
    Parquet(files::ParquetArgs),
    /// `.npy` arrays (memory-mapped) with one id per line of a text file, and optionally a
    /// Parquet file of the other columns. Every row is validated before the first is written.
    Npy(files::NpyArgs),
    /// The bddx-real JSONL format (see DEVELOPERS.md).
    BddxReal {
        #[command(flatten)]
        data: DataDir,
        #[arg(long)]
        collection: String,
        file: PathBuf,
        /// Create the collection (schema bddx) if it does not exist.
        #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
        create: bool,
        #[command(flatten)]
        json: JsonFlag,
    },
}

fn init_tracing(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Print a report: JSON when asked, else its human rendering.
pub fn emit(json: bool, value: &serde_json::Value, human: impl FnOnce() -> String) {
    use std::io::Write;
    let text = if json {
        serde_json::to_string_pretty(value).unwrap_or_else(|_| value.to_string())
    } else {
        human()
    };
    // A closed pipe (`| head`) is the reader's choice, not an error worth a panic.
    let _ = writeln!(std::io::stdout().lock(), "{text}");
}

pub fn run(cli: Cli) -> Result<(), CliError> {
    init_tracing(&cli.log);
    match cli.cmd {
        Cmd::Serve {
            data,
            addr,
            max_body_mb,
            limits,
            mllm,
        } => {
            if cli.log == "warn" {
                init_tracing("info");
            }
            let pipeline = mllm.pipeline()?;
            let server_limits = limits.limits(&addr)?;
            let grace = server_limits.shutdown_grace;
            let svc = crate::data::open(&data.data)?;
            svc.set_job_memory_budget(limits.job_memory_mb.saturating_mul(1 << 20));
            let svc = std::sync::Arc::new(svc);
            let rt = tokio::runtime::Runtime::new()
                .map_err(|e| CliError::Other(format!("tokio runtime: {e}")))?;
            let cfg = crate::http::ServerConfig {
                max_body: max_body_mb << 20,
                pipeline,
                limits: server_limits,
            };
            let jobs_svc = svc.clone();
            rt.block_on(async move {
                let server = crate::http::start(svc, addr, cfg).await?;
                // Tests and scripts read this line to learn the port when binding to :0.
                println!("listening on {}", server.base_url());
                let signal = stop_signal().await;
                let cancelled = jobs_svc.jobs.cancel_all();
                tracing::info!(signal, cancelled_jobs = cancelled, "shutting down");
                let t0 = std::time::Instant::now();
                server.stop().await?;
                // Cancelled jobs stop at their next batch; a job past the grace is cut off by
                // the exit, which leaves its collection as it was (nothing is activated).
                while jobs_svc.jobs.running() > 0 && t0.elapsed() < grace {
                    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                }
                tracing::info!("stopped");
                Ok::<(), std::io::Error>(())
            })
            .map_err(|e| CliError::Other(format!("server on {addr}: {e}")))?;
            // Dropping the last handle closes every collection (its log is fsync'ed per write).
            drop(rt);
            Ok(())
        }
        Cmd::Create {
            data,
            collection,
            schema,
            backend,
            json,
        } => data::create(&data.data, &collection, &schema, &backend, json.json),
        Cmd::Ingest {
            data,
            collection,
            file,
            batch,
            json,
        } => data::ingest(&data.data, &collection, &file, batch, json.json),
        Cmd::Import {
            format:
                ImportFormat::BddxReal {
                    data,
                    collection,
                    file,
                    create,
                    json,
                },
        } => data::import_bddx_real(&data.data, &collection, &file, create, json.json),
        Cmd::Import {
            format: ImportFormat::Parquet(a),
        } => files::import_parquet(a),
        Cmd::Import {
            format: ImportFormat::Npy(a),
        } => files::import_npy(a),
        Cmd::Export(a) => files::export(a),
        Cmd::Query(a) => data::query(a),
        Cmd::Synth(a) => data::synth(a),
        Cmd::Compact { data, collection } => {
            let svc = crate::data::open(&data.data)?;
            let did = svc.backend(&collection)?.compact()?;
            println!(
                "{}",
                if did {
                    "compacted"
                } else {
                    "nothing to compact"
                }
            );
            Ok(())
        }
        Cmd::BuildIndex {
            data,
            collection,
            index,
            json,
        } => index::build_index(&data, &collection, &index, &json),
        Cmd::Mln { cmd } => pipeline::mln(cmd),
        Cmd::Drive(a) => pipeline::drive_cmd(a),
        Cmd::TrainPolicy(a) => pipeline::train_policy(a),
        Cmd::Eval { what } => pipeline::eval(what),
        Cmd::Train {
            data,
            collection,
            args,
            json,
        } => train::train(&data, &collection, &args, &json),
        Cmd::UseEmbedder {
            data,
            collection,
            model,
        } => train::use_embedder(&data, &collection, &model),
        Cmd::Check {
            data,
            collection,
            json,
        } => repair::check(&data.data, collection.as_deref(), json.json),
        Cmd::Repair {
            data,
            collection,
            salvage,
            json,
        } => repair::repair(&data.data, &collection, salvage, json.json),
        Cmd::Demo(a) => demo::run(a),
        Cmd::Drop(a) => lifecycle::drop_collection(a),
        Cmd::Snapshot(a) => lifecycle::snapshot(a),
        Cmd::Restore(a) => lifecycle::restore(a),
        Cmd::Bench { what } => bench::run(what),
    }
}
