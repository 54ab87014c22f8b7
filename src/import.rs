//! Importers from published dataset formats into the service's experience format.
//!
//! `bddx-real` (the JSONL joined from SafeAuto's release, described in DEVELOPERS.md): `control`
//! becomes the 28-float vector (speed, curvature, acceleration, course x 7), `predicates` the
//! `env_predicates` + `cs_predicates`, `text` the action + " " + lower-cased justification, and every
//! other field goes to the payload. Ground-truth `action_predicates` are labels: payload only.

use serde_json::{json, Map, Value};

use crate::experience::FieldError;

pub const CONTROL_CHANNELS: [&str; 4] = ["speed", "curvature", "acceleration", "course"];

/// The scenario text SafeAuto's ranking loss uses: action + " " + lower-cased justification.
pub fn scenario_text(action: &str, justification: &str) -> String {
    format!("{} {}", action.trim(), justification.trim().to_lowercase())
}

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
