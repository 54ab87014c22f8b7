//! The BDD-X family's views, prompt and drive.

use std::sync::atomic::AtomicBool;

use safeauto_collection::Hit;
use safeauto_pipeline::policy::{TrainedPolicy, FOLDS};
use safeauto_pipeline::prompt::{bddx_conversation, Conversation};
use safeauto_pipeline::{
    DriveConfig, DriveError, DriveOutcome, ExperienceView, LearnedPolicy, Mllm, PolicyConfig,
    QueryView, ViewError,
};
use safeauto_storage::experience::predicate_names;

use crate::drive::DriveOptions;
use crate::error::DriveServiceError;
use crate::family::dataset::{DatasetFamily, Prepared};
use crate::policy::{PolicyTrainError, PolicyTrainProgress, Trained};
use crate::retrieve::{CollectionRetriever, ExperienceReader, Retriever, Situation};
use crate::rules::Family;
use crate::verifier::MlnVerifier;

/// The BDD-X family.
#[derive(Debug, Clone, Copy, Default)]
pub struct Bddx;

impl DatasetFamily for Bddx {
    const FAMILY: Family = Family::Bddx;
    // Action and speed networks, then the folds' action networks.
    const POLICY_FITS: usize = 2 + FOLDS;
    type Query = QueryView;
    type View = ExperienceView;
    type Answer = DriveOutcome;
    type Policy = LearnedPolicy;

    fn query(retriever: &dyn Retriever, s: &Situation) -> Result<QueryView, DriveServiceError> {
        Ok(QueryView {
            id: s.id.clone(),
            video_ref: retriever.media_ref(s),
            control: s
                .experience
                .vectors
                .get("control")
                .cloned()
                .unwrap_or_default(),
            predicates: predicate_names(&s.experience.predicates, retriever.schema()),
            video: s.experience.vectors.get("video").cloned(),
        })
    }

    fn view(reader: &dyn ExperienceReader, hit: &Hit) -> Result<ExperienceView, DriveServiceError> {
        reader.view(hit)
    }

    fn view_id(view: &ExperienceView) -> &str {
        &view.id
    }

    fn conversation(
        query: &QueryView,
        retrieved: &[ExperienceView],
    ) -> Result<Conversation, ViewError> {
        bddx_conversation(query, retrieved)
    }

    /// The answerer's own MLN weight for the rule set, when it has one.
    fn drive_config(mllm: &dyn Mllm, options: &DriveOptions) -> DriveConfig {
        let mut cfg = DriveConfig {
            reprompts: options.reprompts,
            ..DriveConfig::default()
        };
        if let Some(w) = mllm.mln_weight(options.rules.name()) {
            cfg.combine.mln_weight = w;
        }
        cfg
    }

    /// Action, MLN verification (and re-prompt), justification, control.
    async fn answer(
        p: &Prepared<Self>,
        mllm: &dyn Mllm,
        verifier: &MlnVerifier,
        config: &DriveConfig,
    ) -> Result<DriveOutcome, DriveError> {
        safeauto_pipeline::drive::run(&p.query, &p.retrieved, mllm, verifier, config).await
    }

    fn train_policy(
        retriever: &CollectionRetriever,
        config: &PolicyConfig,
        progress: &mut dyn FnMut(PolicyTrainProgress),
        cancel: &AtomicBool,
    ) -> Result<(LearnedPolicy, Trained), PolicyTrainError> {
        super::policy::train(retriever, config, progress, cancel)
    }

    fn saved(policy: LearnedPolicy) -> TrainedPolicy {
        TrainedPolicy::Bddx(policy)
    }
}
