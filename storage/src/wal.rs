//! The write-ahead log: one record per acknowledged operation, checksummed, fsync'ed before the
//! caller is told the write is durable.
//!
//! Record framing (little-endian): `len: u32 | crc32: u32 | lsn: u64 | body[len]`, where the CRC
//! covers `lsn` and `body`. A whole batch is one record, so a batch is atomic on disk too: a crash
//! mid-write leaves a torn last record that fails its length or CRC check and is cut off at replay
//! (it was never acknowledged).

use std::fs::{File, OpenOptions};
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::StoreError;
use crate::experience::Experience;

const HEADER: usize = 16;
/// Upper bound on one record: larger ones are refused before they are written.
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

fn decode(bytes: &[u8]) -> Result<Op, String> {
    bincode::serde::decode_from_slice(bytes, bincode::config::standard())
        .map(|(op, _)| op)
        .map_err(|e| e.to_string())
}

pub struct Wal {
    file: File,
    path: PathBuf,
    bytes: u64,
}

/// What replay found.
#[derive(Debug, Default)]
pub struct Replay {
    pub ops: Vec<(u64, Op)>,
    /// Bytes cut from a torn or corrupt tail.
    pub truncated_bytes: u64,
}

impl Wal {
    /// Open (creating if needed) a log file, replay its valid records and cut any torn tail so new
    /// records follow the last good one.
    pub fn open(path: &Path) -> Result<(Wal, Replay), StoreError> {
        let io = |e| StoreError::io(path, e);
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(path)
            .map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let mut replay = Replay::default();
        let mut good = 0u64;
        {
            let mut r = BufReader::new(&mut file);
            r.seek(SeekFrom::Start(0)).map_err(io)?;
            let mut header = [0u8; HEADER];
            loop {
                if good + HEADER as u64 > len || r.read_exact(&mut header).is_err() {
                    break;
                }
                let n = u32::from_le_bytes(header[0..4].try_into().unwrap_or_default()) as u64;
                let crc = u32::from_le_bytes(header[4..8].try_into().unwrap_or_default());
                let lsn_bytes: [u8; 8] = header[8..16].try_into().unwrap_or_default();
                if n as usize > MAX_RECORD || good + HEADER as u64 + n > len {
                    break;
                }
                let mut body = vec![0u8; n as usize];
                if r.read_exact(&mut body).is_err() {
                    break;
                }
                let mut h = crc32fast::Hasher::new();
                h.update(&lsn_bytes);
                h.update(&body);
                if h.finalize() != crc {
                    break;
                }
                match decode(&body) {
                    Ok(op) => replay.ops.push((u64::from_le_bytes(lsn_bytes), op)),
                    Err(e) => {
                        tracing::warn!(path = %path.display(), offset = good, error = %e, "undecodable WAL record; cutting the log here");
                        break;
                    }
                }
                good += HEADER as u64 + n;
            }
        }
        if good < len {
            replay.truncated_bytes = len - good;
            tracing::warn!(path = %path.display(), kept = good, cut = len - good, "cutting torn WAL tail");
            file.set_len(good).map_err(io)?;
            file.sync_all().map_err(io)?;
        }
        Ok((
            Wal {
                file,
                path: path.to_path_buf(),
                bytes: good,
            },
            replay,
        ))
    }

    /// Append one record and fsync it. Returns only once the record is durable.
    pub fn append(&mut self, lsn: u64, body: &[u8]) -> Result<(), StoreError> {
        if body.len() > MAX_RECORD {
            return Err(StoreError::TooLarge(body.len()));
        }
        let lsn_bytes = lsn.to_le_bytes();
        let mut h = crc32fast::Hasher::new();
        h.update(&lsn_bytes);
        h.update(body);
        let mut rec = Vec::with_capacity(HEADER + body.len());
        rec.extend_from_slice(&(body.len() as u32).to_le_bytes());
        rec.extend_from_slice(&h.finalize().to_le_bytes());
        rec.extend_from_slice(&lsn_bytes);
        rec.extend_from_slice(body);
        let io = |e| StoreError::io(&self.path, e);
        if let Err(e) = self
            .file
            .write_all(&rec)
            .and_then(|_| self.file.sync_data())
        {
            // A partial write must not stay in front of the next record: cut back to the last good end.
            let _ = self.file.set_len(self.bytes);
            return Err(io(e));
        }
        self.bytes += rec.len() as u64;
        Ok(())
    }

    pub fn bytes(&self) -> u64 {
        self.bytes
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
            let (mut w, r) = Wal::open(&p).unwrap();
            assert!(r.ops.is_empty());
            w.append(1, &encode(&Op::Upsert(vec![exp("a"), exp("b")])).unwrap())
                .unwrap();
            w.append(2, &encode(&Op::Delete(vec!["a".into()])).unwrap())
                .unwrap();
        }
        let good_len = std::fs::metadata(&p).unwrap().len();
        // A torn third record: header claims more bytes than were written.
        let mut f = OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(&[200, 0, 0, 0, 1, 2, 3, 4, 3, 0, 0, 0, 0, 0, 0, 0, 9, 9])
            .unwrap();
        drop(f);
        let (mut w, r) = Wal::open(&p).unwrap();
        assert_eq!(r.ops.len(), 2);
        assert_eq!(r.ops[0].0, 1);
        assert_eq!(r.ops[1].1, Op::Delete(vec!["a".into()]));
        assert_eq!(r.truncated_bytes, 18);
        assert_eq!(std::fs::metadata(&p).unwrap().len(), good_len);
        w.append(3, &encode(&Op::Delete(vec!["b".into()])).unwrap())
            .unwrap();
        drop(w);
        let (_, r) = Wal::open(&p).unwrap();
        assert_eq!(r.ops.len(), 3);
    }

    #[test]
    fn a_flipped_bit_ends_replay_at_the_bad_record() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("wal.log");
        {
            let (mut w, _) = Wal::open(&p).unwrap();
            w.append(1, &encode(&Op::Delete(vec!["x".into()])).unwrap())
                .unwrap();
            w.append(2, &encode(&Op::Delete(vec!["y".into()])).unwrap())
                .unwrap();
        }
        let mut bytes = std::fs::read(&p).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x40;
        std::fs::write(&p, &bytes).unwrap();
        let (_, r) = Wal::open(&p).unwrap();
        assert_eq!(r.ops.len(), 1);
        assert!(r.truncated_bytes > 0);
    }
}
