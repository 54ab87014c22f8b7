//! The `safeauto-db` command line. Each subcommand is a thin layer over the service and library
//! crates: parse flags, call, print a human report or (`--json`) the machine-readable one.

mod bench;
mod config;
mod data;
mod demo;
mod demo_ml;
mod drive;
mod eval;
mod files;
mod index;
mod lifecycle;
mod mln;
mod policy;
mod reads;
mod repair;
mod serve;
mod train;

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

pub use crate::logging::LogFormat;
pub use config::{parse, parse_from, ConfigError, ParseError};
/// Printing is shared with the benches (which the binary dispatches to).
pub use safeauto_bench::output::{emit, Progress};
pub use serve::{ServeArgs, ServeLimits};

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
    #[error(transparent)]
    Bench(#[from] safeauto_bench::BenchError),
    #[error(transparent)]
    File(#[from] crate::data::files::FileError),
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
    /// Log filter (tracing EnvFilter syntax), e.g. `info`, `safeauto_db=debug`. Without it
    /// `RUST_LOG` applies, else `info` for `serve` and `warn` for the other commands.
    #[arg(long, global = true, env = "SAFEAUTO_LOG")]
    pub log: Option<String>,
    /// Log lines on stderr as text (colours only on a terminal) or as one JSON object each.
    #[arg(long, global = true, env = "SAFEAUTO_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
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

#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// Run the REST API server. Every flag can also be set by its environment variable
    /// (`SAFEAUTO_ADDR`, `SAFEAUTO_API_KEY`, ...) or a `--config FILE.toml` key.
    #[command(
        after_help = "Example: SAFEAUTO_API_KEY=$(cat key) safeauto-db serve --data ./db --addr 0.0.0.0:7878"
    )]
    Serve(serve::ServeArgs),
    /// Create a collection.
    #[command(
        after_help = "Example: safeauto-db create --data ./db --collection bx --schema bddx"
    )]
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
    #[command(
        after_help = "Example: safeauto-db ingest --data ./db --collection bx experiences.jsonl"
    )]
    Ingest {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        /// JSONL file, one experience per line in the ingest API's format.
        file: PathBuf,
        /// Experiences per durable batch.
        #[arg(long, default_value_t = 2000)]
        batch: usize,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Import a published dataset format.
    #[command(
        after_help = "Example: safeauto-db import bddx-real --data ./db --collection bx ../shared/data/bddx-real/train.jsonl"
    )]
    Import {
        #[command(subcommand)]
        format: ImportFormat,
    },
    /// Write a collection to a Parquet file or an Arrow IPC stream file (the columns Arrow
    /// ingest reads), batch by batch.
    #[command(
        after_help = "Example: safeauto-db export --data ./db --collection bx --format parquet bx.parquet"
    )]
    Export(files::ExportArgs),
    /// Query a collection.
    #[command(
        after_help = "Example: safeauto-db query --data ./db --collection bx --body schemas/examples/query.json --json"
    )]
    Query(data::QueryArgs),
    /// Generate seeded synthetic BDD-X-shaped experiences (JSONL to a file, or straight into a collection).
    #[command(after_help = "Example: safeauto-db synth --n 1000 --seed 7 --out synth.jsonl")]
    Synth(data::SynthArgs),
    /// Compact a collection's log into a segment.
    #[command(after_help = "Example: safeauto-db compact --data ./db --collection bx --json")]
    Compact {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Build an HNSW index generation over the collection's unified embeddings and make it current.
    #[command(
        after_help = "Example: safeauto-db build-index --data ./db --collection bx --m 16 --ef-construction 200"
    )]
    BuildIndex {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        #[command(flatten)]
        index: index::IndexArgs,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Markov Logic Network tools: check, infer, learn, eval.
    #[command(after_help = "Example: safeauto-db mln check schemas/bddx.mln")]
    Mln {
        #[command(subcommand)]
        cmd: mln::MlnCmd,
    },
    /// Drive situations through retrieval, the MLLM and MLN verification; print outcome + trace.
    #[command(
        after_help = "Example: safeauto-db drive --data ./db --collection bx --bddx-real dev.jsonl --limit 5"
    )]
    Drive(drive::DriveArgs),
    /// Train the learned driving policy on a collection (saved under its models directory; use
    /// it with `drive --mllm learned` and `eval drive --mllm learned`). On a `bddx` collection it
    /// answers action, justification, speed and course; on a `drivelm` one it chooses among the
    /// behaviour question's options.
    #[command(after_help = "Example: safeauto-db train-policy --data ./db --collection bx --json")]
    TrainPolicy(policy::TrainPolicyArgs),
    /// Evaluators: parser, drive, control, retrieval.
    #[command(
        after_help = "Example: safeauto-db eval retrieval --data ./db --collection bx --queries dev.jsonl"
    )]
    Eval {
        #[command(subcommand)]
        what: eval::EvalCmd,
    },
    /// Train the SafeAuto ranking projector on a collection (unified embedding mirroring text similarity).
    #[command(
        after_help = "Example: safeauto-db train --data ./db --collection bx --preset contrastive"
    )]
    Train {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        #[command(flatten)]
        args: train::TrainArgs,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Choose the embedder queries use: `baseline` or a model id.
    #[command(
        after_help = "Example: safeauto-db use-embedder --data ./db --collection bx baseline"
    )]
    UseEmbedder {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        /// `baseline`, or the id of a model trained on this collection (`train` prints it).
        model: String,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// The main job on an embedded default: build a database, ingest, query, print a report.
    #[command(after_help = "Example: safeauto-db demo --json")]
    Demo(demo::DemoArgs),
    /// Verify every file of a data directory (log records, segment CRCs, manifests, index
    /// generations, models) without changing anything; exit status 1 when a file is damaged.
    #[command(after_help = "Example: safeauto-db check --data ./db --json")]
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
    #[command(after_help = "Example: safeauto-db repair --data ./db --collection bx --salvage")]
    Repair {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        /// Keep every intact record on both sides of the damage (the only repair there is).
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
    /// One page of a collection's experiences in id order, optionally filtered (`--offset` the
    /// previous page's `next_offset` for the next).
    Scroll(reads::ScrollArgs),
    /// Count the experiences a filter selects (exact).
    Count(reads::CountArgs),
    /// Measurements (all report JSON with --json).
    #[command(after_help = "Example: safeauto-db bench ingest --n 100000 --json")]
    Bench {
        #[command(subcommand)]
        what: bench::BenchCmd,
    },
}

#[derive(Subcommand, Debug)]
pub enum ImportFormat {
    /// A Parquet file, read by record batches (columns as Arrow ingest reads them; `--video
    /// COL` etc. map other names). Every row is validated before the first is written.
    #[command(
        after_help = "Example: safeauto-db import parquet --data ./db --collection bx --video emb bx.parquet"
    )]
    Parquet(files::ParquetArgs),
    /// `.npy` arrays (memory-mapped) with one id per line of a text file, and optionally a
    /// Parquet file of the other columns. Every row is validated before the first is written.
    #[command(
        after_help = "Example: safeauto-db import npy --data ./db --collection bx --ids ids.txt --video video.npy --meta meta.parquet"
    )]
    Npy(files::NpyArgs),
    /// The bddx-real JSONL format (see DEVELOPERS.md).
    #[command(
        after_help = "Example: safeauto-db import bddx-real --data ./db --collection bx ../shared/data/bddx-real/train.jsonl --json"
    )]
    BddxReal {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        /// A bddx-real JSONL file (`train.jsonl`, `dev.jsonl`).
        file: PathBuf,
        /// Create the collection (schema bddx) if it does not exist.
        #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
        create: bool,
        #[command(flatten)]
        json: JsonFlag,
    },
}

/// A report as JSON for [`emit`].
fn to_json<T: serde::Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or(serde_json::Value::Null)
}

pub fn run(cli: Cli) -> Result<(), CliError> {
    let default_level = match cli.cmd {
        Cmd::Serve(_) => "info",
        _ => "warn",
    };
    // The cause is already in the message: one line, as for every other bad flag.
    crate::logging::init(
        &crate::logging::filter_text(cli.log.as_deref(), default_level),
        cli.log_format,
    )
    .map_err(|e| CliError::Input(e.to_string()))?;
    match cli.cmd {
        Cmd::Serve(a) => serve::serve(a),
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
        Cmd::Compact {
            data,
            collection,
            json,
        } => {
            let svc = crate::data::open(&data.data)?;
            let did = svc.backend(&collection)?.compact()?;
            let report = serde_json::json!({"collection": collection, "compacted": did});
            emit(json.json, &report, || {
                if did {
                    "compacted"
                } else {
                    "nothing to compact"
                }
                .to_string()
            });
            Ok(())
        }
        Cmd::BuildIndex {
            data,
            collection,
            index,
            json,
        } => index::build_index(&data, &collection, &index, &json),
        Cmd::Mln { cmd } => mln::mln(cmd),
        Cmd::Drive(a) => drive::drive_cmd(a),
        Cmd::TrainPolicy(a) => policy::train_policy(a),
        Cmd::Eval { what } => eval::eval(what),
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
            json,
        } => train::use_embedder(&data, &collection, &model, json.json),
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
        Cmd::Scroll(a) => reads::scroll(a),
        Cmd::Count(a) => reads::count(a),
        Cmd::Bench { what } => bench::run(what),
    }
}
