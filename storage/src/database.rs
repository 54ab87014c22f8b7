//! The experience store: a database directory of collections, each with a write-ahead log and
//! immutable memory-mapped segments.
//!
//! On-disk layout:
//! ```text
//! <data>/collections/<name>/collection.json   name + schema
//!                           MANIFEST.json     live segments, current log, flushed LSN
//!                           wal-000001.log    the log since the last compaction
//!                           segments/seg-000001/...   column files (see `segment`)
//!                           LOCK              held by the process that has it open
//! <data>/LOCK                                 held by the process serving the directory
//! ```

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parking_lot::RwLock;

use crate::collection::{self, Collection};
use crate::error::StoreError;
use crate::schema::Schema;

/// A database directory: a set of collections opened on demand and kept open.
pub struct Database {
    root: PathBuf,
    open: RwLock<BTreeMap<String, Arc<Collection>>>,
    // Held for the database's lifetime: one process serves a data directory (each collection
    // also has its own LOCK, for tools that open one collection).
    _lock: File,
}

impl Database {
    /// Open (creating if needed) a data directory and take its `LOCK`; a second opener, in this
    /// process or another, gets [`StoreError::Locked`]. Collections whose creation was cut short
    /// (`collections/<name>.creating`) are removed.
    pub fn open(root: &Path) -> Result<Database, StoreError> {
        let cdir = root.join("collections");
        fs::create_dir_all(&cdir).map_err(|e| StoreError::io(&cdir, e))?;
        let lock_path = root.join("LOCK");
        let lock = File::create(&lock_path).map_err(|e| StoreError::io(&lock_path, e))?;
        if lock.try_lock().is_err() {
            return Err(StoreError::Locked(root.to_path_buf()));
        }
        for e in fs::read_dir(&cdir)
            .map_err(|e| StoreError::io(&cdir, e))?
            .flatten()
        {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "creating") {
                match fs::remove_dir_all(&p) {
                    Ok(()) => tracing::info!(path = %p.display(), "removed an unfinished create"),
                    Err(e) => {
                        tracing::warn!(path = %p.display(), error = %e, "could not remove an unfinished create")
                    }
                }
            }
        }
        Ok(Database {
            root: root.to_path_buf(),
            open: RwLock::new(BTreeMap::new()),
            _lock: lock,
        })
    }

    /// The directory of a collection (whether or not it exists).
    pub fn collection_dir(&self, name: &str) -> PathBuf {
        self.dir_of(name)
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn dir_of(&self, name: &str) -> PathBuf {
        self.root.join("collections").join(name)
    }

    pub fn create(&self, name: &str, schema: Schema) -> Result<Arc<Collection>, StoreError> {
        if !collection::valid_name(name) {
            return Err(StoreError::InvalidName(name.to_string()));
        }
        let mut open = self.open.write();
        let c = Arc::new(Collection::create(&self.dir_of(name), name, schema)?);
        open.insert(name.to_string(), c.clone());
        Ok(c)
    }

    /// The named collection, opening it if it is on disk but not yet open.
    pub fn get(&self, name: &str) -> Result<Arc<Collection>, StoreError> {
        if let Some(c) = self.open.read().get(name) {
            return Ok(c.clone());
        }
        if !collection::valid_name(name) {
            return Err(StoreError::NotFound(name.to_string()));
        }
        let dir = self.dir_of(name);
        if !dir.join("collection.json").exists() {
            return Err(StoreError::NotFound(name.to_string()));
        }
        let mut open = self.open.write();
        if let Some(c) = open.get(name) {
            return Ok(c.clone());
        }
        let c = Arc::new(Collection::open(&dir)?);
        open.insert(name.to_string(), c.clone());
        Ok(c)
    }

    /// Close a collection this database holds open (its directory stays); returns it.
    pub fn forget(&self, name: &str) -> Option<Arc<Collection>> {
        self.open.write().remove(name)
    }

    /// Names of every collection on disk.
    pub fn list(&self) -> Result<Vec<String>, StoreError> {
        let cdir = self.root.join("collections");
        let mut names: Vec<String> = fs::read_dir(&cdir)
            .map_err(|e| StoreError::io(&cdir, e))?
            .flatten()
            .filter(|e| e.path().join("collection.json").exists())
            .filter_map(|e| e.file_name().to_str().map(str::to_string))
            .collect();
        names.sort();
        Ok(names)
    }

    /// Open every collection on disk (the server does this at start so replay happens up front).
    pub fn open_all(&self) -> Result<Vec<Arc<Collection>>, StoreError> {
        self.list()?.iter().map(|n| self.get(n)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experience::parse_experience;
    use serde_json::json;

    fn exp(id: &str, speed: f64, preds: &[&str]) -> crate::experience::Experience {
        let control: Vec<f64> = (0..28).map(|i| speed + i as f64 * 0.01).collect();
        parse_experience(
            &json!({"id": id, "control": control, "predicates": preds, "payload": {"video_id": format!("v-{id}")}}),
            "",
            &Schema::builtin("bddx").unwrap(),
        )
        .unwrap()
    }

    #[test]
    fn upsert_delete_compact_and_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let db = Database::open(dir.path()).unwrap();
        let c = db.create("bx", Schema::builtin("bddx").unwrap()).unwrap();
        c.upsert(vec![exp("a", 1.0, &["StopSign"]), exp("b", 2.0, &[])])
            .unwrap();
        c.upsert(vec![exp("a", 3.0, &["HCSStop"])]).unwrap(); // idempotent overwrite
        assert_eq!(c.read().len(), 2);
        assert_eq!(c.get("a").unwrap().vectors["control"][0], 3.0);
        assert!(c.compact().unwrap());
        c.upsert(vec![exp("c", 4.0, &[])]).unwrap();
        assert_eq!(c.delete(&["b".into(), "zz".into()]).unwrap(), ["b"]);
        let before: Vec<_> = c.read().live().map(|(_, r)| r.to_experience()).collect();
        drop(c);
        drop(db);
        let db = Database::open(dir.path()).unwrap();
        let c = db.get("bx").unwrap();
        let after: Vec<_> = c.read().live().map(|(_, r)| r.to_experience()).collect();
        assert_eq!(before, after);
        assert_eq!(
            after.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(),
            ["a", "c"]
        );
        // Compact again: the delete of a segment row must survive as the segment's deleted list.
        assert!(c.compact().unwrap());
        drop(c);
        drop(db);
        let db = Database::open(dir.path()).unwrap();
        let c = db.get("bx").unwrap();
        assert!(c.get("b").is_none());
        assert_eq!(c.read().len(), 2);
        assert_eq!(c.stats().segments, 2);
    }

    #[test]
    fn automatic_compaction_keeps_everything() {
        let dir = tempfile::tempdir().unwrap();
        let db = Database::open(dir.path()).unwrap();
        db.create("bx", Schema::builtin("bddx").unwrap()).unwrap();
        drop(db);
        let mut c = Collection::open(&dir.path().join("collections/bx")).unwrap();
        c.set_compaction(3, u64::MAX);
        for i in 0..10 {
            c.upsert(vec![exp(&format!("e{i}"), i as f64, &[])])
                .unwrap();
        }
        assert!(c.stats().segments >= 3);
        assert_eq!(c.read().len(), 10);
        drop(c);
        let c = Collection::open(&dir.path().join("collections/bx")).unwrap();
        assert_eq!(c.read().len(), 10);
        assert_eq!(c.get("e7").unwrap().vectors["control"][0], 7.0);
    }

    #[test]
    fn a_second_opener_is_refused_and_names_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let db = Database::open(dir.path()).unwrap();
        db.create("bx", Schema::builtin("bddx").unwrap()).unwrap();
        assert!(matches!(
            Collection::open(&dir.path().join("collections/bx")),
            Err(StoreError::Locked(_))
        ));
        assert!(matches!(
            db.create("bad name", Schema::builtin("bddx").unwrap()),
            Err(StoreError::InvalidName(_))
        ));
        assert!(matches!(
            db.create("bx", Schema::builtin("bddx").unwrap()),
            Err(StoreError::Exists(_))
        ));
        assert!(matches!(db.get("nope"), Err(StoreError::NotFound(_))));
    }

    #[test]
    fn one_process_holds_a_data_directory() {
        let dir = tempfile::tempdir().unwrap();
        let db = Database::open(dir.path()).unwrap();
        match Database::open(dir.path()) {
            Err(StoreError::Locked(p)) => assert_eq!(p, dir.path()),
            other => panic!("second open must be refused, got {:?}", other.err()),
        }
        drop(db);
        Database::open(dir.path()).unwrap();
    }

    #[test]
    fn an_unfinished_create_is_removed_at_open() {
        let dir = tempfile::tempdir().unwrap();
        let stale = dir.path().join("collections/bx.creating/segments");
        fs::create_dir_all(&stale).unwrap();
        let db = Database::open(dir.path()).unwrap();
        assert!(!dir.path().join("collections/bx.creating").exists());
        db.create("bx", Schema::builtin("bddx").unwrap()).unwrap();
    }
}
