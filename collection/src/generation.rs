//! A collection's ANN index generation as the query engine uses it: the memory-mapped index
//! (crate `safeauto-index`), the frozen embedder its vectors were made with, the LSN it covers,
//! and the per-row state that filters need (predicate bits, tombstones, payload value lists).
//!
//! Rows ingested after the build (LSN > `build_lsn`) are the *unindexed tail*: the query engine
//! scans them exactly and merges them in, so a write is visible as soon as it is acknowledged.
//! An indexed row whose id was deleted or overwritten since the build is a tombstone.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parking_lot::Mutex;
use safeauto_index::{Index, IndexDir, IndexError, IndexParams, RowFilter};
use safeauto_storage::{write_atomic, State, Store, StoreError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::conventions::parse_payload;
use crate::embedder::{row_vectors, EmbedError, EmbedInput, Embedder, EmbedderSpec};
use crate::models::{self, ModelError};
use crate::search::payload_index::{IndexedField, PayloadIndexSpec};

/// Sidecar written next to each generation's index file.
const SIDECAR: &str = "safeauto.json";

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sidecar {
    pub build_lsn: u64,
    pub embedder: EmbedderSpec,
}

/// Why a generation could not be opened or built.
#[derive(Debug, thiserror::Error)]
pub enum GenerationError {
    #[error("index directory")]
    Dir(#[source] IndexError),
    #[error("the collection is empty: nothing to index")]
    Empty,
    #[error("embedding the rows to index")]
    Embed(#[source] EmbedError),
    #[error("building the index")]
    Build(#[source] IndexError),
    #[error("committing the index generation")]
    Commit(#[source] IndexError),
    #[error("sidecar {path} is unreadable")]
    Sidecar {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("sidecar {path} is not a valid sidecar")]
    SidecarFormat {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("the embedder of the generation")]
    Embedder(#[source] ModelError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Turn a stored embedder spec back into the embedder that made a generation's vectors.
pub fn resolve(spec: &EmbedderSpec, store: &Store) -> Result<Arc<dyn Embedder>, ModelError> {
    match spec {
        EmbedderSpec::Baseline { baseline } => Ok(Arc::new(baseline.clone())),
        EmbedderSpec::Projector { model } => Ok(Arc::new(models::load(store, model)?)),
    }
}

/// JSON value text -> index rows whose payload field has that value.
type RowsByValue = HashMap<String, Vec<u32>>;

struct Tombstones {
    deny: RowFilter,
    seen: u64,
}

pub struct Generation {
    pub index: Arc<Index>,
    pub number: u64,
    pub embedder: Arc<dyn Embedder>,
    pub build_lsn: u64,
    words: usize,
    preds: Vec<u64>,
    tomb: Mutex<Tombstones>,
    /// field -> JSON value text -> rows, built on first use of a field in `exclude_payload`.
    payload_rows: Mutex<HashMap<String, Arc<RowsByValue>>>,
    /// The collection's declared payload indexes, built over this generation's rows.
    payload_indexes: parking_lot::RwLock<HashMap<String, Arc<IndexedField>>>,
}

impl Generation {
    /// Attach an opened index to the collection's current state.
    pub fn attach(
        index: Arc<Index>,
        number: u64,
        sidecar: Sidecar,
        embedder: Arc<dyn Embedder>,
        s: &State,
        words: usize,
    ) -> Generation {
        let n = index.len();
        let mut preds = vec![0u64; n * words];
        let mut deny = RowFilter::all(n);
        for r in 0..n as u32 {
            let live = index
                .id(r)
                .and_then(|id| s.get(id))
                .filter(|row| row.lsn() <= sidecar.build_lsn);
            match live {
                Some(row) => {
                    let p = row.predicates();
                    let w = &mut preds[r as usize * words..(r as usize + 1) * words];
                    for (i, x) in w.iter_mut().enumerate() {
                        *x = p.get(i).copied().unwrap_or(0);
                    }
                }
                None => deny.deny(r),
            }
        }
        Generation {
            index,
            number,
            embedder,
            build_lsn: sidecar.build_lsn,
            words,
            preds,
            tomb: Mutex::new(Tombstones {
                deny,
                seen: s.change_pos(),
            }),
            payload_rows: Mutex::new(HashMap::new()),
            payload_indexes: parking_lot::RwLock::new(HashMap::new()),
        }
    }

    /// The payload index of `field` (dotted path) over this generation's rows, if built.
    pub fn payload_index(&self, field: &str) -> Option<Arc<IndexedField>> {
        self.payload_indexes.read().get(field).cloned()
    }

    /// Entries of each payload index built over this generation, by field.
    pub fn payload_index_entries(&self) -> HashMap<String, usize> {
        self.payload_indexes
            .read()
            .iter()
            .map(|(f, ix)| (f.clone(), ix.entries()))
            .collect()
    }

    /// Bring the generation's payload indexes in line with `specs`: build the missing ones (or
    /// those whose type changed) in one pass over the rows' payloads, drop the undeclared ones.
    pub fn sync_payload_indexes(&self, s: &State, specs: &[PayloadIndexSpec]) {
        let missing: Vec<&PayloadIndexSpec> = {
            let have = self.payload_indexes.read();
            specs
                .iter()
                .filter(|sp| have.get(&sp.field).is_none_or(|ix| ix.kind != sp.kind))
                .collect()
        };
        let mut built = Vec::with_capacity(missing.len());
        if !missing.is_empty() {
            // Rows overwritten or deleted since the build are tombstones: their payload now is
            // not the one the index row was built from, and they are never returned anyway.
            let payloads: Vec<(u32, crate::conventions::Payload)> = (0..self.index.len() as u32)
                .filter_map(|r| {
                    let row = self.index.id(r).and_then(|id| s.get(id))?;
                    (row.lsn() <= self.build_lsn).then(|| (r, parse_payload(row.payload())))
                })
                .collect();
            for sp in missing {
                let ix =
                    IndexedField::build(sp.kind, &sp.key(), payloads.iter().map(|(r, p)| (*r, p)));
                built.push((sp.field.clone(), Arc::new(ix)));
            }
        }
        let mut have = self.payload_indexes.write();
        have.retain(|f, _| specs.iter().any(|sp| sp.field == *f));
        have.extend(built);
    }

    /// Rows that may be returned given the store's current state (tombstones caught up).
    pub fn live_filter(&self, s: &State) -> RowFilter {
        let mut t = self.tomb.lock();
        if t.seen != s.change_pos() {
            match s.changes_since(t.seen) {
                Some(ids) => {
                    for id in ids {
                        if let Some(r) = self.index.row_of(id) {
                            t.deny.deny(r);
                        }
                    }
                }
                None => {
                    for r in 0..self.index.len() as u32 {
                        let live = self
                            .index
                            .id(r)
                            .and_then(|id| s.get(id))
                            .is_some_and(|row| row.lsn() <= self.build_lsn);
                        if !live {
                            t.deny.deny(r);
                        }
                    }
                }
            }
            t.seen = s.change_pos();
        }
        t.deny.clone()
    }

    /// Index rows tombstoned so far.
    pub fn tombstones(&self, s: &State) -> usize {
        let f = self.live_filter(s);
        f.len() - f.count()
    }

    pub fn has_predicates(&self, row: u32, must: &[u64]) -> bool {
        let w = &self.preds[row as usize * self.words..(row as usize + 1) * self.words];
        must.iter()
            .enumerate()
            .all(|(i, m)| w.get(i).copied().unwrap_or(0) & m == *m)
    }

    /// Rows whose payload field equals `value`.
    pub fn rows_with_payload(&self, s: &State, field: &str, value: &Value) -> Vec<u32> {
        let map = {
            let mut cache = self.payload_rows.lock();
            cache
                .entry(field.to_string())
                .or_insert_with(|| {
                    let mut m: HashMap<String, Vec<u32>> = HashMap::new();
                    for r in 0..self.index.len() as u32 {
                        if let Some(row) = self.index.id(r).and_then(|id| s.get(id)) {
                            if let Ok(Value::Object(o)) =
                                serde_json::from_str::<Value>(row.payload())
                            {
                                if let Some(v) = o.get(field) {
                                    m.entry(v.to_string()).or_default().push(r);
                                }
                            }
                        }
                    }
                    Arc::new(m)
                })
                .clone()
        };
        map.get(&value.to_string()).cloned().unwrap_or_default()
    }
}

pub fn index_root(store: &Store) -> PathBuf {
    store.dir().join("index")
}

/// What [`open`] found: the directory, its usable current generation, and why a current
/// generation was set aside instead (corrupt, truncated, an older format, an unreadable sidecar).
pub struct Opened {
    pub dir: IndexDir,
    pub generation: Option<Generation>,
    pub set_aside: Option<String>,
}

/// Open the collection's index directory and its current generation, if any. A generation that
/// cannot be used does not make the collection unavailable: it is set aside (queries scan
/// exactly) and reported, until the next build replaces it.
pub fn open(coll: &Store) -> Result<Opened, GenerationError> {
    let (dir, bad) = IndexDir::open_or_set_aside(index_root(coll)).map_err(GenerationError::Dir)?;
    let set_aside = |dir, why: String| {
        tracing::warn!(collection = %coll.name, %why, "index generation set aside; run build-index");
        Ok(Opened {
            dir,
            generation: None,
            set_aside: Some(why),
        })
    };
    if let Some(e) = bad {
        return set_aside(dir, e.to_string());
    }
    let Some(index) = dir.current() else {
        return Ok(Opened {
            dir,
            generation: None,
            set_aside: None,
        });
    };
    let number = dir.current_generation().unwrap_or(0);
    let sidecar = match read_sidecar(index.path()) {
        Ok(s) => s,
        Err(e) => return set_aside(dir, chain(&e)),
    };
    let embedder = match resolve(&sidecar.embedder, coll) {
        Ok(e) => e,
        Err(e) => {
            return set_aside(
                dir,
                format!("embedder of generation {number}: {}", chain(&e)),
            )
        }
    };
    let s = coll.read();
    let g = Generation::attach(
        index,
        number,
        sidecar,
        embedder,
        &s,
        coll.schema.predicate_words(),
    );
    drop(s);
    Ok(Opened {
        dir,
        generation: Some(g),
        set_aside: None,
    })
}

fn sidecar_path(index_file: &Path) -> PathBuf {
    index_file
        .parent()
        .map(|p| p.join(SIDECAR))
        .unwrap_or_else(|| PathBuf::from(SIDECAR))
}

pub(crate) fn read_sidecar(index_file: &Path) -> Result<Sidecar, GenerationError> {
    let path = sidecar_path(index_file);
    let bytes = std::fs::read(&path).map_err(|source| GenerationError::Sidecar {
        path: path.clone(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|source| GenerationError::SidecarFormat { path, source })
}

/// An error and its causes, joined: for reports that keep only text.
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        s.push_str(": ");
        s.push_str(&c.to_string());
        src = c.source();
    }
    s
}

/// What a build did.
#[derive(Debug, Clone, Serialize)]
pub struct BuildSummary {
    pub generation: u64,
    pub rows: usize,
    pub dim: usize,
    pub embedder: String,
    pub build_lsn: u64,
    pub embed_seconds: f64,
    pub report: safeauto_index::BuildReport,
}

/// Embed every live row with `embedder` and build a new generation. Queries and writes go on
/// meanwhile; rows written after the snapshot are the new generation's tail.
pub fn build(
    coll: &Store,
    dir: &IndexDir,
    embedder: Arc<dyn Embedder>,
    params: &IndexParams,
    progress: &mut dyn FnMut(safeauto_index::BuildProgress),
) -> Result<(Generation, BuildSummary), GenerationError> {
    let t0 = std::time::Instant::now();
    let (ids, vectors, build_lsn) = {
        let s = coll.read();
        let mut ids = Vec::with_capacity(s.len());
        let mut vectors = Vec::with_capacity(s.len() * embedder.dim());
        let rows: Vec<_> = s.live().collect();
        for chunk in rows.chunks(4096) {
            let vecs: Vec<Vec<Option<&[f32]>>> = chunk
                .iter()
                .map(|(_, r)| row_vectors(&coll.schema, r))
                .collect();
            let inputs: Vec<EmbedInput> = chunk
                .iter()
                .zip(&vecs)
                .map(|((_, r), v)| EmbedInput {
                    vectors: v,
                    predicates: Some(r.predicates()),
                })
                .collect();
            embedder
                .embed_into(&inputs, &mut vectors)
                .map_err(GenerationError::Embed)?;
            ids.extend(chunk.iter().map(|(_, r)| r.id().to_string()));
        }
        (ids, vectors, s.last_lsn)
    };
    if ids.is_empty() {
        return Err(GenerationError::Empty);
    }
    let embed_seconds = t0.elapsed().as_secs_f64();
    let gen = dir.begin().map_err(GenerationError::Dir)?;
    let report = safeauto_index::build(
        &gen.file(),
        &vectors,
        embedder.dim(),
        &ids,
        params,
        progress,
    )
    .map_err(GenerationError::Build)?;
    let sidecar = Sidecar {
        build_lsn,
        embedder: embedder.spec(),
    };
    let json = serde_json::to_vec_pretty(&sidecar)
        .map_err(|e| GenerationError::Store(StoreError::encode("index sidecar", e)))?;
    write_atomic(&sidecar_path(&gen.file()), &json)?;
    let number = gen.number();
    let index = dir.commit(gen).map_err(GenerationError::Commit)?;
    let s = coll.read();
    let g = Generation::attach(
        index,
        number,
        sidecar,
        embedder.clone(),
        &s,
        coll.schema.predicate_words(),
    );
    drop(s);
    let summary = BuildSummary {
        generation: number,
        rows: ids.len(),
        dim: embedder.dim(),
        embedder: embedder.name(),
        build_lsn,
        embed_seconds,
        report,
    };
    Ok((g, summary))
}
