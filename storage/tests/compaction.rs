//! Compaction beside writes: writes that land while a background compaction runs (overwriting
//! and deleting rows of its cut), a crash at each of its steps, logs that do not continue, a
//! failed background compaction, the bound on the memory tail, and a snapshot cut mid-compaction.
//!
//! A compaction is held at a step with a fault-point callback (`Gate`); a crash at that step is
//! the directory copied while it is held (the copy is what a killed process leaves: every
//! acknowledged write is fsync'ed before its ack). Fault points are process-global, so every test
//! holds the `FailScenario` lock.

mod common;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::{mpsc, Mutex};
use std::time::Duration;

use common::{exp, make, rows};
use safeauto_storage::check::{check_dir, Status};
use safeauto_storage::repair::salvage;
use safeauto_storage::snapshot;
use safeauto_storage::{wal, Database, Experience, Store, StoreError};

/// Holds a compaction at a fault point until released.
struct Gate {
    point: &'static str,
    reached: mpsc::Receiver<()>,
    go: mpsc::Sender<()>,
}

impl Gate {
    fn arm(point: &'static str) -> Gate {
        let (reached_tx, reached) = mpsc::channel();
        let (go, go_rx) = mpsc::channel::<()>();
        let (reached_tx, go_rx) = (Mutex::new(reached_tx), Mutex::new(go_rx));
        fail::cfg_callback(point, move || {
            let _ = reached_tx.lock().unwrap().send(());
            let _ = go_rx.lock().unwrap().recv();
        })
        .unwrap();
        Gate { point, reached, go }
    }

    /// Wait until a compaction is held here.
    fn wait(&self) {
        self.reached
            .recv_timeout(Duration::from_secs(120))
            .unwrap_or_else(|_| panic!("no compaction reached {}", self.point));
    }

    fn release(self) {
        fail::remove(self.point);
        let _ = self.go.send(());
    }
}

/// The acknowledged writes, as the collection must show them.
#[derive(Default, Clone)]
struct Model(BTreeMap<String, Experience>);

impl Model {
    fn upsert(&mut self, c: &Store, exps: Vec<Experience>) {
        c.upsert(exps.clone()).unwrap();
        for e in exps {
            self.0.insert(e.id.clone(), e);
        }
    }
    fn delete(&mut self, c: &Store, ids: &[&str]) {
        let ids: Vec<String> = ids.iter().map(|s| s.to_string()).collect();
        let gone = c.delete(&ids).unwrap();
        for id in &ids {
            assert_eq!(
                gone.contains(id),
                self.0.remove(id).is_some(),
                "delete of {id} reported wrongly"
            );
        }
    }
    /// Close `c`, open its directory again and check what recovery gives back.
    fn check_reopened(&self, c: Store, dir: &std::path::Path, when: &str) -> Store {
        drop(c);
        let c = Store::open(dir).unwrap();
        self.check(&c, when);
        c
    }

    fn check(&self, c: &Store, when: &str) {
        let want: Vec<Experience> = self.0.values().cloned().collect();
        let got = rows(c);
        let ids = |v: &[Experience]| v.iter().map(|e| e.id.clone()).collect::<Vec<_>>();
        assert_eq!(ids(&got), ids(&want), "{when}: live ids differ");
        assert_eq!(got, want, "{when}: row contents differ");
        for (id, e) in &self.0 {
            assert_eq!(c.get(id).as_ref(), Some(e), "{when}: get({id})");
        }
    }
}

fn ids(prefix: &str, n: usize, version: u64) -> Vec<Experience> {
    (0..n)
        .map(|i| exp(&format!("{prefix}{i}"), version))
        .collect()
}

fn logs(coll: &Path) -> Vec<String> {
    let mut v: Vec<String> = fs::read_dir(coll)
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .filter(|n| n.starts_with("wal-"))
        .collect();
    v.sort();
    v
}

fn copy_dir(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for e in fs::read_dir(from).unwrap().flatten() {
        let p = e.path();
        let dst = to.join(e.file_name());
        if p.is_dir() {
            copy_dir(&p, &dst);
        } else {
            fs::copy(&p, &dst).unwrap();
        }
    }
}

/// A copy of the collection directory as a crash at this moment leaves it, laid out as
/// `<root>/collections/bx` so errors name it relative to `<root>`.
fn crash_copy(coll: &Path, root: &Path) -> PathBuf {
    let dst = root.join("collections/bx");
    copy_dir(coll, &dst);
    dst
}

/// A collection with an older segment (`o0..o3`) and thresholds of `rows` tail rows.
fn setup(root: &Path, rows: usize, model: &mut Model) -> (PathBuf, Store) {
    let coll = make(root, 0, 0);
    let mut c = Store::open(&coll).unwrap();
    model.upsert(&c, ids("o", 4, 1));
    assert!(c.compact().unwrap());
    assert_eq!(c.stats().segments, 1);
    c.set_compaction(rows, u64::MAX);
    (coll, c)
}

/// Fill the tail to the threshold (8 rows, touching the older segment too): the last write
/// seals the log and its compaction starts in the background.
fn fill_and_seal(c: &Store, model: &mut Model) {
    model.upsert(c, ids("k", 6, 2));
    // An older segment's row overwritten and one deleted inside the cut.
    model.upsert(c, vec![exp("o0", 2)]);
    model.delete(c, &["o1"]);
    // The eighth live tail row: crosses the threshold.
    model.upsert(c, vec![exp("k6", 2)]);
}

/// Writes after the seal that touch rows of the cut in every way.
fn after_seal(c: &Store, model: &mut Model) {
    model.upsert(c, vec![exp("k0", 3), exp("n0", 3)]); // overwrite a cut row; a new row
    model.delete(c, &["k1", "o2"]); // delete a cut row; an older segment's row
    model.delete(c, &["k2"]);
    model.upsert(c, vec![exp("k2", 4)]); // deleted and written again after the cut
    model.upsert(c, vec![exp("o1", 3)]); // deleted in the cut, written again after it
    model.upsert(c, vec![exp("k3", 3)]);
    model.delete(c, &["k3"]); // overwritten, then deleted after the cut
}

/// A collection whose compaction is held after the seal, with the writes of `after_seal` done
/// meanwhile.
fn held(root: &Path) -> (PathBuf, Store, Model, Gate) {
    let mut model = Model::default();
    let (coll, c) = setup(root, 8, &mut model);
    let gate = Gate::arm("compaction.segment");
    fill_and_seal(&c, &mut model);
    gate.wait();
    assert_eq!(
        logs(&coll),
        ["wal-000001.log", "wal-000002.log"],
        "the sealed log and the next one"
    );
    after_seal(&c, &mut model);
    (coll, c, model, gate)
}

#[test]
fn writes_during_a_background_compaction_end_as_the_model_says() {
    let scenario = fail::FailScenario::setup();
    let dir = tempfile::tempdir().unwrap();
    let (coll, c, mut model, gate) = held(dir.path());
    model.check(&c, "while the compaction is held");
    gate.release();
    c.wait_for_compaction();
    assert_eq!(c.stats().segments, 2);
    assert_eq!(logs(&coll), ["wal-000002.log"], "the sealed log is removed");
    model.check(&c, "after the commit");
    // Only rows written after the cut stay in the tail: k0, n0, k2, o1.
    assert_eq!(c.stats().memory_rows, 4);
    // A delete and an overwrite of rows now in the new segment.
    model.delete(&c, &["k4"]);
    model.upsert(&c, vec![exp("k5", 5)]);
    model.check(&c, "after writes to the new segment's rows");
    let c = model.check_reopened(c, &coll, "after reopen");
    assert!(c.compact().unwrap());
    assert_eq!(c.stats().memory_rows, 0);
    let c = model.check_reopened(c, &coll, "after a second compaction and reopen");
    drop(c);
    scenario.teardown();
}

#[test]
fn a_crash_at_each_step_of_a_compaction_reopens_to_exactly_the_acknowledged_writes() {
    let scenario = fail::FailScenario::setup();
    for point in [
        "compaction.segment",
        "compaction.manifest",
        "compaction.log_removal",
    ] {
        let dir = tempfile::tempdir().unwrap();
        let (coll, c, mut model, first) = held(dir.path());
        let crash = tempfile::tempdir().unwrap();
        let copy = if point == "compaction.segment" {
            let copy = crash_copy(&coll, crash.path());
            first.release();
            copy
        } else {
            let at = Gate::arm(point);
            first.release();
            at.wait();
            let copy = crash_copy(&coll, crash.path());
            at.release();
            copy
        };
        c.wait_for_compaction();
        model.check(&c, &format!("{point}: the collection that went on"));
        drop(c);
        let c = Store::open(&copy).unwrap();
        model.check(&c, &format!("{point}: reopened after the crash"));
        c.wait_for_compaction();
        model.check(&c, &format!("{point}: the resumed compaction committed"));
        assert_eq!(logs(&copy), ["wal-000002.log"], "{point}");
        assert_eq!(c.stats().segments, 2, "{point}");
        model.upsert(&c, vec![exp("z0", 9)]);
        drop(c);
        let c = Store::open(&copy).unwrap();
        model.check(&c, &format!("{point}: reopened once more"));
        drop(c);
    }
    scenario.teardown();
}

/// A crash image with a compaction in flight: logs 1 (sealed) and 2 (writes since).
fn two_logs(root: &Path, crash: &Path) -> PathBuf {
    let (coll, c, _, gate) = held(root);
    let copy = crash_copy(&coll, crash);
    gate.release();
    drop(c);
    copy
}

/// The status the offline checker gives each log of the crash image under `root`.
fn checked_logs(root: &Path) -> Vec<(String, Status)> {
    let rep = check_dir(root, Some("bx")).unwrap();
    rep.collections[0]
        .files
        .iter()
        .filter(|f| f.kind == "log")
        .map(|f| (f.file.clone(), f.status))
        .collect()
}

fn refused(copy: &Path, file: &str) {
    let root = copy.parent().and_then(Path::parent).unwrap();
    assert!(
        checked_logs(root).contains(&(format!("collections/bx/{file}"), Status::Error)),
        "check names {file}: {:?}",
        checked_logs(root)
    );
    let before = logs(copy);
    match Store::open(copy) {
        Err(e @ StoreError::Corrupt { .. }) => {
            let shown = e.client_message();
            assert!(
                shown.contains(&format!("collections/bx/{file}")),
                "{shown} should name {file}"
            );
            assert!(!shown.contains("/tmp"), "{shown}");
        }
        Err(e) => panic!("expected the log {file} refused, got {e}"),
        Ok(_) => panic!("a log that does not continue ({file}) was accepted"),
    }
    assert_eq!(logs(copy), before, "a refused open removes no log");
}

#[test]
fn a_log_that_does_not_continue_is_refused_naming_it() {
    let scenario = fail::FailScenario::setup();
    // The log after the sealed one renamed two on: a gap in the sequence.
    let (dir, crash) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let copy = two_logs(dir.path(), crash.path());
    fs::rename(copy.join("wal-000002.log"), copy.join("wal-000003.log")).unwrap();
    refused(&copy, "wal-000003.log");

    // Its LSNs overlap the sealed log's: renumbered to start one LSN early.
    let (dir, crash) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let copy = two_logs(dir.path(), crash.path());
    let next = copy.join("wal-000002.log");
    let (bytes, scan) = wal::read(&next, 0).unwrap();
    assert!(scan.records.len() > 1);
    let shifted: Vec<u8> = scan
        .records
        .iter()
        .flat_map(|r| wal::frame(r.lsn - 1, r.body(&bytes)))
        .collect();
    fs::write(&next, shifted).unwrap();
    refused(&copy, "wal-000002.log");

    // The sealed log missing: what follows it cannot be replayed alone.
    let (dir, crash) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let copy = two_logs(dir.path(), crash.path());
    fs::remove_file(copy.join("wal-000001.log")).unwrap();
    refused(&copy, "wal-000002.log");

    // Unchanged, the same image checks without errors and opens.
    let (dir, crash) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let copy = two_logs(dir.path(), crash.path());
    assert_eq!(
        checked_logs(crash.path()),
        [
            ("collections/bx/wal-000001.log".to_string(), Status::Ok),
            ("collections/bx/wal-000002.log".to_string(), Status::Warning),
        ]
    );
    drop(Store::open(&copy).unwrap());
    scenario.teardown();
}

#[test]
fn a_failed_background_compaction_removes_its_segment_and_a_later_write_retries() {
    let scenario = fail::FailScenario::setup();
    let dir = tempfile::tempdir().unwrap();
    let mut model = Model::default();
    let (coll, c) = setup(dir.path(), 8, &mut model);
    let segments = || {
        let mut v: Vec<String> = fs::read_dir(coll.join("segments"))
            .unwrap()
            .flatten()
            .filter_map(|e| e.file_name().to_str().map(str::to_string))
            .collect();
        v.sort();
        v
    };
    fail::cfg("segment.write", "return").unwrap();
    fill_and_seal(&c, &mut model);
    c.wait_for_compaction();
    assert_eq!(segments(), ["seg-000001"], "the failed segment is removed");
    // Writes keep working (they are in the logs), and keep failing to compact.
    after_seal(&c, &mut model);
    c.wait_for_compaction();
    assert_eq!(c.stats().segments, 1);
    assert_eq!(segments(), ["seg-000001"]);
    model.check(&c, "after failed compactions");
    fail::remove("segment.write");
    // The next write retries the compaction, which now succeeds.
    model.upsert(&c, vec![exp("r0", 6)]);
    c.wait_for_compaction();
    assert_eq!(c.stats().segments, 2, "the retry committed");
    model.check(&c, "after the retry");
    let c = model.check_reopened(c, &coll, "after reopen");
    drop(c);
    scenario.teardown();
}

#[test]
fn a_writer_waits_once_the_tail_doubles_while_a_compaction_runs() {
    let scenario = fail::FailScenario::setup();
    let dir = tempfile::tempdir().unwrap();
    let mut model = Model::default();
    let (_coll, c) = setup(dir.path(), 4, &mut model);
    let gate = Gate::arm("compaction.segment");
    model.upsert(&c, ids("a", 4, 1)); // seals
    gate.wait();
    model.upsert(&c, ids("b", 4, 1)); // the tail is now at twice the threshold
    let (done_tx, done) = mpsc::channel();
    std::thread::scope(|s| {
        let c = &c;
        s.spawn(move || {
            c.upsert(vec![exp("c0", 1)]).unwrap();
            done_tx.send(()).unwrap();
        });
        assert_eq!(
            done.recv_timeout(Duration::from_millis(300)),
            Err(mpsc::RecvTimeoutError::Timeout),
            "a write went through with the tail at twice its bound"
        );
        gate.release();
        done.recv_timeout(Duration::from_secs(120))
            .expect("the write went on once the compaction ended");
    });
    model.0.insert("c0".into(), exp("c0", 1));
    c.wait_for_compaction();
    model.check(&c, "after the held write");
    drop(c);
    scenario.teardown();
}

#[test]
fn a_snapshot_taken_mid_compaction_restores_exactly_the_acknowledged_writes() {
    let scenario = fail::FailScenario::setup();
    let dir = tempfile::tempdir().unwrap();
    let (_coll, c, mut model, gate) = held(dir.path());
    let snaps = dir.path().join("snaps");
    snapshot::create(&c, &snaps, "mid", &|_| false).unwrap();
    let at_snapshot = model.clone();
    gate.release();
    model.upsert(&c, vec![exp("late", 1)]);
    c.wait_for_compaction();
    drop(c);
    let other = tempfile::tempdir().unwrap();
    let db = Database::open(other.path()).unwrap();
    let tar = fs::File::open(snaps.join("mid.tar")).unwrap();
    let (restored, _) = db.restore("copy", tar, Default::default()).unwrap();
    at_snapshot.check(&restored, "restored snapshot");
    restored.wait_for_compaction();
    at_snapshot.check(&restored, "restored snapshot, compaction resumed");
    drop(restored);
    scenario.teardown();
}

#[test]
fn an_explicit_compact_waits_for_the_one_in_flight_and_empties_the_tail() {
    let scenario = fail::FailScenario::setup();
    let dir = tempfile::tempdir().unwrap();
    let (coll, c, model, gate) = held(dir.path());
    std::thread::scope(|s| {
        let compacting = s.spawn(|| c.compact().unwrap());
        gate.release();
        assert!(compacting.join().unwrap());
    });
    let st = c.stats();
    assert_eq!((st.segments, st.memory_rows), (3, 0));
    assert_eq!(logs(&coll), ["wal-000003.log"]);
    model.check(&c, "after the explicit compaction");
    let c = model.check_reopened(c, &coll, "after reopen");
    drop(c);
    scenario.teardown();
}

#[test]
fn salvage_repairs_the_log_after_a_sealed_one() {
    let scenario = fail::FailScenario::setup();
    let (dir, crash) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let copy = two_logs(dir.path(), crash.path());
    let next = copy.join("wal-000002.log");
    let (bytes, scan) = wal::read(&next, 0).unwrap();
    let first = scan.records[0];
    let mut damaged = bytes.clone();
    damaged[first.offset as usize + wal::HEADER + 4] ^= 0x40;
    fs::write(&next, &damaged).unwrap();
    match Store::open(&copy) {
        Err(StoreError::WalCorrupt { path, .. }) => assert_eq!(path, next),
        Err(e) => panic!("expected the damaged log refused, got {e}"),
        Ok(_) => panic!("a damaged log was opened"),
    }
    let r = salvage(crash.path(), "bx").unwrap();
    assert!(!r.changed, "the sealed log is intact");
    let n = r.next.as_ref().expect("the log after it was salvaged");
    assert!(n.changed);
    assert_eq!(n.set_aside.len(), 1);
    assert_eq!(n.records_kept, scan.records.len() - 1);
    assert_eq!(r.records_lost_at_least(), 1);
    // Every record but the damaged one is replayed, the cut's compaction included.
    let c = Store::open(&copy).unwrap();
    c.wait_for_compaction();
    assert_eq!(c.stats().segments, 2);
    assert_eq!(c.read().last_lsn, scan.records.last().unwrap().lsn);
    drop(c);
    scenario.teardown();
}
