//! The [`DatasetFamily`] trait, and the retrieval, prompt and drive written once over it.

use std::fmt::Debug;
use std::future::Future;
use std::sync::atomic::AtomicBool;

use safeauto_collection::Hit;
use safeauto_pipeline::policy::TrainedPolicy;
use safeauto_pipeline::{Conversation, DriveConfig, DriveError, Mllm, PolicyConfig, ViewError};
use serde::Serialize;

use super::outcome::Outcome;
use crate::drive::{prompt_response, supported, DriveOptions, DriveRequest, PromptResponse};
use crate::error::DriveServiceError;
use crate::policy::{PolicyTrainError, PolicyTrainProgress, Trained};
use crate::retrieve::{CollectionRetriever, ExperienceReader, Retriever, Situation};
use crate::rules::Family;
use crate::verifier::MlnVerifier;

/// A dataset the drive pipeline serves: how a query situation and a retrieved experience read,
/// how the MLLM is asked and verified, and which policy learns from its collections.
pub trait DatasetFamily: Debug + Clone + Send + Sync + 'static {
    /// The schema family and its MLN rules.
    const FAMILY: Family;
    /// Networks one ensemble member fits per epoch of a training run (final policy and folds).
    const POLICY_FITS: usize;
    /// The prompt's view of the query situation.
    type Query: Debug + Clone + Serialize + Send + Sync;
    /// The prompt's view of one retrieved experience.
    type View: Debug + Clone + Serialize + Send + Sync;
    /// The answer of one drive.
    type Answer: Into<Outcome> + Send;
    /// The learned policy trained on a collection of the family.
    type Policy;

    /// The query view of a situation; a situation the family cannot ask about is a field error.
    fn query(
        retriever: &dyn Retriever,
        situation: &Situation,
    ) -> Result<Self::Query, DriveServiceError>;
    /// The view of a retrieved hit (retrieved `with_vectors`).
    fn view(reader: &dyn ExperienceReader, hit: &Hit) -> Result<Self::View, DriveServiceError>;
    /// The stored id of a retrieved view.
    fn view_id(view: &Self::View) -> &str;
    /// The retrieval-augmented conversation.
    fn conversation(
        query: &Self::Query,
        retrieved: &[Self::View],
    ) -> Result<Conversation, ViewError>;
    /// The drive's settings: the options' re-prompts, and whatever else the family takes from
    /// the options or the answerer.
    fn drive_config(mllm: &dyn Mllm, options: &DriveOptions) -> DriveConfig {
        let _ = mllm;
        DriveConfig {
            reprompts: options.reprompts,
            ..DriveConfig::default()
        }
    }
    /// Asks the MLLM and verifies its answer with the family's MLN (and re-asks).
    fn answer(
        prepared: &Prepared<Self>,
        mllm: &dyn Mllm,
        verifier: &MlnVerifier,
        config: &DriveConfig,
    ) -> impl Future<Output = Result<Self::Answer, DriveError>> + Send;
    /// Trains the family's policy on every labelled experience of the collection.
    fn train_policy(
        retriever: &CollectionRetriever,
        config: &PolicyConfig,
        progress: &mut dyn FnMut(PolicyTrainProgress),
        cancel: &AtomicBool,
    ) -> Result<(Self::Policy, Trained), PolicyTrainError>;
    /// The policy as the file the collection keeps.
    fn saved(policy: Self::Policy) -> TrainedPolicy;
}

/// A query situation with its retrieved experiences, ready to prompt.
#[derive(Debug, Clone, Serialize)]
#[serde(bound = "")]
pub struct Prepared<F: DatasetFamily> {
    pub query: F::Query,
    /// Best first, with similarity.
    pub retrieved: Vec<(F::View, f32)>,
}

/// The top `k` experiences for the situation as family `F` reads them, best first.
pub fn retrieve<F: DatasetFamily>(
    retriever: &dyn Retriever,
    situation: &Situation,
    k: usize,
    exclude_same_video: bool,
) -> Result<Vec<(F::View, f32)>, DriveServiceError> {
    retriever
        .hits(situation, k, exclude_same_video)?
        .iter()
        .map(|h| Ok((F::view(retriever.reader(), h)?, h.score)))
        .collect()
}

/// Retrieves for the request's situation of a collection of family `F` (blocking: it scans).
pub fn prepare_as<F: DatasetFamily>(
    retriever: &dyn Retriever,
    req: &DriveRequest,
) -> Result<Prepared<F>, DriveServiceError> {
    let schema = retriever.schema();
    if supported(schema)? != F::FAMILY {
        return Err(DriveServiceError::Unsupported(schema.name.clone()));
    }
    let s = &req.situation;
    let query = F::query(retriever, s)?;
    let retrieved = retrieve::<F>(retriever, s, req.options.k, req.options.exclude_same_video)?;
    Ok(Prepared { query, retrieved })
}

impl<F: DatasetFamily> Prepared<F> {
    /// The conversation the MLLM would be asked (the `/prompt` answer).
    pub fn prompt(&self) -> Result<PromptResponse, DriveServiceError> {
        let views: Vec<F::View> = self.retrieved.iter().map(|(e, _)| e.clone()).collect();
        prompt_response(
            F::conversation(&self.query, &views),
            self.retrieved.iter().map(|(e, s)| (F::view_id(e), *s)),
        )
    }

    /// Drives the prepared situation (see [`DatasetFamily::answer`]). The outer error is the
    /// service's (rules that do not compile); the inner one the drive's failure at a stage.
    pub async fn drive(
        &self,
        mllm: &dyn Mllm,
        options: &DriveOptions,
    ) -> Result<Result<F::Answer, Box<DriveError>>, DriveServiceError> {
        let verifier = MlnVerifier::new(F::FAMILY, options.rules)?;
        let config = F::drive_config(mllm, options);
        Ok(F::answer(self, mllm, &verifier, &config)
            .await
            .map_err(Box::new))
    }
}
