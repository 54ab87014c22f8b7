//! MLLM back-ends behind one object-safe async trait: an OpenAI-compatible HTTP client (how a
//! user plugs in a fine-tuned Video-LLaVA behind vLLM, SGLang or llama.cpp), the offline
//! retrieval policy that is the embedded default, and the learned policy
//! ([`crate::policy::LearnedPolicy`]), which also reports its probabilities over action sets.

mod drivelm;
mod learned;
mod learned_drivelm;
mod openai;
mod retrieval;

use std::future::Future;
use std::pin::Pin;

use serde::Serialize;

pub use openai::{MediaMode, OpenAiClient, OpenAiConfig};
pub use retrieval::{RetrievalPolicy, VoteMode};

use crate::prompt::Turn;
use crate::verify::ActionProbabilities;
use crate::view::{DriveLmExperienceView, DriveLmQueryView, ExperienceView, QueryView};

/// A boxed future, so `&dyn Mllm` works without an async-trait macro.
pub type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// Which question a request asks; the retrieval policy answers by it, HTTP back-ends ignore it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Question {
    Action,
    Justification,
    Control,
    /// DriveLM's multiple-choice behaviour question.
    Behavior,
    /// DriveLM's safe-actions question.
    SafeActions,
    /// DriveLM's trajectory question.
    Motion,
}

/// One request: the conversation so far, ending with the human question to answer.
#[derive(Debug, Clone, Copy)]
pub struct MllmRequest<'a> {
    pub question: Question,
    pub turns: &'a [Turn],
    pub media: &'a [String],
    /// The retrieved experiences with their similarity, best first.
    pub retrieved: &'a [(ExperienceView, f32)],
    /// DriveLM drives: the retrieved DriveLM experiences with their similarity, best first.
    pub drivelm_retrieved: &'a [(DriveLmExperienceView, f32)],
    /// The world the re-prompt suggests (the MLN's MAP world, or the product of experts).
    pub suggested_actions: Option<&'a [String]>,
    /// The query situation itself, for back-ends that read inputs rather than prompt text.
    pub query: Option<&'a QueryView>,
    /// DriveLM drives: the query situation itself.
    pub drivelm_query: Option<&'a DriveLmQueryView>,
}

/// Why a back-end gave no usable answer.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Serialize)]
pub enum MllmError {
    #[error("MLLM endpoint {url} unreachable after {attempts} attempt(s): {detail}")]
    Unreachable {
        url: String,
        attempts: u32,
        detail: String,
    },
    #[error("MLLM endpoint {url} timed out after {timeout_ms} ms ({attempts} attempt(s))")]
    Timeout {
        url: String,
        timeout_ms: u64,
        attempts: u32,
    },
    #[error("MLLM endpoint {url} answered HTTP {status} after {attempts} attempt(s): {body}")]
    BadStatus {
        url: String,
        status: u16,
        attempts: u32,
        body: String,
    },
    #[error("MLLM endpoint {url} answered something that is not a chat completion: {detail}")]
    Garbage { url: String, detail: String },
    #[error("environment variable `{var}` (the API key) is not set")]
    MissingApiKey { var: String },
    #[error("MLLM back-end cannot answer: {0}")]
    Unsupported(String),
}

impl MllmError {
    /// Whether the caller waited too long (504) rather than got a bad answer (502).
    pub fn is_timeout(&self) -> bool {
        matches!(self, MllmError::Timeout { .. })
    }
}

/// A multimodal LLM that answers the last human turn of a conversation.
pub trait Mllm: Send + Sync {
    /// A short name for traces and reports ("retrieval", "openai:<model>").
    fn name(&self) -> String;
    fn answer<'a>(&'a self, request: MllmRequest<'a>) -> BoxFuture<'a, Result<String, MllmError>>;

    /// The back-end's probabilities over action sets for the action question of `request`, when
    /// it has them (a chat model does not). The drive combines them with the MLN.
    fn action_probabilities<'a>(
        &'a self,
        _request: MllmRequest<'a>,
    ) -> BoxFuture<'a, Result<Option<ActionProbabilities>, MllmError>> {
        Box::pin(async { Ok(None) })
    }

    /// The exponent on the MLN's world probabilities this back-end's probabilities were
    /// calibrated with for the rule set `rules` (by name), if any.
    fn mln_weight(&self, _rules: &str) -> Option<f64> {
        None
    }
}
