//! Store aliases: other names for collections, kept in `<data>/aliases.json` and replaced
//! atomically, so moving an alias from one collection to another is one step for every reader.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use parking_lot::RwLock;

use crate::durable::write_atomic;
use crate::error::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum AliasError {
    #[error("invalid alias name {0:?}: use 1-64 characters of [A-Za-z0-9_-]")]
    InvalidName(String),
    #[error("no alias {0:?}")]
    NotFound(String),
    #[error("alias {0:?} would shadow the collection of that name")]
    ShadowsCollection(String),
    #[error("alias {alias:?} cannot point at {collection:?}: no such collection")]
    NoCollection { alias: String, collection: String },
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The alias table of a data directory.
pub struct Aliases {
    path: PathBuf,
    map: RwLock<BTreeMap<String, String>>,
}

impl Aliases {
    /// Read `<root>/aliases.json` (none yet: no aliases).
    pub(crate) fn load(root: &Path) -> Result<Aliases, StoreError> {
        let path = root.join("aliases.json");
        let map = match std::fs::read(&path) {
            Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| StoreError::Corrupt {
                path: path.clone(),
                reason: e.to_string(),
            })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => BTreeMap::new(),
            Err(e) => return Err(StoreError::io(&path, e)),
        };
        Ok(Aliases {
            path,
            map: RwLock::new(map),
        })
    }

    /// The collection an alias names.
    pub fn resolve(&self, alias: &str) -> Option<String> {
        self.map.read().get(alias).cloned()
    }

    /// Every alias and its collection, sorted by alias.
    pub fn list(&self) -> BTreeMap<String, String> {
        self.map.read().clone()
    }

    /// The aliases naming `collection`.
    pub fn pointing_at(&self, collection: &str) -> Vec<String> {
        self.map
            .read()
            .iter()
            .filter(|(_, c)| c.as_str() == collection)
            .map(|(a, _)| a.clone())
            .collect()
    }

    /// Apply `change` to a copy of the table, persist it, then make it current: readers see the
    /// old table or the new one, and a crash leaves the one on disk.
    pub(crate) fn update<T>(
        &self,
        change: impl FnOnce(&mut BTreeMap<String, String>) -> Result<T, AliasError>,
    ) -> Result<T, AliasError> {
        let mut map = self.map.write();
        let mut next = map.clone();
        let out = change(&mut next)?;
        let json =
            serde_json::to_vec_pretty(&next).map_err(|e| StoreError::encode("aliases", e))?;
        write_atomic(&self.path, &json)?;
        *map = next;
        Ok(out)
    }
}
