//! Salvage a damaged log: keep every intact record on both sides of the damage, move the
//! damaged bytes aside into a file, and say exactly what was lost.
//!
//! Acknowledged records of one log carry consecutive LSNs, so the records lost to a damaged range
//! are exactly the LSNs missing between the intact records around it; damage at the very end of
//! the log hides how many records it held (at least one, unless it is a torn tail, which was never
//! acknowledged). The collection's `LOCK` is taken, so a process that has the collection open
//! makes the repair fail instead of racing it; a server that could not open the collection does
//! not hold its lock, and can reopen it after the repair.
//!
//! Layout of what is set aside: `<collection>/salvage/<log>.<unix-ms>.damaged` (the damaged byte
//! ranges, concatenated) and `<...>.damaged.json` (where each range was in the log and why it was
//! rejected).

use std::path::Path;

use serde::Serialize;

use crate::check::relative;
use crate::collection::{live_logs, lock, read_manifest};
use crate::durable::{fsync_dir, write_atomic};
use crate::error::StoreError;
use crate::wal::{self, Format};

/// A damaged range of the log, as set aside.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct SetAside {
    /// Offset and length in the log before the repair.
    pub offset: u64,
    pub bytes: u64,
    /// Offset of these bytes in the `.damaged` file.
    pub at: u64,
    pub reason: String,
    /// An incomplete last record: never acknowledged, so nothing acknowledged is lost with it.
    pub torn: bool,
}

/// Acknowledged records lost to one damaged range: the LSNs after `after_lsn` and before
/// `before_lsn`. Without a `before_lsn` (damage at the end), `count` is unknown.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct Lost {
    pub after_lsn: u64,
    pub before_lsn: Option<u64>,
    pub count: Option<u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SalvageReport {
    pub collection: String,
    /// The log, relative to the data directory.
    pub log: String,
    /// Whether anything was written (false: the log was intact and in the current format).
    pub changed: bool,
    pub format_before: Format,
    pub records_kept: usize,
    pub set_aside: Vec<SetAside>,
    pub bytes_set_aside: u64,
    pub lost: Vec<Lost>,
    /// The file holding the damaged bytes, relative to the data directory.
    pub damaged_file: Option<String>,
    /// The log after this one, salvaged the same way, where a compaction was in flight.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next: Option<Box<SalvageReport>>,
}

impl SalvageReport {
    /// Acknowledged records known to be lost (ranges of unknown size count as one), in this log
    /// and the one after it.
    pub fn records_lost_at_least(&self) -> u64 {
        self.lost.iter().map(|l| l.count.unwrap_or(1)).sum::<u64>()
            + self.next.as_ref().map_or(0, |n| n.records_lost_at_least())
    }
}

/// Salvage the current log of collection `name` in data directory `root` (and the log after it,
/// where a compaction was in flight).
pub fn salvage(root: &Path, name: &str) -> Result<SalvageReport, StoreError> {
    let dir = root.join("collections").join(name);
    if !dir.join("collection.json").exists() {
        return Err(StoreError::NotFound(name.to_string()));
    }
    let _lock = lock(&dir)?;
    let manifest = read_manifest(&dir)?;
    let (current, next) = live_logs(&dir, &manifest)?;
    let mut report = salvage_log(root, name, &dir, &current, manifest.flushed_lsn)?;
    if let Some(next) = next {
        let after = wal::read(&current, manifest.flushed_lsn)?
            .1
            .records
            .last()
            .map_or(manifest.flushed_lsn, |r| r.lsn.max(manifest.flushed_lsn));
        report.next = Some(Box::new(salvage_log(root, name, &dir, &next, after)?));
    }
    Ok(report)
}

fn salvage_log(
    root: &Path,
    name: &str,
    dir: &Path,
    path: &Path,
    flushed_lsn: u64,
) -> Result<SalvageReport, StoreError> {
    let path = path.to_path_buf();
    let (bytes, s) = wal::read(&path, flushed_lsn)?;
    let mut bad: Vec<(wal::Damage, bool)> = s.damage.iter().cloned().map(|d| (d, false)).collect();
    let mut kept = Vec::new();
    for r in &s.records {
        match wal::decode(r.body(&bytes)) {
            Ok(_) => kept.push(*r),
            Err(e) => bad.push((
                wal::Damage {
                    offset: r.offset,
                    bytes: r.len,
                    reason: format!("record passes its checksums but does not decode: {e}"),
                },
                false,
            )),
        }
    }
    if let Some(t) = &s.torn {
        bad.push((t.clone(), true));
    }
    bad.sort_by_key(|(d, _)| d.offset);
    let mut report = SalvageReport {
        collection: name.to_string(),
        log: relative(root, &path),
        changed: false,
        format_before: s.format,
        records_kept: kept.len(),
        set_aside: Vec::new(),
        bytes_set_aside: 0,
        lost: Vec::new(),
        damaged_file: None,
        next: None,
    };
    if bad.is_empty() && s.format == Format::V2 {
        return Ok(report);
    }
    let mut damaged = Vec::new();
    for (d, torn) in &bad {
        let range = &bytes[d.offset as usize..(d.offset + d.bytes) as usize];
        report.set_aside.push(SetAside {
            offset: d.offset,
            bytes: d.bytes,
            at: damaged.len() as u64,
            reason: d.reason.clone(),
            torn: *torn,
        });
        damaged.extend_from_slice(range);
        if *torn {
            continue;
        }
        let after_lsn = kept
            .iter()
            .rev()
            .find(|r| r.offset < d.offset)
            .map_or(flushed_lsn, |r| r.lsn);
        let before_lsn = kept.iter().find(|r| r.offset > d.offset).map(|r| r.lsn);
        report.lost.push(Lost {
            after_lsn,
            before_lsn,
            count: before_lsn.map(|b| b.saturating_sub(after_lsn + 1)),
        });
    }
    report.bytes_set_aside = damaged.len() as u64;
    if !damaged.is_empty() {
        let sdir = dir.join("salvage");
        std::fs::create_dir_all(&sdir).map_err(|e| StoreError::io(&sdir, e))?;
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis())
            .unwrap_or(0);
        let log_name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let dpath = sdir.join(format!("{log_name}.{stamp}.damaged"));
        // The damaged bytes are durable before the log that no longer holds them replaces it.
        write_atomic(&dpath, &damaged)?;
        let json = serde_json::to_vec_pretty(&report.set_aside)
            .map_err(|e| StoreError::encode("salvage report", e))?;
        write_atomic(
            &sdir.join(format!("{log_name}.{stamp}.damaged.json")),
            &json,
        )?;
        fsync_dir(dir)?;
        report.damaged_file = Some(relative(root, &dpath));
    }
    let log: Vec<u8> = kept
        .iter()
        .flat_map(|r| wal::frame(r.lsn, r.body(&bytes)))
        .collect();
    write_atomic(&path, &log)?;
    report.changed = true;
    tracing::warn!(
        collection = name,
        kept = kept.len(),
        set_aside = report.bytes_set_aside,
        "log salvaged"
    );
    Ok(report)
}
