//! Training the learned policy on a collection (`train-policy`). Every stored experience with
//! labels becomes a training row whose neighbours are retrieved as a query's would be (itself and
//! its source video excluded), so the policy learns from honest neighbours; the MLN weight of the
//! product of experts is chosen per shipped rule set on out-of-fold predictions; the model is
//! saved as a file in the collection's `models/` directory, beside the projectors' folders.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;

use safeauto_collection::conventions::parse_payload;
use safeauto_collection::{CollectionError, Hit};
use safeauto_pipeline::policy::{
    DriveLmTrainReport, PolicyError, PolicyFileError, TrainProgress, TrainReport, TrainedPolicy,
    FILE_EXTENSION,
};
use safeauto_pipeline::verify::{MlnWeightChoice, ProbabilitiesError, VerifyError};
use safeauto_pipeline::{LearnedPolicy, PolicyConfig};

use crate::drive::supported;
use crate::error::DriveServiceError;
use crate::retrieve::{CollectionRetriever, Retriever, Situation};

#[derive(Debug, thiserror::Error)]
pub enum PolicyTrainError {
    #[error(transparent)]
    Drive(#[from] DriveServiceError),
    #[error("training the policy")]
    Train(#[source] PolicyError),
    #[error("choosing the MLN weight")]
    Verify(#[source] VerifyError),
    #[error("choosing the MLN weight")]
    Probabilities(#[source] ProbabilitiesError),
    #[error("policy file")]
    File(#[source] PolicyFileError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("collection {0:?} has no trained policy (run `train-policy` first)")]
    NoPolicy(String),
    #[error("policy training cancelled")]
    Cancelled,
    #[error("policy {policy} drives {dataset} experiences; collection {collection:?} holds {family} ones")]
    WrongDataset {
        policy: String,
        dataset: &'static str,
        collection: String,
        family: &'static str,
    },
}

/// Where training is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PolicyTrainProgress {
    /// Neighbours retrieved for `done` of `total` experiences.
    Retrieve { done: usize, total: usize },
    /// The final policy's networks (see [`TrainProgress`]).
    Train(TrainProgress),
    /// Fold `fold` of the out-of-fold predictions that choose the MLN weight.
    CrossFit {
        fold: usize,
        progress: TrainProgress,
    },
}

/// What training measured, by dataset.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum PolicyTrainSummary {
    Bddx(TrainReport),
    DriveLm(DriveLmTrainReport),
}

impl PolicyTrainSummary {
    /// Distinct label sets (BDD-X) or behaviours (DriveLM) the policy answers.
    pub fn classes(&self) -> usize {
        match self {
            PolicyTrainSummary::Bddx(r) => r.classes,
            PolicyTrainSummary::DriveLm(r) => r.classes,
        }
    }
}

/// What `train-policy` reports.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyTrainReport {
    pub collection: String,
    pub policy: String,
    pub path: PathBuf,
    /// Experiences that became training rows, and those skipped for lack of labels.
    pub rows: usize,
    pub skipped: usize,
    pub config: PolicyConfig,
    pub train: PolicyTrainSummary,
    /// Per rule set: the weight chosen and the out-of-fold accuracy for each weight tried.
    pub mln_weights: BTreeMap<String, MlnWeightChoice>,
}

/// Every stored experience of the collection, in store order, as a query situation with its
/// stored hit and its source group; `row` makes it a training row or returns `None` to skip it.
/// Returns the rows and how many experiences were skipped.
pub(crate) fn stored_rows<T>(
    retriever: &CollectionRetriever,
    progress: &mut dyn FnMut(PolicyTrainProgress),
    cancel: &AtomicBool,
    mut row: impl FnMut(Situation, &Hit, Option<String>) -> Result<Option<T>, PolicyTrainError>,
) -> Result<(Vec<T>, usize), PolicyTrainError> {
    let collection = &retriever.collection;
    let reads = collection
        .reads()
        .ok_or_else(|| CollectionError::NotEmbedded {
            collection: collection.name().to_string(),
            what: "policy training",
        })
        .map_err(DriveServiceError::from)?;
    let stored = reads.live_experiences();
    let total = stored.len();
    let mut rows = Vec::with_capacity(total);
    let mut skipped = 0;
    for (done, experience) in stored.into_iter().enumerate() {
        if cancel.load(Ordering::Relaxed) {
            return Err(PolicyTrainError::Cancelled);
        }
        let payload = parse_payload(&experience.payload);
        let group = collection
            .conventions()
            .source_video(&payload)
            .map(|(_, v)| v.to_string());
        let hit = Hit {
            id: experience.id.clone(),
            score: 1.0,
            predicates: Vec::new(),
            payload,
            vectors: Some(experience.vectors.clone()),
        };
        let situation = Situation {
            id: Some(experience.id.clone()),
            experience,
        };
        match row(situation, &hit, group)? {
            Some(r) => rows.push(r),
            None => skipped += 1,
        }
        progress(PolicyTrainProgress::Retrieve {
            done: done + 1,
            total,
        });
    }
    Ok((rows, skipped))
}

/// What a training run measured, besides the policy itself.
pub struct Trained {
    pub(crate) rows: usize,
    pub(crate) skipped: usize,
    pub(crate) train: PolicyTrainSummary,
    pub(crate) mln_weights: BTreeMap<String, MlnWeightChoice>,
}

/// Saves the policy in the collection's models directory and reports the run.
pub(crate) fn save(
    retriever: &CollectionRetriever,
    policy: &TrainedPolicy,
    config: &PolicyConfig,
    t: Trained,
) -> Result<PolicyTrainReport, PolicyTrainError> {
    let path = policy
        .save_in(&models_dir(retriever))
        .map_err(PolicyTrainError::File)?;
    tracing::info!(
        collection = retriever.collection.name(),
        policy = policy.id(),
        "policy trained"
    );
    Ok(PolicyTrainReport {
        collection: retriever.collection.name().to_string(),
        policy: policy.id().to_string(),
        path,
        rows: t.rows,
        skipped: t.skipped,
        config: config.clone(),
        train: t.train,
        mln_weights: t.mln_weights,
    })
}

pub(crate) fn models_dir(retriever: &CollectionRetriever) -> PathBuf {
    retriever.collection.dir().join("models")
}

/// The file of the collection's policy `id`, or of its most recently trained one.
pub(crate) fn policy_path(
    retriever: &CollectionRetriever,
    id: Option<&str>,
) -> Result<PathBuf, PolicyTrainError> {
    let dir = models_dir(retriever);
    match id {
        Some(id) => LearnedPolicy::path_in(&dir, id).map_err(PolicyTrainError::File),
        None => newest_policy(&dir)
            .ok_or_else(|| PolicyTrainError::NoPolicy(retriever.collection.name().into())),
    }
}

/// Loads the policy at `path` for the collection, refusing one trained on the other dataset.
pub(crate) fn load_policy_file(
    retriever: &CollectionRetriever,
    path: &Path,
) -> Result<TrainedPolicy, PolicyTrainError> {
    let policy = TrainedPolicy::load(path).map_err(PolicyTrainError::File)?;
    let family = supported(retriever.schema())?;
    if family.name() != policy.dataset() {
        return Err(PolicyTrainError::WrongDataset {
            policy: policy.id().to_string(),
            dataset: policy.dataset(),
            collection: retriever.collection.name().to_string(),
            family: family.name(),
        });
    }
    Ok(policy)
}

/// The collection's policy `id`, or its most recently trained one when `id` is `None`.
pub fn load_policy(
    retriever: &CollectionRetriever,
    id: Option<&str>,
) -> Result<TrainedPolicy, PolicyTrainError> {
    load_policy_file(retriever, &policy_path(retriever, id)?)
}

pub(crate) fn newest_policy(dir: &Path) -> Option<PathBuf> {
    let suffix = format!(".{FILE_EXTENSION}");
    std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(&suffix))
        .filter_map(|e| Some((e.metadata().ok()?.modified().ok()?, e.path())))
        .max()
        .map(|(_, p)| p)
}
