//! DriveLM: what its stored payload fields mean to the drive pipeline.
//!
//! Payload conventions (the only place that knows them): `images` lists the 6 camera images
//! (CAM_FRONT, CAM_FRONT_LEFT, CAM_FRONT_RIGHT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT),
//! `safe_actions` answers "what are safe actions to take for the ego vehicle?",
//! `behavior_question` is the multiple-choice behaviour question ("... options: A. <s>. <s>.
//! B. ...") and `behavior_answer` its chosen letter, `future_positions` the 6 future (x, y)
//! positions relative to the current frame as `[[x, y], ...]`. The 42-float `control` vector
//! (position, speed, orientation x 7 (x, y) pairs, channel-major) is the stored modality. A
//! query situation carries `behavior_question` (required) and `images` (optional) the same way.

use serde_json::Value;

use safeauto_collection::{Hit, Payload};
use safeauto_drive::{DriveServiceError, ExperienceReader};
use safeauto_pipeline::{DriveLmExperienceView, ExperienceView};

/// Reads stored DriveLM experiences as the DriveLM prompt's examples.
pub struct DriveLm;

/// Camera images per DriveLM experience.
pub const CAMERAS: usize = 6;

impl ExperienceReader for DriveLm {
    fn view(&self, hit: &Hit) -> Result<ExperienceView, DriveServiceError> {
        Err(DriveServiceError::Unusable {
            id: hit.id.clone(),
            field: "payload",
            want: "a BDD-X experience (this is a DriveLM one)",
        })
    }

    fn media_ref(&self, payload: &Payload) -> Option<String> {
        payload
            .get("images")
            .and_then(Value::as_array)
            .and_then(|a| a.first())
            .and_then(Value::as_str)
            .map(str::to_string)
    }

    fn drivelm_view(&self, hit: &Hit) -> Result<DriveLmExperienceView, DriveServiceError> {
        let bad = |field: &'static str, want: &'static str| DriveServiceError::Unusable {
            id: hit.id.clone(),
            field,
            want,
        };
        let p = &hit.payload;
        let text = |field: &'static str| {
            p.get(field)
                .and_then(Value::as_str)
                .map(str::to_string)
                .ok_or_else(|| bad(field, "a string"))
        };
        let images = p
            .get("images")
            .and_then(Value::as_array)
            .filter(|a| a.len() == CAMERAS)
            .and_then(|a| {
                a.iter()
                    .map(|x| x.as_str().map(str::to_string))
                    .collect::<Option<Vec<_>>>()
            })
            .ok_or_else(|| bad("images", "a list of 6 image paths"))?;
        let future_positions = p
            .get("future_positions")
            .and_then(Value::as_array)
            .and_then(|a| a.iter().map(pair).collect::<Option<Vec<_>>>())
            .filter(|v| !v.is_empty())
            .ok_or_else(|| bad("future_positions", "a list of [x, y] number pairs"))?;
        let control = hit
            .vectors
            .as_ref()
            .and_then(|v| v.get("control"))
            .cloned()
            .ok_or_else(|| bad("control", "a stored control vector"))?;
        Ok(DriveLmExperienceView {
            id: hit.id.clone(),
            images,
            safe_actions: text("safe_actions")?,
            behavior_question: text("behavior_question")?,
            behavior_answer: text("behavior_answer")?,
            control,
            future_positions,
        })
    }
}

fn pair(v: &Value) -> Option<(f32, f32)> {
    match v.as_array()?.as_slice() {
        [x, y] => Some((x.as_f64()? as f32, y.as_f64()? as f32)),
        _ => None,
    }
}
