//! The write-ahead log: one record per acknowledged operation, checksummed, fsync'ed before the
//! caller is told the write is durable. A whole batch is one record, so a batch is atomic on
//! disk too.
//!
//! # Format
//!
//! A log file is a sequence of records, nothing else (no file header). Records written today are
//! **version 2** (little-endian):
//!
//! ```text
//! offset  size  field
//!      0     4  magic   b"SWAL" (0x4C415753 as a u32: larger than any version-1 length)
//!      4     4  len     body length in bytes (at most MAX_RECORD)
//!      8     8  lsn     log sequence number; strictly increasing through the file
//!     16     4  crc     CRC-32 of the body
//!     20     4  hcrc    CRC-32 of bytes 0..20 (magic, len, lsn, crc)
//!     24   len  body    bincode of `Op`
//! ```
//!
//! The header has its own checksum, so a damaged length field is detected before it is used:
//! it can never make the reader skip over (swallow) the good records behind it, and the magic
//! lets the reader find the next intact record after a damaged one.
//!
//! **Version 1** (logs written before the magic existed) is `len: u32 | crc: u32 | lsn: u64 |
//! body`, the CRC covering `lsn` and `body`. It is still read: a file that does not start with
//! the magic and whose first record is an intact version-1 record is version 1. Opening such a
//! log rewrites it as version 2 (same records, same LSNs; written to a temporary file and renamed
//! over the log), so new records are always version 2 and one file never mixes versions.
//!
//! # Recovery rules
//!
//! Reading stops being sequential at the first record that fails its checks. What follows decides:
//! - **Torn tail** (cut, as an append interrupted by a crash leaves it): nothing intact follows
//!   and the bytes are an incomplete record: fewer bytes than a header that begin like one, or a
//!   header that passes its checks whose body runs past the end of the file; or the rest of the
//!   file is zero bytes (a file extended without its data after a power loss). Such a record was
//!   never acknowledged: `append` returns only after the whole record is fsync'ed.
//! - **Corruption** (refused, nothing cut): an intact record follows the damage, or the damaged
//!   record is complete (its bytes are all there but a checksum, the magic or the LSN order is
//!   wrong). The collection does not open; the error names the file, the offset, the damaged
//!   bytes and how many intact records follow. `safeauto-db repair --salvage` keeps every intact
//!   record and moves the damaged bytes aside.
//!
//! Version 1 has no header checksum, so there a damaged length that points past the end of the
//! file looks like a torn tail; the reader first searches the rest of the file for intact
//! version-1 records (matching LSN and CRC) and calls it corruption if it finds one.
//!
//! # Files
//!
//! A collection's log is `wal-NNNNNN.log`, `N` the sequence number the manifest names. While a
//! compaction is in flight there are two: `wal-N`, sealed (no more appends) at LSN `L`, and
//! `wal-(N+1)`, which takes the writes after the seal. `wal-(N+1)` has no header of its own: its
//! first record carries LSN `L + 1` (a failed append never consumes an LSN), and recovery refuses
//! it if that LSN is not past `L` (the records of the two files would overlap); an empty
//! `wal-(N+1)` is a seal that no write followed yet. The compaction's manifest commit names `wal-(N+1)` with
//! `flushed_lsn = L`, after which `wal-N` is removed. Which files recovery accepts, and which
//! it refuses, is described in the `collection` module.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use serde::{Deserialize, Serialize};

use crate::durable::{fsync_dir, write_atomic};
use crate::error::StoreError;
use crate::experience::Experience;

/// The first four bytes of every version-2 record.
pub const MAGIC: [u8; 4] = *b"SWAL";
/// Header bytes of a version-2 record.
pub const HEADER: usize = 24;
/// Header bytes of a version-1 record.
pub const HEADER_V1: usize = 16;
/// Upper bound on one record's body: larger ones are refused before they are written.
pub const MAX_RECORD: usize = 1 << 30;

/// A logged operation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Op {
    Upsert(Vec<Experience>),
    Delete(Vec<String>),
}

pub fn encode(op: &Op) -> Result<Vec<u8>, StoreError> {
    bincode::serde::encode_to_vec(op, bincode::config::standard())
        .map_err(|e| StoreError::encode("log record", e))
}

/// Decode a record body.
pub fn decode(bytes: &[u8]) -> Result<Op, String> {
    // A damaged length inside a body must not allocate gigabytes before the read fails: the
    // decoder may claim at most about 64 bytes of memory per input byte (a valid record claims
    // under 25: a 24-byte `String` per one-byte empty id is the worst case). bincode's limit is a
    // const generic, hence the tiers.
    macro_rules! limited {
        ($limit:expr) => {
            bincode::serde::decode_from_slice(
                bytes,
                bincode::config::standard().with_limit::<{ $limit }>(),
            )
        };
    }
    let decoded = match bytes.len() {
        n if n <= 1 << 12 => limited!(64 << 12),
        n if n <= 1 << 16 => limited!(64 << 16),
        n if n <= 1 << 20 => limited!(64 << 20),
        n if n <= 1 << 24 => limited!(64 << 24),
        _ => limited!(64 * MAX_RECORD),
    };
    decoded.map(|(op, _)| op).map_err(|e| e.to_string())
}

/// A version-2 record (header + body) for `lsn`.
pub fn frame(lsn: u64, body: &[u8]) -> Vec<u8> {
    let mut rec = Vec::with_capacity(HEADER + body.len());
    rec.extend_from_slice(&MAGIC);
    rec.extend_from_slice(&(body.len() as u32).to_le_bytes());
    rec.extend_from_slice(&lsn.to_le_bytes());
    rec.extend_from_slice(&crc32fast::hash(body).to_le_bytes());
    let hcrc = crc32fast::hash(&rec[..20]);
    rec.extend_from_slice(&hcrc.to_le_bytes());
    rec.extend_from_slice(body);
    rec
}

/// A version-1 record, as logs were written before version 2 (kept for tests of the reader).
pub fn frame_v1(lsn: u64, body: &[u8]) -> Vec<u8> {
    let lsn_bytes = lsn.to_le_bytes();
    let mut h = crc32fast::Hasher::new();
    h.update(&lsn_bytes);
    h.update(body);
    let mut rec = Vec::with_capacity(HEADER_V1 + body.len());
    rec.extend_from_slice(&(body.len() as u32).to_le_bytes());
    rec.extend_from_slice(&h.finalize().to_le_bytes());
    rec.extend_from_slice(&lsn_bytes);
    rec.extend_from_slice(body);
    rec
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    V1,
    V2,
}

/// An intact record: where it is and what LSN it carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct RecordSpan {
    /// Offset of the record's first header byte.
    pub offset: u64,
    /// Header + body bytes.
    pub len: u64,
    pub lsn: u64,
    #[serde(skip)]
    body_start: usize,
    #[serde(skip)]
    body_len: usize,
}

impl RecordSpan {
    /// The body bytes of this record within the scanned file.
    pub fn body<'a>(&self, file: &'a [u8]) -> &'a [u8] {
        file.get(self.body_start..self.body_start + self.body_len)
            .unwrap_or(&[])
    }
    pub fn end(&self) -> u64 {
        self.offset + self.len
    }
}

/// Damaged bytes: from `offset`, `bytes` long, up to the next intact record or the end.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Damage {
    pub offset: u64,
    pub bytes: u64,
    pub reason: String,
}

/// What a reader makes of a whole log file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Scan {
    pub format: Format,
    pub file_bytes: u64,
    /// Intact records, in file order.
    pub records: Vec<RecordSpan>,
    /// Damaged ranges that are not a torn tail, in file order.
    pub damage: Vec<Damage>,
    /// An incomplete last record (cut when the log opens).
    pub torn: Option<Damage>,
}

impl Scan {
    /// Intact records that start after `offset`.
    pub fn intact_after(&self, offset: u64) -> usize {
        self.records.iter().filter(|r| r.offset > offset).count()
    }
    /// Intact records that start before `offset`.
    pub fn intact_before(&self, offset: u64) -> usize {
        self.records.iter().filter(|r| r.offset < offset).count()
    }
    /// Where the last intact record ends (where the log is cut if its tail is torn).
    pub fn good_end(&self) -> u64 {
        self.records.last().map_or(0, RecordSpan::end)
    }
}

/// Why a record at some offset is not intact.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Bad {
    /// Fewer bytes than a header remain.
    Short,
    Magic,
    HeaderCrc,
    TooLarge(u64),
    /// The header is believable but the body runs past the end of the file.
    PastEnd,
    BodyCrc,
    LsnOrder {
        prev: u64,
        lsn: u64,
    },
}

impl Bad {
    fn reason(&self) -> String {
        match self {
            Bad::Short => "incomplete record header".into(),
            Bad::Magic => "bad record magic".into(),
            Bad::HeaderCrc => "record header checksum mismatch".into(),
            Bad::TooLarge(n) => format!("record length {n} exceeds the limit"),
            Bad::PastEnd => "record runs past the end of the file".into(),
            Bad::BodyCrc => "record body checksum mismatch".into(),
            Bad::LsnOrder { prev, lsn } => {
                format!("record LSN {lsn} does not follow the previous LSN {prev}")
            }
        }
    }
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut w = [0u8; 4];
    w.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(w)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut w = [0u8; 8];
    w.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(w)
}

fn check_order(prev: Option<u64>, lsn: u64) -> Result<(), Bad> {
    match prev {
        Some(p) if lsn <= p => Err(Bad::LsnOrder { prev: p, lsn }),
        _ => Ok(()),
    }
}

fn parse_v2(b: &[u8], pos: usize, prev: Option<u64>) -> Result<RecordSpan, Bad> {
    let rem = b.len() - pos;
    if rem < HEADER {
        return Err(Bad::Short);
    }
    let h = &b[pos..pos + HEADER];
    if h[0..4] != MAGIC {
        return Err(Bad::Magic);
    }
    if crc32fast::hash(&h[..20]) != u32_at(h, 20) {
        return Err(Bad::HeaderCrc);
    }
    let len = u32_at(h, 4) as u64;
    if len as usize > MAX_RECORD {
        return Err(Bad::TooLarge(len));
    }
    if ((rem - HEADER) as u64) < len {
        return Err(Bad::PastEnd);
    }
    let body = &b[pos + HEADER..pos + HEADER + len as usize];
    if crc32fast::hash(body) != u32_at(h, 16) {
        return Err(Bad::BodyCrc);
    }
    let lsn = u64_at(h, 8);
    check_order(prev, lsn)?;
    Ok(RecordSpan {
        offset: pos as u64,
        len: HEADER as u64 + len,
        lsn,
        body_start: pos + HEADER,
        body_len: len as usize,
    })
}

fn parse_v1(b: &[u8], pos: usize, prev: Option<u64>) -> Result<RecordSpan, Bad> {
    let rem = b.len() - pos;
    if rem < HEADER_V1 {
        return Err(Bad::Short);
    }
    let len = u32_at(b, pos) as u64;
    if len as usize > MAX_RECORD {
        return Err(Bad::TooLarge(len));
    }
    if ((rem - HEADER_V1) as u64) < len {
        return Err(Bad::PastEnd);
    }
    let mut h = crc32fast::Hasher::new();
    h.update(&b[pos + 8..pos + HEADER_V1 + len as usize]);
    if h.finalize() != u32_at(b, pos + 4) {
        return Err(Bad::BodyCrc);
    }
    let lsn = u64_at(b, pos + 8);
    check_order(prev, lsn)?;
    Ok(RecordSpan {
        offset: pos as u64,
        len: HEADER_V1 as u64 + len,
        lsn,
        body_start: pos + HEADER_V1,
        body_len: len as usize,
    })
}

/// The first intact version-2 record starting at or after `from`.
fn next_v2(b: &[u8], from: usize, prev: Option<u64>) -> Option<RecordSpan> {
    if b.len() < HEADER {
        return None;
    }
    (from..=b.len() - HEADER)
        .filter(|&p| b[p..p + 4] == MAGIC)
        .find_map(|p| parse_v2(b, p, prev).ok())
}

/// The first intact version-1 record starting at or after `from`. Version 1 has no magic, so
/// every offset is a candidate; the LSN must lie in the range the records that could fit in the
/// rest of the file would use, which rejects nearly every offset before its CRC is computed.
fn next_v1(b: &[u8], from: usize, prev: Option<u64>, after_lsn: u64) -> Option<RecordSpan> {
    if b.len() < HEADER_V1 {
        return None;
    }
    let base = prev.unwrap_or(after_lsn);
    (from..=b.len() - HEADER_V1).find_map(|p| {
        let lsn = u64_at(b, p + 8);
        let fit = ((b.len() - p) / HEADER_V1) as u64 + 1;
        if lsn <= base || lsn > base.saturating_add(fit) {
            return None;
        }
        parse_v1(b, p, Some(base)).ok()
    })
}

/// Is `bad` at `pos` what an interrupted append leaves (given nothing intact follows)?
fn torn_shape(b: &[u8], pos: usize, bad: &Bad, format: Format) -> bool {
    let rest = &b[pos..];
    if rest.iter().all(|&x| x == 0) {
        return true;
    }
    match (format, bad) {
        (Format::V2, Bad::Short) => {
            let n = rest.len().min(MAGIC.len());
            rest[..n] == MAGIC[..n]
        }
        (Format::V1, Bad::Short) => true,
        (_, Bad::PastEnd) => true,
        _ => false,
    }
}

fn detect(b: &[u8]) -> Format {
    if b.len() < MAGIC.len() {
        // Empty, or a torn first header: either way a new log, written as version 2.
        return Format::V2;
    }
    if b[..4] == MAGIC {
        return Format::V2;
    }
    if parse_v1(b, 0, None).is_ok() {
        return Format::V1;
    }
    // Neither format's first record is intact: a version-2 log whose first record is damaged
    // still has intact records later, or a first header that checks out once the magic is
    // restored (the one record of a short log, its magic hit).
    let magic_hit = b.len() >= HEADER && {
        let mut h = [0u8; 20];
        h[..4].copy_from_slice(&MAGIC);
        h[4..].copy_from_slice(&b[4..20]);
        crc32fast::hash(&h) == u32_at(b, 20)
    };
    if magic_hit || next_v2(b, 0, None).is_some() {
        Format::V2
    } else {
        Format::V1
    }
}

/// Read a whole log file. `after_lsn` is the LSN the log's records follow (the manifest's
/// flushed LSN); it only narrows the search for version-1 records after damage.
pub fn scan(b: &[u8], after_lsn: u64) -> Scan {
    let format = detect(b);
    let parse = |pos, prev| match format {
        Format::V2 => parse_v2(b, pos, prev),
        Format::V1 => parse_v1(b, pos, prev),
    };
    let next = |from, prev| match format {
        Format::V2 => next_v2(b, from, prev),
        Format::V1 => next_v1(b, from, prev, after_lsn),
    };
    let mut out = Scan {
        format,
        file_bytes: b.len() as u64,
        records: Vec::new(),
        damage: Vec::new(),
        torn: None,
    };
    let mut pos = 0usize;
    let mut prev = None;
    while pos < b.len() {
        match parse(pos, prev) {
            Ok(r) => {
                prev = Some(r.lsn);
                pos = r.end() as usize;
                out.records.push(r);
            }
            Err(bad) => match next(pos + 1, prev) {
                Some(r) => {
                    out.damage.push(Damage {
                        offset: pos as u64,
                        bytes: r.offset - pos as u64,
                        reason: bad.reason(),
                    });
                    pos = r.offset as usize;
                }
                None => {
                    let d = Damage {
                        offset: pos as u64,
                        bytes: (b.len() - pos) as u64,
                        reason: bad.reason(),
                    };
                    if torn_shape(b, pos, &bad, format) {
                        out.torn = Some(d);
                    } else {
                        out.damage.push(d);
                    }
                    break;
                }
            },
        }
    }
    out
}

/// Read a log file as a checker does (no lock, no changes): its bytes and their scan.
pub fn read(path: &Path, after_lsn: u64) -> Result<(Vec<u8>, Scan), StoreError> {
    let bytes = std::fs::read(path).map_err(|e| StoreError::io(path, e))?;
    let s = scan(&bytes, after_lsn);
    Ok((bytes, s))
}

pub struct Wal {
    file: File,
    path: PathBuf,
    /// End of the last durable record.
    bytes: u64,
    /// A failed append could not be cut back: cut before the next append.
    dirty: bool,
}

/// What replay found.
#[derive(Debug, Default)]
pub struct Replay {
    pub ops: Vec<(u64, Op)>,
    /// Bytes cut from a torn tail.
    pub truncated_bytes: u64,
    /// The log was version 1 and has been rewritten as version 2.
    pub upgraded: bool,
}

fn open_append(path: &Path) -> Result<File, StoreError> {
    OpenOptions::new()
        .read(true)
        .append(true)
        .create(true)
        .open(path)
        .map_err(|e| StoreError::io(path, e))
}

fn write_record(file: &mut File, rec: &[u8]) -> std::io::Result<()> {
    #[cfg(feature = "failpoints")]
    fail::fail_point!("wal.append", |arg| {
        if arg.as_deref() == Some("partial") {
            let _ = file.write_all(&rec[..rec.len() / 2]);
        }
        Err(std::io::Error::from_raw_os_error(28))
    });
    file.write_all(rec)?;
    file.sync_data()
}

impl Wal {
    /// Open (creating if needed) a log file and replay its records. A torn tail is cut so new
    /// records follow the last intact one; corruption is refused with
    /// [`StoreError::WalCorrupt`] and the file is left as it is.
    pub fn open(path: &Path, after_lsn: u64) -> Result<(Wal, Replay), StoreError> {
        let io = |e| StoreError::io(path, e);
        let existed = path.exists();
        let mut file = open_append(path)?;
        if !existed {
            // The log's directory entry must be as durable as the records fsync'ed into it.
            if let Some(dir) = path.parent() {
                fsync_dir(dir)?;
            }
        }
        let len = file.metadata().map_err(io)?.len();
        let mut replay = Replay::default();
        let (good, rewrite) = {
            let map = if len == 0 {
                None
            } else {
                // SAFETY: the collection's LOCK is held, so no other process writes this file,
                // and this process does not write it until the mapping is dropped below.
                Some(unsafe { Mmap::map(&file) }.map_err(io)?)
            };
            let bytes: &[u8] = map.as_deref().unwrap_or(&[]);
            let s = scan(bytes, after_lsn);
            if let Some(d) = s.damage.first() {
                return Err(StoreError::WalCorrupt {
                    path: path.to_path_buf(),
                    offset: d.offset,
                    damaged_bytes: s.damage.iter().map(|d| d.bytes).sum(),
                    reason: d.reason.clone(),
                    intact_before: s.intact_before(d.offset),
                    intact_after: s.intact_after(d.offset),
                });
            }
            for r in &s.records {
                match decode(r.body(bytes)) {
                    Ok(op) => replay.ops.push((r.lsn, op)),
                    Err(e) => {
                        return Err(StoreError::WalCorrupt {
                            path: path.to_path_buf(),
                            offset: r.offset,
                            damaged_bytes: r.len,
                            reason: format!("record passes its checksums but does not decode: {e}"),
                            intact_before: s.intact_before(r.offset),
                            intact_after: s.intact_after(r.offset),
                        })
                    }
                }
            }
            if let Some(t) = &s.torn {
                replay.truncated_bytes = t.bytes;
                tracing::warn!(path = %path.display(), kept = s.good_end(), cut = t.bytes, reason = %t.reason, "cutting the torn tail of the log (an append interrupted before it was acknowledged)");
            }
            let rewrite = (s.format == Format::V1 && !s.records.is_empty()).then(|| {
                s.records
                    .iter()
                    .flat_map(|r| frame(r.lsn, r.body(bytes)))
                    .collect::<Vec<u8>>()
            });
            (s.good_end(), rewrite)
        };
        let good = match rewrite {
            Some(v2) => {
                write_atomic(path, &v2)?;
                file = open_append(path)?;
                replay.upgraded = true;
                tracing::info!(path = %path.display(), records = replay.ops.len(), "log rewritten in format version 2");
                v2.len() as u64
            }
            None => {
                if good < len {
                    file.set_len(good).map_err(io)?;
                    file.sync_all().map_err(io)?;
                }
                good
            }
        };
        Ok((
            Wal {
                file,
                path: path.to_path_buf(),
                bytes: good,
                dirty: false,
            },
            replay,
        ))
    }

    /// Append one record and fsync it. Returns only once the record is durable. A failed append
    /// leaves nothing behind: a partial record is cut back before any later record is written.
    pub fn append(&mut self, lsn: u64, body: &[u8]) -> Result<(), StoreError> {
        if body.len() > MAX_RECORD {
            return Err(StoreError::TooLarge(body.len()));
        }
        let io = |e| StoreError::io(&self.path, e);
        if self.dirty {
            self.file.set_len(self.bytes).map_err(io)?;
            self.dirty = false;
        }
        let rec = frame(lsn, body);
        if let Err(e) = write_record(&mut self.file, &rec) {
            // A partial write must not stay in front of the next record.
            self.dirty = self.file.set_len(self.bytes).is_err();
            return Err(io(e));
        }
        self.bytes += rec.len() as u64;
        Ok(())
    }

    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Before the log is sealed (no more appends): cut back what a failed append left, so the
    /// file ends at its last acknowledged record.
    pub fn seal(&mut self) -> Result<(), StoreError> {
        if self.dirty {
            self.file
                .set_len(self.bytes)
                .and_then(|()| self.file.sync_all())
                .map_err(|e| StoreError::io(&self.path, e))?;
            self.dirty = false;
        }
        Ok(())
    }

    /// fsync the file (its length and metadata included).
    pub fn sync(&self) -> Result<(), StoreError> {
        self.file
            .sync_all()
            .map_err(|e| StoreError::io(&self.path, e))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exp(id: &str) -> Experience {
        Experience {
            id: id.into(),
            vectors: [("control".to_string(), vec![1.0, 2.0])]
                .into_iter()
                .collect(),
            predicates: vec![3],
            text: Some("t".into()),
            text_embedding: None,
            payload: "{}".into(),
        }
    }

    #[test]
    fn replays_records_and_cuts_a_torn_tail() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("wal.log");
        {
            let (mut w, r) = Wal::open(&p, 0).unwrap();
            assert!(r.ops.is_empty());
            w.append(1, &encode(&Op::Upsert(vec![exp("a"), exp("b")])).unwrap())
                .unwrap();
            w.append(2, &encode(&Op::Delete(vec!["a".into()])).unwrap())
                .unwrap();
        }
        let good_len = std::fs::metadata(&p).unwrap().len();
        // A torn third record: its header checks out but only part of its body was written.
        let third = frame(3, &encode(&Op::Delete(vec!["b".into()])).unwrap());
        let mut f = OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(&third[..third.len() - 3]).unwrap();
        drop(f);
        let (mut w, r) = Wal::open(&p, 0).unwrap();
        assert_eq!(r.ops.len(), 2);
        assert_eq!(r.ops[0].0, 1);
        assert_eq!(r.ops[1].1, Op::Delete(vec!["a".into()]));
        assert_eq!(r.truncated_bytes, third.len() as u64 - 3);
        assert_eq!(std::fs::metadata(&p).unwrap().len(), good_len);
        w.append(3, &encode(&Op::Delete(vec!["b".into()])).unwrap())
            .unwrap();
        drop(w);
        let (_, r) = Wal::open(&p, 0).unwrap();
        assert_eq!(r.ops.len(), 3);
    }

    #[test]
    fn a_flipped_bit_in_the_last_record_is_refused_not_cut() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("wal.log");
        {
            let (mut w, _) = Wal::open(&p, 0).unwrap();
            w.append(1, &encode(&Op::Delete(vec!["x".into()])).unwrap())
                .unwrap();
            w.append(2, &encode(&Op::Delete(vec!["y".into()])).unwrap())
                .unwrap();
        }
        let mut bytes = std::fs::read(&p).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x40;
        std::fs::write(&p, &bytes).unwrap();
        match Wal::open(&p, 0) {
            Err(StoreError::WalCorrupt {
                intact_before,
                intact_after,
                ..
            }) => assert_eq!((intact_before, intact_after), (1, 0)),
            other => panic!("expected corruption, got {:?}", other.map(|_| ())),
        }
        assert_eq!(std::fs::read(&p).unwrap(), bytes, "nothing was cut");
    }
}
