//! A full disk: every failure path removes what it wrote (no `*.tmp`, no half segment, no
//! `.creating`), the error is typed as [`StoreError::StorageFull`] and names no server path in
//! its client rendering, and writes resume by themselves once space returns.
//!
//! The fault points (crate feature `failpoints`, see `src/faults.rs`) fail one step at a time;
//! the tmpfs test fills a real file system (it needs root to mount one and says so when it skips).
//! Fault points are process-global, so every test here holds the `FailScenario` lock.

mod common;

use std::fs;
use std::path::{Path, PathBuf};

use common::{batch, expected, make, rows, schema, video_batch};
use safeauto_storage::{Database, Store, StoreError};
use safeauto_testing::Tmpfs;

/// Every path under `dir`, recursively.
fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        }
        out.push(p);
    }
    out.sort();
    out
}

/// Paths that only interrupted work leaves: temporary files and unfinished creates.
fn temporaries(dir: &Path) -> Vec<PathBuf> {
    walk(dir)
        .into_iter()
        .filter(|p| {
            let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            n.ends_with(".tmp") || n.ends_with(".creating")
        })
        .collect()
}

fn full<T>(r: Result<T, StoreError>) -> StoreError {
    match r {
        Err(e @ StoreError::StorageFull { .. }) => e,
        Err(e) => panic!("expected a full-disk error, got {e}"),
        Ok(_) => panic!("expected a full-disk error, got success"),
    }
}

#[test]
fn a_failed_append_leaves_no_partial_record_and_the_next_write_succeeds() {
    let scenario = fail::FailScenario::setup();
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), 2, 3);
    let c = Store::open(&coll).unwrap();
    let log = common::log_path(&coll);
    let before = fs::read(&log).unwrap();
    fail::cfg("wal.append", "return(partial)").unwrap();
    let e = full(c.upsert(batch(7, 3)));
    assert!(!e.client_message().contains(&*dir.path().to_string_lossy()));
    assert_eq!(
        fs::read(&log).unwrap(),
        before,
        "the partial record was cut back"
    );
    assert!(c.get("b7-0").is_none(), "a failed batch is not applied");
    fail::remove("wal.append");
    c.upsert(batch(8, 3)).unwrap();
    drop(c);
    let c = Store::open(&coll).unwrap();
    let mut want = expected(2, 3, &[]);
    want.extend(batch(8, 3));
    want.sort_by(|a, b| a.id.cmp(&b.id));
    assert_eq!(rows(&c), want);
    scenario.teardown();
}

#[test]
fn a_compaction_that_fails_at_any_step_removes_what_it_wrote_and_retries() {
    let scenario = fail::FailScenario::setup();
    for point in ["segment.write", "atomic.write", "atomic.rename"] {
        let dir = tempfile::tempdir().unwrap();
        let coll = make(dir.path(), 3, 4);
        let c = Store::open(&coll).unwrap();
        let files_before = walk(&coll);
        fail::cfg(point, "return").unwrap();
        full(c.compact());
        fail::remove(point);
        assert_eq!(
            walk(&coll),
            files_before,
            "{point}: leftovers after a failed compaction"
        );
        assert_eq!(rows(&c), expected(3, 4, &[]), "{point}");
        // The log still takes writes, and the next compaction succeeds.
        c.upsert(batch(3, 4)).unwrap();
        assert!(c.compact().unwrap(), "{point}");
        assert_eq!(c.stats().segments, 1, "{point}");
        drop(c);
        let c = Store::open(&coll).unwrap();
        assert_eq!(rows(&c), expected(4, 4, &[]), "{point}");
        assert!(temporaries(dir.path()).is_empty(), "{point}");
    }
    scenario.teardown();
}

#[test]
fn a_failed_create_leaves_no_creating_directory() {
    let scenario = fail::FailScenario::setup();
    let dir = tempfile::tempdir().unwrap();
    let db = Database::open(dir.path()).unwrap();
    for point in ["collection.create", "atomic.write"] {
        fail::cfg(point, "return").unwrap();
        full(db.create("bx", schema()));
        fail::remove(point);
        assert!(temporaries(dir.path()).is_empty(), "{point}");
        assert!(!dir.path().join("collections/bx").exists(), "{point}");
    }
    db.create("bx", schema())
        .unwrap()
        .upsert(batch(0, 1))
        .unwrap();
    scenario.teardown();
}

#[test]
fn leftovers_of_interrupted_work_are_removed_at_open() {
    let scenario = fail::FailScenario::setup();
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), 2, 2);
    let junk = [
        coll.join("segments/seg-000001.tmp"),
        coll.join("segments/seg-000004"),
        coll.join("MANIFEST.tmp"),
        coll.join("wal-000007.log"),
    ];
    fs::create_dir_all(&junk[0]).unwrap();
    fs::write(junk[0].join("control.f32"), [0u8; 64]).unwrap();
    fs::create_dir_all(&junk[1]).unwrap();
    fs::write(&junk[2], b"{").unwrap();
    fs::write(&junk[3], b"").unwrap();
    let c = Store::open(&coll).unwrap();
    for j in &junk {
        assert!(!j.exists(), "{} is still there", j.display());
    }
    assert_eq!(rows(&c), expected(2, 2, &[]));
    scenario.teardown();
}

#[test]
fn a_full_tmpfs_fails_writes_cleanly_and_they_resume_once_space_returns() {
    let scenario = fail::FailScenario::setup();
    let fs_ = match Tmpfs::mount(4 << 20) {
        Ok(t) => t,
        Err(why) => {
            println!(
                "skipped: no tmpfs to fill ({why}); the fault-point tests cover the same paths"
            );
            return;
        }
    };
    let root = fs_.path();
    let db = Database::open(root).unwrap();
    let c = db.create("bx", schema()).unwrap();
    // Room to give back later: enough for a compaction of everything the log holds.
    let filler = root.join("filler");
    fs::write(&filler, vec![1u8; 5 << 19]).unwrap();
    let mut acked = 0;
    let e = loop {
        match c.upsert(video_batch(acked, 4)) {
            Ok(_) => acked += 1,
            Err(e) => break e,
        }
        assert!(acked < 100_000, "the file system never filled");
    };
    assert!(matches!(e, StoreError::StorageFull { .. }), "{e}");
    let shown = e.client_message();
    assert!(!shown.contains(&*root.to_string_lossy()), "{shown}");
    assert!(shown.contains("collections/bx/wal-"), "{shown}");
    assert!(acked > 10, "only {acked} batches fitted");
    // A compaction needs as much room again: it fails and gives back what it took.
    let files_before = walk(root);
    full(c.compact());
    assert_eq!(walk(root), files_before, "a failed compaction left files");
    assert!(temporaries(root).is_empty());
    full(c.upsert(video_batch(acked, 4)));
    fs::remove_file(&filler).unwrap();
    // Space is back: the same calls now succeed without a restart.
    c.upsert(video_batch(acked, 4)).unwrap();
    assert!(c.compact().unwrap());
    c.upsert(video_batch(acked + 1, 4)).unwrap();
    drop(c);
    drop(db);
    let db = Database::open(root).unwrap();
    let c = db.get("bx").unwrap();
    let want: Vec<_> = (0..acked + 2).flat_map(|b| video_batch(b, 4)).collect();
    assert_eq!(rows(&c).len(), want.len());
    for w in &want {
        assert_eq!(c.get(&w.id).as_ref(), Some(w), "{}", w.id);
    }
    assert!(temporaries(root).is_empty());
    drop(c);
    drop(db);
    scenario.teardown();
}
