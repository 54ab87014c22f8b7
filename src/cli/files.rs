//! Columnar files in and out: `import parquet`, `import npy` and `export`. Every path goes
//! through `data::columnar`, the conversion Arrow ingest over HTTP uses too.
//!
//! Imports stream (Parquet by record batches, npy memory-mapped) and read the input twice: the
//! first pass validates every row, the second writes, so a bad row anywhere writes nothing.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow_array::{ArrayRef, FixedSizeListArray, Float32Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema as ArrowSchema};
use clap::{Args, ValueEnum};
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::arrow::ArrowWriter;
use serde_json::json;

use safeauto_storage::{Experience, FieldError, Schema, ValidBatch};

use super::data::ensure;
use super::{emit, CliError, DataDir, JsonFlag, Progress};
use crate::api::export::ExportParams;
use crate::api::ingest::validate_batch_at;
use crate::data::columnar::{self, Export};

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

/// About what an experience holds in memory.
fn footprint(e: &Experience) -> usize {
    let floats = e.vectors.values().map(Vec::len).sum::<usize>()
        + e.text_embedding.as_ref().map_or(0, Vec::len);
    e.id.len()
        + 4 * floats
        + 8 * e.predicates.len()
        + e.payload.len()
        + e.text.as_ref().map_or(0, String::len)
}

/// A source of record batches, readable more than once (one pass validates, one writes).
trait Source {
    fn rows(&self) -> u64;
    fn pass(
        &self,
    ) -> Result<Box<dyn Iterator<Item = Result<RecordBatch, CliError>> + '_>, CliError>;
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

struct ParquetFile {
    path: PathBuf,
    rows: u64,
    batch: usize,
    renames: Vec<(String, String)>,
}

impl ParquetFile {
    fn open(path: &Path, batch: usize, renames: Vec<(String, String)>) -> Result<Self, CliError> {
        let rows = Self::reader(path, batch)?.1;
        Ok(ParquetFile {
            path: path.to_path_buf(),
            rows,
            batch,
            renames,
        })
    }

    fn reader(path: &Path, batch: usize) -> Result<(ParquetRecordBatchReader, u64), CliError> {
        let f = File::open(path).map_err(|e| CliError::io(path, e))?;
        let b = ParquetRecordBatchReaderBuilder::try_new(f)
            .map_err(|e| input(path, format!("not a readable Parquet file: {e}")))?;
        let rows = b.metadata().file_metadata().num_rows().max(0) as u64;
        let r = b
            .with_batch_size(batch.max(1))
            .build()
            .map_err(|e| input(path, e))?;
        Ok((r, rows))
    }
}

impl Source for ParquetFile {
    fn rows(&self) -> u64 {
        self.rows
    }

    fn pass(
        &self,
    ) -> Result<Box<dyn Iterator<Item = Result<RecordBatch, CliError>> + '_>, CliError> {
        let (r, _) = Self::reader(&self.path, self.batch)?;
        Ok(Box::new(r.map(|b| {
            let b = b.map_err(|e| input(&self.path, e))?;
            columnar::rename(b, &self.renames).map_err(|e| input(&self.path, e))
        })))
    }
}

pub fn import_parquet(a: ParquetArgs) -> Result<(), CliError> {
    let t0 = Instant::now();
    let src = ParquetFile::open(&a.file, a.target.batch, a.columns.renames())?;
    let n = import(&src, &a.file, &a.target)?;
    report("parquet", &a.file, &a.target, n, t0);
    Ok(())
}

/// A memory-mapped `.npy` array of shape (rows, dim), float32 or float64, C order.
struct Npy {
    path: PathBuf,
    map: memmap2::Mmap,
    /// Where the data starts (after the header).
    offset: usize,
    rows: usize,
    dim: usize,
    /// Bytes per value: 4 (float32) or 8 (float64).
    width: usize,
}

impl Npy {
    fn open(path: &Path) -> Result<Npy, CliError> {
        let f = File::open(path).map_err(|e| CliError::io(path, e))?;
        // SAFETY: the file is only read; a concurrent writer could change what is read (the
        // values are validated per batch), not make the mapping unsound to read.
        let map = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| CliError::io(path, e))?;
        // The reader is left at the first byte of data: that is where the values start.
        let mut rest: &[u8] = &map[..];
        let header = npyz::NpyFile::new(&mut rest)
            .map_err(|e| input(path, format!("not a .npy file: {e}")))?
            .header()
            .clone();
        let offset = map.len() - rest.len();
        let shape = header.shape().to_vec();
        let [rows, dim] = shape[..] else {
            return Err(input(
                path,
                format!("expected a 2-D array, got shape {shape:?}"),
            ));
        };
        if header.order() != npyz::Order::C {
            return Err(input(path, "expected a C-order (row-major) array"));
        }
        let width = match header.dtype() {
            npyz::DType::Plain(t) if t.to_string() == "<f4" => 4,
            npyz::DType::Plain(t) if t.to_string() == "<f8" => 8,
            other => {
                return Err(input(
                    path,
                    format!(
                        "dtype {}: expected little-endian float32 (<f4) or float64 (<f8)",
                        other.descr()
                    ),
                ))
            }
        };
        let need = rows as usize * dim as usize * width;
        if map.len() < offset + need {
            return Err(input(
                path,
                format!(
                    "truncated: shape {shape:?} needs {need} bytes of data, the file has {}",
                    map.len().saturating_sub(offset)
                ),
            ));
        }
        Ok(Npy {
            path: path.to_path_buf(),
            map,
            offset,
            rows: rows as usize,
            dim: dim as usize,
            width,
        })
    }

    /// Rows `start..end` as a FixedSizeList<float32> column.
    fn column(&self, start: usize, end: usize) -> Result<ArrayRef, CliError> {
        let bytes = &self.map[self.offset + start * self.dim * self.width
            ..self.offset + end * self.dim * self.width];
        let values: Vec<f32> = if self.width == 4 {
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        } else {
            bytes
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b) as f32
                })
                .collect()
        };
        let a = FixedSizeListArray::try_new(
            Arc::new(Field::new("item", DataType::Float32, false)),
            self.dim as i32,
            Arc::new(Float32Array::from(values)),
            None,
        )
        .map_err(|e| input(&self.path, e))?;
        Ok(Arc::new(a))
    }
}

struct NpySource {
    ids: PathBuf,
    rows: usize,
    arrays: Vec<(String, Npy)>,
    meta: Option<PathBuf>,
    batch: usize,
}

impl Source for NpySource {
    fn rows(&self) -> u64 {
        self.rows as u64
    }

    fn pass(
        &self,
    ) -> Result<Box<dyn Iterator<Item = Result<RecordBatch, CliError>> + '_>, CliError> {
        let f = File::open(&self.ids).map_err(|e| CliError::io(&self.ids, e))?;
        let mut ids = BufReader::new(f).lines();
        let mut meta = match &self.meta {
            Some(p) => Some(ParquetFile::reader(p, self.batch)?.0),
            None => None,
        };
        let mut start = 0;
        Ok(Box::new(std::iter::from_fn(move || {
            if start >= self.rows {
                return None;
            }
            let end = (start + self.batch.max(1)).min(self.rows);
            let r = (|| {
                let mut id = Vec::with_capacity(end - start);
                for _ in start..end {
                    match ids.next() {
                        Some(l) => id.push(l.map_err(|e| CliError::io(&self.ids, e))?),
                        None => {
                            return Err(input(
                                &self.ids,
                                format!("{} ids for {} rows", start + id.len(), self.rows),
                            ))
                        }
                    }
                }
                let mut fields = vec![Field::new("id", DataType::Utf8, false)];
                let mut cols: Vec<ArrayRef> = vec![Arc::new(StringArray::from(id))];
                for (name, a) in &self.arrays {
                    let c = a.column(start, end)?;
                    fields.push(Field::new(name, c.data_type().clone(), false));
                    cols.push(c);
                }
                if let (Some(m), Some(p)) = (meta.as_mut(), &self.meta) {
                    let b = m
                        .next()
                        .transpose()
                        .map_err(|e| input(p, e))?
                        .filter(|b| b.num_rows() == end - start)
                        .ok_or_else(|| {
                            input(p, format!("fewer rows than the arrays' {}", self.rows))
                        })?;
                    for (f, c) in b.schema().fields().iter().zip(b.columns()) {
                        fields.push(f.as_ref().clone());
                        cols.push(c.clone());
                    }
                }
                RecordBatch::try_new(Arc::new(ArrowSchema::new(fields)), cols)
                    .map_err(|e| CliError::Input(format!("columns do not line up: {e}")))
            })();
            start = end;
            Some(r)
        })))
    }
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

/// An error and its causes on one line.
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(&format!(": {c}"));
        cur = c.source();
    }
    s
}
