//! External control predictions in the COCO-caption style many driving papers publish:
//! predictions `[{"image_id": "2010", "caption": "Speed: 2.22 Course: -0.14"}]`, ground truth
//! `{"2010": {"speed": 2.22, "course": -0.14}}`.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::metrics::{signal_metrics, SignalMetrics};
use crate::parser::control_answer;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{file}: not valid JSON of the expected shape: {source}")]
    Json {
        file: &'static str,
        source: serde_json::Error,
    },
    #[error("predictions: image_id {id} appears twice")]
    Duplicate { id: String },
}

#[derive(Deserialize)]
struct Caption {
    image_id: IdValue,
    caption: String,
}

/// COCO files use both numbers and strings as ids.
#[derive(Deserialize)]
#[serde(untagged)]
enum IdValue {
    Text(String),
    Number(i64),
}

impl IdValue {
    fn key(self) -> String {
        match self {
            IdValue::Text(s) => s,
            IdValue::Number(n) => n.to_string(),
        }
    }
}

#[derive(Deserialize)]
struct Truth {
    speed: f64,
    course: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ControlReport {
    pub n: usize,
    /// Ground-truth ids without a prediction, or whose caption did not parse.
    pub missing: usize,
    pub unparsable: usize,
    /// Predictions for ids absent from the ground truth (ignored).
    pub extra: usize,
    pub halved_course: bool,
    pub speed: SignalMetrics,
    pub course: SignalMetrics,
}

/// Scores prediction text against ground-truth text. `halved_course`: both files hold halved
/// course (SafeAuto's convention) and are compared x2.
pub fn control(
    pred_json: &str,
    gt_json: &str,
    halved_course: bool,
) -> Result<ControlReport, EvalError> {
    let preds: Vec<Caption> =
        serde_json::from_str(pred_json).map_err(|source| EvalError::Json {
            file: "predictions",
            source,
        })?;
    let gt: BTreeMap<String, Truth> =
        serde_json::from_str(gt_json).map_err(|source| EvalError::Json {
            file: "ground truth",
            source,
        })?;
    let mut by_id: BTreeMap<String, String> = BTreeMap::new();
    for p in preds {
        let id = p.image_id.key();
        if by_id.insert(id.clone(), p.caption).is_some() {
            return Err(EvalError::Duplicate { id });
        }
    }
    let scale = if halved_course { 2.0 } else { 1.0 };
    let (mut speed, mut course) = (Vec::new(), Vec::new());
    let (mut missing, mut unparsable) = (0, 0);
    for (id, t) in &gt {
        let parsed = match by_id.get(id) {
            None => {
                missing += 1;
                None
            }
            Some(c) => {
                let v = control_answer(c);
                unparsable += usize::from(v.is_none());
                v
            }
        };
        speed.push((t.speed, parsed.map(|p| p.0)));
        course.push((scale * t.course, parsed.map(|p| scale * p.1)));
    }
    let extra = by_id.keys().filter(|k| !gt.contains_key(*k)).count();
    Ok(ControlReport {
        n: gt.len(),
        missing,
        unparsable,
        extra,
        halved_course,
        speed: signal_metrics(&speed),
        course: signal_metrics(&course),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coco_style_files() {
        let pred = r#"[{"image_id": "2010", "caption": "Speed: 2.22 Course: -0.14"},
                       {"image_id": 7, "caption": "I cannot tell"},
                       {"image_id": "99", "caption": "Speed: 1 Course: 1"}]"#;
        let gt = r#"{"2010": {"speed": 2.32, "course": -0.14}, "7": {"speed": 1.0, "course": 0.0},
                     "8": {"speed": 3.0, "course": 1.0}}"#;
        let r = control(pred, gt, false).unwrap();
        assert_eq!((r.n, r.missing, r.unparsable, r.extra), (3, 1, 1, 1));
        assert_eq!(r.speed.failed, 2);
        assert!((r.speed.rmse.unwrap() - 0.1).abs() < 1e-9);
        let halved = control(pred, gt, true).unwrap();
        assert_eq!(halved.course.rmse, Some(0.0));
        assert!(matches!(
            control("{", gt, false),
            Err(EvalError::Json {
                file: "predictions",
                ..
            })
        ));
    }
}
