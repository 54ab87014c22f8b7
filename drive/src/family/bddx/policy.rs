//! Training the BDD-X policy: its action and control networks, and the MLN weight of the product
//! of experts chosen per shipped rule set on out-of-fold predictions.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};

use safeauto_pipeline::policy::{cross_fit, train as train_networks, FOLDS};
use safeauto_pipeline::verify::{choose_mln_weight, CalibrationRow, MLN_WEIGHT_GRID};
use safeauto_pipeline::{
    ActionVerifier, CombineConfig, LearnedPolicy, PolicyConfig, PolicyExample,
};

use super::Bddx;
use crate::drive::{DriveOptions, DriveRequest};
use crate::error::DriveServiceError;
use crate::family::dataset::prepare_as;
use crate::policy::{
    stored_rows, PolicyTrainError, PolicyTrainProgress, PolicyTrainSummary, Trained,
};
use crate::retrieve::CollectionRetriever;
use crate::rules::{Family, RuleSet};
use crate::verifier::MlnVerifier;

/// The training rows of a BDD-X collection: every stored experience that reads as a labelled
/// example, with its top-`k` honest neighbours. Returns the rows and how many experiences were
/// skipped.
pub fn examples(
    retriever: &CollectionRetriever,
    k: usize,
    progress: &mut dyn FnMut(PolicyTrainProgress),
    cancel: &AtomicBool,
) -> Result<(Vec<PolicyExample>, usize), PolicyTrainError> {
    stored_rows(retriever, progress, cancel, |situation, hit, group| {
        // An experience without the recorded answer and next control cannot teach the policy.
        let Ok(labels) = retriever.reader.view(hit) else {
            return Ok(None);
        };
        if labels.action_predicates.is_empty() {
            return Ok(None);
        }
        let request = DriveRequest {
            situation,
            options: DriveOptions {
                k,
                exclude_same_video: true,
                ..DriveOptions::default()
            },
        };
        let prepared = prepare_as::<Bddx>(retriever, &request)?;
        Ok(Some(PolicyExample {
            query: prepared.query,
            retrieved: prepared.retrieved,
            action_predicates: labels.action_predicates,
            next_speed: labels.next_speed,
            next_course: labels.next_course,
            group,
        }))
    })
}

/// Trains the policy and chooses its MLN weight for both shipped rule sets. `cancel` is looked at
/// between experiences while retrieving and between the networks' training stages.
pub(crate) fn train(
    retriever: &CollectionRetriever,
    config: &PolicyConfig,
    progress: &mut dyn FnMut(PolicyTrainProgress),
    cancel: &AtomicBool,
) -> Result<(LearnedPolicy, Trained), PolicyTrainError> {
    let stop = || {
        if cancel.load(Ordering::Relaxed) {
            Err(PolicyTrainError::Cancelled)
        } else {
            Ok(())
        }
    };
    let (examples, skipped) = examples(retriever, config.k, progress, cancel)?;
    let mut policy = train_networks(&examples, config, &mut |p| {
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
    let train = PolicyTrainSummary::Bddx(policy.report().clone());
    let trained = Trained {
        rows: examples.len(),
        skipped,
        train,
        mln_weights,
    };
    Ok((policy, trained))
}
