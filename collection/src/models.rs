//! Trained projector models inside a collection, and which embedder queries use.
//!
//! Layout: `<collection>/models/<id>/` (`model.safetensors` + `projector.json`, written by the
//! embed crate) and `<collection>/models/CURRENT` naming the model queries use (absent or
//! `baseline`: the baseline embedder).

use std::path::PathBuf;

use safeauto_embed::Projector;
use safeauto_storage::{collection::valid_name, write_atomic, Store, StoreError};

use crate::embedder::ProjectorEmbedder;

/// Why a model could not be found, read or written.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("invalid model id {0:?}: use 1-64 characters of [A-Za-z0-9_-]")]
    InvalidId(String),
    #[error("collection {collection:?} has no model {id:?}")]
    Unknown { collection: String, id: String },
    #[error("model {id:?} could not be loaded")]
    Load {
        id: String,
        #[source]
        source: safeauto_embed::EmbedError,
    },
    #[error("model {id:?} could not be saved")]
    Save {
        id: String,
        #[source]
        source: safeauto_embed::EmbedError,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
}

fn models_dir(store: &Store) -> PathBuf {
    store.dir().join("models")
}

/// Load a model of the collection by id.
pub fn load(store: &Store, id: &str) -> Result<ProjectorEmbedder, ModelError> {
    if !valid_name(id) {
        return Err(ModelError::InvalidId(id.to_string()));
    }
    let dir = models_dir(store).join(id);
    if !dir.exists() {
        return Err(ModelError::Unknown {
            collection: store.name.clone(),
            id: id.to_string(),
        });
    }
    let model = Projector::load(&dir).map_err(|source| ModelError::Load {
        id: id.to_string(),
        source,
    })?;
    Ok(ProjectorEmbedder::new(id.to_string(), model, &store.schema))
}

/// Save a freshly trained model under `id`.
pub fn save(store: &Store, id: &str, model: &Projector) -> Result<(), ModelError> {
    model
        .save(&models_dir(store).join(id))
        .map_err(|source| ModelError::Save {
            id: id.to_string(),
            source,
        })
}

/// The model named by `models/CURRENT`, if any.
pub fn current(store: &Store) -> Result<Option<ProjectorEmbedder>, ModelError> {
    let p = models_dir(store).join("CURRENT");
    match std::fs::read_to_string(&p) {
        Ok(s) if s.trim() != "baseline" && !s.trim().is_empty() => load(store, s.trim()).map(Some),
        _ => Ok(None),
    }
}

/// Make `id` (or `baseline`) the collection's current embedder on disk.
pub fn set_current(store: &Store, id: &str) -> Result<(), ModelError> {
    let dir = models_dir(store);
    std::fs::create_dir_all(&dir).map_err(|e| StoreError::io(&dir, e))?;
    write_atomic(&dir.join("CURRENT"), id.as_bytes())?;
    Ok(())
}

/// Model ids present in the collection.
pub fn list(store: &Store) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(models_dir(store))
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .collect();
    v.sort();
    v
}

/// A new model id: `m` + the time in milliseconds.
pub fn new_id() -> String {
    format!(
        "m{}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis())
            .unwrap_or(0)
    )
}
