//! The driving pipeline over retrieved experiences (paper Figure 1): build the
//! retrieval-augmented conversation, drive it with an MLLM and verify the action with the MLN.

use safeauto_pipeline::prompt::{bddx_conversation, Conversation};
use safeauto_pipeline::{DriveConfig, DriveError, DriveOutcome, ExperienceView, Mllm, QueryView};
use safeauto_storage::experience::predicate_names;
use safeauto_storage::{FieldError, Schema};
use serde::Serialize;

use crate::error::DriveServiceError;
use crate::retrieve::{Retriever, Situation};
use crate::rules::{Family, RuleSet};
use crate::verifier::MlnVerifier;

/// Most retrieved experiences per prompt (each adds a full exchange to the context).
pub const MAX_K: usize = 16;
/// Most re-prompts per drive.
pub const MAX_REPROMPTS: u32 = 5;

/// Options of one drive (request body fields besides the situation).
#[derive(Debug, Clone, Serialize)]
pub struct DriveOptions {
    pub k: usize,
    pub rules: RuleSet,
    pub reprompts: u32,
    /// Exclude experiences of the query's source video.
    pub exclude_same_video: bool,
}

impl Default for DriveOptions {
    fn default() -> Self {
        DriveOptions {
            k: 2,
            rules: RuleSet::Paper,
            reprompts: 1,
            exclude_same_video: true,
        }
    }
}

/// A `/prompt` or `/drive` request: the situation and the options.
#[derive(Debug, Clone)]
pub struct DriveRequest {
    pub situation: Situation,
    pub options: DriveOptions,
}

/// A query situation with its retrieved experiences, ready to prompt.
#[derive(Debug, Clone, Serialize)]
pub struct Prepared {
    pub query: QueryView,
    /// Best first, with similarity.
    pub retrieved: Vec<(ExperienceView, f32)>,
    #[serde(skip)]
    pub family: Family,
}

/// The MLN family a collection drives with, or why its schema cannot drive.
pub fn supported(schema: &Schema) -> Result<Family, DriveServiceError> {
    match Family::of(schema) {
        Some(Family::Bddx) if schema.modalities.contains_key("control") => Ok(Family::Bddx),
        _ => Err(DriveServiceError::Unsupported(schema.name.clone())),
    }
}

/// Retrieves the top-K experiences for the request's situation (blocking: it scans).
pub fn prepare(
    retriever: &dyn Retriever,
    req: &DriveRequest,
) -> Result<Prepared, DriveServiceError> {
    let schema = retriever.schema();
    let family = supported(schema)?;
    let s = &req.situation;
    let retrieved = retriever.retrieve(s, req.options.k, req.options.exclude_same_video)?;
    Ok(Prepared {
        query: QueryView {
            id: s.id.clone(),
            video_ref: retriever.media_ref(s),
            control: s
                .experience
                .vectors
                .get("control")
                .cloned()
                .unwrap_or_default(),
            predicates: predicate_names(&s.experience.predicates, schema),
            video: s.experience.vectors.get("video").cloned(),
        },
        retrieved,
        family,
    })
}

/// The conversation the MLLM would be asked (the `/prompt` answer).
#[derive(Debug, Clone, Serialize)]
pub struct PromptResponse {
    pub conversation: Conversation,
    pub retrieved: Vec<Retrieved>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Retrieved {
    pub id: String,
    pub score: f32,
}

/// Builds the BDD-X conversation (bad control in a view is the caller's input: a field error).
pub fn prompt(p: &Prepared) -> Result<PromptResponse, DriveServiceError> {
    let views: Vec<ExperienceView> = p.retrieved.iter().map(|(e, _)| e.clone()).collect();
    let conversation = bddx_conversation(&p.query, &views)
        .map_err(|e| FieldError::new("invalid_value", "experience.control", e.to_string()))?;
    Ok(PromptResponse {
        conversation,
        retrieved: p
            .retrieved
            .iter()
            .map(|(e, s)| Retrieved {
                id: e.id.clone(),
                score: *s,
            })
            .collect(),
    })
}

/// Drives a prepared situation: action, MLN verification (and re-prompt), justification, control.
/// The outer error is the service's (rules that do not compile); the inner one the drive's own
/// failure at a stage, with its trace.
pub async fn drive(
    p: &Prepared,
    mllm: &dyn Mllm,
    options: &DriveOptions,
) -> Result<Result<DriveOutcome, Box<DriveError>>, DriveServiceError> {
    let verifier = MlnVerifier::new(p.family, options.rules)?;
    let mut cfg = DriveConfig {
        reprompts: options.reprompts,
        ..DriveConfig::default()
    };
    if let Some(w) = mllm.mln_weight(options.rules.name()) {
        cfg.combine.mln_weight = w;
    }
    Ok(
        safeauto_pipeline::drive::run(&p.query, &p.retrieved, mllm, &verifier, &cfg)
            .await
            .map_err(Box::new),
    )
}
