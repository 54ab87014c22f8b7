//! Which MLLM answers a drive.

use std::sync::Arc;
use std::time::Duration;

use safeauto_pipeline::mllm::VoteMode;
use safeauto_pipeline::{
    Mllm, MllmError, OpenAiClient, OpenAiConfig, RetrievalPolicy, TrainedPolicy,
};

/// Which MLLM answers.
#[derive(Debug, Clone)]
pub enum MllmChoice {
    /// The built-in policy: answers from the retrieved experiences, needs no model.
    Retrieval(VoteMode),
    /// An OpenAI-compatible chat-completions endpoint (vLLM, SGLang, llama.cpp...).
    OpenAi(OpenAiConfig),
    /// A policy trained on a collection (`train-policy`), loaded from its models directory.
    Learned(Arc<TrainedPolicy>),
}

impl Default for MllmChoice {
    fn default() -> Self {
        MllmChoice::Retrieval(VoteMode::default())
    }
}

/// Builds the back-end (reads the API key now, so a missing variable fails at start-up).
pub fn build_mllm(choice: &MllmChoice) -> Result<Arc<dyn Mllm>, MllmError> {
    Ok(match choice {
        MllmChoice::Retrieval(mode) => Arc::new(RetrievalPolicy::new(*mode)),
        MllmChoice::OpenAi(cfg) => Arc::new(OpenAiClient::new(cfg.clone())?),
        MllmChoice::Learned(policy) => Arc::clone(policy) as Arc<dyn Mllm>,
    })
}

/// Convenience for flags: an OpenAI config from URL, model, key variable and timeout.
pub fn openai_config(
    url: &str,
    model: &str,
    api_key_env: Option<String>,
    timeout_s: f64,
    retries: u32,
) -> OpenAiConfig {
    OpenAiConfig {
        base_url: url.to_string(),
        model: model.to_string(),
        api_key_env,
        timeout: Duration::from_secs_f64(timeout_s.max(0.001)),
        max_retries: retries,
        ..OpenAiConfig::default()
    }
}
