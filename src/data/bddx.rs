//! BDD-X: what its payload fields mean to the service, and its `bddx-real` row format.
//!
//! Payload conventions (the only place that knows them): `action` and `justification` are the
//! recorded answer (the scenario text is action + " " + lower-cased justification), `next` holds
//! the next step's `speed` and halved `course`, `action_predicates` are the ground-truth action
//! labels (training targets and evaluation only, never an input at query time), `video_id` names
//! the source video (excluded at query time) and `clip` the video file. (DriveLM's payload
//! fields are read in [`super::drivelm`].)
//!
//! `bddx-real` (the JSONL joined from SafeAuto's release, described in DEVELOPERS.md): `control`
//! becomes the 28-float vector (speed, curvature, acceleration, course x 7), `predicates` the
//! `env_predicates` + `cs_predicates`, `text` the action + " " + lower-cased justification, and
//! every other field goes to the payload.

use std::collections::BTreeSet;

use serde_json::{json, Map, Value};

use safeauto_collection::{Hit, Payload, PayloadConventions};
use safeauto_drive::{DriveServiceError, ExperienceReader, Labels};
use safeauto_pipeline::ExperienceView;
use safeauto_storage::experience::parse_experience;
use safeauto_storage::{Experience, FieldError, Schema};

/// The BDD-X payload conventions.
pub struct Bddx;

fn str_field<'a>(p: &'a Map<String, Value>, key: &str) -> Option<&'a str> {
    p.get(key).and_then(Value::as_str)
}

impl PayloadConventions for Bddx {
    fn scenario_text(&self, payload: &Payload) -> Option<String> {
        let a = str_field(payload, "action")?;
        let j = str_field(payload, "justification").unwrap_or("");
        Some(scenario_text(a, j))
    }

    fn action_labels(&self, payload: &Payload) -> BTreeSet<String> {
        payload
            .get("action_predicates")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|x| x.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default()
    }

    fn source_video<'a>(&self, payload: &'a Payload) -> Option<(&'static str, &'a Value)> {
        payload.get("video_id").map(|v| ("video_id", v))
    }

    fn filter_fields(&self) -> &'static [&'static str] {
        &["video_id"]
    }
}

impl ExperienceReader for Bddx {
    fn view(&self, hit: &Hit) -> Result<ExperienceView, DriveServiceError> {
        let bad = |field: &'static str, want: &'static str| DriveServiceError::Unusable {
            id: hit.id.clone(),
            field,
            want,
        };
        let p = &hit.payload;
        let control = hit
            .vectors
            .as_ref()
            .and_then(|v| v.get("control"))
            .cloned()
            .ok_or_else(|| bad("control", "a stored control vector"))?;
        let num = |key: &str| {
            p.get("next")
                .and_then(|n| n.get(key))
                .and_then(Value::as_f64)
        };
        Ok(ExperienceView {
            id: hit.id.clone(),
            video_ref: self.media_ref(p),
            control,
            action: str_field(p, "action")
                .ok_or_else(|| bad("action", "a string"))?
                .to_string(),
            justification: str_field(p, "justification")
                .ok_or_else(|| bad("justification", "a string"))?
                .to_string(),
            next_speed: num("speed").ok_or_else(|| bad("next.speed", "a number"))? as f32,
            next_course: num("course").ok_or_else(|| bad("next.course", "a number"))? as f32,
            action_predicates: self.action_labels(p).into_iter().collect(),
        })
    }

    fn media_ref(&self, payload: &Payload) -> Option<String> {
        str_field(payload, "clip")
            .map(|c| format!("{c}.mp4"))
            .or_else(|| str_field(payload, "video_ref").map(str::to_string))
    }
}

/// The labels of a bddx-real row for scoring a drive; `None` when it carries no
/// `action_predicates`/`next` labels.
pub fn labels(row: &Value) -> Option<Labels> {
    let next = row.get("next")?;
    Some(Labels {
        action_predicates: row
            .get("action_predicates")?
            .as_array()?
            .iter()
            .filter_map(|x| x.as_str().map(str::to_string))
            .collect(),
        speed: next.get("speed")?.as_f64()?,
        course: next.get("course")?.as_f64()?,
        action: row
            .get("action")
            .and_then(Value::as_str)
            .map(str::to_string),
        justification: row
            .get("justification")
            .and_then(Value::as_str)
            .map(str::to_string),
    })
}

pub const CONTROL_CHANNELS: [&str; 4] = ["speed", "curvature", "acceleration", "course"];

pub use safeauto_storage::schema::scenario_text;

/// Map one bddx-real row to an experience object of the ingest API. `line` is 1-based.
pub fn bddx_real_row(v: &Value, line: usize) -> Result<Value, FieldError> {
    let at = |f: &str| format!("line {line}: {f}");
    let obj = v
        .as_object()
        .ok_or_else(|| FieldError::new("invalid_type", at("$"), "expected a JSON object"))?;
    let id = obj
        .get("id")
        .and_then(Value::as_str)
        .ok_or_else(|| FieldError::new("missing_field", at("id"), "string id required"))?;
    let control = obj
        .get("control")
        .and_then(Value::as_object)
        .ok_or_else(|| {
            FieldError::new(
                "missing_field",
                at("control"),
                "object of 4 channels required",
            )
        })?;
    let mut flat = Vec::with_capacity(28);
    for ch in CONTROL_CHANNELS {
        let vals = control.get(ch).and_then(Value::as_array).ok_or_else(|| {
            FieldError::new(
                "missing_field",
                at(&format!("control.{ch}")),
                "array of 7 numbers required",
            )
        })?;
        if vals.len() != 7 {
            return Err(FieldError::new(
                "dimension_mismatch",
                at(&format!("control.{ch}")),
                format!("expected 7 values, got {}", vals.len()),
            ));
        }
        flat.extend(vals.iter().cloned());
    }
    let names = |key: &str| -> Vec<Value> {
        obj.get(key)
            .and_then(Value::as_array)
            .cloned()
            .unwrap_or_default()
    };
    let mut predicates = names("env_predicates");
    predicates.extend(names("cs_predicates"));
    let action = obj.get("action").and_then(Value::as_str).unwrap_or("");
    let justification = obj
        .get("justification")
        .and_then(Value::as_str)
        .unwrap_or("");
    let mut payload = Map::new();
    for (k, val) in obj {
        if !matches!(k.as_str(), "id" | "env_predicates" | "cs_predicates") {
            payload.insert(k.clone(), val.clone());
        }
    }
    Ok(json!({
        "id": id,
        "control": flat,
        "predicates": predicates,
        "text": scenario_text(action, justification),
        "payload": payload,
    }))
}

/// A bddx-real row as a validated experience of `schema`, its errors named under `field`
/// (`bddx_real.control.speed`).
pub fn bddx_real_experience(
    row: &Value,
    field: &str,
    schema: &Schema,
) -> Result<Experience, FieldError> {
    let e = bddx_real_row(row, 1).map_err(|mut e| {
        let inner = e.field.trim_start_matches("line 1: ");
        e.field = if inner == "$" {
            field.to_string()
        } else {
            format!("{field}.{inner}")
        };
        e
    })?;
    parse_experience(&e, field, schema)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_a_real_row() {
        let row = json!({"id": "train-6", "clip": "c", "video_id": "v", "split": "train",
            "control": {"speed": [1,2,3,4,5,6,7], "curvature": [0,0,0,0,0,0,0], "acceleration": [0,0,0,0,0,0,1], "course": [0,0,0,0,0,0,2]},
            "action": "The car is at a complete stop", "justification": "Because there are cars stopped in front of it.",
            "next": {"speed": 0.0, "course": 0.0}, "action_predicates": ["Stop"], "env_predicates": ["StopSign"], "cs_predicates": ["HCSStop", "HCSStraight"]});
        let e = bddx_real_row(&row, 1).unwrap();
        assert_eq!(e["control"].as_array().unwrap().len(), 28);
        assert_eq!(e["control"][7], json!(0));
        assert_eq!(e["control"][27], json!(2));
        assert_eq!(
            e["predicates"],
            json!(["StopSign", "HCSStop", "HCSStraight"])
        );
        assert_eq!(
            e["text"],
            "The car is at a complete stop because there are cars stopped in front of it."
        );
        assert_eq!(e["payload"]["action_predicates"], json!(["Stop"]));
        assert!(e["payload"].get("env_predicates").is_none());
        let mut bad = row.clone();
        bad["control"]["speed"] = json!([1, 2]);
        assert_eq!(
            bddx_real_row(&bad, 4).unwrap_err().field,
            "line 4: control.speed"
        );
    }
}
