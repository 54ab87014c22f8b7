//! The fuzz targets' inputs replayed on stable, through the same entry points the fuzzer runs
//! (`fuzz/src/harness.rs`, included by path): the generated starting inputs, and every input
//! kept under `fuzz/regressions/<target>/` (inputs that once crashed a target, kept so the bug
//! stays fixed). A panic fails the test.

#[path = "../fuzz/src/harness.rs"]
mod harness;

use std::path::Path;

fn replay(target: &str, f: fn(&[u8])) {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut n = 0;
    for (t, _, bytes) in harness::seeds(repo) {
        if t == target {
            f(&bytes);
            n += 1;
        }
    }
    assert!(n > 0, "no starting inputs for {target}");
    let dir = repo.join("fuzz/regressions").join(target);
    for e in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
        let bytes = std::fs::read(e.path()).unwrap();
        println!("{target}: replaying {}", e.path().display());
        f(&bytes);
    }
}

#[test]
fn wal_scan() {
    replay("wal_scan", harness::wal_scan);
}

#[test]
fn segment_open() {
    replay("segment_open", harness::segment_open);
}

#[test]
fn index_open() {
    replay("index_open", harness::index_open);
}

#[test]
fn mln_parse() {
    replay("mln_parse", harness::mln_parse);
}

#[test]
fn ingest_parse() {
    replay("ingest_parse", harness::ingest_parse);
}

#[test]
fn query_parse() {
    replay("query_parse", harness::query_parse);
}
