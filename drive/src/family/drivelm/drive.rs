//! The DriveLM family's views, prompt and drive.

use std::sync::atomic::AtomicBool;

use safeauto_collection::conventions::parse_payload;
use safeauto_collection::Hit;
use safeauto_pipeline::drive::DriveLmOutcome;
use safeauto_pipeline::policy::{TrainedPolicy, FOLDS};
use safeauto_pipeline::prompt::{drivelm_conversation, Conversation};
use safeauto_pipeline::{
    DriveConfig, DriveError, DriveLmExperienceView, DriveLmPolicy, DriveLmQueryView, Mllm,
    PolicyConfig, ViewError,
};
use safeauto_storage::experience::predicate_names;
use safeauto_storage::FieldError;

use crate::error::DriveServiceError;
use crate::family::dataset::{DatasetFamily, Prepared};
use crate::policy::{PolicyTrainError, PolicyTrainProgress, Trained};
use crate::retrieve::{CollectionRetriever, ExperienceReader, Retriever, Situation};
use crate::rules::Family;
use crate::verifier::MlnVerifier;

/// The DriveLM family.
#[derive(Debug, Clone, Copy, Default)]
pub struct DriveLm;

impl DatasetFamily for DriveLm {
    const FAMILY: Family = Family::DriveLm;
    const POLICY_FITS: usize = 1 + FOLDS;
    type Query = DriveLmQueryView;
    type View = DriveLmExperienceView;
    type Answer = DriveLmOutcome;
    type Policy = DriveLmPolicy;

    /// The DriveLM query view of a situation: its payload must carry `behavior_question` (a
    /// string) and may carry `images` (strings, the 6 camera images).
    fn query(
        retriever: &dyn Retriever,
        situation: &Situation,
    ) -> Result<DriveLmQueryView, DriveServiceError> {
        let e = &situation.experience;
        let payload = parse_payload(&e.payload);
        let behavior_question =
            match payload.get("behavior_question") {
                Some(serde_json::Value::String(q)) if !q.trim().is_empty() => q.clone(),
                Some(_) => {
                    return Err(FieldError::new(
                        "invalid_type",
                        "experience.payload.behavior_question",
                        "expected the multiple-choice behaviour question as a non-empty string",
                    )
                    .into())
                }
                None => return Err(FieldError::new(
                    "missing_field",
                    "experience.payload.behavior_question",
                    "a DriveLM drive asks the query's behaviour question: give it in the payload",
                )
                .into()),
            };
        let images = match payload.get("images") {
            None | Some(serde_json::Value::Null) => Vec::new(),
            Some(serde_json::Value::Array(a)) => a
                .iter()
                .map(|x| x.as_str().map(str::to_string))
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| {
                    FieldError::new(
                        "invalid_type",
                        "experience.payload.images",
                        "expected a list of image paths (strings)",
                    )
                })?,
            Some(_) => {
                return Err(FieldError::new(
                    "invalid_type",
                    "experience.payload.images",
                    "expected a list of image paths (strings)",
                )
                .into())
            }
        };
        Ok(DriveLmQueryView {
            id: situation.id.clone(),
            images,
            behavior_question,
            control: e.vectors.get("control").cloned().unwrap_or_default(),
            predicates: predicate_names(&e.predicates, retriever.schema()),
        })
    }

    fn view(
        reader: &dyn ExperienceReader,
        hit: &Hit,
    ) -> Result<DriveLmExperienceView, DriveServiceError> {
        reader.drivelm_view(hit)
    }

    fn view_id(view: &DriveLmExperienceView) -> &str {
        &view.id
    }

    fn conversation(
        query: &DriveLmQueryView,
        retrieved: &[DriveLmExperienceView],
    ) -> Result<Conversation, ViewError> {
        drivelm_conversation(query, retrieved)
    }

    /// Verifies the chosen option with the DriveLM MLN and re-asks without the options it rules
    /// out.
    async fn answer(
        p: &Prepared<Self>,
        mllm: &dyn Mllm,
        verifier: &MlnVerifier,
        config: &DriveConfig,
    ) -> Result<DriveLmOutcome, DriveError> {
        safeauto_pipeline::drive::run_drivelm(&p.query, &p.retrieved, mllm, verifier, config).await
    }

    fn train_policy(
        retriever: &CollectionRetriever,
        config: &PolicyConfig,
        progress: &mut dyn FnMut(PolicyTrainProgress),
        cancel: &AtomicBool,
    ) -> Result<(DriveLmPolicy, Trained), PolicyTrainError> {
        super::policy::train(retriever, config, progress, cancel)
    }

    fn saved(policy: DriveLmPolicy) -> TrainedPolicy {
        TrainedPolicy::DriveLm(policy)
    }
}
