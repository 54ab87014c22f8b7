//! `safeauto-db check` and `safeauto-db repair --salvage`: thin layers over
//! `safeauto_collection::check` and `safeauto_storage::repair`.

use std::path::Path;

use safeauto_storage::check::{DirReport, Status};
use safeauto_storage::repair::SalvageReport;
use serde_json::json;

use super::{emit, CliError};

fn status(s: Status) -> &'static str {
    match s {
        Status::Ok => "ok",
        Status::Warning => "warning",
        Status::Error => "ERROR",
    }
}

fn human(rep: &DirReport) -> String {
    let mut out = String::new();
    for f in &rep.files {
        out.push_str(&format!(
            "{:<8} {:<10} {}: {}\n",
            status(f.status),
            f.kind,
            f.file,
            f.detail
        ));
    }
    for c in &rep.collections {
        out.push_str(&format!("collection {}: {}\n", c.name, status(c.status)));
        for f in &c.files {
            out.push_str(&format!(
                "  {:<8} {:<10} {}{}{}\n",
                status(f.status),
                f.kind,
                f.file,
                if f.detail.is_empty() { "" } else { ": " },
                f.detail
            ));
        }
    }
    out.push_str(&format!(
        "{} collections, {} damaged files: {}",
        rep.collections.len(),
        rep.errors(),
        status(rep.status)
    ));
    out
}

fn failed(rep: &DirReport) -> Result<(), CliError> {
    match rep.errors() {
        0 => Ok(()),
        n => Err(CliError::Damaged(format!(
            "{n} damaged files (see the report above; `safeauto-db repair --salvage` repairs logs)"
        ))),
    }
}

/// `check`: print the report; fail (exit status 1) when a file is damaged.
pub fn check(data: &Path, collection: Option<&str>, json_out: bool) -> Result<(), CliError> {
    let rep = safeauto_collection::check::check(data, collection)?;
    let value = serde_json::to_value(&rep).unwrap_or_default();
    emit(json_out, &value, || human(&rep));
    failed(&rep)
}

fn human_salvage(r: &SalvageReport) -> String {
    if !r.changed {
        return format!("{}: intact, nothing to salvage", r.log);
    }
    let mut out = format!(
        "{}: kept {} intact records; set aside {} bytes in {} range(s){}\n",
        r.log,
        r.records_kept,
        r.bytes_set_aside,
        r.set_aside.len(),
        r.damaged_file
            .as_ref()
            .map(|f| format!(" into {f}"))
            .unwrap_or_default()
    );
    for s in &r.set_aside {
        out.push_str(&format!(
            "  bytes {}..{}: {}{}\n",
            s.offset,
            s.offset + s.bytes,
            s.reason,
            if s.torn {
                " (torn tail: never acknowledged)"
            } else {
                ""
            }
        ));
    }
    for l in &r.lost {
        out.push_str(&match (l.before_lsn, l.count) {
            (Some(b), Some(n)) => format!(
                "  lost {n} acknowledged record(s): LSNs {}..{}\n",
                l.after_lsn + 1,
                b
            ),
            _ => format!(
                "  lost acknowledged record(s) from LSN {} on (how many is unknown: the damage runs to the end)\n",
                l.after_lsn + 1
            ),
        });
    }
    out.pop();
    // A compaction in flight left a second log; it was salvaged too.
    if let Some(next) = &r.next {
        out.push('\n');
        out.push_str(&human_salvage(next));
    }
    out
}

/// `repair --salvage`: salvage the collection's log, then check it again.
pub fn repair(
    data: &Path,
    collection: &str,
    salvage: bool,
    json_out: bool,
) -> Result<(), CliError> {
    if !salvage {
        return Err(CliError::Input(
            "repair needs --salvage (keep every intact log record, set the damaged bytes aside)"
                .into(),
        ));
    }
    let r = safeauto_storage::repair::salvage(data, collection)?;
    let after = safeauto_collection::check::check(data, Some(collection))?;
    let value = json!({"salvage": r, "check": after});
    emit(json_out, &value, || {
        format!("{}\n{}", human_salvage(&r), human(&after))
    });
    failed(&after)
}

#[cfg(test)]
mod tests {
    use safeauto_storage::repair::{Lost, SetAside};
    use safeauto_storage::wal::Format;

    use super::*;

    fn report(log: &str, lost_from: u64) -> SalvageReport {
        SalvageReport {
            collection: "bx".into(),
            log: log.into(),
            changed: true,
            format_before: Format::V2,
            records_kept: 3,
            set_aside: vec![SetAside {
                offset: 100,
                bytes: 20,
                at: 0,
                reason: "body CRC mismatch".into(),
                torn: false,
            }],
            bytes_set_aside: 20,
            lost: vec![Lost {
                after_lsn: lost_from,
                before_lsn: Some(lost_from + 2),
                count: Some(1),
            }],
            damaged_file: None,
            next: None,
        }
    }

    #[test]
    fn the_second_log_of_an_interrupted_compaction_is_reported_too() {
        let mut r = report("bx/wal-1.log", 4);
        r.next = Some(Box::new(report("bx/wal-2.log", 9)));
        let text = human_salvage(&r);
        assert!(text.contains("bx/wal-1.log: kept 3"), "{text}");
        assert!(text.contains("bx/wal-2.log: kept 3"), "{text}");
        assert!(
            text.contains("LSNs 10..11"),
            "the second log's loss: {text}"
        );
    }
}
