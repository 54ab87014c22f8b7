//! The driving pipeline over retrieved experiences (paper Figure 1): build the
//! retrieval-augmented conversation, drive it with an MLLM and verify the action with the MLN.

use safeauto_collection::conventions::parse_payload;
use safeauto_pipeline::drive::DriveLmOutcome;
use safeauto_pipeline::prompt::{bddx_conversation, drivelm_conversation, Conversation};
use safeauto_pipeline::{
    DriveConfig, DriveError, DriveLmExperienceView, DriveLmQueryView, DriveOutcome, ExperienceView,
    Mllm, QueryView, ViewError,
};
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
        Some(f) if schema.modalities.contains_key("control") => Ok(f),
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
    if family != Family::Bddx {
        return Err(DriveServiceError::Unsupported(schema.name.clone()));
    }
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

/// The `/prompt` answer of either dataset; bad control in a view is the caller's input: a field
/// error.
fn prompt_response<'a>(
    conversation: Result<Conversation, ViewError>,
    retrieved: impl Iterator<Item = (&'a str, f32)>,
) -> Result<PromptResponse, DriveServiceError> {
    let conversation = conversation
        .map_err(|e| FieldError::new("invalid_value", "experience.control", e.to_string()))?;
    Ok(PromptResponse {
        conversation,
        retrieved: retrieved
            .map(|(id, score)| Retrieved {
                id: id.to_string(),
                score,
            })
            .collect(),
    })
}

/// Builds the BDD-X conversation.
pub fn prompt(p: &Prepared) -> Result<PromptResponse, DriveServiceError> {
    let views: Vec<ExperienceView> = p.retrieved.iter().map(|(e, _)| e.clone()).collect();
    prompt_response(
        bddx_conversation(&p.query, &views),
        p.retrieved.iter().map(|(e, s)| (e.id.as_str(), *s)),
    )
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

/// A DriveLM situation with its retrieved experiences, ready to prompt.
#[derive(Debug, Clone, Serialize)]
pub struct PreparedDriveLm {
    pub query: DriveLmQueryView,
    /// Best first, with similarity.
    pub retrieved: Vec<(DriveLmExperienceView, f32)>,
}

/// A prepared situation of either dataset, by the collection's family.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum Preparation {
    Bddx(Prepared),
    DriveLm(PreparedDriveLm),
}

/// The answer of a drive of either dataset.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum Outcome {
    Bddx(DriveOutcome),
    DriveLm(DriveLmOutcome),
}

/// The DriveLM query view of a situation: its payload must carry `behavior_question` (a
/// string) and may carry `images` (strings, the 6 camera images).
pub fn drivelm_query(
    schema: &Schema,
    situation: &Situation,
) -> Result<DriveLmQueryView, DriveServiceError> {
    let e = &situation.experience;
    let payload = parse_payload(&e.payload);
    let behavior_question = match payload.get("behavior_question") {
        Some(serde_json::Value::String(q)) if !q.trim().is_empty() => q.clone(),
        Some(_) => {
            return Err(FieldError::new(
                "invalid_type",
                "experience.payload.behavior_question",
                "expected the multiple-choice behaviour question as a non-empty string",
            )
            .into())
        }
        None => {
            return Err(FieldError::new(
                "missing_field",
                "experience.payload.behavior_question",
                "a DriveLM drive asks the query's behaviour question: give it in the payload",
            )
            .into())
        }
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
        predicates: predicate_names(&e.predicates, schema),
    })
}

/// Retrieves for the request's situation by the collection's family (blocking: it scans).
pub fn prepare_any(
    retriever: &dyn Retriever,
    req: &DriveRequest,
) -> Result<Preparation, DriveServiceError> {
    match supported(retriever.schema())? {
        Family::Bddx => Ok(Preparation::Bddx(prepare(retriever, req)?)),
        Family::DriveLm => {
            let query = drivelm_query(retriever.schema(), &req.situation)?;
            let retrieved = retriever.retrieve_drivelm(
                &req.situation,
                req.options.k,
                req.options.exclude_same_video,
            )?;
            Ok(Preparation::DriveLm(PreparedDriveLm { query, retrieved }))
        }
    }
}

/// The conversation the MLLM would be asked, of either dataset.
pub fn prompt_any(p: &Preparation) -> Result<PromptResponse, DriveServiceError> {
    let p = match p {
        Preparation::Bddx(p) => return prompt(p),
        Preparation::DriveLm(p) => p,
    };
    let views: Vec<DriveLmExperienceView> = p.retrieved.iter().map(|(e, _)| e.clone()).collect();
    prompt_response(
        drivelm_conversation(&p.query, &views),
        p.retrieved.iter().map(|(e, s)| (e.id.as_str(), *s)),
    )
}

/// Drives a prepared situation of either dataset; DriveLM verifies the chosen option with its
/// own MLN and re-asks without the options it rules out.
pub async fn drive_any(
    p: &Preparation,
    mllm: &dyn Mllm,
    options: &DriveOptions,
) -> Result<Result<Outcome, Box<DriveError>>, DriveServiceError> {
    let p = match p {
        Preparation::Bddx(p) => return Ok(drive(p, mllm, options).await?.map(Outcome::Bddx)),
        Preparation::DriveLm(p) => p,
    };
    let verifier = MlnVerifier::new(Family::DriveLm, options.rules)?;
    let cfg = DriveConfig {
        reprompts: options.reprompts,
        ..DriveConfig::default()
    };
    Ok(
        safeauto_pipeline::drive::run_drivelm(&p.query, &p.retrieved, mllm, &verifier, &cfg)
            .await
            .map(Outcome::DriveLm)
            .map_err(Box::new),
    )
}
