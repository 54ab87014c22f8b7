//! Columnar files in and out: `import parquet`, `import npy` and `export`. Every path goes
//! through `data::columnar`, the conversion Arrow ingest over HTTP uses too; the files are read
//! by `data::files`.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::Instant;

use arrow_array::RecordBatch;
use clap::{Args, ValueEnum};
use parquet::arrow::ArrowWriter;
use serde_json::json;

use safeauto_storage::{FieldError, Schema, ValidBatch};

use super::data::ensure;
use super::{emit, CliError, DataDir, JsonFlag, Progress};
use safeauto_collection::generation::chain;

use crate::api::export::ExportParams;
use crate::api::ingest::validate_batch_at;
use crate::data::columnar::{self, Export};
use crate::data::files::{footprint, Npy, NpySource, ParquetFile, Source};

/// Which column of the file holds each field (`--video emb` reads the `emb` column as video).
#[derive(Args, Debug, Clone)]
pub struct ColumnMap {
    /// Column holding the ids.
    #[arg(long = "id", default_value = "id")]
    id_col: String,
    /// Column holding the video embedding.
    #[arg(long = "video", default_value = "video")]
    video_col: String,
    /// Column holding the control signal.
    #[arg(long = "control", default_value = "control")]
    control_col: String,
    /// Column holding the predicate list.
    #[arg(long = "predicates", default_value = "predicates")]
    predicates_col: String,
    /// Column holding the scenario text.
    #[arg(long = "text", default_value = "text")]
    text_col: String,
}

impl ColumnMap {
    fn renames(&self) -> Vec<(String, String)> {
        [
            ("id", &self.id_col),
            ("video", &self.video_col),
            ("control", &self.control_col),
            ("predicates", &self.predicates_col),
            ("text", &self.text_col),
        ]
        .into_iter()
        .map(|(to, from)| (to.to_string(), from.clone()))
        .collect()
    }
}

/// Where an import goes.
#[derive(Args, Debug, Clone)]
pub struct Target {
    #[command(flatten)]
    data: DataDir,
    /// Collection name.
    #[arg(long)]
    collection: String,
    /// Schema of the collection if it must be created (a built-in name or a schema file).
    #[arg(long, default_value = "bddx")]
    schema: String,
    /// Rows per record batch (and per durable write).
    #[arg(long, default_value_t = 2048)]
    batch: usize,
    /// Memory for the validated rows kept between the validating pass and the writes; a file
    /// whose rows need more is read (and decoded) a second time to write it.
    #[arg(long, default_value_t = 1024)]
    keep_mb: usize,
    #[command(flatten)]
    json: JsonFlag,
}

#[derive(Args, Debug)]
pub struct ParquetArgs {
    #[command(flatten)]
    target: Target,
    #[command(flatten)]
    columns: ColumnMap,
    /// The Parquet file to import.
    file: PathBuf,
}

#[derive(Args, Debug)]
pub struct NpyArgs {
    #[command(flatten)]
    target: Target,
    /// One id per line, row i of the arrays.
    #[arg(long)]
    ids: PathBuf,
    /// A float32 (or float64) array of shape (rows, video dim).
    #[arg(long)]
    video: Option<PathBuf>,
    /// A float32 (or float64) array of shape (rows, control dim).
    #[arg(long)]
    control: Option<PathBuf>,
    /// A Parquet file with the other columns (predicates, text, payload fields), row i to row i.
    #[arg(long)]
    meta: Option<PathBuf>,
}

#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportFormat {
    Parquet,
    Arrow,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    #[command(flatten)]
    data: DataDir,
    /// Collection name.
    #[arg(long)]
    collection: String,
    /// Output format: `parquet` or `arrow` (an Arrow IPC stream file).
    #[arg(long, value_enum)]
    format: ExportFormat,
    /// Add the unified embedding (the vector the index searches) as an `embedding` column.
    #[arg(long)]
    with_embedding: bool,
    /// Only rows with every one of these predicates (comma-separated).
    #[arg(long)]
    predicates: Option<String>,
    /// Only rows this filter selects: JSON as a query's `filter` takes it, e.g.
    /// '{"must": [{"key": "payload.video_id", "match": {"any": ["v1", "v2"]}}]}'.
    #[arg(long)]
    filter: Option<String>,
    /// Rows per record batch.
    #[arg(long, default_value_t = 4096)]
    batch: usize,
    /// The file to write.
    out: PathBuf,
    #[command(flatten)]
    json: JsonFlag,
}

fn input(path: &Path, e: impl std::fmt::Display) -> CliError {
    CliError::Input(format!("{}: {e}", path.display()))
}

fn bad_row(path: &Path, e: &FieldError) -> CliError {
    CliError::Input(format!(
        "{}: nothing written: {} ({}): {}",
        path.display(),
        e.field,
        e.code,
        e.message
    ))
}

/// Validate every batch, then write them all: the rows kept from validating when they fit in
/// `--keep-mb` (the file is read and decoded once), else read again; returns the rows written.
fn import(src: &dyn Source, path: &Path, t: &Target) -> Result<usize, CliError> {
    let svc = crate::data::open(&t.data.data)?;
    ensure(&svc, &t.collection, &t.schema)?;
    let coll = svc.collection(&t.collection)?;
    let schema: &Schema = coll.schema();
    let decode = |b: &RecordBatch, first: usize| -> Result<ValidBatch, CliError> {
        let drafts = columnar::drafts(b, schema, first).map_err(|e| bad_row(path, &e))?;
        validate_batch_at(drafts, schema, first).map_err(|e| bad_row(path, &e))
    };
    let bar = Progress::new(src.rows(), "validate");
    let mut row = 0;
    let (mut kept, mut kept_bytes) = (Some(Vec::new()), 0);
    for b in src.pass()? {
        let b = b?;
        let exps = decode(&b, row)?;
        row += b.num_rows();
        bar.inc(b.num_rows() as u64);
        if let Some(k) = &mut kept {
            kept_bytes += exps.iter().map(footprint).sum::<usize>();
            if kept_bytes > t.keep_mb.saturating_mul(1 << 20) {
                kept = None;
            } else {
                k.push(exps);
            }
        }
    }
    bar.set(0);
    bar.message("import".into());
    let mut written = 0;
    let mut write = |exps: ValidBatch| -> Result<(), CliError> {
        let n = exps.len() as u64;
        written += coll.upsert(exps)?;
        bar.inc(n);
        Ok(())
    };
    match kept {
        Some(batches) => batches.into_iter().try_for_each(&mut write)?,
        None => {
            let mut row = 0;
            for b in src.pass()? {
                let b = b?;
                let exps = decode(&b, row)?;
                row += b.num_rows();
                write(exps)?;
            }
        }
    }
    bar.finish();
    Ok(written)
}

fn report(what: &str, path: &Path, t: &Target, n: usize, t0: Instant) {
    let secs = t0.elapsed().as_secs_f64();
    let r = json!({"imported": n, "collection": t.collection, "file": path, "seconds": secs,
        "per_second": n as f64 / secs.max(1e-9), "format": what});
    emit(t.json.json, &r, || {
        format!(
            "imported {n} experiences from {} into {:?} in {secs:.2}s ({:.0}/s)",
            path.display(),
            t.collection,
            n as f64 / secs.max(1e-9)
        )
    });
}

pub fn import_parquet(a: ParquetArgs) -> Result<(), CliError> {
    let t0 = Instant::now();
    let src = ParquetFile::open(&a.file, a.target.batch, a.columns.renames())?;
    let n = import(&src, &a.file, &a.target)?;
    report("parquet", &a.file, &a.target, n, t0);
    Ok(())
}

pub fn import_npy(a: NpyArgs) -> Result<(), CliError> {
    let t0 = Instant::now();
    let mut arrays = Vec::new();
    for (name, p) in [("video", &a.video), ("control", &a.control)] {
        if let Some(p) = p {
            arrays.push((name.to_string(), Npy::open(p)?));
        }
    }
    let rows = arrays.first().map_or(0, |(_, n)| n.rows);
    if let Some((name, n)) = arrays.iter().find(|(_, n)| n.rows != rows) {
        return Err(input(
            &n.path,
            format!("{name} has {} rows, the other array {rows}", n.rows),
        ));
    }
    if arrays.is_empty() {
        return Err(CliError::Input("give --video and/or --control".into()));
    }
    let src = NpySource {
        ids: a.ids.clone(),
        rows,
        arrays,
        meta: a.meta.clone(),
        batch: a.target.batch,
    };
    let n = import(&src, &a.ids, &a.target)?;
    report("npy", &a.ids, &a.target, n, t0);
    Ok(())
}

pub fn export(a: ExportArgs) -> Result<(), CliError> {
    let t0 = Instant::now();
    let svc = crate::data::open(&a.data.data)?;
    let coll = svc.collection(&a.collection)?;
    let opts = ExportParams {
        with_embedding: Some(a.with_embedding),
        predicates: a.predicates.clone(),
        batch_size: Some(a.batch),
        filter: a.filter.clone(),
    }
    .options(coll.schema())?;
    let ex = Export::new(coll, &opts).map_err(|e| CliError::Other(chain(&e)))?;
    let f = File::create(&a.out).map_err(|e| CliError::io(&a.out, e))?;
    let bar = Progress::new(ex.len() as u64, "export");
    let n = match a.format {
        ExportFormat::Arrow => ex
            .write_ipc(BufWriter::new(f), |n| bar.inc(n as u64))
            .map_err(|e| CliError::Other(chain(&e)))?,
        ExportFormat::Parquet => {
            let mut w = ArrowWriter::try_new(f, ex.schema(), None)
                .map_err(|e| CliError::Other(format!("{}: {e}", a.out.display())))?;
            let mut n = 0;
            for b in ex.batches() {
                let b = b.map_err(|e| CliError::Other(chain(&e)))?;
                n += b.num_rows();
                bar.inc(b.num_rows() as u64);
                w.write(&b)
                    .map_err(|e| CliError::Other(format!("{}: {e}", a.out.display())))?;
            }
            w.close()
                .map_err(|e| CliError::Other(format!("{}: {e}", a.out.display())))?;
            n
        }
    };
    bar.finish();
    let secs = t0.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    let r = json!({"exported": n, "file": a.out, "bytes": bytes, "seconds": secs,
        "per_second": n as f64 / secs.max(1e-9)});
    emit(a.json.json, &r, || {
        format!(
            "exported {n} experiences to {} ({bytes} bytes) in {secs:.2}s",
            a.out.display()
        )
    });
    Ok(())
}
