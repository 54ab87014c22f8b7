//! Generations of a Milvus-backed collection: the first one, blue/green re-embedding into the
//! next one, index builds, training and the embedder choice.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use safeauto_index::{BuildProgress, IndexParams, Phase};
use safeauto_milvus::{Expr, HnswParams};
use safeauto_storage::{Experience, RowRef};

use super::bridge::run;
use super::rows::{self, STORED};
use super::{Generation, MilvusBackendError, MilvusCollection, MilvusIndexSummary, Pending};
use crate::backend::Backend;
use crate::embedder::Embedder;
use crate::error::CollectionError;
use crate::models;
use crate::search::REFIT_FRACTION;
use crate::train::{self, TrainOutcome, TrainRequest};

/// Rows per page when copying a generation or reading a sample.
const PAGE: usize = 1_000;
/// Most rows read to fit the baseline or train a projector (the first ones in id order).
pub const SAMPLE_ROWS: usize = 200_000;
/// Up to this many experiences, a baseline whose statistics drifted past [`REFIT_FRACTION`] is
/// refitted (re-embedded) as the write that drifted it returns, as the embedded store refits
/// at its next query; larger collections wait for `build-index`.
pub const AUTO_REFIT_ROWS: usize = 2_000;

/// Whether a collection of `n` rows has drifted from a fit on `fitted` rows.
pub(crate) fn drifted(n: usize, fitted: usize) -> bool {
    fitted == 0 || (n as f64 - fitted as f64).abs() > REFIT_FRACTION * fitted as f64
}

/// Holds the right to re-embed; released on drop.
struct Claim<'a>(&'a AtomicBool);

impl Drop for Claim<'_> {
    fn drop(&mut self) {
        self.0.store(false, Ordering::Release);
    }
}

impl MilvusCollection {
    pub(crate) fn count_of(&self, g: &Generation) -> Result<usize, CollectionError> {
        let c = g.coll.clone();
        Ok(run(async move { c.count(&Expr::All).await })? as usize)
    }

    /// Create generation `number` (dropping what a failed earlier attempt left under its name),
    /// with its index, loaded.
    fn create_generation(
        &self,
        number: u64,
        embedder: Arc<dyn Embedder>,
        fitted_rows: usize,
        auto_refit: bool,
        index: HnswParams,
    ) -> Result<Arc<Generation>, CollectionError> {
        let name = format!("{}_g{number}", self.alias);
        let mut spec = rows::collection_spec(
            self.schema(),
            embedder.dim(),
            self.spec.shards,
            self.conventions.filter_fields(),
        );
        spec.index = index;
        let c = self.client.clone();
        let coll = run(async move {
            c.drop_collection(&name).await?;
            c.create_collection(&name, &spec).await
        })?;
        Ok(Arc::new(Generation {
            number,
            coll,
            embedder,
            fitted_rows,
            auto_refit,
        }))
    }

    /// The first batch creates generation 1, embedded with a baseline fitted on the batch, and
    /// points the alias at it.
    pub(crate) fn first_generation(
        &self,
        batch: &[Experience],
    ) -> Result<Arc<Generation>, CollectionError> {
        let baseline = rows::fit_baseline(self.schema(), batch);
        let g = self.create_generation(
            1,
            Arc::new(baseline),
            batch.len(),
            true,
            HnswParams::default(),
        )?;
        let (c, alias, name, url) = (
            self.client.clone(),
            self.alias.clone(),
            g.coll.name().to_string(),
            self.spec.url.clone(),
        );
        run(async move {
            // Another client may have taken the alias since this collection was created.
            if c.exists(&alias).await? && c.describe(&alias).await?.name != name {
                return Err(MilvusBackendError::Taken { url, name: alias });
            }
            c.point_alias(&alias, &name).await?;
            Ok(())
        })?;
        self.persist(&g)?;
        *self.current.write() = Some(g.clone());
        Ok(g)
    }

    /// Up to `limit` stored experiences (the first in id order) and the collection's size.
    fn sample(
        &self,
        g: &Generation,
        limit: usize,
    ) -> Result<(Vec<Experience>, usize), CollectionError> {
        let total = self.count_of(g)?;
        let mut out = Vec::with_capacity(total.min(limit));
        let mut after: Option<String> = None;
        while out.len() < limit {
            let (c, a, page) = (g.coll.clone(), after.clone(), PAGE.min(limit - out.len()));
            let p = run(async move { c.scroll(&Expr::All, STORED, page, a.as_deref()).await })?;
            out.extend(
                p.rows
                    .into_iter()
                    .map(|r| rows::to_experience(r, self.schema())),
            );
            match p.next {
                Some(n) => after = Some(n),
                None => break,
            }
        }
        Ok((out, total))
    }

    /// Copy every row of `from` into `to`, embedded with `to`'s embedder. Each page is read and
    /// written under the write lock, so a concurrent write lands either before the page was read
    /// (and is copied) or after it was written (and reaches `to` through the dual write).
    fn copy_into(
        &self,
        from: &Generation,
        to: &Generation,
        progress: &mut dyn FnMut(usize, usize),
        cancel: &AtomicBool,
    ) -> Result<(), CollectionError> {
        let total = self.count_of(from)?;
        let mut after: Option<String> = None;
        let mut done = 0;
        loop {
            if cancel.load(Ordering::Relaxed) {
                return Err(MilvusBackendError::Cancelled {
                    collection: self.store.name.clone(),
                    generation: to.coll.name().to_string(),
                }
                .into());
            }
            let _w = self.writes.lock();
            // A write that could not be copied dooms this generation: stop copying.
            if self
                .pending
                .lock()
                .as_ref()
                .is_some_and(|p| p.failed.is_some())
            {
                return Ok(());
            }
            let (c, a) = (from.coll.clone(), after.clone());
            let page = run(async move { c.scroll(&Expr::All, STORED, PAGE, a.as_deref()).await })?;
            let lsns: Vec<u64> = page.rows.iter().map(|r| r.lsn).collect();
            let exps: Vec<Experience> = page
                .rows
                .into_iter()
                .map(|r| rows::to_experience(r, self.schema()))
                .collect();
            let rows = rows::to_rows(
                &exps,
                to.embedder.as_ref(),
                self.schema(),
                to.coll.spec(),
                |i| lsns[i],
            )?;
            let c = to.coll.clone();
            run(async move { c.upsert(&rows, |_, _| {}).await })?;
            drop(_w);
            done += exps.len();
            progress(done, total.max(done));
            match page.next {
                Some(n) => after = Some(n),
                None => return Ok(()),
            }
        }
    }

    /// Blue/green: fill a new generation with everything embedded by `embedder` while writes go
    /// to both, index it, then switch the alias and this service to it at once and drop the old
    /// one. On any failure the new generation is dropped and the current one stays.
    pub(crate) fn reembed(
        &self,
        embedder: Arc<dyn Embedder>,
        fitted_rows: usize,
        auto_refit: bool,
        index: HnswParams,
        progress: &mut dyn FnMut(usize, usize),
        cancel: &AtomicBool,
    ) -> Result<Arc<Generation>, CollectionError> {
        let old = self.generation_or_empty()?;
        if self
            .reembedding
            .compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire)
            .is_err()
        {
            return Err(MilvusBackendError::Busy {
                collection: self.store.name.clone(),
            }
            .into());
        }
        let _claim = Claim(&self.reembedding);
        let t0 = Instant::now();
        let new =
            self.create_generation(old.number + 1, embedder, fitted_rows, auto_refit, index)?;
        {
            let _w = self.writes.lock();
            *self.pending.lock() = Some(Pending {
                generation: new.clone(),
                failed: None,
            });
        }
        let filled = self.copy_into(&old, &new, progress, cancel).and_then(|()| {
            // Flush and wait until every row is indexed before queries move over.
            let c = new.coll.clone();
            run(async move { c.build_index(None).await })?;
            Ok(())
        });
        let w = self.writes.lock();
        let failed = self.pending.lock().take().and_then(|p| p.failed);
        let result = filled.and_then(|()| match failed {
            Some(e) => Err(MilvusBackendError::Abandoned {
                collection: self.store.name.clone(),
                generation: new.coll.name().to_string(),
                source: Box::new(e),
            }
            .into()),
            None => self.switch(&old, &new),
        });
        drop(w);
        let retired = match &result {
            Ok(()) => old.coll.name().to_string(),
            Err(_) => new.coll.name().to_string(),
        };
        let c = self.client.clone();
        let r = retired.clone();
        if let Err(e) = run(async move { c.drop_collection(&r).await }) {
            tracing::warn!(collection = %self.store.name, generation = %retired, error = %e, "could not drop a retired generation");
        }
        result?;
        tracing::info!(collection = %self.store.name, generation = %new.coll.name(), embedder = %new.embedder.name(), seconds = t0.elapsed().as_secs_f64(), "re-embedded");
        Ok(new)
    }

    /// Point the alias at `new`, record it, and serve from it (called under the write lock).
    fn switch(&self, old: &Generation, new: &Arc<Generation>) -> Result<(), CollectionError> {
        let (c, alias, name) = (
            self.client.clone(),
            self.alias.clone(),
            new.coll.name().to_string(),
        );
        run(async move { c.point_alias(&alias, &name).await })?;
        if let Err(e) = self.persist(new) {
            let (c, alias, name) = (
                self.client.clone(),
                self.alias.clone(),
                old.coll.name().to_string(),
            );
            let _ = run(async move { c.point_alias(&alias, &name).await });
            return Err(e.into());
        }
        *self.current.write() = Some(new.clone());
        Ok(())
    }

    /// Refit the baseline on a sample and re-embed everything with it.
    fn refit(
        &self,
        g: &Generation,
        auto_refit: bool,
        index: HnswParams,
        progress: &mut dyn FnMut(usize, usize),
        cancel: &AtomicBool,
    ) -> Result<Arc<Generation>, CollectionError> {
        let (sample, total) = self.sample(g, SAMPLE_ROWS)?;
        let baseline = rows::fit_baseline(self.schema(), &sample);
        drop(sample);
        self.reembed(
            Arc::new(baseline),
            total,
            auto_refit,
            index,
            progress,
            cancel,
        )
    }

    /// After a write (under the write lock): refit a small collection's drifted baseline, as
    /// the embedded store does at its next query. A failure keeps the current generation and
    /// does not fail the write, which is done.
    pub(crate) fn refit_if_small_and_drifted(&self) {
        let Some(g) = self.current() else { return };
        if !g.auto_refit || g.embedder.name() != "baseline" {
            return;
        }
        let n = match self.count_of(&g) {
            Ok(n) => n,
            Err(e) => {
                tracing::warn!(collection = %self.store.name, error = %e, "could not count rows for a refit");
                return;
            }
        };
        if n == 0 || n > AUTO_REFIT_ROWS || !drifted(n, g.fitted_rows) {
            return;
        }
        let index = g.coll.spec().index;
        if let Err(e) = self.refit(&g, true, index, &mut |_, _| {}, &AtomicBool::new(false)) {
            tracing::warn!(collection = %self.store.name, error = %e, "refitting the baseline failed; the old statistics stay");
        }
    }

    /// The current generation with automatic refits switched off, recorded.
    fn freeze(&self, g: &Arc<Generation>) -> Result<Arc<Generation>, CollectionError> {
        if !g.auto_refit {
            return Ok(g.clone());
        }
        let _w = self.writes.lock();
        let frozen = Arc::new(Generation {
            number: g.number,
            coll: g.coll.clone(),
            embedder: g.embedder.clone(),
            fitted_rows: g.fitted_rows,
            auto_refit: false,
        });
        self.persist(&frozen)?;
        *self.current.write() = Some(frozen.clone());
        Ok(frozen)
    }

    /// `build-index`: re-embed if the baseline's statistics drifted, else build or refresh the
    /// Milvus index with `params` and wait until every row is indexed.
    pub(crate) fn index(
        &self,
        params: &IndexParams,
        progress: &mut dyn FnMut(BuildProgress),
    ) -> Result<MilvusIndexSummary, CollectionError> {
        let t0 = Instant::now();
        let hnsw = HnswParams {
            m: params.m as u32,
            ef_construction: params.ef_construction as u32,
        };
        let g = self.generation_or_empty()?;
        let n = self.count_of(&g)?;
        let reembedded = g.embedder.name() == "baseline" && drifted(n, g.fitted_rows);
        let mut report = |done, total| {
            progress(BuildProgress {
                phase: Phase::Insert,
                done,
                total,
            })
        };
        let g = if reembedded {
            self.refit(&g, false, hnsw, &mut report, &AtomicBool::new(false))?
        } else {
            let c = g.coll.clone();
            let p = run(async move { c.build_index(Some(hnsw)).await })?;
            report(p.indexed_rows.max(0) as usize, p.total_rows.max(0) as usize);
            // The index parameters are part of the recorded spec.
            let rebuilt = Arc::new(Generation {
                number: g.number,
                coll: self.client.collection(g.coll.name(), {
                    let mut s = g.coll.spec().clone();
                    s.index = hnsw;
                    s
                }),
                embedder: g.embedder.clone(),
                fitted_rows: g.fitted_rows,
                auto_refit: false,
            });
            {
                let _w = self.writes.lock();
                self.persist(&rebuilt)?;
                *self.current.write() = Some(rebuilt.clone());
            }
            rebuilt
        };
        let c = g.coll.clone();
        let p = run(async move { c.index_progress().await })?;
        Ok(MilvusIndexSummary {
            backend: "milvus",
            generation: g.coll.name().to_string(),
            rows: p.indexed_rows,
            dim: g.coll.spec().dim,
            embedder: g.embedder.name(),
            m: hnsw.m,
            ef_construction: hnsw.ef_construction,
            reembedded,
            seconds: t0.elapsed().as_secs_f64(),
        })
    }

    /// Train a projector on a sample read back from Milvus; activated, everything is re-embedded
    /// with it into a new generation.
    pub(crate) fn train_projector(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
        cancel: &AtomicBool,
    ) -> Result<TrainOutcome, CollectionError> {
        let g = self.generation_or_empty()?;
        let (sample, _) = self.sample(&g, SAMPLE_ROWS)?;
        let refs: Vec<RowRef> = sample.iter().map(|e| RowRef::Mem(e, 0)).collect();
        train::check_rows(self.conventions(), req, &refs)?;
        let (model, outcome) = train::train_rows(
            &self.store,
            self.conventions(),
            req,
            &refs,
            progress,
            cancel,
        )?;
        drop(refs);
        drop(sample);
        if req.activate {
            let index = g.coll.spec().index;
            self.reembed(Arc::new(model), 0, false, index, &mut |_, _| {}, cancel)?;
        }
        Ok(outcome)
    }

    /// `baseline` (refitted on a sample) or a model of the collection; the current embedder
    /// again is a no-op.
    pub(crate) fn choose_embedder(&self, model: &str) -> Result<String, CollectionError> {
        let embedder: Option<Arc<dyn Embedder>> = if model == "baseline" {
            None
        } else {
            Some(Arc::new(models::load(&self.store, model)?))
        };
        let want = embedder.as_ref().map_or("baseline".into(), |e| e.name());
        let Some(g) = self.current() else {
            // Nothing is embedded yet: the first batch fits the baseline.
            if embedder.is_none() {
                return Ok(want);
            }
            return Err(MilvusBackendError::Empty {
                collection: self.store.name.clone(),
            }
            .into());
        };
        if g.embedder.name() == want {
            self.freeze(&g)?;
            return Ok(want);
        }
        let index = g.coll.spec().index;
        let never = AtomicBool::new(false);
        let g = match embedder {
            Some(e) => self.reembed(e, 0, false, index, &mut |_, _| {}, &never)?,
            None => self.refit(&g, false, index, &mut |_, _| {}, &never)?,
        };
        Ok(g.embedder.name())
    }
}
