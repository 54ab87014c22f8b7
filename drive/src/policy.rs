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
    cross_fit, train, PolicyError, PolicyFileError, TrainProgress, TrainReport, FILE_EXTENSION,
    FOLDS,
};
use safeauto_pipeline::verify::{
    choose_mln_weight, CalibrationRow, MlnWeightChoice, ProbabilitiesError, MLN_WEIGHT_GRID,
};
use safeauto_pipeline::{
    ActionVerifier, CombineConfig, LearnedPolicy, PolicyConfig, PolicyExample, VerifyError,
};

use crate::drive::{prepare, DriveOptions, DriveRequest};
use crate::error::DriveServiceError;
use crate::retrieve::{CollectionRetriever, Situation};
use crate::rules::{Family, RuleSet};
use crate::verifier::MlnVerifier;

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
    pub train: TrainReport,
    /// Per rule set: the weight chosen and the out-of-fold accuracy for each weight tried.
    pub mln_weights: BTreeMap<String, MlnWeightChoice>,
}

/// The training rows of a collection: every stored experience that reads as a labelled example,
/// with its top-`k` honest neighbours. Returns the rows and how many experiences were skipped.
pub fn policy_examples(
    retriever: &CollectionRetriever,
    k: usize,
    progress: &mut dyn FnMut(PolicyTrainProgress),
    cancel: &AtomicBool,
) -> Result<(Vec<PolicyExample>, usize), PolicyTrainError> {
    let collection = &retriever.collection;
    let embedded = collection
        .as_embedded()
        .ok_or_else(|| CollectionError::NotEmbedded {
            collection: collection.name().to_string(),
            what: "policy training",
        })
        .map_err(DriveServiceError::from)?;
    let stored: Vec<_> = {
        let state = embedded.store().read();
        state.live().map(|(_, row)| row.to_experience()).collect()
    };
    let total = stored.len();
    let mut examples = Vec::with_capacity(total);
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
        // An experience without the recorded answer and next control cannot teach the policy.
        let Ok(labels) = retriever.reader.view(&hit) else {
            skipped += 1;
            continue;
        };
        if labels.action_predicates.is_empty() {
            skipped += 1;
            continue;
        }
        let request = DriveRequest {
            situation: Situation {
                id: Some(experience.id.clone()),
                experience,
            },
            options: DriveOptions {
                k,
                exclude_same_video: true,
                ..DriveOptions::default()
            },
        };
        let prepared = prepare(retriever, &request)?;
        examples.push(PolicyExample {
            query: prepared.query,
            retrieved: prepared.retrieved,
            action_predicates: labels.action_predicates,
            next_speed: labels.next_speed,
            next_course: labels.next_course,
            group,
        });
        progress(PolicyTrainProgress::Retrieve {
            done: done + 1,
            total,
        });
    }
    Ok((examples, skipped))
}

/// Trains a policy on the collection, chooses its MLN weight for both shipped rule sets and
/// saves it in the collection's models directory. `cancel` is looked at between experiences
/// while retrieving and between the networks' training stages.
pub fn train_policy(
    retriever: &CollectionRetriever,
    config: &PolicyConfig,
    progress: &mut dyn FnMut(PolicyTrainProgress),
    cancel: &AtomicBool,
) -> Result<PolicyTrainReport, PolicyTrainError> {
    let stop = || {
        if cancel.load(Ordering::Relaxed) {
            Err(PolicyTrainError::Cancelled)
        } else {
            Ok(())
        }
    };
    let (examples, skipped) = policy_examples(retriever, config.k, progress, cancel)?;
    let mut policy = train(&examples, config, &mut |p| {
        progress(PolicyTrainProgress::Train(p))
    })
    .map_err(PolicyTrainError::Train)?;
    stop()?;
    let out_of_fold = cross_fit(&examples, config, FOLDS, &mut |fold, p| {
        progress(PolicyTrainProgress::CrossFit { fold, progress: p })
    })
    .map_err(PolicyTrainError::Train)?;
    stop()?;
    let mut mln_weights = BTreeMap::new();
    for rules in [RuleSet::Paper, RuleSet::Improved] {
        let verifier = MlnVerifier::new(Family::Bddx, rules).map_err(DriveServiceError::from)?;
        let rows = examples
            .iter()
            .zip(&out_of_fold)
            .map(|(e, p)| {
                let worlds = verifier
                    .world_probabilities(&e.query.predicates)
                    .map_err(PolicyTrainError::Verify)?
                    .unwrap_or_default();
                Ok(CalibrationRow {
                    answer: p.probabilities(),
                    worlds,
                    label: e.action_predicates.clone(),
                })
            })
            .collect::<Result<Vec<_>, PolicyTrainError>>()?;
        let choice = choose_mln_weight(&rows, &MLN_WEIGHT_GRID, &CombineConfig::default())
            .map_err(PolicyTrainError::Probabilities)?;
        policy.set_mln_weight(rules.name(), choice.weight);
        mln_weights.insert(rules.name().to_string(), choice);
    }
    let dir = models_dir(retriever);
    std::fs::create_dir_all(&dir).map_err(|source| PolicyTrainError::Io {
        path: dir.clone(),
        source,
    })?;
    let path = policy.save_in(&dir).map_err(PolicyTrainError::File)?;
    tracing::info!(
        collection = retriever.collection.name(),
        policy = policy.id(),
        "policy trained"
    );
    Ok(PolicyTrainReport {
        collection: retriever.collection.name().to_string(),
        policy: policy.id().to_string(),
        path,
        rows: examples.len(),
        skipped,
        config: config.clone(),
        train: policy.report().clone(),
        mln_weights,
    })
}

pub(crate) fn models_dir(retriever: &CollectionRetriever) -> PathBuf {
    retriever.collection.dir().join("models")
}

/// The collection's policy `id`, or its most recently trained one when `id` is `None`.
pub fn load_policy(
    retriever: &CollectionRetriever,
    id: Option<&str>,
) -> Result<LearnedPolicy, PolicyTrainError> {
    let dir = models_dir(retriever);
    match id {
        Some(id) => LearnedPolicy::load_by_id(&dir, id).map_err(PolicyTrainError::File),
        None => {
            let newest = newest_policy(&dir)
                .ok_or_else(|| PolicyTrainError::NoPolicy(retriever.collection.name().into()))?;
            LearnedPolicy::load(&newest).map_err(PolicyTrainError::File)
        }
    }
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
