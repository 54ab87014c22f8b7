//! Shared helpers of the store's integration tests: small bddx experiences and a collection
//! written batch by batch.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use safeauto_storage::experience::parse_experience;
use safeauto_storage::{Database, Experience, Schema, Store};
use serde_json::json;

pub fn schema() -> Schema {
    Schema::builtin("bddx").unwrap()
}

/// An experience whose content depends on `id` and `version`, so a stale copy is told apart.
pub fn exp(id: &str, version: u64) -> Experience {
    let control: Vec<f64> = (0..28).map(|i| version as f64 + i as f64 * 0.01).collect();
    parse_experience(
        &json!({"id": id, "control": control, "text": format!("{id} v{version}"),
                "payload": {"version": version}}),
        "",
        &schema(),
    )
    .unwrap()
}

/// Batch `b` of `per` experiences: ids `b<b>-<i>`.
pub fn batch(b: usize, per: usize) -> Vec<Experience> {
    (0..per)
        .map(|i| exp(&format!("b{b}-{i}"), b as u64))
        .collect()
}

/// A collection `bx` under `root` with `batches` batches of `per` rows, never compacted. Returns
/// the collection directory; nothing holds it open.
pub fn make(root: &Path, batches: usize, per: usize) -> PathBuf {
    let db = Database::open(root).unwrap();
    let c = db.create("bx", schema()).unwrap();
    for b in 0..batches {
        c.upsert(batch(b, per)).unwrap();
    }
    root.join("collections/bx")
}

/// The collection's current log file (the only `wal-*.log`).
pub fn log_path(coll: &Path) -> PathBuf {
    let mut logs: Vec<PathBuf> = std::fs::read_dir(coll)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("wal-") && n.ends_with(".log"))
        })
        .collect();
    assert_eq!(logs.len(), 1, "one log expected in {}", coll.display());
    logs.pop().unwrap()
}

/// Every live row, sorted by id.
pub fn rows(c: &Store) -> Vec<Experience> {
    let mut v: Vec<Experience> = c.read().live().map(|(_, r)| r.to_experience()).collect();
    v.sort_by(|a, b| a.id.cmp(&b.id));
    v
}

/// What `make` wrote, minus the batches in `lost`, sorted by id.
pub fn expected(batches: usize, per: usize, lost: &[usize]) -> Vec<Experience> {
    let mut v: Vec<Experience> = (0..batches)
        .filter(|b| !lost.contains(b))
        .flat_map(|b| batch(b, per))
        .collect();
    v.sort_by(|a, b| a.id.cmp(&b.id));
    v
}

/// Batch `b` with a video vector in every row (so a segment is about as large as the log).
pub fn video_batch(b: usize, per: usize) -> Vec<Experience> {
    (0..per)
        .map(|i| {
            let mut e = exp(&format!("b{b}-{i}"), b as u64);
            e.vectors
                .insert("video".into(), vec![b as f32 + i as f32 * 1e-3; 1024]);
            e
        })
        .collect()
}
