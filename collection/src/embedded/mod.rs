//! One collection as the database serves it: the store (log + segments), its embedder, its
//! current index generation and the embedding cache that queries scan.
//!
//! Concerns live in their own files, each an `impl Collection` block: [`point_ops`] (writes and
//! reads by id), [`read_ops`] (reads by many ids and by filter, scroll, count, delete by
//! filter), [`search`](self::search) (queries), [`index_ops`] (index generations),
//! [`model_ops`] (training and the embedder choice) and [`info`] (what the collection reports).

mod filter_rows;
mod index_ops;
mod info;
mod model_ops;
mod payload_index_ops;
mod point_ops;
mod read_ops;
mod search;
mod snapshot_ops;

use std::sync::Arc;

use arc_swap::ArcSwapOption;
use parking_lot::{RwLock, RwLockReadGuard, RwLockWriteGuard};

use safeauto_index::IndexDir;
use safeauto_storage::{Schema, State, Store};

use crate::conventions::PayloadConventions;
use crate::embedder::{Baseline, EmbedError, Embedder};
use crate::error::CollectionError;
use crate::generation::{self, Generation};
use crate::models;
use crate::search::cache::Cache;

pub use info::{CollectionInfo, IndexInfo};
pub use payload_index_ops::PayloadIndexInfo;
pub use read_ops::{DeleteSelector, GetMany, Projection, ScrollPage, ScrollRequest};

pub struct Collection {
    store: Arc<Store>,
    conventions: Arc<dyn PayloadConventions>,
    cache: RwLock<Cache>,
    generation: ArcSwapOption<Generation>,
    index_dir: IndexDir,
    /// A fixed embedder (a trained projector) chosen for this collection, if any.
    model: RwLock<Option<Arc<dyn Embedder>>>,
    /// Why the on-disk generation was unusable at open; cleared by the next install.
    set_aside: RwLock<Option<String>>,
    /// Live ids in order, for scrolls.
    id_order: RwLock<read_ops::IdOrder>,
    /// The payload indexes the collection declares (kept in its directory).
    payload_indexes: RwLock<Vec<crate::search::payload_index::PayloadIndexSpec>>,
}

impl Collection {
    /// Wrap an open store: its index generation (set aside if unusable) and its chosen model.
    pub fn open(
        store: Arc<Store>,
        conventions: Arc<dyn PayloadConventions>,
    ) -> Result<Collection, CollectionError> {
        let generation::Opened {
            dir,
            generation,
            set_aside,
        } = generation::open(&store)?;
        let model = models::current(&store)?;
        let payload_indexes = crate::search::payload_index::load(store.dir())?;
        let c = Collection {
            store,
            conventions,
            cache: RwLock::new(Cache::empty()),
            generation: ArcSwapOption::empty(),
            index_dir: dir,
            model: RwLock::new(None),
            set_aside: RwLock::new(None),
            id_order: RwLock::new(Default::default()),
            payload_indexes: RwLock::new(payload_indexes),
        };
        if let Some(g) = generation {
            c.install(g);
        }
        *c.set_aside.write() = set_aside;
        // Reconcile the generation with the chosen embedder (a generation built with another one
        // is set aside until the next build).
        c.set_embedder(model.map(|m| Arc::new(m) as Arc<dyn Embedder>));
        Ok(c)
    }

    pub fn name(&self) -> &str {
        &self.store.name
    }

    pub fn schema(&self) -> &Arc<Schema> {
        &self.store.schema
    }

    /// The store underneath (log, segments, rows).
    pub fn store(&self) -> &Arc<Store> {
        &self.store
    }

    pub fn conventions(&self) -> &dyn PayloadConventions {
        self.conventions.as_ref()
    }

    /// Use a fixed embedder (a trained projector) instead of the refitting baseline, or go back
    /// to the baseline with `None`. Queries use it at once: an index generation built with another
    /// embedder is set aside (kept on disk) and queries scan exactly until the next build.
    pub fn set_embedder(&self, e: Option<Arc<dyn Embedder>>) {
        *self.model.write() = e.clone();
        if let Some(g) = self.generation() {
            let same = match &e {
                Some(m) => m.name() == g.embedder.name(),
                None => g.embedder.name() == "baseline",
            };
            if same {
                return;
            }
            self.generation.store(None);
        }
        let mut c = self.cache.write();
        *c = Cache::empty();
        c.refit = e.is_none();
        c.embedder = e;
    }

    /// The embedder chosen for new index builds: the model if set, else a fresh baseline fit.
    pub fn embedder_for_build(&self) -> Arc<dyn Embedder> {
        if let Some(m) = self.model.read().clone() {
            return m;
        }
        let s = self.store.read();
        Arc::new(Baseline::fit_live(&self.store.schema, &s))
    }

    /// The current index generation, if any.
    pub fn generation(&self) -> Option<Arc<Generation>> {
        self.generation.load_full()
    }

    /// Make a generation current: queries embed with its embedder and scan only its tail.
    pub(crate) fn install(&self, g: Generation) {
        g.sync_payload_indexes(&self.store.read(), &self.payload_indexes.read());
        let g = Arc::new(g);
        let mut c = self.cache.write();
        *c = Cache::empty();
        c.refit = false;
        c.embedder = Some(g.embedder.clone());
        c.min_lsn = g.build_lsn;
        self.generation.store(Some(g));
        drop(c);
        *self.set_aside.write() = None;
    }

    /// The embedding cache, brought up to date with the store's state `s`.
    pub(crate) fn cache_for(&self, s: &State) -> Result<RwLockReadGuard<'_, Cache>, EmbedError> {
        let specs = self.payload_indexes.read().clone();
        {
            let c = self.cache.read();
            if c.fresh(s, &specs) {
                return Ok(c);
            }
        }
        let mut c = self.cache.write();
        if !c.fresh(s, &specs) {
            c.refresh(&self.store.schema, s, &specs)?;
        }
        Ok(RwLockWriteGuard::downgrade(c))
    }

    /// The embedder queries use now (fitting the baseline if needed); `None` for a collection
    /// with no rows to fit it on.
    pub fn embedder(&self) -> Result<Option<Arc<dyn Embedder>>, EmbedError> {
        let s = self.store.read();
        let c = self.cache_for(&s)?;
        Ok(c.embedder.clone())
    }
}
