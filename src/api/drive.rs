//! `/verify`, `/prompt` and `/drive` bodies.

use serde::Deserialize;
use serde_json::Value;

use safeauto_drive::drive::{MAX_K, MAX_REPROMPTS};
use safeauto_drive::{DriveOptions, DriveRequest, RuleSet, Situation, VerifyRequest};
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
}

impl DriveBody {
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

pub fn parse_verify(bytes: &[u8]) -> Result<VerifyRequest, FieldError> {
    decode::object(bytes)
}
