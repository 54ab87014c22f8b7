//! A collection stored in a Milvus cluster (crate `safeauto-milvus`), behind the same
//! [`Backend`](crate::backend::Backend) as the embedded store.
//!
//! - The collection still has its directory in the data directory: the schema, the lock, the
//!   trained models and `backend.json` (the Milvus address, the alias it is served under and the
//!   current generation with the embedder that made its vectors). No experience is stored there.
//! - A **generation** is one Milvus collection `<alias>_g<n>` holding every experience: its
//!   unified embedding (HNSW, inner product), predicate bits, the payload, the text, a scalar copy
//!   of the payload fields filters use (`video_id` for BDD-X) and the raw modalities, so it can
//!   be re-embedded. The alias points at the current generation.
//! - Embeddings come from the generation's embedder. The baseline's statistics are fitted on
//!   the first batch, refitted (a re-embedding) while the collection is small and drifts by more
//!   than the embedded backend's refit fraction, and otherwise frozen until `build-index` finds
//!   them drifted; `train` (activated) and `use-embedder` re-embed with the chosen embedder.
//! - Re-embedding is blue/green: a new generation is filled from the current one while writes go
//!   to both, indexed, then the alias and the service switch to it at once; queries never see a
//!   half re-embedded collection.
//!
//! The Milvus schema of a generation (one Milvus collection; `safeauto-milvus` owns it):
//!
//! | field | Milvus type | holds |
//! |---|---|---|
//! | `id` | VarChar(512), primary key, no auto-id | the experience id (upserts replace by it) |
//! | `embedding` | FloatVector(dim), HNSW, metric IP | the unified embedding of the generation's embedder |
//! | `predicates` | Array<Int16> | indices of the set predicate bits (`must_have` is `array_contains_all`) |
//! | `payload` | JSON | the payload |
//! | `text`, `has_text` | VarChar, Bool | the text, and whether there is one (2.3 has no nullable fields) |
//! | `lsn` | Int64 | this service's sequence number of the write |
//! | `s_<field>` | VarChar / Int64 / Double / Bool | copies of payload fields the filters use (`s_video_id`) |
//! | `raw_<modality>` | Array<Float> | the raw modalities (`raw_video`, `raw_control`), for re-embedding |
//!
//! Reads use the spec's consistency level: `session` (default) makes this process's
//! acknowledged writes visible to its next query; `strong` makes every process's visible (several
//! service replicas). A batch is validated whole before anything is sent; a batch that fails
//! half-way in Milvus is rolled back from its before image, or reported in doubt (503) with the
//! ids it touched when the rollback cannot be trusted; re-sending it is idempotent (upsert by id).
//!
//! See docs/scale-out.md for running against a cluster and sizing it.

mod bridge;
mod generations;
mod ops;
mod rows;

pub use ops::EXACT_EF;

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::Arc;

use parking_lot::{Mutex, ReentrantMutex, RwLock};
use serde::{Deserialize, Serialize};

use safeauto_milvus::{CollectionSpec, MilvusClient, MilvusError};
use safeauto_storage::{write_atomic, Database, FieldError, Schema, Store, StoreError};

use crate::backend_types::{is_generation_of, BackendSpec};
pub use crate::backend_types::{
    MilvusBackendError, MilvusIndexInfo, MilvusIndexSummary, MilvusInfo, MilvusSpec,
    ReadConsistency,
};
use crate::conventions::PayloadConventions;
use crate::embedder::{Embedder, EmbedderSpec};
use crate::error::CollectionError;
use crate::models;

/// The file in a collection's directory that says it lives in Milvus.
pub const BACKEND_FILE: &str = "backend.json";

/// The current generation as `backend.json` records it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct GenerationFile {
    number: u64,
    collection: String,
    spec: CollectionSpec,
    embedder: EmbedderSpec,
    fitted_rows: usize,
    /// The baseline is refitted automatically while the collection is small (until an index
    /// build, training or an explicit embedder choice freezes it).
    auto_refit: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct BackendFile {
    backend: BackendSpec,
    alias: String,
    generation: Option<GenerationFile>,
}

/// One Milvus collection holding every experience, and the embedder that made its vectors.
pub(crate) struct Generation {
    number: u64,
    coll: safeauto_milvus::RemoteCollection,
    embedder: Arc<dyn Embedder>,
    fitted_rows: usize,
    auto_refit: bool,
}

/// A re-embedding under way: writes go to its generation too.
struct Pending {
    generation: Arc<Generation>,
    /// Why a write could not be copied to it, if one could not.
    failed: Option<MilvusError>,
}

pub struct MilvusCollection {
    /// The local directory: schema, lock, models, `backend.json`; it holds no experiences.
    store: Arc<Store>,
    conventions: Arc<dyn PayloadConventions>,
    spec: MilvusSpec,
    alias: String,
    client: MilvusClient,
    current: RwLock<Option<Arc<Generation>>>,
    pending: Mutex<Option<Pending>>,
    /// Serialises writes and generation switches (Milvus batches are not isolated from each
    /// other); re-entrant because a write may trigger a refit that copies under the same lock.
    writes: ReentrantMutex<()>,
    /// Held by the one re-embedding that may run at a time.
    reembedding: AtomicBool,
    /// Log sequence numbers of this process's writes (stored per row).
    lsn: AtomicU64,
}

/// Whether a collection directory holds a Milvus-backed collection.
pub fn is_milvus_dir(dir: &Path) -> bool {
    dir.join(BACKEND_FILE).exists()
}

fn read_file(dir: &Path) -> Result<BackendFile, StoreError> {
    let p = dir.join(BACKEND_FILE);
    let bytes = std::fs::read(&p).map_err(|e| StoreError::io(&p, e))?;
    serde_json::from_slice(&bytes).map_err(|e| StoreError::Corrupt {
        path: p,
        reason: e.to_string(),
    })
}

/// A client that connects on first use (a service may start before Milvus does).
fn client(spec: &MilvusSpec) -> Result<MilvusClient, CollectionError> {
    let (url, cfg) = (spec.url.clone(), spec.client_config());
    let c =
        bridge::run(async move { MilvusClient::connect_lazy(&url, cfg) }).map_err(|e| match e {
            MilvusBackendError::Client(MilvusError::InvalidUrl { .. }) => CollectionError::Field(
                FieldError::new("invalid_value", "backend.url", e.to_string()),
            ),
            e => e.into(),
        })?;
    // Reads see what other processes wrote before this one's first write.
    c.sync_with_earlier_writes();
    Ok(c)
}

impl MilvusCollection {
    /// Create a Milvus-backed collection: check the cluster answers and the alias is free, then
    /// write the local directory. The first batch creates the first generation. Nothing is left
    /// behind when a step fails.
    pub fn create(
        db: &Database,
        name: &str,
        schema: Schema,
        spec: &MilvusSpec,
        conventions: Arc<dyn PayloadConventions>,
    ) -> Result<MilvusCollection, CollectionError> {
        spec.check()?;
        rows::check_schema(&schema, conventions.filter_fields())?;
        if !safeauto_storage::collection::valid_name(name) {
            return Err(StoreError::InvalidName(name.to_string()).into());
        }
        let alias = spec.new_alias(name)?;
        if db.list()?.iter().any(|n| n == name) {
            return Err(StoreError::Exists(name.to_string()).into());
        }
        let client = client(spec)?;
        let (c, a) = (client.clone(), alias.clone());
        if bridge::run(async move { c.exists(&a).await })? {
            return Err(MilvusBackendError::Taken {
                url: spec.url.clone(),
                name: alias,
            }
            .into());
        }
        let store = db.create(name, schema)?;
        let file = BackendFile {
            backend: BackendSpec::Milvus(spec.clone()),
            alias: alias.clone(),
            generation: None,
        };
        if let Err(e) = write_file(&store, &file) {
            // Without its backend file the directory would reopen as an embedded collection.
            let dir = store.dir().to_path_buf();
            db.forget(name);
            // The last handle goes, and the directory's lock with it.
            drop(store);
            let _ = std::fs::remove_dir_all(&dir);
            return Err(e.into());
        }
        tracing::info!(collection = name, url = %spec.url, %alias, "created a Milvus-backed collection");
        Ok(MilvusCollection::new(
            store,
            conventions,
            spec.clone(),
            alias,
            client,
            None,
        ))
    }

    /// Open a Milvus-backed collection from its directory. Makes no call to Milvus: a service
    /// starts while Milvus is down, and its requests get 503s until Milvus is back.
    pub fn open(
        store: Arc<Store>,
        conventions: Arc<dyn PayloadConventions>,
    ) -> Result<MilvusCollection, CollectionError> {
        let file = read_file(store.dir())?;
        let BackendSpec::Milvus(spec) = file.backend else {
            return Err(StoreError::Corrupt {
                path: store.dir().join(BACKEND_FILE),
                reason: "not a Milvus backend".into(),
            }
            .into());
        };
        let client = client(&spec)?;
        let current = match file.generation {
            None => None,
            Some(g) => {
                let embedder: Arc<dyn Embedder> = match g.embedder {
                    EmbedderSpec::Baseline { baseline } => Arc::new(baseline),
                    EmbedderSpec::Projector { model } => Arc::new(models::load(&store, &model)?),
                };
                Some(Arc::new(Generation {
                    number: g.number,
                    coll: client.collection(&g.collection, g.spec),
                    embedder,
                    fitted_rows: g.fitted_rows,
                    auto_refit: g.auto_refit,
                }))
            }
        };
        Ok(MilvusCollection::new(
            store,
            conventions,
            spec,
            file.alias,
            client,
            current,
        ))
    }

    fn new(
        store: Arc<Store>,
        conventions: Arc<dyn PayloadConventions>,
        spec: MilvusSpec,
        alias: String,
        client: MilvusClient,
        current: Option<Arc<Generation>>,
    ) -> MilvusCollection {
        MilvusCollection {
            store,
            conventions,
            spec,
            alias,
            client,
            current: RwLock::new(current),
            pending: Mutex::new(None),
            writes: ReentrantMutex::new(()),
            reembedding: AtomicBool::new(false),
            lsn: AtomicU64::new(0),
        }
    }

    pub fn spec(&self) -> &MilvusSpec {
        &self.spec
    }

    /// The alias the collection is served under.
    pub fn alias(&self) -> &str {
        &self.alias
    }

    /// The local directory's store (schema, lock, models, `backend.json`).
    pub(crate) fn store(&self) -> &Arc<Store> {
        &self.store
    }

    /// Remove what the collection holds in Milvus: the alias first (so no reader reaches a
    /// generation being dropped), then every generation (`{alias}_g{n}`). Missing ones are
    /// skipped, so a drop cut short by a crash finishes when it is asked again.
    pub(crate) fn drop_remote(&self) -> Result<(), CollectionError> {
        let _w = self.writes.lock();
        let (c, alias) = (self.client.clone(), self.alias.clone());
        bridge::run(async move {
            if c.exists(&alias).await? {
                c.drop_alias(&alias).await?;
            }
            for name in c.list_collections().await? {
                if is_generation_of(&name, &alias) {
                    c.drop_collection(&name).await?;
                }
            }
            Ok::<(), MilvusError>(())
        })?;
        *self.current.write() = None;
        *self.pending.lock() = None;
        tracing::info!(collection = %self.store.name, alias = %self.alias, "dropped its Milvus collections");
        Ok(())
    }

    pub(crate) fn current(&self) -> Option<Arc<Generation>> {
        self.current.read().clone()
    }

    /// Record `g` as the current generation in `backend.json`.
    fn persist(&self, g: &Generation) -> Result<(), StoreError> {
        write_file(
            &self.store,
            &BackendFile {
                backend: BackendSpec::Milvus(self.spec.clone()),
                alias: self.alias.clone(),
                generation: Some(GenerationFile {
                    number: g.number,
                    collection: g.coll.name().to_string(),
                    spec: g.coll.spec().clone(),
                    embedder: g.embedder.spec(),
                    fitted_rows: g.fitted_rows,
                    auto_refit: g.auto_refit,
                }),
            },
        )
    }
}

fn write_file(store: &Store, file: &BackendFile) -> Result<(), StoreError> {
    let bytes = serde_json::to_vec_pretty(file).map_err(|e| StoreError::encode(BACKEND_FILE, e))?;
    write_atomic(&store.dir().join(BACKEND_FILE), &bytes)
}
