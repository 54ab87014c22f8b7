//! One damaged collection does not take the others down: the service opens, the healthy
//! collections serve, and the damaged one is reported (state, error, file relative to the data
//! directory) and answers `Unavailable` until it is repaired and reopened. `check` reports the
//! index and model files beside the store's.

use std::fs;
use std::path::Path;

use safeauto_collection::check::check;
use safeauto_collection::{CollectionError, CollectionState, Query, Service};
use safeauto_storage::check::Status;
use safeauto_storage::experience::parse_experience;
use safeauto_storage::{Experience, Schema, ValidBatch};
use serde_json::json;

fn schema() -> Schema {
    Schema::builtin("bddx").unwrap()
}

fn valid(rows: Vec<Experience>) -> ValidBatch {
    ValidBatch::check(&schema(), rows).unwrap()
}

fn exp(id: &str, speed: f64) -> Experience {
    let control: Vec<f64> = (0..28).map(|i| speed + (i as f64 * 0.3).sin()).collect();
    parse_experience(
        &json!({"id": id, "control": control, "predicates": ["HCSStop"]}),
        "",
        &schema(),
    )
    .unwrap()
}

fn rows(prefix: &str, n: usize) -> Vec<Experience> {
    (0..n)
        .map(|i| exp(&format!("{prefix}{i}"), i as f64))
        .collect()
}

/// Collections `good` and `bad` with a segment and a log tail each.
fn two_collections(root: &Path) {
    let svc = Service::open(root).unwrap();
    for name in ["bad", "good"] {
        let c = svc.create(name, schema()).unwrap();
        c.upsert(valid(rows("a", 20))).unwrap();
        c.compact().unwrap();
        c.upsert(valid(rows("b", 5))).unwrap();
    }
}

fn flip(path: &Path, at: usize) {
    let mut b = fs::read(path).unwrap();
    b[at] ^= 0x08;
    fs::write(path, &b).unwrap();
}

fn assert_isolated(root: &Path, file: &str) -> Service {
    let svc = Service::open(root).unwrap();
    let good = svc.collection("good").unwrap();
    assert_eq!(good.store().read().len(), 25);
    good.upsert(valid(vec![exp("a0", 1.5)])).unwrap();
    let hits = good
        .query(&Query::like(&exp("q", 3.0), &schema(), 3))
        .unwrap();
    assert_eq!(hits.hits.len(), 3);
    match svc.collection("bad") {
        Err(CollectionError::Unavailable { status, .. }) => {
            assert_eq!(status.state, CollectionState::Corrupt, "{status:?}");
            assert_eq!(status.file.as_deref(), Some(file), "{status:?}");
            let msg = status.error.clone().unwrap();
            assert!(msg.contains(file), "{msg}");
            assert!(!msg.contains(&*root.to_string_lossy()), "{msg}");
        }
        other => panic!("expected unavailable, got {:?}", other.err()),
    }
    let e = svc.collection("bad").err().unwrap();
    assert!(!e.to_string().contains(&*root.to_string_lossy()), "{e}");
    let states: Vec<(String, CollectionState)> = svc
        .statuses()
        .into_iter()
        .map(|s| (s.name, s.state))
        .collect();
    assert_eq!(
        states,
        [
            ("bad".to_string(), CollectionState::Corrupt),
            ("good".to_string(), CollectionState::Open)
        ]
    );
    assert_eq!(svc.failed().len(), 1);
    assert_eq!(svc.names(), ["good"]);
    svc
}

#[test]
fn a_corrupt_segment_closes_only_its_collection() {
    let dir = tempfile::tempdir().unwrap();
    two_collections(dir.path());
    let col = dir
        .path()
        .join("collections/bad/segments/seg-000001/control.f32");
    flip(&col, 5);
    let svc = assert_isolated(
        dir.path(),
        "collections/bad/segments/seg-000001/control.f32",
    );
    // Still closed on a second ask; open again once the file is whole.
    assert!(svc.collection("bad").is_err());
    flip(&col, 5);
    assert_eq!(svc.reopen("bad").unwrap().store().read().len(), 25);
    assert!(svc.failed().is_empty());
}

#[test]
fn a_corrupt_log_closes_only_its_collection_until_salvaged() {
    let dir = tempfile::tempdir().unwrap();
    two_collections(dir.path());
    let log = dir.path().join("collections/bad/wal-000001.log");
    flip(&log, 30);
    let svc = assert_isolated(dir.path(), "collections/bad/wal-000001.log");
    // The server holds the data directory, not the closed collection: salvage runs beside it.
    let r = safeauto_storage::repair::salvage(dir.path(), "bad").unwrap();
    assert_eq!(r.records_kept, 0);
    assert_eq!(svc.reopen("bad").unwrap().store().read().len(), 20);
}

#[test]
fn a_corrupt_manifest_or_index_manifest_closes_only_its_collection() {
    let dir = tempfile::tempdir().unwrap();
    two_collections(dir.path());
    let m = dir.path().join("collections/bad/MANIFEST.json");
    let good_manifest = fs::read(&m).unwrap();
    fs::write(&m, b"{\"segments\": [1,").unwrap();
    drop(assert_isolated(dir.path(), "collections/bad/MANIFEST.json"));
    fs::write(&m, &good_manifest).unwrap();
    let idx = dir.path().join("collections/bad/index");
    fs::create_dir_all(&idx).unwrap();
    fs::write(idx.join("MANIFEST"), b"not json").unwrap();
    drop(assert_isolated(
        dir.path(),
        "collections/bad/index/MANIFEST",
    ));
}

#[test]
fn check_reports_index_generations_and_models() {
    let dir = tempfile::tempdir().unwrap();
    {
        let svc = Service::open(dir.path()).unwrap();
        let c = svc.create("bx", schema()).unwrap();
        c.upsert(valid(rows("a", 200))).unwrap();
        c.build_index(&safeauto_index::IndexParams::default(), &mut |_| {})
            .unwrap();
    }
    let rep = check(dir.path(), None).unwrap();
    assert_eq!(rep.status, Status::Ok, "{rep:#?}");
    let index = |rep: &safeauto_storage::check::DirReport| {
        rep.collections[0]
            .files
            .iter()
            .find(|f| f.kind == "index")
            .cloned()
            .unwrap()
    };
    let f = index(&rep);
    assert!(
        f.file.starts_with("collections/bx/index/gen-"),
        "{}",
        f.file
    );
    let file = dir.path().join(&f.file);
    let len = fs::metadata(&file).unwrap().len() as usize;
    flip(&file, len - 10);
    let rep = check(dir.path(), None).unwrap();
    let f = index(&rep);
    assert_eq!(f.status, Status::Warning, "{f:?}");
    assert!(f.detail.contains("checksum"), "{}", f.detail);
    assert!(!f.detail.contains(&*dir.path().to_string_lossy()));
    // A current model that is not there keeps the collection closed.
    fs::create_dir_all(dir.path().join("collections/bx/models")).unwrap();
    fs::write(dir.path().join("collections/bx/models/CURRENT"), "m123").unwrap();
    let rep = check(dir.path(), Some("bx")).unwrap();
    assert_eq!(rep.status, Status::Error);
    let svc = Service::open(dir.path()).unwrap();
    assert!(matches!(
        svc.collection("bx"),
        Err(CollectionError::Unavailable { .. })
    ));
}
