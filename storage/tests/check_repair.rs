//! `check` reports every damaged file of a data directory without changing it; `salvage` keeps
//! every intact record on both sides of a damaged one, sets the damaged bytes aside and says
//! exactly which acknowledged records were lost; the collection then opens.

mod common;

use std::fs;

use common::{batch, expected, log_path, make, rows};
use safeauto_storage::check::{check_dir, Status};
use safeauto_storage::repair::{salvage, Lost};
use safeauto_storage::{wal, Database, Store, StoreError};

#[test]
fn check_finds_a_damaged_record_and_salvage_keeps_both_sides() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), 10, 5);
    let log = log_path(&coll);
    let mut bytes = fs::read(&log).unwrap();
    let recs = wal::scan(&bytes, 0).records;
    let bad = recs[4];
    bytes[bad.offset as usize + wal::HEADER + 2] ^= 0xFF;
    fs::write(&log, &bytes).unwrap();

    let rep = check_dir(dir.path(), None).unwrap();
    assert_eq!(rep.status, Status::Error);
    assert_eq!(rep.errors(), 1);
    let f = rep.collections[0]
        .files
        .iter()
        .find(|f| f.kind == "log")
        .unwrap();
    assert_eq!(f.file, "collections/bx/wal-000000.log");
    let l = f.log.as_ref().unwrap();
    assert_eq!((l.records, l.damage.len()), (9, 1));
    assert_eq!(l.damage[0].offset, bad.offset);
    assert!(f.detail.contains("5 intact records follow"), "{}", f.detail);
    assert_eq!(fs::read(&log).unwrap(), bytes, "check changed the log");

    let r = salvage(dir.path(), "bx").unwrap();
    assert!(r.changed);
    assert_eq!(r.records_kept, 9);
    assert_eq!(r.bytes_set_aside, bad.len);
    assert_eq!(
        r.lost,
        [Lost {
            after_lsn: 4,
            before_lsn: Some(6),
            count: Some(1)
        }]
    );
    let aside = dir.path().join(r.damaged_file.as_ref().unwrap());
    assert_eq!(
        fs::read(&aside).unwrap(),
        &bytes[bad.offset as usize..bad.end() as usize]
    );
    let c = Store::open(&coll).unwrap();
    assert_eq!(rows(&c), expected(10, 5, &[4]));
    c.upsert(batch(20, 1)).unwrap();
    drop(c);
    assert_eq!(check_dir(dir.path(), None).unwrap().status, Status::Ok);
    assert_eq!(Store::open(&coll).unwrap().read().len(), 9 * 5 + 1);
}

#[test]
fn salvage_of_damage_at_the_end_and_of_an_intact_log() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), 4, 2);
    let r = salvage(dir.path(), "bx").unwrap();
    assert!(!r.changed && r.set_aside.is_empty());
    let log = log_path(&coll);
    let mut bytes = fs::read(&log).unwrap();
    let n = bytes.len();
    bytes[n - 1] ^= 1;
    fs::write(&log, &bytes).unwrap();
    let r = salvage(dir.path(), "bx").unwrap();
    assert_eq!(r.records_kept, 3);
    // The count is unknown: the damage ran to the end of the log.
    assert_eq!(
        r.lost,
        [Lost {
            after_lsn: 3,
            before_lsn: None,
            count: None
        }]
    );
    assert_eq!(r.records_lost_at_least(), 1);
    assert_eq!(rows(&Store::open(&coll).unwrap()), expected(4, 2, &[3]));
}

#[test]
fn salvage_refuses_a_collection_that_is_open() {
    let dir = tempfile::tempdir().unwrap();
    make(dir.path(), 1, 1);
    let db = Database::open(dir.path()).unwrap();
    let _c = db.get("bx").unwrap();
    assert!(matches!(
        salvage(dir.path(), "bx"),
        Err(StoreError::Locked(_))
    ));
    assert!(matches!(
        salvage(dir.path(), "nope"),
        Err(StoreError::NotFound(_))
    ));
}

#[test]
fn check_names_damaged_segments_manifests_and_leftovers() {
    let dir = tempfile::tempdir().unwrap();
    let coll = make(dir.path(), 2, 3);
    {
        let c = Store::open(&coll).unwrap();
        assert!(c.compact().unwrap());
    }
    let col = coll.join("segments/seg-000001/control.f32");
    let mut b = fs::read(&col).unwrap();
    b[3] ^= 0x20;
    fs::write(&col, &b).unwrap();
    fs::create_dir_all(coll.join("segments/seg-000002.tmp")).unwrap();
    let rep = check_dir(dir.path(), Some("bx")).unwrap();
    let by_kind = |k: &str| {
        rep.collections[0]
            .files
            .iter()
            .filter(|f| f.kind == k)
            .collect::<Vec<_>>()
    };
    let seg = by_kind("segment");
    assert_eq!(seg[0].status, Status::Error);
    assert!(seg[0]
        .file
        .starts_with("collections/bx/segments/seg-000001"));
    assert!(
        seg[0]
            .detail
            .contains("collections/bx/segments/seg-000001/control.f32")
            && !seg[0].detail.contains(&*dir.path().to_string_lossy()),
        "{}",
        seg[0].detail
    );
    let left = by_kind("leftover");
    assert_eq!(left.len(), 1);
    assert_eq!(left[0].status, Status::Warning);
    fs::write(coll.join("MANIFEST.json"), b"{\"format\": 1, \"segm").unwrap();
    let rep = check_dir(dir.path(), None).unwrap();
    let m = rep.collections[0]
        .files
        .iter()
        .find(|f| f.kind == "manifest")
        .unwrap();
    assert_eq!(m.status, Status::Error);
    assert!(matches!(
        check_dir(dir.path(), Some("nope")),
        Err(StoreError::NotFound(_))
    ));
}
