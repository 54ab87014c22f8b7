//! Snapshots: a collection's durable files as one `.tar`, cut at one LSN while writes go on,
//! and the restore of such a tar into a new collection.
//!
//! A snapshot holds every file of the collection directory under `collection/` (segments,
//! manifest, models, index generation, whatever else a layer above keeps there) and, last,
//! `SNAPSHOT.json`: the collection, the LSN it was cut at and the size and CRC-32 of every
//! member. Segments and manifests are replaced by rename, never rewritten, so a file opened
//! while the writer is paused keeps the content it had then; the log is the one file that
//! grows, and only its bytes up to the cut are copied (while a compaction is in flight there are
//! two logs, the sealed one and the one after it, and both are copied that way; the segment it
//! is writing is not named by the manifest and is left out). The pause lasts as long as listing the
//! directory and opening its files takes; the copying happens after it.
//!
//! A restore extracts into a directory no collection is read from, verifies every member
//! against the manifest (and the manifest against the members) and only then renames the
//! directory into place: a damaged or truncated tar restores nothing.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File};
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::collection::{self as coll, Store};
use crate::durable::{fsync_dir, write_atomic};
use crate::error::StoreError;

/// The last member of every snapshot: what it holds and how to check it.
pub const MANIFEST_MEMBER: &str = "SNAPSHOT.json";
/// Members that are files of the collection directory live under this prefix.
pub const COLLECTION_PREFIX: &str = "collection/";
const FORMAT: u32 = 1;
/// Longest accepted `SNAPSHOT.json`, in bytes.
const MAX_MANIFEST_BYTES: u64 = 64 << 20;
/// Deepest accepted member path (components).
const MAX_DEPTH: usize = 16;
/// Longest accepted member path, in bytes.
const MAX_PATH: usize = 512;

/// Bounds on what a restore accepts.
#[derive(Debug, Clone, Copy)]
pub struct RestoreLimits {
    /// Bytes of member data in all.
    pub max_bytes: u64,
    /// Members (files and directories).
    pub max_members: usize,
}

impl Default for RestoreLimits {
    fn default() -> Self {
        RestoreLimits {
            max_bytes: 64 << 30,
            max_members: 1_000_000,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    #[error("invalid snapshot name {0:?}: use 1-64 characters of [A-Za-z0-9_-]")]
    InvalidName(String),
    #[error("collection {collection:?} has no snapshot {name:?}")]
    NotFound { collection: String, name: String },
    #[error("snapshot {0:?} already exists")]
    Exists(String),
    /// The tar is damaged, truncated, or does not match its own manifest; nothing was restored.
    #[error("the snapshot is damaged and was not restored: {0}")]
    Corrupt(String),
    #[error("the snapshot is larger than the server accepts: {0}")]
    TooLarge(String),
    /// A file of the collection changed while it was copied (something rewrote it in place).
    #[error("{0} changed while the snapshot was written; try again")]
    Changed(PathBuf),
    #[error(transparent)]
    Store(#[from] StoreError),
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> SnapshotError + '_ {
    move |e| SnapshotError::Store(StoreError::io(path, e))
}

/// One member of a snapshot, as its manifest lists it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct Member {
    /// Path inside the collection directory (`/`-separated).
    pub path: String,
    pub size: u64,
    pub crc32: u32,
}

/// `SNAPSHOT.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct SnapshotManifest {
    pub format: u32,
    /// The collection the snapshot was taken of.
    pub collection: String,
    /// Every write with an LSN up to this one is in the snapshot, and none after it.
    pub lsn: u64,
    pub created_unix: u64,
    /// Directories of the collection (some may be empty).
    pub dirs: Vec<String>,
    pub files: Vec<Member>,
}

/// A stored snapshot, as listings show it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct SnapshotInfo {
    pub name: String,
    /// Bytes of the `.tar`.
    pub size: u64,
    pub lsn: u64,
    pub created_unix: u64,
    pub collection: String,
}

/// Snapshot names: the collection name rules (no separators, no dots, so no traversal).
pub fn valid_name(name: &str) -> bool {
    coll::valid_name(name)
}

fn now_unix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// A file opened while writes were paused, with the length to copy.
struct Captured {
    rel: String,
    path: PathBuf,
    file: File,
    size: u64,
}

struct Capture {
    lsn: u64,
    dirs: Vec<String>,
    files: Vec<Captured>,
}

fn rel_of(root: &Path, p: &Path) -> Option<String> {
    let rel = p.strip_prefix(root).ok()?;
    let parts: Option<Vec<&str>> = rel.components().map(|c| c.as_os_str().to_str()).collect();
    Some(parts?.join("/"))
}

/// Files and directories under `dir`, depth first in name order, without `skip`ped ones.
fn walk(
    dir: &Path,
    skip: &dyn Fn(&Path) -> bool,
    dirs: &mut Vec<PathBuf>,
    files: &mut Vec<PathBuf>,
) -> Result<(), SnapshotError> {
    let mut entries: Vec<PathBuf> = fs::read_dir(dir)
        .map_err(io_err(dir))?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()
        .map_err(io_err(dir))?;
    entries.sort();
    for p in entries {
        if skip(&p) {
            continue;
        }
        let meta = fs::symlink_metadata(&p).map_err(io_err(&p))?;
        if meta.is_dir() {
            dirs.push(p.clone());
            walk(&p, skip, dirs, files)?;
        } else if meta.is_file() {
            files.push(p);
        }
    }
    Ok(())
}

/// What the writer pause does: list the collection's durable files and open them.
fn capture(
    c: &Store,
    exclude: &dyn Fn(&Path) -> bool,
    logs: &[(PathBuf, u64)],
    lsn: u64,
) -> Result<Capture, SnapshotError> {
    let root = c.dir();
    let manifest = coll::read_manifest(root)?;
    let leftovers: BTreeSet<PathBuf> = coll::leftovers(root, &manifest).into_iter().collect();
    let live_segments: BTreeSet<PathBuf> = manifest
        .segments
        .iter()
        .map(|&id| coll::segment_path(root, id))
        .collect();
    let segments_dir = root.join("segments");
    let skip = |p: &Path| {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        // The lock belongs to the process; temporary files are unfinished writes; a segment the
        // manifest does not name may be one a compaction is writing right now.
        (p.parent() == Some(root) && name == "LOCK")
            || name.ends_with(".tmp")
            || leftovers.contains(p)
            || (p.parent() == Some(segments_dir.as_path()) && !live_segments.contains(p))
            || exclude(p)
    };
    let (mut dirs, mut files) = (Vec::new(), Vec::new());
    walk(root, &skip, &mut dirs, &mut files)?;
    let mut out = Vec::with_capacity(files.len());
    for p in files {
        let Some(rel) = rel_of(root, &p) else {
            continue;
        };
        let file = File::open(&p).map_err(io_err(&p))?;
        let size = match logs.iter().find(|(log, _)| *log == p) {
            Some(&(_, len)) => len,
            None => file.metadata().map_err(io_err(&p))?.len(),
        };
        out.push(Captured {
            rel,
            path: p,
            file,
            size,
        });
    }
    Ok(Capture {
        lsn,
        dirs: dirs.iter().filter_map(|d| rel_of(root, d)).collect(),
        files: out,
    })
}

/// Counts and checksums what passes through it.
struct Crc<T> {
    inner: T,
    hasher: crc32fast::Hasher,
    bytes: u64,
}

impl<T> Crc<T> {
    fn new(inner: T) -> Self {
        Crc {
            inner,
            hasher: crc32fast::Hasher::new(),
            bytes: 0,
        }
    }
}

impl<R: Read> Read for Crc<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
}

impl<W: Write> Write for Crc<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

fn header(kind: tar::EntryType, size: u64, mtime: u64) -> tar::Header {
    let mut h = tar::Header::new_gnu();
    h.set_entry_type(kind);
    h.set_size(size);
    h.set_mode(if kind == tar::EntryType::Directory {
        0o755
    } else {
        0o644
    });
    h.set_mtime(mtime);
    h
}

/// Where a collection's snapshots are kept: `<data>/snapshots/<collection>/`.
pub fn snapshots_dir(data_root: &Path, collection: &str) -> PathBuf {
    data_root.join("snapshots").join(collection)
}

fn tar_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.tar"))
}

fn info_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.json"))
}

/// Take a snapshot of `c` into `<dir>/<name>.tar` (and its listing entry `<name>.json`).
/// Writes are paused only while the files are listed and opened; `exclude` leaves out paths
/// a layer above knows are not part of the collection's state (an index build in progress).
pub fn create(
    c: &Store,
    dir: &Path,
    name: &str,
    exclude: &dyn Fn(&Path) -> bool,
) -> Result<SnapshotInfo, SnapshotError> {
    if !valid_name(name) {
        return Err(SnapshotError::InvalidName(name.to_string()));
    }
    fs::create_dir_all(dir).map_err(io_err(dir))?;
    let out = tar_path(dir, name);
    let tmp = dir.join(format!("{name}.tar.tmp"));
    if out.exists() || tmp.exists() {
        return Err(SnapshotError::Exists(name.to_string()));
    }
    let cap = c.with_writes_paused(|logs, lsn| capture(c, exclude, logs, lsn))?;
    let created_unix = now_unix();
    let written = write_tar(&tmp, &c.name, created_unix, cap);
    let manifest = match written {
        Ok(m) => m,
        Err(e) => {
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
    };
    let size = fs::metadata(&tmp).map_err(io_err(&tmp))?.len();
    let info = SnapshotInfo {
        name: name.to_string(),
        size,
        lsn: manifest.lsn,
        created_unix,
        collection: c.name.clone(),
    };
    let json = serde_json::to_vec_pretty(&info).map_err(|e| StoreError::encode("snapshot", e))?;
    let commit = || -> Result<(), SnapshotError> {
        write_atomic(&info_path(dir, name), &json)?;
        fs::rename(&tmp, &out).map_err(io_err(&out))?;
        Ok(fsync_dir(dir)?)
    };
    if let Err(e) = commit() {
        let _ = fs::remove_file(&tmp);
        let _ = fs::remove_file(info_path(dir, name));
        return Err(e);
    }
    tracing::info!(collection = %c.name, snapshot = name, lsn = info.lsn, bytes = size, "snapshot created");
    Ok(info)
}

fn write_tar(
    tmp: &Path,
    collection: &str,
    mtime: u64,
    cap: Capture,
) -> Result<SnapshotManifest, SnapshotError> {
    let f = File::create(tmp).map_err(io_err(tmp))?;
    let mut b = tar::Builder::new(BufWriter::with_capacity(1 << 20, f));
    for d in &cap.dirs {
        let mut h = header(tar::EntryType::Directory, 0, mtime);
        b.append_data(&mut h, format!("{COLLECTION_PREFIX}{d}/"), io::empty())
            .map_err(io_err(tmp))?;
    }
    let mut members = Vec::with_capacity(cap.files.len());
    for f in cap.files {
        let mut h = header(tar::EntryType::Regular, f.size, mtime);
        let mut r = Crc::new(BufReader::with_capacity(1 << 20, (&f.file).take(f.size)));
        b.append_data(&mut h, format!("{COLLECTION_PREFIX}{}", f.rel), &mut r)
            .map_err(io_err(tmp))?;
        // A short read would leave a member shorter than its header says.
        if r.bytes != f.size {
            return Err(SnapshotError::Changed(f.path));
        }
        members.push(Member {
            path: f.rel,
            size: f.size,
            crc32: r.hasher.finalize(),
        });
    }
    let manifest = SnapshotManifest {
        format: FORMAT,
        collection: collection.to_string(),
        lsn: cap.lsn,
        created_unix: mtime,
        dirs: cap.dirs,
        files: members,
    };
    let json =
        serde_json::to_vec_pretty(&manifest).map_err(|e| StoreError::encode("snapshot", e))?;
    let mut h = header(tar::EntryType::Regular, json.len() as u64, mtime);
    b.append_data(&mut h, MANIFEST_MEMBER, json.as_slice())
        .map_err(io_err(tmp))?;
    let w = b.into_inner().map_err(io_err(tmp))?;
    let f = w.into_inner().map_err(|e| io_err(tmp)(e.into_error()))?;
    f.sync_all().map_err(io_err(tmp))?;
    Ok(manifest)
}

/// The snapshots of a collection, oldest first.
pub fn list(dir: &Path) -> Result<Vec<SnapshotInfo>, SnapshotError> {
    let rd = match fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io_err(dir)(e)),
    };
    let mut out = Vec::new();
    for e in rd.flatten() {
        let p = e.path();
        let Some(name) = p
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".tar"))
        else {
            continue;
        };
        // A tar without its listing entry is half of a failed create.
        if let Ok(bytes) = fs::read(info_path(dir, name)) {
            match serde_json::from_slice::<SnapshotInfo>(&bytes) {
                Ok(i) => out.push(i),
                Err(e) => {
                    tracing::warn!(path = %p.display(), error = %e, "unreadable snapshot listing entry")
                }
            }
        }
    }
    out.sort_by(|a, b| (a.created_unix, &a.name).cmp(&(b.created_unix, &b.name)));
    Ok(out)
}

/// The `.tar` of a stored snapshot.
pub fn file(dir: &Path, collection: &str, name: &str) -> Result<PathBuf, SnapshotError> {
    if !valid_name(name) {
        return Err(SnapshotError::InvalidName(name.to_string()));
    }
    let p = tar_path(dir, name);
    if !p.is_file() || !info_path(dir, name).is_file() {
        return Err(SnapshotError::NotFound {
            collection: collection.to_string(),
            name: name.to_string(),
        });
    }
    Ok(p)
}

/// Remove a stored snapshot.
pub fn remove(dir: &Path, collection: &str, name: &str) -> Result<(), SnapshotError> {
    let p = file(dir, collection, name)?;
    // The listing entry goes first: a crash between leaves a tar that lists as nothing.
    let info = info_path(dir, name);
    fs::remove_file(&info).map_err(io_err(&info))?;
    fs::remove_file(&p).map_err(io_err(&p))?;
    Ok(fsync_dir(dir)?)
}

fn corrupt(msg: impl Into<String>) -> SnapshotError {
    SnapshotError::Corrupt(msg.into())
}

/// A member path, checked: relative, plain components of safe characters, bounded.
fn member_path(raw: &[u8]) -> Result<String, SnapshotError> {
    let s = std::str::from_utf8(raw).map_err(|_| corrupt("a member path is not UTF-8"))?;
    let trimmed = s.trim_end_matches('/');
    if trimmed.is_empty() || trimmed.len() > MAX_PATH {
        return Err(corrupt(format!("member path {s:?} is empty or too long")));
    }
    let p = Path::new(trimmed);
    let mut depth = 0;
    for c in p.components() {
        let Component::Normal(part) = c else {
            return Err(corrupt(format!("member path {s:?} leaves the snapshot")));
        };
        let ok = part.to_str().is_some_and(|x| {
            x.chars()
                .all(|ch| ch.is_ascii_alphanumeric() || matches!(ch, '-' | '_' | '.'))
        });
        if !ok {
            return Err(corrupt(format!(
                "member path {s:?} has unexpected characters"
            )));
        }
        depth += 1;
    }
    if depth > MAX_DEPTH {
        return Err(corrupt(format!("member path {s:?} is too deep")));
    }
    Ok(trimmed.to_string())
}

/// Extract a snapshot tar into `into` (which must not exist) and verify every member against
/// its manifest. On any failure `into` is removed and nothing else was touched.
pub fn extract_verified(
    reader: impl Read,
    into: &Path,
    limits: RestoreLimits,
) -> Result<SnapshotManifest, SnapshotError> {
    fs::create_dir(into).map_err(io_err(into))?;
    let r = extract_inner(reader, into, limits);
    if r.is_err() {
        let _ = fs::remove_dir_all(into);
    }
    r
}

fn tar_error(e: io::Error) -> SnapshotError {
    corrupt(format!("unreadable tar (truncated or damaged): {e}"))
}

fn extract_inner(
    reader: impl Read,
    into: &Path,
    limits: RestoreLimits,
) -> Result<SnapshotManifest, SnapshotError> {
    let mut archive = tar::Archive::new(reader);
    let mut seen: BTreeMap<String, (u64, u32)> = BTreeMap::new();
    let mut dirs: BTreeSet<String> = BTreeSet::new();
    let mut manifest: Option<SnapshotManifest> = None;
    let mut total = 0u64;
    let mut members = 0usize;
    for entry in archive.entries().map_err(tar_error)? {
        let mut entry = entry.map_err(tar_error)?;
        members += 1;
        if members > limits.max_members {
            return Err(SnapshotError::TooLarge(format!(
                "more than {} members",
                limits.max_members
            )));
        }
        if manifest.is_some() {
            return Err(corrupt(format!(
                "members follow {MANIFEST_MEMBER}, which must be last"
            )));
        }
        let path = member_path(&entry.path_bytes())?;
        let kind = entry.header().entry_type();
        let size = entry.header().size().map_err(tar_error)?;
        total = total.saturating_add(size);
        if total > limits.max_bytes {
            return Err(SnapshotError::TooLarge(format!(
                "more than {} bytes of data",
                limits.max_bytes
            )));
        }
        if path == MANIFEST_MEMBER {
            if size > MAX_MANIFEST_BYTES {
                return Err(SnapshotError::TooLarge(format!(
                    "{MANIFEST_MEMBER} of {size} bytes"
                )));
            }
            let mut bytes = Vec::with_capacity(size as usize);
            entry.read_to_end(&mut bytes).map_err(tar_error)?;
            let m: SnapshotManifest = serde_json::from_slice(&bytes)
                .map_err(|e| corrupt(format!("{MANIFEST_MEMBER}: {e}")))?;
            manifest = Some(m);
            continue;
        }
        let Some(rel) = path.strip_prefix(COLLECTION_PREFIX) else {
            return Err(corrupt(format!("unexpected member {path:?}")));
        };
        let dest = into.join(rel);
        match kind {
            tar::EntryType::Directory => {
                fs::create_dir_all(&dest).map_err(io_err(&dest))?;
                dirs.insert(rel.to_string());
            }
            tar::EntryType::Regular | tar::EntryType::Continuous => {
                if seen.contains_key(rel) {
                    return Err(corrupt(format!("member {rel:?} appears twice")));
                }
                if let Some(parent) = dest.parent() {
                    fs::create_dir_all(parent).map_err(io_err(parent))?;
                }
                let f = File::create(&dest).map_err(io_err(&dest))?;
                let mut w = Crc::new(BufWriter::with_capacity(1 << 20, f));
                io::copy(&mut entry, &mut w).map_err(tar_error)?;
                let f = w
                    .inner
                    .into_inner()
                    .map_err(|e| io_err(&dest)(e.into_error()))?;
                f.sync_all().map_err(io_err(&dest))?;
                if w.bytes != size {
                    return Err(corrupt(format!("member {rel:?} is truncated")));
                }
                seen.insert(rel.to_string(), (w.bytes, w.hasher.finalize()));
            }
            other => {
                return Err(corrupt(format!(
                    "member {rel:?} is a {other:?}, not a file or directory"
                )))
            }
        }
    }
    let m = manifest.ok_or_else(|| {
        corrupt(format!(
            "no {MANIFEST_MEMBER}: the tar is truncated or not a snapshot"
        ))
    })?;
    if m.format != FORMAT {
        return Err(corrupt(format!(
            "snapshot format {} (this server reads {FORMAT})",
            m.format
        )));
    }
    for f in &m.files {
        match seen.remove(&f.path) {
            None => return Err(corrupt(format!("member {:?} is missing", f.path))),
            Some((size, _)) if size != f.size => {
                return Err(corrupt(format!(
                    "member {:?} has {size} bytes, the manifest says {}",
                    f.path, f.size
                )))
            }
            Some((_, crc)) if crc != f.crc32 => {
                return Err(corrupt(format!(
                    "member {:?} fails its checksum (crc32 {crc:08x}, the manifest says {:08x})",
                    f.path, f.crc32
                )))
            }
            Some(_) => {}
        }
    }
    if let Some(extra) = seen.keys().next() {
        return Err(corrupt(format!("member {extra:?} is not in the manifest")));
    }
    for d in &m.dirs {
        let p = into.join(member_path(d.as_bytes())?);
        fs::create_dir_all(&p).map_err(io_err(&p))?;
    }
    if !into.join("collection.json").is_file() || !into.join("MANIFEST.json").is_file() {
        return Err(corrupt("the snapshot holds no collection"));
    }
    for d in dirs.iter().rev() {
        fsync_dir(&into.join(d))?;
    }
    fsync_dir(into)?;
    Ok(m)
}

/// Give a restored collection directory its new name (`collection.json` carries it).
pub(crate) fn rename_collection(dir: &Path, name: &str) -> Result<(), SnapshotError> {
    let p = dir.join("collection.json");
    let bytes = fs::read(&p).map_err(io_err(&p))?;
    let mut v: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| corrupt(format!("collection.json: {e}")))?;
    let Some(obj) = v.as_object_mut() else {
        return Err(corrupt("collection.json is not an object"));
    };
    obj.insert("name".into(), serde_json::Value::String(name.to_string()));
    let json = serde_json::to_vec_pretty(&v).map_err(|e| StoreError::encode("collection", e))?;
    Ok(write_atomic(&p, &json)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn member_paths_never_leave_the_snapshot() {
        for bad in [
            "../x",
            "/etc/passwd",
            "collection/../../x",
            "collection/a b",
            "",
        ] {
            assert!(member_path(bad.as_bytes()).is_err(), "{bad:?} accepted");
        }
        assert_eq!(
            member_path(b"collection/segments/seg-000001/ids.bin").unwrap(),
            "collection/segments/seg-000001/ids.bin"
        );
        assert_eq!(
            member_path(b"collection/index/").unwrap(),
            "collection/index"
        );
    }

    #[test]
    fn names_are_checked() {
        assert!(valid_name("bx-2026_1"));
        for bad in ["", "a/b", "..", "a.tar", &"x".repeat(65)] {
            assert!(!valid_name(bad), "{bad:?}");
        }
    }
}
