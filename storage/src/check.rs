//! Verify the store's files of a data directory without changing anything: collection files,
//! manifests, every log record, every segment file's length and CRC, and leftovers of
//! interrupted work. Takes no lock, so it can run beside a server (a log tail being appended at
//! that moment may show as torn). Layers above add their own files to the same report (index
//! generations, models).

use std::fs;
use std::path::Path;

use serde::Serialize;

use crate::collection::{
    leftovers, live_logs, read_collection_file, read_manifest, segment_path, wal_path,
};
use crate::error::{client_path, StoreError};
use crate::segment::Segment;
use crate::wal::{self, Damage, Format};

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Ok,
    /// Nothing is lost, but something will change at the next open (a torn tail cut, a
    /// leftover removed, a version-1 log rewritten).
    Warning,
    /// Data is damaged or missing; the collection does not open until it is repaired.
    Error,
}

/// What a log file holds.
#[derive(Debug, Clone, Serialize)]
pub struct LogReport {
    pub format: Format,
    pub bytes: u64,
    pub records: usize,
    pub first_lsn: Option<u64>,
    pub last_lsn: Option<u64>,
    pub damage: Vec<Damage>,
    pub torn: Option<Damage>,
    /// Records whose checksums pass but whose body does not decode.
    pub undecodable: Vec<Damage>,
}

/// One file (or directory) checked.
#[derive(Debug, Clone, Serialize)]
pub struct FileReport {
    /// The path relative to the data directory.
    pub file: String,
    /// `collection`, `manifest`, `log`, `segment`, `leftover`, `index`, `model`, ...
    pub kind: &'static str,
    pub status: Status,
    pub detail: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub log: Option<LogReport>,
}

#[derive(Debug, Clone, Serialize)]
pub struct CollectionReport {
    pub name: String,
    /// The worst status of its files.
    pub status: Status,
    pub files: Vec<FileReport>,
}

impl CollectionReport {
    pub fn push(&mut self, f: FileReport) {
        self.status = self.status.max(f.status);
        self.files.push(f);
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct DirReport {
    pub status: Status,
    pub collections: Vec<CollectionReport>,
    /// Files of the data directory itself (unfinished creates).
    pub files: Vec<FileReport>,
}

impl DirReport {
    /// Files with an error, over every collection.
    pub fn errors(&self) -> usize {
        self.files
            .iter()
            .chain(self.collections.iter().flat_map(|c| &c.files))
            .filter(|f| f.status == Status::Error)
            .count()
    }
    pub fn refresh_status(&mut self) {
        self.status = self
            .files
            .iter()
            .map(|f| f.status)
            .chain(self.collections.iter().map(|c| c.status))
            .max()
            .unwrap_or(Status::Ok);
    }
}

/// `path` relative to the data directory `root` (`/`-separated).
pub fn relative(root: &Path, path: &Path) -> String {
    match path.strip_prefix(root) {
        Ok(rel) => rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy())
            .collect::<Vec<_>>()
            .join("/"),
        Err(_) => client_path(path),
    }
}

/// The message of a store error with the data directory's prefix taken off its paths.
pub fn relative_message(root: &Path, e: &StoreError) -> String {
    let prefix = format!("{}/", root.display());
    e.to_string().replace(&prefix, "")
}

fn file(
    root: &Path,
    path: &Path,
    kind: &'static str,
    status: Status,
    detail: String,
) -> FileReport {
    FileReport {
        file: relative(root, path),
        kind,
        status,
        detail,
        log: None,
    }
}

/// Scan a log and decode each record, as opening it would, but change nothing.
pub fn check_log(root: &Path, path: &Path, after_lsn: u64) -> FileReport {
    let (bytes, s) = match wal::read(path, after_lsn) {
        Ok(x) => x,
        Err(e) => {
            let missing = matches!(&e, StoreError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound);
            let (status, detail) = if missing {
                (
                    Status::Warning,
                    "missing: an empty log is created at open".to_string(),
                )
            } else {
                (Status::Error, relative_message(root, &e))
            };
            return file(root, path, "log", status, detail);
        }
    };
    let undecodable: Vec<Damage> = s
        .records
        .iter()
        .filter_map(|r| {
            wal::decode(r.body(&bytes)).err().map(|e| Damage {
                offset: r.offset,
                bytes: r.len,
                reason: format!("record passes its checksums but does not decode: {e}"),
            })
        })
        .collect();
    let (status, detail) = if let Some(d) = s.damage.first().or(undecodable.first()) {
        (
            Status::Error,
            format!(
                "corrupt at byte {}: {}; {} intact records follow",
                d.offset,
                d.reason,
                s.intact_after(d.offset)
            ),
        )
    } else if let Some(t) = &s.torn {
        (
            Status::Warning,
            format!(
                "torn tail of {} bytes at byte {} ({}): an unacknowledged append, cut at open",
                t.bytes, t.offset, t.reason
            ),
        )
    } else if s.format == Format::V1 && !s.records.is_empty() {
        (
            Status::Warning,
            "format version 1: rewritten as version 2 at the next open".to_string(),
        )
    } else {
        (Status::Ok, format!("{} records", s.records.len()))
    };
    FileReport {
        log: Some(LogReport {
            format: s.format,
            bytes: s.file_bytes,
            records: s.records.len(),
            first_lsn: s.records.first().map(|r| r.lsn),
            last_lsn: s.records.last().map(|r| r.lsn),
            damage: s.damage,
            torn: s.torn,
            undecodable,
        }),
        ..file(root, path, "log", status, detail)
    }
}

/// Check one collection's store files.
pub fn check_collection(root: &Path, name: &str) -> CollectionReport {
    let dir = root.join("collections").join(name);
    let mut rep = CollectionReport {
        name: name.to_string(),
        status: Status::Ok,
        files: Vec::new(),
    };
    let cpath = dir.join("collection.json");
    rep.push(match read_collection_file(&dir) {
        Ok(c) => file(
            root,
            &cpath,
            "collection",
            Status::Ok,
            format!("schema {}", c.schema.name),
        ),
        Err(e) => file(
            root,
            &cpath,
            "collection",
            Status::Error,
            relative_message(root, &e),
        ),
    });
    let mpath = crate::collection::manifest_path(&dir);
    let manifest = match read_manifest(&dir) {
        Ok(m) => {
            rep.push(file(
                root,
                &mpath,
                "manifest",
                Status::Ok,
                format!(
                    "{} segments, log {}, flushed LSN {}",
                    m.segments.len(),
                    m.wal,
                    m.flushed_lsn
                ),
            ));
            m
        }
        Err(e) => {
            rep.push(file(
                root,
                &mpath,
                "manifest",
                Status::Error,
                relative_message(root, &e),
            ));
            return rep;
        }
    };
    for &id in &manifest.segments {
        let p = segment_path(&dir, id);
        rep.push(match Segment::open(&p, id) {
            Ok(s) => file(
                root,
                &p,
                "segment",
                Status::Ok,
                format!("{} rows, {} deleted ids", s.rows(), s.meta.deleted),
            ),
            Err(e) => file(
                root,
                &p,
                "segment",
                Status::Error,
                relative_message(root, &e),
            ),
        });
    }
    match live_logs(&dir, &manifest) {
        Ok((current, next)) => {
            let cur = check_log(root, &current, manifest.flushed_lsn);
            let cur_last = cur
                .log
                .as_ref()
                .and_then(|l| l.last_lsn)
                .map_or(manifest.flushed_lsn, |l| l.max(manifest.flushed_lsn));
            rep.push(cur);
            // A compaction was in flight: the log after the current one holds the writes since.
            if let Some(next) = next {
                let mut f = check_log(root, &next, cur_last);
                let first = f.log.as_ref().and_then(|l| l.first_lsn);
                match first {
                    Some(first) if first <= cur_last => {
                        f.status = Status::Error;
                        f.detail = format!(
                            "starts at LSN {first}, but the logs before it reach LSN {cur_last}: \
                             their records overlap; the collection does not open"
                        );
                    }
                    _ if f.status == Status::Ok => {
                        f.status = Status::Warning;
                        f.detail = format!(
                            "{}; continues log {} (a compaction was in flight: it resumes at the \
                             next open)",
                            f.detail, manifest.wal
                        );
                    }
                    _ => {}
                }
                rep.push(f);
            }
        }
        Err(e) => {
            let p = e
                .path()
                .map_or_else(|| wal_path(&dir, manifest.wal), Path::to_path_buf);
            rep.push(file(
                root,
                &p,
                "log",
                Status::Error,
                relative_message(root, &e),
            ));
        }
    }
    for p in leftovers(&dir, &manifest) {
        rep.push(file(
            root,
            &p,
            "leftover",
            Status::Warning,
            "left by interrupted work; removed at the next open".into(),
        ));
    }
    rep
}

/// Check the store files of every collection of a data directory, or of one.
pub fn check_dir(root: &Path, only: Option<&str>) -> Result<DirReport, StoreError> {
    let cdir = root.join("collections");
    let mut names = Vec::new();
    let mut files = Vec::new();
    for e in fs::read_dir(&cdir)
        .map_err(|e| StoreError::io(&cdir, e))?
        .flatten()
    {
        let p = e.path();
        let Some(n) = p.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
            continue;
        };
        if p.extension().is_some_and(|x| x == "creating") {
            files.push(file(
                root,
                &p,
                "leftover",
                Status::Warning,
                "an unfinished create; removed at the next open".into(),
            ));
        } else if p.join("collection.json").exists() {
            names.push(n);
        }
    }
    names.sort();
    if let Some(o) = only {
        if !names.iter().any(|n| n == o) {
            return Err(StoreError::NotFound(o.to_string()));
        }
        names.retain(|n| n == o);
        files.clear();
    }
    let mut rep = DirReport {
        status: Status::Ok,
        collections: names.iter().map(|n| check_collection(root, n)).collect(),
        files,
    };
    rep.refresh_status();
    Ok(rep)
}
