//! OpenAI-compatible `/chat/completions` client over plain HTTP (reqwest, no TLS: the endpoint
//! is a local vLLM/SGLang/llama.cpp server). Bounded retries with exponential backoff on
//! connection errors, timeouts, 429 and 5xx; other statuses and malformed bodies fail at once.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::{BoxFuture, Mllm, MllmError, MllmRequest};
use crate::prompt::{Role, Turn};

/// How media references reach the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum MediaMode {
    /// Appended to the first user message as text ("Media: a.mp4, b.mp4"); works everywhere.
    #[default]
    Text,
    /// vLLM-style content parts: `{"type": "video_url", "video_url": {"url": ...}}` per reference
    /// (`image_url` for .jpg/.png), then the text part.
    ContentParts,
}

/// Client settings (the CLI/REST layer fills these from flags or config).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OpenAiConfig {
    /// e.g. "http://127.0.0.1:8000/v1"; "/chat/completions" is appended.
    pub base_url: String,
    pub model: String,
    /// Name of the environment variable holding the API key; `None` sends no key.
    pub api_key_env: Option<String>,
    pub timeout: Duration,
    /// Extra attempts after the first.
    pub max_retries: u32,
    /// Wait before retry k is `backoff * 2^k`.
    pub backoff: Duration,
    pub max_tokens: u32,
    pub temperature: f32,
    pub media: MediaMode,
}

impl Default for OpenAiConfig {
    fn default() -> Self {
        OpenAiConfig {
            base_url: "http://127.0.0.1:8000/v1".into(),
            model: "safeauto-video-llava".into(),
            api_key_env: None,
            timeout: Duration::from_secs(60),
            max_retries: 2,
            backoff: Duration::from_millis(500),
            max_tokens: 128,
            temperature: 0.0,
            media: MediaMode::Text,
        }
    }
}

/// The HTTP back-end.
pub struct OpenAiClient {
    config: OpenAiConfig,
    url: String,
    api_key: Option<String>,
    http: reqwest::Client,
}

enum Attempt {
    Retry(MllmError),
    Fail(MllmError),
}

impl OpenAiClient {
    /// Reads the API key now, so a missing variable fails at start-up rather than per request.
    pub fn new(config: OpenAiConfig) -> Result<Self, MllmError> {
        let api_key = match &config.api_key_env {
            Some(var) => Some(
                std::env::var(var).map_err(|_| MllmError::MissingApiKey { var: var.clone() })?,
            ),
            None => None,
        };
        let http = reqwest::Client::builder()
            .timeout(config.timeout)
            .build()
            .map_err(|e| MllmError::Unsupported(format!("HTTP client: {e}")))?;
        let url = format!("{}/chat/completions", config.base_url.trim_end_matches('/'));
        Ok(OpenAiClient {
            config,
            url,
            api_key,
            http,
        })
    }

    /// The JSON body for a conversation (public so the REST layer can show what it would send).
    pub fn request_body(&self, turns: &[Turn], media: &[String]) -> Value {
        let mut messages = Vec::with_capacity(turns.len());
        for (i, t) in turns.iter().enumerate() {
            let role = match t.from {
                Role::Human => "user",
                Role::Gpt => "assistant",
            };
            let content = if i == 0 && !media.is_empty() {
                match self.config.media {
                    MediaMode::Text => json!(format!("{}\nMedia: {}", t.value, media.join(", "))),
                    MediaMode::ContentParts => {
                        let mut parts: Vec<Value> = media
                            .iter()
                            .map(|m| {
                                let lower = m.to_lowercase();
                                if lower.ends_with(".jpg")
                                    || lower.ends_with(".jpeg")
                                    || lower.ends_with(".png")
                                {
                                    json!({"type": "image_url", "image_url": {"url": m}})
                                } else {
                                    json!({"type": "video_url", "video_url": {"url": m}})
                                }
                            })
                            .collect();
                        parts.push(json!({"type": "text", "text": t.value}));
                        Value::Array(parts)
                    }
                }
            } else {
                json!(t.value)
            };
            messages.push(json!({"role": role, "content": content}));
        }
        json!({
            "model": self.config.model,
            "messages": messages,
            "max_tokens": self.config.max_tokens,
            "temperature": self.config.temperature,
        })
    }

    async fn attempt(&self, body: &Value, attempts: u32) -> Result<String, Attempt> {
        let mut req = self.http.post(&self.url).json(body);
        if let Some(key) = &self.api_key {
            req = req.bearer_auth(key);
        }
        let resp = match req.send().await {
            Ok(r) => r,
            Err(e) => return Err(Attempt::Retry(self.transport_error(&e, attempts))),
        };
        let status = resp.status();
        let text = match resp.text().await {
            Ok(t) => t,
            Err(e) => return Err(Attempt::Retry(self.transport_error(&e, attempts))),
        };
        if !status.is_success() {
            let err = MllmError::BadStatus {
                url: self.url.clone(),
                status: status.as_u16(),
                attempts,
                body: text.chars().take(300).collect(),
            };
            return Err(if status.is_server_error() || status.as_u16() == 429 {
                Attempt::Retry(err)
            } else {
                Attempt::Fail(err)
            });
        }
        parse_completion(&text).map_err(|detail| {
            Attempt::Fail(MllmError::Garbage {
                url: self.url.clone(),
                detail,
            })
        })
    }

    fn transport_error(&self, e: &reqwest::Error, attempts: u32) -> MllmError {
        if e.is_timeout() {
            MllmError::Timeout {
                url: self.url.clone(),
                timeout_ms: self.config.timeout.as_millis() as u64,
                attempts,
            }
        } else {
            MllmError::Unreachable {
                url: self.url.clone(),
                attempts,
                detail: e.to_string(),
            }
        }
    }

    /// Sends a conversation, retrying transient failures.
    pub async fn complete(&self, turns: &[Turn], media: &[String]) -> Result<String, MllmError> {
        let body = self.request_body(turns, media);
        let mut attempt = 0u32;
        loop {
            attempt += 1;
            match self.attempt(&body, attempt).await {
                Ok(answer) => return Ok(answer),
                Err(Attempt::Fail(e)) => return Err(e),
                Err(Attempt::Retry(e)) => {
                    if attempt > self.config.max_retries {
                        return Err(e);
                    }
                    let wait = self.config.backoff * 2u32.saturating_pow(attempt - 1);
                    tracing::warn!(url = %self.url, attempt, error = %e, "retrying MLLM request");
                    tokio::time::sleep(wait).await;
                }
            }
        }
    }
}

#[derive(Deserialize)]
struct Completion {
    choices: Vec<Choice>,
}
#[derive(Deserialize)]
struct Choice {
    message: Message,
}
#[derive(Deserialize)]
struct Message {
    content: Option<String>,
}

fn parse_completion(text: &str) -> Result<String, String> {
    let c: Completion = serde_json::from_str(text).map_err(|e| {
        format!(
            "{e}; body starts {:?}",
            text.chars().take(80).collect::<String>()
        )
    })?;
    let content = c
        .choices
        .into_iter()
        .next()
        .ok_or("no choices")?
        .message
        .content
        .ok_or("choices[0].message.content is null")?;
    if content.trim().is_empty() {
        return Err("empty answer".into());
    }
    Ok(content.trim().to_string())
}

impl Mllm for OpenAiClient {
    fn name(&self) -> String {
        format!("openai:{}", self.config.model)
    }
    fn answer<'a>(&'a self, request: MllmRequest<'a>) -> BoxFuture<'a, Result<String, MllmError>> {
        Box::pin(self.complete(request.turns, request.media))
    }
}
