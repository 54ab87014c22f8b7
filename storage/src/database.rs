//! The experience store: a database directory of collections, each with a write-ahead log and
//! immutable memory-mapped segments.
//!
//! On-disk layout:
//! ```text
//! <data>/collections/<name>/collection.json   name + schema
//!                           MANIFEST.json     live segments, current log, flushed LSN
//!                           wal-000001.log    the log since the last compaction
//!                           wal-000002.log    while a compaction of wal-000001 runs: the
//!                                             writes since it was sealed (see `collection`)
//!                           segments/seg-000001/...   column files (see `segment`)
//!                           LOCK              held by the process that has it open
//! <data>/LOCK                                 held by the process serving the directory
//! <data>/aliases.json                         alias -> collection
//! <data>/snapshots/<name>/<snapshot>.tar      snapshots (see `snapshot`), and `.json` listings
//! ```

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parking_lot::RwLock;

use crate::aliases::{AliasError, Aliases};
use crate::collection::{self, Store};
use crate::durable::fsync_dir;
use crate::error::StoreError;
use crate::schema::Schema;
use crate::snapshot::{self, RestoreLimits, SnapshotError, SnapshotManifest};

/// Suffixes of collection directories in passing: a create or restore not yet renamed into
/// place, a drop renamed aside but not yet removed. None is a valid name, so none ever opens.
const PASSING: [&str; 3] = ["creating", "restoring", "dropping"];

/// When a collection folds its memory tail into a segment: at `rows` live rows in the tail or
/// `wal_bytes` of log, whichever comes first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CompactionPolicy {
    pub rows: usize,
    pub wal_bytes: u64,
}

impl Default for CompactionPolicy {
    fn default() -> Self {
        CompactionPolicy {
            rows: collection::DEFAULT_COMPACT_ROWS,
            wal_bytes: collection::DEFAULT_COMPACT_WAL_BYTES,
        }
    }
}

/// A database directory: a set of collections opened on demand and kept open.
pub struct Database {
    root: PathBuf,
    open: RwLock<BTreeMap<String, Arc<Store>>>,
    aliases: Aliases,
    compaction: CompactionPolicy,
    // Held for the database's lifetime: one process serves a data directory (each collection
    // also has its own LOCK, for tools that open one collection).
    _lock: File,
}

impl Database {
    /// Open (creating if needed) a data directory and take its `LOCK`; a second opener, in this
    /// process or another, gets [`StoreError::Locked`]. Collections whose creation, restore or
    /// drop was cut short (`collections/<name>.creating`, `.restoring`, `.dropping`) are removed.
    pub fn open(root: &Path) -> Result<Database, StoreError> {
        Self::open_with(root, CompactionPolicy::default())
    }

    /// [`Database::open`] with every collection it opens or creates compacting by `compaction`.
    pub fn open_with(root: &Path, compaction: CompactionPolicy) -> Result<Database, StoreError> {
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
            if p.extension()
                .is_some_and(|x| PASSING.iter().any(|s| x == *s))
            {
                match fs::remove_dir_all(&p) {
                    Ok(()) => {
                        tracing::info!(path = %p.display(), "removed an unfinished create, restore or drop")
                    }
                    Err(e) => {
                        tracing::warn!(path = %p.display(), error = %e, "could not remove an unfinished create, restore or drop")
                    }
                }
            }
        }
        Ok(Database {
            root: root.to_path_buf(),
            open: RwLock::new(BTreeMap::new()),
            aliases: Aliases::load(root)?,
            compaction,
            _lock: lock,
        })
    }

    /// A collection opened from (or created in) its directory, with this database's compaction
    /// policy.
    fn hold(&self, mut c: Store) -> Arc<Store> {
        c.set_compaction(self.compaction.rows, self.compaction.wal_bytes);
        Arc::new(c)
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

    pub fn create(&self, name: &str, schema: Schema) -> Result<Arc<Store>, StoreError> {
        if !collection::valid_name(name) {
            return Err(StoreError::InvalidName(name.to_string()));
        }
        let mut open = self.open.write();
        if self.aliases.resolve(name).is_some() {
            return Err(StoreError::Exists(name.to_string()));
        }
        let c = self.hold(Store::create(&self.dir_of(name), name, schema)?);
        open.insert(name.to_string(), c.clone());
        Ok(c)
    }

    /// The named collection, opening it if it is on disk but not yet open.
    pub fn get(&self, name: &str) -> Result<Arc<Store>, StoreError> {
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
        let c = self.hold(Store::open(&dir)?);
        open.insert(name.to_string(), c.clone());
        Ok(c)
    }

    /// Close a collection this database holds open (its directory stays); returns it.
    pub fn forget(&self, name: &str) -> Option<Arc<Store>> {
        self.open.write().remove(name)
    }

    /// The alias table.
    pub fn aliases(&self) -> &Aliases {
        &self.aliases
    }

    /// Point `alias` at `collection` (creating or moving it); returns the collection it named
    /// before. An alias may not take a collection's name.
    pub fn put_alias(&self, alias: &str, collection: &str) -> Result<Option<String>, AliasError> {
        if !collection::valid_name(alias) {
            return Err(AliasError::InvalidName(alias.to_string()));
        }
        // Under the lock creates and drops take: the collection cannot vanish meanwhile.
        let _open = self.open.write();
        if self.dir_of(alias).exists() {
            return Err(AliasError::ShadowsCollection(alias.to_string()));
        }
        if !collection::valid_name(collection)
            || !self.dir_of(collection).join("collection.json").exists()
        {
            return Err(AliasError::NoCollection {
                alias: alias.to_string(),
                collection: collection.to_string(),
            });
        }
        self.aliases
            .update(|m| Ok(m.insert(alias.to_string(), collection.to_string())))
    }

    /// Remove an alias; returns the collection it named.
    pub fn delete_alias(&self, alias: &str) -> Result<String, AliasError> {
        self.aliases.update(|m| {
            m.remove(alias)
                .ok_or_else(|| AliasError::NotFound(alias.to_string()))
        })
    }

    /// Remove a collection's files. It must be closed (see [`Database::forget`]) and no alias
    /// may name it. The directory is first renamed aside (`<name>.dropping`, removed at the
    /// next open if a crash interrupts the removal), so a half-removed collection never opens.
    pub fn drop_collection(&self, name: &str) -> Result<(), DropError> {
        let open = self.open.write();
        if open.contains_key(name) {
            return Err(DropError::Open(name.to_string()));
        }
        let aliases = self.aliases.pointing_at(name);
        if !aliases.is_empty() {
            return Err(DropError::Aliased {
                collection: name.to_string(),
                aliases,
            });
        }
        let dir = self.dir_of(name);
        if !collection::valid_name(name) || !dir.join("collection.json").exists() {
            return Err(StoreError::NotFound(name.to_string()).into());
        }
        let aside = dir.with_extension("dropping");
        if aside.exists() {
            fs::remove_dir_all(&aside).map_err(|e| StoreError::io(&aside, e))?;
        }
        fs::rename(&dir, &aside).map_err(|e| StoreError::io(&dir, e))?;
        fsync_dir(&self.root.join("collections"))?;
        drop(open);
        // The collection is gone once renamed; a failure here leaves only a leftover.
        if let Err(e) = fs::remove_dir_all(&aside) {
            tracing::warn!(path = %aside.display(), error = %e, "dropped collection's files not all removed; the next open removes them");
        }
        tracing::info!(collection = name, "collection dropped");
        Ok(())
    }

    /// Restore a snapshot tar into a new collection `name`: extracted and verified beside the
    /// collections (`<name>.restoring`), renamed into place only once every member checks.
    pub fn restore(
        &self,
        name: &str,
        reader: impl std::io::Read,
        limits: RestoreLimits,
    ) -> Result<(Arc<Store>, SnapshotManifest), SnapshotError> {
        if !collection::valid_name(name) {
            return Err(StoreError::InvalidName(name.to_string()).into());
        }
        let dir = self.dir_of(name);
        if dir.exists() || self.aliases.resolve(name).is_some() {
            return Err(StoreError::Exists(name.to_string()).into());
        }
        let tmp = dir.with_extension("restoring");
        if tmp.exists() {
            return Err(SnapshotError::Exists(format!(
                "{name} (a restore is in progress)"
            )));
        }
        let manifest = snapshot::extract_verified(reader, &tmp, limits)?;
        let place = || -> Result<Arc<Store>, SnapshotError> {
            snapshot::rename_collection(&tmp, name)?;
            let mut open = self.open.write();
            if dir.exists() || self.aliases.resolve(name).is_some() {
                return Err(StoreError::Exists(name.to_string()).into());
            }
            fs::rename(&tmp, &dir).map_err(|e| StoreError::io(&dir, e))?;
            fsync_dir(&self.root.join("collections"))?;
            let c = self.hold(Store::open(&dir)?);
            open.insert(name.to_string(), c.clone());
            Ok(c)
        };
        match place() {
            Ok(c) => {
                tracing::info!(collection = name, from = %manifest.collection, lsn = manifest.lsn, "snapshot restored");
                Ok((c, manifest))
            }
            Err(e) => {
                let _ = fs::remove_dir_all(&tmp);
                Err(e)
            }
        }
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
    pub fn open_all(&self) -> Result<Vec<Arc<Store>>, StoreError> {
        self.list()?.iter().map(|n| self.get(n)).collect()
    }
}

/// Why a collection's files were not removed.
#[derive(Debug, thiserror::Error)]
pub enum DropError {
    #[error("collection {0:?} is still open")]
    Open(String),
    #[error(
        "collection {collection:?} is named by alias(es) {aliases:?}: move or delete them first"
    )]
    Aliased {
        collection: String,
        aliases: Vec<String>,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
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
        let mut c = Store::open(&dir.path().join("collections/bx")).unwrap();
        c.set_compaction(3, u64::MAX);
        for i in 0..10 {
            c.upsert(vec![exp(&format!("e{i}"), i as f64, &[])])
                .unwrap();
        }
        // Compactions run beside the writes; once the last one ends, three have committed.
        c.wait_for_compaction();
        assert!(c.stats().segments >= 3);
        assert_eq!(c.read().len(), 10);
        drop(c);
        let c = Store::open(&dir.path().join("collections/bx")).unwrap();
        assert_eq!(c.read().len(), 10);
        assert_eq!(c.get("e7").unwrap().vectors["control"][0], 7.0);
    }

    #[test]
    fn a_second_opener_is_refused_and_names_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let db = Database::open(dir.path()).unwrap();
        db.create("bx", Schema::builtin("bddx").unwrap()).unwrap();
        assert!(matches!(
            Store::open(&dir.path().join("collections/bx")),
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
    fn a_drop_cut_short_never_leaves_a_collection_that_opens() {
        let dir = tempfile::tempdir().unwrap();
        let db = Database::open(dir.path()).unwrap();
        let c = db.create("bx", Schema::builtin("bddx").unwrap()).unwrap();
        c.upsert(vec![exp("a", 1.0, &[])]).unwrap();
        drop(c);
        // Open collections are not removed.
        assert!(matches!(db.drop_collection("bx"), Err(DropError::Open(_))));
        db.forget("bx");
        db.put_alias("live", "bx").unwrap();
        match db.drop_collection("bx") {
            Err(DropError::Aliased { aliases, .. }) => assert_eq!(aliases, ["live"]),
            other => panic!("expected Aliased, got {other:?}"),
        }
        db.delete_alias("live").unwrap();
        db.drop_collection("bx").unwrap();
        assert!(matches!(db.get("bx"), Err(StoreError::NotFound(_))));
        assert!(matches!(
            db.drop_collection("bx"),
            Err(DropError::Store(StoreError::NotFound(_)))
        ));
        drop(db);
        // A crash after the rename aside, before the removal finished: the leftover is not a
        // collection, and the next open removes it.
        let aside = dir.path().join("collections/old.dropping/segments");
        fs::create_dir_all(&aside).unwrap();
        fs::write(
            dir.path().join("collections/old.dropping/collection.json"),
            b"{}",
        )
        .unwrap();
        let db = Database::open(dir.path()).unwrap();
        assert!(!dir.path().join("collections/old.dropping").exists());
        assert_eq!(db.list().unwrap(), Vec::<String>::new());
    }

    #[test]
    fn a_snapshot_cut_under_writes_restores_exactly_the_writes_up_to_its_lsn() {
        let dir = tempfile::tempdir().unwrap();
        let db = Arc::new(Database::open(dir.path()).unwrap());
        let c = db.create("bx", Schema::builtin("bddx").unwrap()).unwrap();
        c.upsert(
            (0..50)
                .map(|i| exp(&format!("s{i}"), i as f64, &[]))
                .collect(),
        )
        .unwrap();
        assert!(c.compact().unwrap());
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let writer = {
            let (c, stop) = (c.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut acked = Vec::new();
                let mut i = 0;
                while !stop.load(std::sync::atomic::Ordering::SeqCst) || i < 20 {
                    // New rows, and overwrites and deletes of older ones.
                    let batch = vec![
                        exp(&format!("w{i}"), i as f64, &["HCSStop"]),
                        exp(&format!("s{}", i % 50), 100.0 + i as f64, &[]),
                    ];
                    acked.push(c.upsert(batch).unwrap());
                    if i % 7 == 3 {
                        c.delete(&[format!("w{}", i - 1)]).unwrap();
                    }
                    i += 1;
                }
                acked
            })
        };
        while c.read().last_lsn < 10 {
            std::thread::yield_now();
        }
        let snaps = dir.path().join("snaps");
        let info = snapshot::create(&c, &snaps, "one", &|_| false).unwrap();
        stop.store(true, std::sync::atomic::Ordering::SeqCst);
        let acked = writer.join().unwrap();
        assert!(
            acked.iter().any(|&l| l > info.lsn),
            "writes went on after the cut"
        );

        let tar = fs::File::open(snaps.join("one.tar")).unwrap();
        let (copy, m) = db.restore("copy", tar, RestoreLimits::default()).unwrap();
        assert_eq!(m.lsn, info.lsn);
        assert_eq!(copy.name, "copy");
        assert_eq!(copy.read().last_lsn, info.lsn);
        let now: BTreeMap<String, (u64, crate::experience::Experience)> = c
            .read()
            .live()
            .map(|(_, r)| (r.id().to_string(), (r.lsn(), r.to_experience())))
            .collect();
        let restored: BTreeMap<String, (u64, crate::experience::Experience)> = copy
            .read()
            .live()
            .map(|(_, r)| (r.id().to_string(), (r.lsn(), r.to_experience())))
            .collect();
        // Every row written at or before the cut and not changed since is there, identical;
        // nothing written after the cut is.
        for (id, (lsn, e)) in &now {
            if *lsn <= info.lsn {
                assert_eq!(restored.get(id), Some(&(*lsn, e.clone())), "{id}");
            }
        }
        assert!(restored.values().all(|(lsn, _)| *lsn <= info.lsn));
        let batches_in = acked.iter().filter(|&&l| l <= info.lsn).count();
        for i in 0..acked.len() {
            let deleted_before_cut =
                (0..acked.len()).any(|j| j % 7 == 3 && j - 1 == i && acked[j] < info.lsn);
            let present = restored.contains_key(&format!("w{i}"));
            assert_eq!(present, i < batches_in && !deleted_before_cut, "w{i}");
        }
        // Reopened from disk, the restored collection is the same.
        drop(copy);
        db.forget("copy");
        let again = db.get("copy").unwrap();
        assert_eq!(again.read().len(), restored.len());
    }

    #[test]
    fn aliases_persist_and_never_shadow_collections() {
        let dir = tempfile::tempdir().unwrap();
        let db = Database::open(dir.path()).unwrap();
        db.create("a", Schema::builtin("bddx").unwrap()).unwrap();
        db.create("b", Schema::builtin("bddx").unwrap()).unwrap();
        assert_eq!(db.put_alias("live", "a").unwrap(), None);
        assert_eq!(db.put_alias("live", "b").unwrap(), Some("a".into()));
        assert!(matches!(
            db.put_alias("a", "b"),
            Err(AliasError::ShadowsCollection(_))
        ));
        assert!(matches!(
            db.put_alias("x", "nope"),
            Err(AliasError::NoCollection { .. })
        ));
        assert!(matches!(
            db.put_alias("../x", "a"),
            Err(AliasError::InvalidName(_))
        ));
        assert!(matches!(
            db.create("live", Schema::builtin("bddx").unwrap()),
            Err(StoreError::Exists(_))
        ));
        drop(db);
        let db = Database::open(dir.path()).unwrap();
        assert_eq!(db.aliases().resolve("live").as_deref(), Some("b"));
        assert_eq!(db.delete_alias("live").unwrap(), "b");
        assert!(matches!(
            db.delete_alias("live"),
            Err(AliasError::NotFound(_))
        ));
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
