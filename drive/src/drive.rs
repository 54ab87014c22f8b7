//! A drive's request, options and `/prompt` answer, whatever the dataset: each dataset family
//! prepares, prompts and drives them its own way.

use safeauto_pipeline::prompt::Conversation;
use safeauto_pipeline::ViewError;
use safeauto_storage::{FieldError, Schema};
use serde::Serialize;

use crate::error::DriveServiceError;
use crate::retrieve::Situation;
use crate::rules::{Family, RuleSet};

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

/// The MLN family a collection drives with, or why its schema cannot drive.
pub fn supported(schema: &Schema) -> Result<Family, DriveServiceError> {
    match Family::of(schema) {
        Some(f) if schema.modalities.contains_key("control") => Ok(f),
        _ => Err(DriveServiceError::Unsupported(schema.name.clone())),
    }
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

/// The `/prompt` answer of any family; bad control in a view is the caller's input: a field
/// error.
pub(crate) fn prompt_response<'a>(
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
