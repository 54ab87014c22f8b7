//! Index generations: build, install, set aside, collect.

use safeauto_index::{BuildProgress, IndexParams};

use super::Collection;
use crate::error::CollectionError;
use crate::generation::{self, BuildSummary};

impl Collection {
    /// Build a new index generation of the collection and make it current. Queries and writes
    /// go on meanwhile; rows written after the build's snapshot are the new generation's tail.
    pub fn build_index(
        &self,
        params: &IndexParams,
        progress: &mut dyn FnMut(BuildProgress),
    ) -> Result<BuildSummary, CollectionError> {
        let (g, summary) = generation::build(
            &self.store,
            &self.index_dir,
            self.embedder_for_build(),
            params,
            progress,
        )?;
        self.install(g);
        // The retired generation goes as soon as the last query holding it finishes.
        self.index_dir.gc();
        Ok(summary)
    }

    /// Remove retired index generations that no query holds any more; returns how many.
    pub fn gc_indexes(&self) -> usize {
        self.index_dir.gc()
    }

    /// Why the collection's index generation could not be used, if so (queries then scan
    /// exactly until the next build).
    pub fn index_set_aside(&self) -> Option<String> {
        self.set_aside.read().clone()
    }

    /// Live rows written after the current generation's build (all rows without one).
    pub fn unindexed_rows(&self) -> usize {
        let s = self.store.read();
        match self.generation() {
            Some(g) => s.live().filter(|(_, r)| r.lsn() > g.build_lsn).count(),
            None => s.len(),
        }
    }
}
