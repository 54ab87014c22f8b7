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
            format!("{} experiences in one batch; the limit is {MAX_BATCH}", items.len()),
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
}

pub struct Service {
    pub db: Database,
    engines: RwLock<HashMap<String, Arc<QueryEngine>>>,
}

impl Service {
    /// Open a database directory and every collection in it (replaying their logs).
    pub fn open(dir: &Path) -> Result<Service, ServiceError> {
        let db = Database::open(dir)?;
        let mut engines = HashMap::new();
        for c in db.open_all()? {
            engines.insert(c.name.clone(), Arc::new(QueryEngine::new(c)));
        }
        Ok(Service {
            db,
            engines: RwLock::new(engines),
        })
    }

    pub fn create(&self, name: &str, schema: Schema) -> Result<Arc<QueryEngine>, ServiceError> {
        let c = self.db.create(name, schema)?;
        let e = Arc::new(QueryEngine::new(c));
        self.engines.write().insert(name.to_string(), e.clone());
        Ok(e)
    }

    pub fn engine(&self, name: &str) -> Result<Arc<QueryEngine>, ServiceError> {
        if let Some(e) = self.engines.read().get(name) {
            return Ok(e.clone());
        }
        let c = self.db.get(name)?;
        let mut engines = self.engines.write();
        Ok(engines
            .entry(name.to_string())
            .or_insert_with(|| Arc::new(QueryEngine::new(c)))
            .clone())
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
            embedder: e.embedder().map(|x| x.name()).unwrap_or_else(|_| "none".into()),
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
        let exp = e.coll.get(id).ok_or_else(|| ServiceError::ExperienceNotFound {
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

    pub fn compact(&self, name: &str) -> Result<bool, ServiceError> {
        Ok(self.engine(name)?.coll.compact()?)
    }
}
