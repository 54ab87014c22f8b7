//! Generations: atomic swap under concurrent queries, retirement, restart.

mod common;
use common::*;
use safeauto_index::{IndexDir, IndexParams};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

#[test]
fn swap_under_concurrent_queries_then_restart() {
    let root = tempfile::tempdir().unwrap();
    let v1 = data(1500, 21);
    let v2 = data(1800, 22);
    let params = IndexParams {
        threads: 1,
        ..Default::default()
    };
    let dir = IndexDir::open(root.path()).unwrap();
    assert!(dir.current().is_none());
    dir.publish(|f| Ok(build_small(f, &v1, &params))).unwrap();
    assert_eq!(dir.current().unwrap().len(), 1500);
    let held = dir.current().unwrap(); // an "in-flight query" holding generation 1

    let stop = AtomicBool::new(false);
    let served = AtomicUsize::new(0);
    let q = data(1, 23);
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| {
                while !stop.load(Ordering::Relaxed) {
                    let idx = dir.current().expect("a generation is always current");
                    let hits = idx
                        .search(&q, 10, 32, None)
                        .expect("no query errors during a rebuild");
                    assert_eq!(hits.len(), 10);
                    assert!(hits.iter().all(|h| (h.row as usize) < idx.len()));
                    served.fetch_add(1, Ordering::Relaxed);
                }
            });
        }
        dir.publish(|f| Ok(build_small(f, &v2, &params))).unwrap();
        // Keep querying the new generation for a moment, then stop.
        let before = served.load(Ordering::Relaxed);
        while served.load(Ordering::Relaxed) < before + 20 {
            std::thread::yield_now();
        }
        stop.store(true, Ordering::Relaxed);
    });
    assert_eq!(dir.current().unwrap().len(), 1800);
    assert_eq!(dir.current_generation(), Some(2));
    // Generation 1 is still held: its file must still be there and serve.
    assert!(held.path().exists());
    assert_eq!(held.search(&q, 10, 32, None).unwrap().len(), 10);
    assert_eq!(dir.retired_in_use(), 1);
    drop(held);
    assert_eq!(dir.gc(), 1);
    assert!(!root.path().join("gen-1").exists());

    // An abandoned build leaves nothing behind.
    let g = dir.begin().unwrap();
    let abandoned = g.file();
    drop(g);
    assert!(!abandoned.parent().unwrap().exists());

    // Restart: same generation, same answers.
    let want = dir.current().unwrap().search(&q, 10, 32, None).unwrap();
    drop(dir);
    std::fs::create_dir_all(root.path().join("gen-9")).unwrap(); // a crashed build's leftovers
    let dir = IndexDir::open(root.path()).unwrap();
    assert_eq!(dir.current_generation(), Some(2));
    assert_eq!(
        dir.current().unwrap().search(&q, 10, 32, None).unwrap(),
        want
    );
    assert!(!root.path().join("gen-9").exists());
    // Numbers keep increasing past anything seen on disk.
    assert_eq!(dir.begin().unwrap().number(), 10);
}

#[test]
fn corrupt_manifest_is_a_typed_error() {
    let root = tempfile::tempdir().unwrap();
    std::fs::write(root.path().join("MANIFEST"), b"{not json").unwrap();
    match IndexDir::open(root.path()) {
        Err(safeauto_index::IndexError::Manifest { path, .. }) => {
            assert!(path.ends_with("MANIFEST"))
        }
        other => panic!("unexpected {:?}", other.err()),
    }
}

/// A corrupt current generation fails a strict open, and a lenient open sets it aside: no current
/// generation, the error naming the file, a rebuild gets a new number, the bad one goes on reopen.
#[test]
fn corrupt_current_generation_is_set_aside_by_a_lenient_open() {
    let root = tempfile::tempdir().unwrap();
    let v = data(800, 31);
    let params = IndexParams {
        threads: 1,
        ..Default::default()
    };
    let dir = IndexDir::open(root.path()).unwrap();
    dir.publish(|f| Ok(build_small(f, &v, &params))).unwrap();
    let file = dir.current().unwrap().path().to_path_buf();
    drop(dir);
    let mut bytes = std::fs::read(&file).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&file, &bytes).unwrap();

    assert!(
        IndexDir::open(root.path()).is_err(),
        "strict open must fail"
    );
    let (dir, why) = IndexDir::open_or_set_aside(root.path()).unwrap();
    let why = why.expect("the corrupt generation is reported").to_string();
    assert!(why.contains(&file.display().to_string()), "{why}");
    assert!(dir.current().is_none());
    assert_eq!(dir.current_generation(), None);
    assert!(file.exists(), "kept for inspection until the next open");

    dir.publish(|f| Ok(build_small(f, &v, &params))).unwrap();
    assert_eq!(dir.current_generation(), Some(2));
    drop(dir);
    let dir = IndexDir::open(root.path()).unwrap();
    assert_eq!(dir.current().unwrap().len(), 800);
    assert!(
        !file.exists(),
        "the set-aside generation is removed once another is current"
    );
}
