//! The service layer: the operations the REST API and the CLI share, over a [`Database`].
//!
//! Handlers and commands stay thin: they parse transport details (HTTP bodies, CLI flags) and
//! call into here.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use parking_lot::RwLock;
use serde::Serialize;
use serde_json::Value;

use crate::embedder::Embedder;
use crate::experience::{parse_experience, Experience, FieldError};
use crate::query::{Query, QueryEngine, QueryError, QueryResult};
use crate::schema::{Schema, SchemaError};
use crate::store::{CollectionStats, Database, StoreError};

/// Most experiences accepted in one batch.
pub const MAX_BATCH: usize = 200_000;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error(transparent)]
    Schema(#[from] SchemaError),
    #[error(transparent)]
    Query(#[from] QueryError),
    #[error("experience {id:?} not found in collection {collection:?}")]
    ExperienceNotFound { collection: String, id: String },
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    Internal(String),
}

/// Validate a batch: every item or nothing. Errors name the item index and field.
pub fn parse_batch(items: &[Value], schema: &Schema) -> Result<Vec<Experience>, FieldError> {
    if items.len() > MAX_BATCH {
        return Err(FieldError::new(
            "batch_too_large",
            "experiences",
            format!(
                "{} experiences in one batch; the limit is {MAX_BATCH}",
                items.len()
            ),
        ));
    }
    items
        .iter()
        .enumerate()
        .map(|(i, v)| parse_experience(v, &format!("experiences[{i}]"), schema))
        .collect()
}

#[derive(Debug, Clone, Serialize)]
pub struct CollectionInfo {
    pub name: String,
    pub schema: Schema,
    #[serde(flatten)]
    pub stats: CollectionStats,
    pub embedder: String,
    /// The current index generation, if one was built.
    pub index: Option<IndexInfo>,
    /// Why the collection's index generation could not be used (corrupt, truncated, an older
    /// format), if so: queries scan exactly until the next `build-index`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub index_set_aside: Option<String>,
    /// Live rows not in the index generation (scanned exactly by every query).
    pub unindexed: usize,
    /// Trained projector models of the collection.
    pub models: Vec<String>,
}

/// What `GET /v1/collections/{c}` says about the index generation.
#[derive(Debug, Clone, Serialize)]
pub struct IndexInfo {
    pub generation: u64,
    pub rows: usize,
    pub dim: usize,
    pub file_bytes: u64,
    pub embedder: String,
    pub build_lsn: u64,
    pub tombstones: usize,
    pub meta: safeauto_index::IndexMeta,
}

pub struct Service {
    pub db: Database,
    engines: RwLock<HashMap<String, Arc<QueryEngine>>>,
    /// Index directories, one per collection (opened with the engine).
    index_dirs: RwLock<HashMap<String, Arc<safeauto_index::IndexDir>>>,
    pub jobs: crate::jobs::Jobs,
}

impl Service {
    /// Open a database directory and every collection in it (replaying their logs).
    pub fn open(dir: &Path) -> Result<Service, ServiceError> {
        let db = Database::open(dir)?;
        let svc = Service {
            db,
            engines: RwLock::new(HashMap::new()),
            index_dirs: RwLock::new(HashMap::new()),
            jobs: crate::jobs::Jobs::default(),
        };
        for c in svc.db.open_all()? {
            svc.attach(c)?;
        }
        Ok(svc)
    }

    /// Wrap an open collection in a query engine with its index generation.
    fn attach(&self, c: Arc<crate::store::Collection>) -> Result<Arc<QueryEngine>, ServiceError> {
        let name = c.name.clone();
        let crate::ann::Opened {
            dir,
            generation,
            set_aside,
        } = crate::ann::open(&c)?;
        let model = crate::projector::current(&c)?;
        let e = Arc::new(QueryEngine::new(c));
        if let Some(g) = generation {
            e.install(g);
        }
        e.note_index_set_aside(set_aside);
        // Reconcile the generation with the chosen embedder (a generation built with another one
        // is set aside until the next build).
        e.set_embedder(model.map(|m| Arc::new(m) as Arc<dyn Embedder>));
        self.index_dirs.write().insert(name.clone(), Arc::new(dir));
        self.engines.write().insert(name, e.clone());
        Ok(e)
    }

    pub fn create(&self, name: &str, schema: Schema) -> Result<Arc<QueryEngine>, ServiceError> {
        let c = self.db.create(name, schema)?;
        self.attach(c)
    }

    pub fn engine(&self, name: &str) -> Result<Arc<QueryEngine>, ServiceError> {
        if let Some(e) = self.engines.read().get(name) {
            return Ok(e.clone());
        }
        let c = self.db.get(name)?;
        if let Some(e) = self.engines.read().get(name) {
            return Ok(e.clone());
        }
        self.attach(c)
    }

    /// Build a new index generation of a collection and make it current.
    pub fn build_index(
        &self,
        name: &str,
        params: &safeauto_index::IndexParams,
        progress: &mut dyn FnMut(safeauto_index::BuildProgress),
    ) -> Result<crate::ann::BuildSummary, ServiceError> {
        let e = self.engine(name)?;
        let dir =
            self.index_dirs.read().get(name).cloned().ok_or_else(|| {
                ServiceError::Internal(format!("no index directory for {name:?}"))
            })?;
        let (g, summary) =
            crate::ann::build(&e.coll, &dir, e.embedder_for_build(), params, progress)?;
        e.install(g);
        // The retired generation goes as soon as the last query holding it finishes.
        dir.gc();
        Ok(summary)
    }

    /// Train a projector on the collection (see [`crate::projector::train`]); with
    /// `req.activate` it becomes the embedder queries use.
    pub fn train(
        &self,
        name: &str,
        req: &crate::projector::TrainRequest,
        progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
        cancel: &std::sync::atomic::AtomicBool,
    ) -> Result<crate::projector::TrainOutcome, ServiceError> {
        let e = self.engine(name)?;
        crate::projector::precheck(&e.coll, req)?;
        let (model, outcome) = crate::projector::train(&e.coll, req, progress, cancel)?;
        if req.activate {
            e.set_embedder(Some(Arc::new(model)));
        }
        Ok(outcome)
    }

    /// Validate a training request against the collection without training.
    pub fn precheck_train(
        &self,
        name: &str,
        req: &crate::projector::TrainRequest,
    ) -> Result<(), ServiceError> {
        crate::projector::precheck(&self.engine(name)?.coll, req)
    }

    /// Choose the embedder queries use: `baseline` or a model id of the collection.
    pub fn use_embedder(&self, name: &str, model: &str) -> Result<String, ServiceError> {
        let e = self.engine(name)?;
        if model == "baseline" {
            crate::projector::set_current(&e.coll, "baseline")?;
            e.set_embedder(None);
            return Ok("baseline".into());
        }
        let m = crate::projector::load(&e.coll, model)?;
        crate::projector::set_current(&e.coll, model)?;
        let n = Embedder::name(&m);
        e.set_embedder(Some(Arc::new(m)));
        Ok(n)
    }

    /// Remove retired index generations that no query holds any more; returns how many.
    pub fn gc_indexes(&self) -> usize {
        self.index_dirs.read().values().map(|d| d.gc()).sum()
    }

    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.engines.read().keys().cloned().collect();
        v.sort();
        v
    }

    pub fn info(&self, name: &str) -> Result<CollectionInfo, ServiceError> {
        let e = self.engine(name)?;
        Ok(CollectionInfo {
            name: e.coll.name.clone(),
            schema: (*e.coll.schema).clone(),
            stats: e.coll.stats(),
            embedder: e
                .embedder()
                .map(|x| x.name())
                .unwrap_or_else(|_| "none".into()),
            index: e.generation().map(|g| IndexInfo {
                generation: g.number,
                rows: g.index.len(),
                dim: g.index.dim(),
                file_bytes: g.index.file_bytes(),
                embedder: g.embedder.name(),
                build_lsn: g.build_lsn,
                tombstones: g.tombstones(&e.coll.read()),
                meta: g.index.meta().clone(),
            }),
            index_set_aside: e.index_set_aside(),
            unindexed: e.unindexed_rows(),
            models: crate::projector::list(&e.coll),
        })
    }

    /// Validate and durably store a batch; returns the number accepted.
    pub fn ingest(&self, name: &str, items: &[Value]) -> Result<usize, ServiceError> {
        let e = self.engine(name)?;
        let batch = parse_batch(items, &e.coll.schema)?;
        let n = batch.len();
        e.coll.upsert(batch)?;
        Ok(n)
    }

    pub fn get(&self, name: &str, id: &str) -> Result<Value, ServiceError> {
        let e = self.engine(name)?;
        let exp = e
            .coll
            .get(id)
            .ok_or_else(|| ServiceError::ExperienceNotFound {
                collection: name.to_string(),
                id: id.to_string(),
            })?;
        Ok(exp.to_json(&e.coll.schema))
    }

    pub fn delete(&self, name: &str, id: &str) -> Result<(), ServiceError> {
        let e = self.engine(name)?;
        if e.coll.delete(&[id.to_string()])?.is_empty() {
            return Err(ServiceError::ExperienceNotFound {
                collection: name.to_string(),
                id: id.to_string(),
            });
        }
        Ok(())
    }

    pub fn query(&self, name: &str, body: &Value) -> Result<QueryResult, ServiceError> {
        let e = self.engine(name)?;
        let q = Query::parse(body, &e.coll.schema)?;
        Ok(e.query(&q)?)
    }

    /// Several queries at once (`{"queries": [...]}`); errors name `queries[i].field`.
    pub fn query_batch(
        &self,
        name: &str,
        bodies: &[Value],
    ) -> Result<Vec<QueryResult>, ServiceError> {
        let e = self.engine(name)?;
        let qs: Vec<Query> = bodies
            .iter()
            .enumerate()
            .map(|(i, b)| {
                Query::parse(b, &e.coll.schema).map_err(|mut f| {
                    f.field = if f.field == "$" {
                        format!("queries[{i}]")
                    } else {
                        format!("queries[{i}].{}", f.field)
                    };
                    f
                })
            })
            .collect::<Result<_, _>>()?;
        Ok(e.query_batch(&qs)?)
    }

    pub fn compact(&self, name: &str) -> Result<bool, ServiceError> {
        Ok(self.engine(name)?.coll.compact()?)
    }
}

/// Index build parameters from a JSON body (`POST /v1/collections/{c}/index`).
pub fn parse_index_params(v: &Value) -> Result<safeauto_index::IndexParams, FieldError> {
    let mut p = safeauto_index::IndexParams::default();
    let Some(obj) = v.as_object() else {
        return Ok(p);
    };
    for (k, val) in obj {
        let int = |lo: u64, hi: u64| -> Result<usize, FieldError> {
            match val.as_u64() {
                Some(n) if (lo..=hi).contains(&n) => Ok(n as usize),
                _ => Err(FieldError::new(
                    "invalid_value",
                    k.clone(),
                    format!("expected an integer in {lo}..={hi}, got {val}"),
                )),
            }
        };
        match k.as_str() {
            "m" => p.m = int(2, 64)?,
            "ef_construction" => p.ef_construction = int(1, 4096)?,
            "threads" => p.threads = int(0, 256)?,
            "seed" => p.seed = int(0, u64::MAX)? as u64,
            "quantization" => {
                p.quantization = match val.as_str() {
                    Some("none") => safeauto_index::Quantization::None,
                    Some("f16") => safeauto_index::Quantization::F16,
                    Some("i8") => safeauto_index::Quantization::I8,
                    _ => {
                        return Err(FieldError::new(
                            "invalid_value",
                            "quantization",
                            "one of \"none\", \"f16\", \"i8\"",
                        ))
                    }
                }
            }
            _ => {
                return Err(FieldError::new(
                    "unknown_field",
                    k.clone(),
                    "unknown index parameter",
                ))
            }
        }
    }
    Ok(p)
}
