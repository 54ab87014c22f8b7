//! `/verify`, `/prompt` and `/drive` bodies.

use serde::Deserialize;
use serde_json::Value;

use safeauto_drive::drive::{MAX_K, MAX_REPROMPTS};
use safeauto_drive::{DriveOptions, DriveRequest, Family, RuleSet, Situation, VerifyRequest};
use safeauto_storage::experience::parse_experience;
use safeauto_storage::{FieldError, Schema};

use super::decode::{self, int_or, IntParam};
use crate::data::bddx::bddx_real_experience;

/// A `/prompt` or `/drive` body: `{"experience": {...}}` (the ingest format; `id` optional) or
/// `{"bddx_real": {...}}` (a bddx-real row), plus options.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveBody {
    pub experience: Option<Value>,
    pub bddx_real: Option<Value>,
    pub k: Option<IntParam>,
    pub rules: Option<RuleSet>,
    pub reprompts: Option<IntParam>,
    pub exclude_same_video: Option<bool>,
    /// Which of the server's back-ends answers this drive (absent: the one `serve --mllm` chose).
    pub mllm: Option<MllmName>,
    /// With the learned back-end: the policy id (absent: the collection's newest).
    pub policy: Option<String>,
}

/// A back-end a request may choose. An OpenAI endpoint is the server's to choose, never the
/// caller's (a request naming a URL would make the server an open proxy).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MllmName {
    /// The built-in retrieval policy.
    Retrieval,
    /// A policy trained on the collection (`train-policy`).
    Learned,
}

/// Which back-end a drive asked for.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct BackendChoice {
    pub mllm: Option<MllmName>,
    pub policy: Option<String>,
}

impl DriveBody {
    /// The request and the back-end it asks for.
    pub fn into_call(self, schema: &Schema) -> Result<(DriveRequest, BackendChoice), FieldError> {
        let mllm = match (self.mllm, &self.policy) {
            (Some(MllmName::Retrieval), Some(_)) => {
                return Err(FieldError::new(
                    "invalid_value",
                    "policy",
                    "a policy is the learned back-end's: give \"mllm\": \"learned\" or no mllm",
                ))
            }
            // Naming a policy asks for the learned back-end.
            (None, Some(_)) => Some(MllmName::Learned),
            (m, _) => m,
        };
        let backend = BackendChoice {
            mllm,
            policy: self.policy.clone(),
        };
        Ok((self.into_request(schema)?, backend))
    }

    pub fn into_request(self, schema: &Schema) -> Result<DriveRequest, FieldError> {
        let situation = match (self.experience, self.bddx_real) {
            (Some(mut e), None) => {
                let id = e.get("id").and_then(Value::as_str).map(str::to_string);
                if let Some(o) = e.as_object_mut() {
                    // The query situation need not be stored, so an id is optional.
                    o.entry("id").or_insert_with(|| Value::from("query"));
                }
                Situation {
                    id,
                    experience: parse_experience(&e, "experience", schema)?,
                }
            }
            (None, Some(_)) if Family::of(schema) == Some(Family::DriveLm) => {
                return Err(FieldError::new(
                    "invalid_value",
                    "bddx_real",
                    "a bddx-real row drives bddx collections: give the situation as experience",
                ))
            }
            (None, Some(r)) => Situation {
                id: r.get("id").and_then(Value::as_str).map(str::to_string),
                experience: bddx_real_experience(&r, "bddx_real", schema)?,
            },
            (Some(_), Some(_)) => {
                return Err(FieldError::new(
                    "invalid_value",
                    "bddx_real",
                    "give either experience or bddx_real, not both",
                ))
            }
            (None, None) => return Err(FieldError::new(
                "missing_field",
                "experience",
                "the query situation is required (experience, or bddx_real for a bddx-real row)",
            )),
        };
        let d = DriveOptions::default();
        let options = DriveOptions {
            k: int_or(&self.k, "k", d.k as u64, 1, MAX_K as u64)? as usize,
            rules: self.rules.unwrap_or(d.rules),
            reprompts: int_or(
                &self.reprompts,
                "reprompts",
                u64::from(d.reprompts),
                0,
                u64::from(MAX_REPROMPTS),
            )? as u32,
            exclude_same_video: self.exclude_same_video.unwrap_or(d.exclude_same_video),
        };
        Ok(DriveRequest { situation, options })
    }
}

pub fn parse_drive(bytes: &[u8], schema: &Schema) -> Result<DriveRequest, FieldError> {
    decode::object::<DriveBody>(bytes)?.into_request(schema)
}

/// A `/drive` body: the request and the back-end it asks for.
pub fn parse_drive_call(
    bytes: &[u8],
    schema: &Schema,
) -> Result<(DriveRequest, BackendChoice), FieldError> {
    decode::object::<DriveBody>(bytes)?.into_call(schema)
}

pub fn parse_verify(bytes: &[u8]) -> Result<VerifyRequest, FieldError> {
    decode::object(bytes)
}
