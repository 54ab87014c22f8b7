//! The learned policy as the service runs it: training as a background job (the projector's
//! registry, limits and memory budget) and the trained policies loaded once per file for the
//! drives that ask for them.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::SystemTime;

use parking_lot::Mutex;
use serde::Deserialize;

use safeauto_collection::generation::chain;
use safeauto_collection::train::{MemoryEstimate, TrainError};
use safeauto_collection::{CollectionError, JobKind, JobOutput, JobStatus, Service};
use safeauto_pipeline::policy::{TrainProgress, MIN_EXAMPLES};
use safeauto_pipeline::{PolicyConfig, TrainedPolicy};
use safeauto_storage::FieldError;

use crate::drive::{supported, MAX_K};
use crate::error::DriveServiceError;
use crate::family::{policy_networks, train_policy};
use crate::policy::{load_policy_file, policy_path, PolicyTrainError, PolicyTrainProgress};
use crate::retrieve::CollectionRetriever;

/// Ranges of the request parameters (inclusive).
pub mod limits {
    pub const EPOCHS: (usize, usize) = (1, 10_000);
    pub const ENSEMBLE: (usize, usize) = (1, 16);
    pub const HIDDEN: (usize, usize) = (1, 4_096);
}

/// `POST .../train-policy`: the settings a caller may choose; the rest are the defaults chosen
/// by cross-validation on bddx-real train.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTrainRequest {
    /// Retrieved experiences the policy reads.
    pub k: Option<usize>,
    pub epochs: Option<usize>,
    /// Networks per head, averaged.
    pub ensemble: Option<usize>,
    pub hidden: Option<usize>,
    pub seed: Option<u64>,
}

fn in_range(
    field: &'static str,
    v: Option<usize>,
    (lo, hi): (usize, usize),
) -> Result<(), FieldError> {
    match v {
        Some(v) if v < lo || v > hi => Err(FieldError::new(
            "invalid_value",
            field,
            format!("{field} {v} is out of range [{lo}, {hi}]"),
        )),
        _ => Ok(()),
    }
}

impl PolicyTrainRequest {
    /// The training settings, every parameter checked against its range (errors name it).
    pub fn config(&self) -> Result<PolicyConfig, FieldError> {
        in_range("k", self.k, (1, MAX_K))?;
        in_range("epochs", self.epochs, limits::EPOCHS)?;
        in_range("ensemble", self.ensemble, limits::ENSEMBLE)?;
        in_range("hidden", self.hidden, limits::HIDDEN)?;
        let d = PolicyConfig::default();
        Ok(PolicyConfig {
            k: self.k.unwrap_or(d.k),
            epochs: self.epochs.unwrap_or(d.epochs),
            ensemble: self.ensemble.unwrap_or(d.ensemble),
            hidden: self.hidden.unwrap_or(d.hidden),
            seed: self.seed.unwrap_or(d.seed),
            ..d
        })
    }
}

/// What training `config` on `rows` experiences of a collection whose video embedding has
/// `video_dim` values holds in memory: every row's neighbours and features (`data`, driven by
/// `k`), and the widest network with its gradients and Adam's moments (`parameters`).
pub fn policy_memory_estimate(
    rows: usize,
    video_dim: usize,
    config: &PolicyConfig,
) -> MemoryEstimate {
    const F32: u64 = 4;
    // A view: 28 control values, the action and justification texts, ids.
    const VIEW: u64 = 28 * F32 + 512;
    let n = rows as u64;
    let k = config.k as u64;
    let h = config.hidden as u64;
    let features = 120 + video_dim as u64 + 4 * k;
    let classes = 256;
    let layers = config.layers.max(1) as u64;
    MemoryEstimate {
        // The examples, and the feature matrix with the copies the folds take.
        data: n * ((k + 1) * VIEW + video_dim as u64 * F32) + 3 * F32 * n * features,
        parameters: 4 * F32 * h * (features + (layers - 1) * h + classes),
        batch: F32 * 8 * config.batch_size as u64 * (h + features),
    }
}

/// Checks `config` against the collection (a drivable schema, enough experiences, the memory
/// budget) and starts training it as a job of `svc`'s registry; the job saves the policy under
/// the collection's models and its result is the training report.
pub fn start_policy_job(
    svc: &Service,
    retriever: CollectionRetriever,
    config: PolicyConfig,
) -> Result<JobStatus, DriveServiceError> {
    let collection = &retriever.collection;
    let family = supported(collection.schema())?;
    // Policies train on the rows read in place; a backend without those reads says so before
    // any job.
    let reads =
        collection
            .reads()
            .ok_or_else(|| safeauto_collection::CollectionError::NotEmbedded {
                collection: collection.name().to_string(),
                what: "policy training",
            })?;
    let rows = reads.live_count();
    if rows < MIN_EXAMPLES {
        return Err(FieldError::new(
            "invalid_training_data",
            "collection",
            format!("the policy trains on at least {MIN_EXAMPLES} experiences, the collection has {rows}"),
        )
        .into());
    }
    let video_dim = collection
        .schema()
        .modalities
        .get("video")
        .map_or(0, |m| m.dim);
    let est = policy_memory_estimate(rows, video_dim, &config);
    let budget = svc.job_memory_budget();
    if est.total() > budget {
        let field = if est.parameters >= est.data {
            "hidden"
        } else {
            "k"
        };
        return Err(CollectionError::from(TrainError::TooLarge {
            field,
            needed_mb: est.total().div_ceil(1 << 20),
            budget_mb: budget >> 20,
        })
        .into());
    }
    let name = collection.name().to_string();
    Ok(svc.jobs.spawn(JobKind::TrainPolicy, &name, move |h| {
        let cancel = h.cancel_flag();
        let networks = policy_networks(family, &config) as f64;
        let mut trained = 0usize;
        // Retrieval is the first tenth of the work, the networks the rest.
        let mut progress = |p: PolicyTrainProgress| match p {
            PolicyTrainProgress::Retrieve { done, total } => h.progress(
                0.1 * done as f64 / total.max(1) as f64,
                format!("neighbours {done}/{total}"),
            ),
            PolicyTrainProgress::Train(TrainProgress::Epoch { .. })
            | PolicyTrainProgress::CrossFit {
                progress: TrainProgress::Epoch { .. },
                ..
            } => {
                trained += 1;
                h.progress(
                    0.1 + 0.9 * trained as f64 / networks,
                    format!("network epochs {trained}/{networks}"),
                );
            }
            _ => {}
        };
        let report =
            train_policy(&retriever, &config, &mut progress, &cancel).map_err(|e| chain(&e))?;
        serde_json::to_value(&report)
            .map(JobOutput::Report)
            .map_err(|e| format!("rendering the report: {e}"))
    }))
}

/// Trained policies, loaded once per file (a retrained policy is a new file; one rewritten in
/// place is reloaded when its modification time changes).
#[derive(Default)]
pub struct PolicyCache {
    loaded: Mutex<HashMap<PathBuf, Loaded>>,
}

/// A loaded policy and its file's modification time when it was read.
type Loaded = (Option<SystemTime>, Arc<TrainedPolicy>);

/// Most policies a server keeps loaded; beyond it the cache starts over.
const CACHED: usize = 64;

impl PolicyCache {
    /// The collection's policy `id`, or its newest when `id` is `None`.
    pub fn get(
        &self,
        retriever: &CollectionRetriever,
        id: Option<&str>,
    ) -> Result<Arc<TrainedPolicy>, PolicyTrainError> {
        let path = policy_path(retriever, id)?;
        let modified = std::fs::metadata(&path).and_then(|m| m.modified()).ok();
        if let Some((when, policy)) = self.loaded.lock().get(&path) {
            if *when == modified {
                return Ok(Arc::clone(policy));
            }
        }
        let policy = Arc::new(load_policy_file(retriever, &path)?);
        let mut loaded = self.loaded.lock();
        if loaded.len() >= CACHED {
            loaded.clear();
        }
        loaded.insert(path, (modified, Arc::clone(&policy)));
        Ok(policy)
    }
}
