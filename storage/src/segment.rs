//! Immutable segments: the log compacted into memory-mapped column files.
//!
//! A segment directory holds, for its `n` rows:
//! - `<modality>.f32`: `n x dim` little-endian f32, row-major (zeros where a row lacks the modality),
//!   and `<modality>.present`: one bit per row;
//! - `predicates.bits`: `n x words` u64 bitsets in schema order;
//! - `lsn.u64`: the log sequence number that wrote each row (the index uses it to tell stale rows);
//! - blob columns (`ids`, `payload`, `text`, `text_embedding`): `<name>.blob` bytes, `<name>.off`
//!   `n + 1` u64 offsets, `<name>.present` bits;
//! - `deleted.blob`/`.off`: ids deleted by the compacted log range (they remove rows of older segments);
//! - `meta.json`: counts, dimensions and a CRC32 and length per file, checked when the segment opens.
//!
//! A segment is written into a temporary directory and renamed into place, so a crash never
//! leaves a half-written segment under a live name.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use serde::{Deserialize, Serialize};

use crate::durable::fsync_dir;
use crate::error::StoreError;
use crate::experience::Experience;
use crate::faults::fault;

#[cfg(not(target_endian = "little"))]
compile_error!("segment files are little-endian and mapped in place");

pub const FORMAT: u32 = 1;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FileMeta {
    pub bytes: u64,
    pub crc32: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SegmentMeta {
    pub format: u32,
    pub rows: usize,
    pub deleted: usize,
    pub max_lsn: u64,
    pub predicate_words: usize,
    pub modalities: BTreeMap<String, usize>,
    pub files: BTreeMap<String, FileMeta>,
}

/// A row to write: the experience and the LSN that wrote it.
pub struct RowIn<'a> {
    pub exp: &'a Experience,
    pub lsn: u64,
}

fn write_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    fault!("segment.write");
    let mut w = BufWriter::new(File::create(path)?);
    w.write_all(bytes)?;
    w.into_inner().map_err(|e| e.into_error())?.sync_all()
}

struct Sink {
    dir: PathBuf,
    files: BTreeMap<String, FileMeta>,
}

impl Sink {
    fn write(&mut self, name: &str, bytes: &[u8]) -> Result<(), StoreError> {
        let path = self.dir.join(name);
        write_file(&path, bytes).map_err(|e| StoreError::io(&path, e))?;
        self.files.insert(
            name.to_string(),
            FileMeta {
                bytes: bytes.len() as u64,
                crc32: crc32fast::hash(bytes),
            },
        );
        Ok(())
    }

    fn blob<'a>(
        &mut self,
        name: &str,
        items: impl Iterator<Item = Option<&'a [u8]>>,
    ) -> Result<(), StoreError> {
        let mut blob = Vec::new();
        let mut off = vec![0u64];
        let mut present = Vec::new();
        for (i, item) in items.enumerate() {
            if i % 64 == 0 {
                present.push(0u64);
            }
            if let Some(b) = item {
                blob.extend_from_slice(b);
                present[i / 64] |= 1 << (i % 64);
            }
            off.push(blob.len() as u64);
        }
        self.write(&format!("{name}.blob"), &blob)?;
        self.write(&format!("{name}.off"), bytemuck::cast_slice(&off))?;
        self.write(&format!("{name}.present"), bytemuck::cast_slice(&present))
    }
}

/// Write rows and deleted ids as a new segment at `dir` (which must not exist yet). The segment
/// is written into `<dir>.tmp` and renamed into place; on any failure the temporary directory is
/// removed, so a full disk gets its space back.
pub fn write(
    dir: &Path,
    rows: &[RowIn<'_>],
    deleted: &[String],
    modalities: &BTreeMap<String, usize>,
    predicate_words: usize,
) -> Result<SegmentMeta, StoreError> {
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(|e| StoreError::io(&tmp, e))?;
    }
    let written = write_into(&tmp, rows, deleted, modalities, predicate_words).and_then(|meta| {
        fs::rename(&tmp, dir).map_err(|e| StoreError::io(dir, e))?;
        Ok(meta)
    });
    let meta = match written {
        Ok(meta) => meta,
        Err(e) => {
            let _ = fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    if let Some(parent) = dir.parent() {
        fsync_dir(parent)?;
    }
    Ok(meta)
}

fn write_into(
    tmp: &Path,
    rows: &[RowIn<'_>],
    deleted: &[String],
    modalities: &BTreeMap<String, usize>,
    predicate_words: usize,
) -> Result<SegmentMeta, StoreError> {
    fs::create_dir_all(tmp).map_err(|e| StoreError::io(tmp, e))?;
    let mut sink = Sink {
        dir: tmp.to_path_buf(),
        files: BTreeMap::new(),
    };
    let n = rows.len();
    for (name, &dim) in modalities {
        let mut col = vec![0f32; n * dim];
        let mut present = vec![0u64; n.div_ceil(64)];
        for (i, r) in rows.iter().enumerate() {
            if let Some(v) = r.exp.vectors.get(name) {
                col[i * dim..(i + 1) * dim].copy_from_slice(v);
                present[i / 64] |= 1 << (i % 64);
            }
        }
        sink.write(&format!("{name}.f32"), bytemuck::cast_slice(&col))?;
        sink.write(&format!("{name}.present"), bytemuck::cast_slice(&present))?;
    }
    let mut bits = Vec::with_capacity(n * predicate_words);
    for r in rows {
        let mut w = r.exp.predicates.clone();
        w.resize(predicate_words, 0);
        bits.extend_from_slice(&w);
    }
    sink.write("predicates.bits", bytemuck::cast_slice(&bits))?;
    let lsns: Vec<u64> = rows.iter().map(|r| r.lsn).collect();
    sink.write("lsn.u64", bytemuck::cast_slice(&lsns))?;
    sink.blob("ids", rows.iter().map(|r| Some(r.exp.id.as_bytes())))?;
    sink.blob(
        "payload",
        rows.iter().map(|r| Some(r.exp.payload.as_bytes())),
    )?;
    sink.blob(
        "text",
        rows.iter()
            .map(|r| r.exp.text.as_deref().map(str::as_bytes)),
    )?;
    sink.blob(
        "text_embedding",
        rows.iter().map(|r| {
            r.exp
                .text_embedding
                .as_deref()
                .map(bytemuck::cast_slice::<f32, u8>)
        }),
    )?;
    sink.blob("deleted", deleted.iter().map(|d| Some(d.as_bytes())))?;
    let meta = SegmentMeta {
        format: FORMAT,
        rows: n,
        deleted: deleted.len(),
        max_lsn: rows.iter().map(|r| r.lsn).max().unwrap_or(0),
        predicate_words,
        modalities: modalities.clone(),
        files: sink.files.clone(),
    };
    let meta_json =
        serde_json::to_vec_pretty(&meta).map_err(|e| StoreError::encode("segment meta", e))?;
    let mut sink2 = Sink {
        dir: tmp.to_path_buf(),
        files: BTreeMap::new(),
    };
    sink2.write("meta.json", &meta_json)?;
    fsync_dir(tmp)?;
    Ok(meta)
}

/// A mapped file (an empty file has no mapping: mmap of length 0 is an error on Linux).
struct Mapped(Option<Mmap>);

/// A column file's bytes as words. An empty file maps to no memory (its slice is not aligned) and
/// a damaged one may have a length that is not a whole number of words: both read as no words
/// rather than panicking (`open` has already checked every length and CRC against `meta.json`).
fn words<T: bytemuck::Pod>(bytes: &[u8]) -> &[T] {
    bytemuck::try_cast_slice(bytes).unwrap_or(&[])
}

impl Mapped {
    fn bytes(&self) -> &[u8] {
        self.0.as_deref().unwrap_or(&[])
    }
}

struct Blob {
    blob: Mapped,
    off: Mapped,
    present: Mapped,
}

impl Blob {
    fn get(&self, row: usize) -> Option<&[u8]> {
        let present: &[u64] = words(self.present.bytes());
        if present
            .get(row / 64)
            .is_none_or(|w| w & (1 << (row % 64)) == 0)
        {
            return None;
        }
        let off: &[u64] = words(self.off.bytes());
        let (a, b) = (*off.get(row)? as usize, *off.get(row + 1)? as usize);
        self.blob.bytes().get(a..b)
    }
}

/// An open, read-only segment.
pub struct Segment {
    pub id: u64,
    pub meta: SegmentMeta,
    vectors: BTreeMap<String, (Mapped, Mapped)>,
    predicates: Mapped,
    lsn: Mapped,
    ids: Blob,
    payload: Blob,
    text: Blob,
    text_embedding: Blob,
    deleted: Blob,
}

impl Segment {
    /// Open a segment and verify every file's length and CRC against `meta.json`.
    pub fn open(dir: &Path, id: u64) -> Result<Segment, StoreError> {
        let meta_path = dir.join("meta.json");
        let meta_bytes = fs::read(&meta_path).map_err(|e| StoreError::io(&meta_path, e))?;
        let meta: SegmentMeta =
            serde_json::from_slice(&meta_bytes).map_err(|e| StoreError::Corrupt {
                path: meta_path.clone(),
                reason: e.to_string(),
            })?;
        if meta.format != FORMAT {
            return Err(StoreError::Corrupt {
                path: meta_path,
                reason: format!("segment format {} is not {FORMAT}", meta.format),
            });
        }
        let map = |name: &str| -> Result<Mapped, StoreError> {
            let path = dir.join(name);
            let expect = meta.files.get(name).ok_or_else(|| StoreError::Corrupt {
                path: meta_path.clone(),
                reason: format!("no entry for file {name}"),
            })?;
            let f = File::open(&path).map_err(|e| StoreError::io(&path, e))?;
            let len = f.metadata().map_err(|e| StoreError::io(&path, e))?.len();
            if len != expect.bytes {
                return Err(StoreError::Corrupt {
                    path,
                    reason: format!("length {len} but meta.json says {}", expect.bytes),
                });
            }
            let m = if len == 0 {
                Mapped(None)
            } else {
                // SAFETY: segment files are immutable once renamed into place; nothing writes them.
                Mapped(Some(
                    unsafe { Mmap::map(&f) }.map_err(|e| StoreError::io(&path, e))?,
                ))
            };
            if crc32fast::hash(m.bytes()) != expect.crc32 {
                return Err(StoreError::Corrupt {
                    path,
                    reason: "CRC32 mismatch".into(),
                });
            }
            Ok(m)
        };
        let blob = |name: &str| -> Result<Blob, StoreError> {
            Ok(Blob {
                blob: map(&format!("{name}.blob"))?,
                off: map(&format!("{name}.off"))?,
                present: map(&format!("{name}.present"))?,
            })
        };
        let mut vectors = BTreeMap::new();
        for (name, dim) in &meta.modalities {
            let col = map(&format!("{name}.f32"))?;
            if col.bytes().len() != meta.rows * dim * 4 {
                return Err(StoreError::Corrupt {
                    path: dir.join(format!("{name}.f32")),
                    reason: format!("expected {} rows x {dim} floats", meta.rows),
                });
            }
            vectors.insert(name.clone(), (col, map(&format!("{name}.present"))?));
        }
        Ok(Segment {
            id,
            predicates: map("predicates.bits")?,
            lsn: map("lsn.u64")?,
            ids: blob("ids")?,
            payload: blob("payload")?,
            text: blob("text")?,
            text_embedding: blob("text_embedding")?,
            deleted: blob("deleted")?,
            vectors,
            meta,
        })
    }

    pub fn rows(&self) -> usize {
        self.meta.rows
    }

    pub fn id_of(&self, row: usize) -> &str {
        self.ids
            .get(row)
            .and_then(|b| std::str::from_utf8(b).ok())
            .unwrap_or("")
    }

    pub fn lsn_of(&self, row: usize) -> u64 {
        words::<u64>(self.lsn.bytes())
            .get(row)
            .copied()
            .unwrap_or(0)
    }

    /// The row's vector of a modality, if the row has it.
    pub fn vector(&self, modality: &str, row: usize) -> Option<&[f32]> {
        let (col, present) = self.vectors.get(modality)?;
        let bits: &[u64] = words(present.bytes());
        if bits
            .get(row / 64)
            .is_none_or(|w| w & (1 << (row % 64)) == 0)
        {
            return None;
        }
        let dim = *self.meta.modalities.get(modality)?;
        words::<f32>(col.bytes()).get(row * dim..(row + 1) * dim)
    }

    pub fn predicates(&self, row: usize) -> &[u64] {
        let w = self.meta.predicate_words;
        words::<u64>(self.predicates.bytes())
            .get(row * w..(row + 1) * w)
            .unwrap_or(&[])
    }

    pub fn payload(&self, row: usize) -> &str {
        self.payload
            .get(row)
            .and_then(|b| std::str::from_utf8(b).ok())
            .unwrap_or("{}")
    }

    pub fn text(&self, row: usize) -> Option<&str> {
        self.text.get(row).and_then(|b| std::str::from_utf8(b).ok())
    }

    pub fn text_embedding(&self, row: usize) -> Option<Vec<f32>> {
        // Blob bytes are not guaranteed 4-aligned, so copy rather than cast in place.
        self.text_embedding.get(row).map(|b| {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        })
    }

    pub fn deleted_ids(&self) -> impl Iterator<Item = &str> {
        (0..self.meta.deleted).filter_map(|i| {
            self.deleted
                .get(i)
                .and_then(|b| std::str::from_utf8(b).ok())
        })
    }

    /// Materialise a row as an experience.
    pub fn experience(&self, row: usize) -> Experience {
        Experience {
            id: self.id_of(row).to_string(),
            vectors: self
                .meta
                .modalities
                .keys()
                .filter_map(|m| self.vector(m, row).map(|v| (m.clone(), v.to_vec())))
                .collect(),
            predicates: self.predicates(row).to_vec(),
            text: self.text(row).map(str::to_string),
            text_embedding: self.text_embedding(row),
            payload: self.payload(row).to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exp(id: &str, video: bool) -> Experience {
        let mut vectors = BTreeMap::new();
        vectors.insert("control".to_string(), vec![id.len() as f32; 3]);
        if video {
            vectors.insert("video".to_string(), vec![0.5; 4]);
        }
        Experience {
            id: id.into(),
            vectors,
            predicates: vec![5],
            text: video.then(|| format!("text {id}")),
            text_embedding: video.then(|| vec![0.25, -1.0]),
            payload: format!(r#"{{"id":"{id}"}}"#),
        }
    }

    #[test]
    fn round_trips_rows_and_detects_corruption() {
        let dir = tempfile::tempdir().unwrap();
        let seg_dir = dir.path().join("seg-1");
        let (a, b) = (exp("a", true), exp("bb", false));
        let rows = [RowIn { exp: &a, lsn: 7 }, RowIn { exp: &b, lsn: 9 }];
        let mods: BTreeMap<String, usize> =
            [("control".to_string(), 3), ("video".to_string(), 4)].into();
        let meta = write(&seg_dir, &rows, &["gone".to_string()], &mods, 1).unwrap();
        assert_eq!(meta.max_lsn, 9);
        let s = Segment::open(&seg_dir, 1).unwrap();
        assert_eq!(s.experience(0), a);
        assert_eq!(s.experience(1), b);
        assert_eq!(s.lsn_of(1), 9);
        assert!(s.vector("video", 1).is_none());
        assert_eq!(s.deleted_ids().collect::<Vec<_>>(), ["gone"]);
        drop(s);
        let col = seg_dir.join("control.f32");
        let mut bytes = fs::read(&col).unwrap();
        bytes[0] ^= 1;
        fs::write(&col, &bytes).unwrap();
        match Segment::open(&seg_dir, 1) {
            Err(StoreError::Corrupt { path, reason }) => {
                assert_eq!(path, col);
                assert!(reason.contains("CRC"));
            }
            other => panic!("expected corruption, got {:?}", other.err()),
        }
        bytes.pop();
        fs::write(&col, &bytes).unwrap();
        assert!(matches!(
            Segment::open(&seg_dir, 1),
            Err(StoreError::Corrupt { .. })
        ));
    }
}
