//! Training the DriveLM policy: its networks and their held-out accuracy on 5 folds of the
//! sources. No MLN weight: the DriveLM drive removes the options the MLN rules out and asks again.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};

use safeauto_pipeline::policy::{train_drivelm, DriveLmExample, DriveLmPolicy};
use safeauto_pipeline::PolicyConfig;

use super::DriveLm;
use crate::family::dataset::{retrieve, DatasetFamily};
use crate::policy::{
    stored_rows, PolicyTrainError, PolicyTrainProgress, PolicyTrainSummary, Trained,
};
use crate::retrieve::CollectionRetriever;

/// The training rows of a DriveLM collection: every stored experience whose answer names one of
/// its question's options, with its top-`k` honest neighbours.
pub fn examples(
    retriever: &CollectionRetriever,
    k: usize,
    progress: &mut dyn FnMut(PolicyTrainProgress),
    cancel: &AtomicBool,
) -> Result<(Vec<DriveLmExample>, usize), PolicyTrainError> {
    stored_rows(retriever, progress, cancel, |situation, hit, group| {
        let Some(behaviour) = DriveLm::view(retriever.reader.as_ref(), hit)
            .ok()
            .and_then(|v| v.chosen_predicates())
            .filter(|b| !b.is_empty())
        else {
            return Ok(None);
        };
        let Ok(query) = DriveLm::query(retriever, &situation) else {
            return Ok(None);
        };
        let retrieved = retrieve::<DriveLm>(retriever, &situation, k, true)?;
        Ok(Some(DriveLmExample {
            query,
            retrieved,
            behaviour,
            group,
        }))
    })
}

/// Trains the policy; `cancel` is looked at between experiences and after the networks.
pub(crate) fn train(
    retriever: &CollectionRetriever,
    config: &PolicyConfig,
    progress: &mut dyn FnMut(PolicyTrainProgress),
    cancel: &AtomicBool,
) -> Result<(DriveLmPolicy, Trained), PolicyTrainError> {
    let (examples, skipped) = examples(retriever, config.k, progress, cancel)?;
    let policy = train_drivelm(&examples, config, true, &mut |p| {
        progress(PolicyTrainProgress::Train(p))
    })
    .map_err(PolicyTrainError::Train)?;
    if cancel.load(Ordering::Relaxed) {
        return Err(PolicyTrainError::Cancelled);
    }
    let trained = Trained {
        rows: examples.len(),
        skipped,
        train: PolicyTrainSummary::DriveLm(policy.report().clone()),
        mln_weights: BTreeMap::new(),
    };
    Ok((policy, trained))
}
