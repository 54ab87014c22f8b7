//! The columnar files `import parquet` and `import npy` read: each is a [`Source`] of Arrow record
//! batches that can be read more than once (one pass validates every row, the next writes), so a
//! bad row anywhere writes nothing. Parquet is streamed by record batches, npy memory-mapped.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, FixedSizeListArray, Float32Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema as ArrowSchema};
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};

use safeauto_storage::Experience;

use crate::data::columnar;

/// A file that cannot be read as the import expects.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// What is wrong with the file, its path first.
    #[error("{0}")]
    Input(String),
}

impl FileError {
    fn io(path: &Path, source: std::io::Error) -> FileError {
        FileError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// A message about the file at `path`.
pub fn input(path: &Path, e: impl std::fmt::Display) -> FileError {
    FileError::Input(format!("{}: {e}", path.display()))
}

/// About what an experience holds in memory.
pub fn footprint(e: &Experience) -> usize {
    let floats = e.vectors.values().map(Vec::len).sum::<usize>()
        + e.text_embedding.as_ref().map_or(0, Vec::len);
    e.id.len()
        + 4 * floats
        + 8 * e.predicates.len()
        + e.payload.len()
        + e.text.as_ref().map_or(0, String::len)
}

/// A source of record batches, readable more than once (one pass validates, one writes).
pub trait Source {
    fn rows(&self) -> u64;
    fn pass(
        &self,
    ) -> Result<Box<dyn Iterator<Item = Result<RecordBatch, FileError>> + '_>, FileError>;
}

pub struct ParquetFile {
    path: PathBuf,
    rows: u64,
    batch: usize,
    renames: Vec<(String, String)>,
}

impl ParquetFile {
    pub fn open(
        path: &Path,
        batch: usize,
        renames: Vec<(String, String)>,
    ) -> Result<Self, FileError> {
        let rows = Self::reader(path, batch)?.1;
        Ok(ParquetFile {
            path: path.to_path_buf(),
            rows,
            batch,
            renames,
        })
    }

    pub fn reader(path: &Path, batch: usize) -> Result<(ParquetRecordBatchReader, u64), FileError> {
        let f = File::open(path).map_err(|e| FileError::io(path, e))?;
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
    ) -> Result<Box<dyn Iterator<Item = Result<RecordBatch, FileError>> + '_>, FileError> {
        let (r, _) = Self::reader(&self.path, self.batch)?;
        Ok(Box::new(r.map(|b| {
            let b = b.map_err(|e| input(&self.path, e))?;
            columnar::rename(b, &self.renames).map_err(|e| input(&self.path, e))
        })))
    }
}

/// A memory-mapped `.npy` array of shape (rows, dim), float32 or float64, C order.
pub struct Npy {
    pub(crate) path: PathBuf,
    pub(crate) map: memmap2::Mmap,
    /// Where the data starts (after the header).
    pub(crate) offset: usize,
    pub(crate) rows: usize,
    pub(crate) dim: usize,
    /// Bytes per value: 4 (float32) or 8 (float64).
    pub(crate) width: usize,
}

impl Npy {
    pub fn open(path: &Path) -> Result<Npy, FileError> {
        let f = File::open(path).map_err(|e| FileError::io(path, e))?;
        // SAFETY: the file is only read; a concurrent writer could change what is read (the
        // values are validated per batch), not make the mapping unsound to read.
        let map = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| FileError::io(path, e))?;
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
    fn column(&self, start: usize, end: usize) -> Result<ArrayRef, FileError> {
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

pub struct NpySource {
    pub(crate) ids: PathBuf,
    pub(crate) rows: usize,
    pub(crate) arrays: Vec<(String, Npy)>,
    pub(crate) meta: Option<PathBuf>,
    pub(crate) batch: usize,
}

impl Source for NpySource {
    fn rows(&self) -> u64 {
        self.rows as u64
    }

    fn pass(
        &self,
    ) -> Result<Box<dyn Iterator<Item = Result<RecordBatch, FileError>> + '_>, FileError> {
        let f = File::open(&self.ids).map_err(|e| FileError::io(&self.ids, e))?;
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
                        Some(l) => id.push(l.map_err(|e| FileError::io(&self.ids, e))?),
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
                    .map_err(|e| FileError::Input(format!("columns do not line up: {e}")))
            })();
            start = end;
            Some(r)
        })))
    }
}
