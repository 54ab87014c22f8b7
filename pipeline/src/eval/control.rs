//! External control predictions in the COCO-caption style many driving papers publish:
//! predictions `[{"image_id": "2010", "caption": "Speed: 2.22 Course: -0.14"}]`, ground truth
//! `{"2010": {"speed": 2.22, "course": -0.14}}`.
//!
//! Published files do not always cover the ground truth, and some repeat an `image_id`, so the
//! report gives two views, each with RMSE and A_delta over the same rows: the predicted rows
//! (how a peer that drops what it cannot score reports itself) and every ground-truth row with a
//! missing or unparsable prediction counted as a miss, with the coverage between them.

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

use super::metrics::{coverage_views, SignalMetrics};
use crate::parser::control_answer;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{file}: not valid JSON of the expected shape: {source}")]
    Json {
        file: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error(
        "predictions: image_id {id} appears {count} times ({ids} repeated ids in all); choose \
         which rows to score with --duplicates first|last|all"
    )]
    Duplicate {
        id: String,
        count: usize,
        ids: usize,
    },
}

/// What to do with repeated `image_id`s in a predictions file.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Duplicates {
    /// Refuse the file.
    #[default]
    Error,
    /// Score the first row of each id.
    First,
    /// Score the last row of each id.
    Last,
    /// Score every row against its ground truth (a repeated id counts as many times).
    All,
}

impl Duplicates {
    pub fn name(self) -> &'static str {
        match self {
            Duplicates::Error => "error",
            Duplicates::First => "first",
            Duplicates::Last => "last",
            Duplicates::All => "all",
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ControlOptions {
    /// Both files hold halved course (SafeAuto's convention): compare x2.
    pub halved_course: bool,
    pub duplicates: Duplicates,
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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DuplicatesReport {
    pub mode: Duplicates,
    /// Ids that appear more than once.
    pub repeated_ids: usize,
    /// Prediction rows not scored because of `first`/`last`.
    pub rows_dropped: usize,
    /// Up to 5 repeated ids, in file order of their first appearance.
    pub examples: Vec<String>,
}

/// The all-rows view of both signals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AllRows {
    pub speed: SignalMetrics,
    pub course: SignalMetrics,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlReport {
    /// Ground-truth rows.
    pub n: usize,
    /// Rows in the predictions file.
    pub prediction_rows: usize,
    /// Ground-truth ids without a prediction.
    pub missing: usize,
    /// Scored predictions whose caption did not parse.
    pub unparsable: usize,
    /// Predicted ids absent from the ground truth (ignored).
    pub extra: usize,
    pub duplicates: DuplicatesReport,
    /// Ground-truth ids with at least one usable prediction, and their share of `n`.
    pub covered: usize,
    pub coverage: f64,
    pub halved_course: bool,
    /// Over the predicted rows: RMSE and A_delta both over the scored rows whose caption parsed.
    pub speed: SignalMetrics,
    pub course: SignalMetrics,
    /// Over every ground-truth row (and every extra row `--duplicates all` scores): a missing or
    /// unparsable prediction is a miss for every A_delta, and RMSE is undefined while any is.
    pub all_rows: AllRows,
}

/// Scores prediction text against ground-truth text.
pub fn control(
    pred_json: &str,
    gt_json: &str,
    options: &ControlOptions,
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
    let prediction_rows = preds.len();
    // Captions per id in file order, and ids in order of first appearance.
    let mut by_id: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut first_seen = Vec::new();
    for p in preds {
        let id = p.image_id.key();
        let rows = by_id.entry(id.clone()).or_default();
        if rows.is_empty() {
            first_seen.push(id);
        }
        rows.push(p.caption);
    }
    let repeated: Vec<&String> = first_seen
        .iter()
        .filter(|id| by_id[*id].len() > 1)
        .collect();
    if let (Duplicates::Error, Some(id)) = (options.duplicates, repeated.first()) {
        return Err(EvalError::Duplicate {
            id: (*id).clone(),
            count: by_id[*id].len(),
            ids: repeated.len(),
        });
    }
    let mut rows_dropped = 0;
    if matches!(options.duplicates, Duplicates::First | Duplicates::Last) {
        for rows in by_id.values_mut().filter(|r| r.len() > 1) {
            rows_dropped += rows.len() - 1;
            if options.duplicates == Duplicates::First {
                rows.truncate(1);
            } else {
                rows.drain(..rows.len() - 1);
            }
        }
    }
    let scale = if options.halved_course { 2.0 } else { 1.0 };
    let (mut speed, mut course) = (Vec::new(), Vec::new());
    let (mut missing, mut unparsable, mut covered) = (0, 0, 0);
    for (id, t) in &gt {
        let Some(captions) = by_id.get(id) else {
            missing += 1;
            speed.push((t.speed, None));
            course.push((scale * t.course, None));
            continue;
        };
        let mut usable = false;
        for c in captions {
            let v = control_answer(c);
            unparsable += usize::from(v.is_none());
            usable |= v.is_some();
            speed.push((t.speed, v.map(|p| p.0)));
            course.push((scale * t.course, v.map(|p| scale * p.1)));
        }
        covered += usize::from(usable);
    }
    let extra = by_id.keys().filter(|k| !gt.contains_key(*k)).count();
    let (speed, course) = (coverage_views(&speed), coverage_views(&course));
    Ok(ControlReport {
        n: gt.len(),
        prediction_rows,
        missing,
        unparsable,
        extra,
        duplicates: DuplicatesReport {
            mode: options.duplicates,
            repeated_ids: repeated.len(),
            rows_dropped,
            examples: repeated.iter().take(5).map(|s| (*s).clone()).collect(),
        },
        covered,
        coverage: if gt.is_empty() {
            0.0
        } else {
            covered as f64 / gt.len() as f64
        },
        halved_course: options.halved_course,
        speed: speed.predicted,
        course: course.predicted,
        all_rows: AllRows {
            speed: speed.all_rows,
            course: course.all_rows,
        },
    })
}

impl fmt::Display for ControlReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "control: {} ground-truth rows, {} prediction rows; covered {} ({:.1}%), missing {}, \
             unparsable {}, extra {}; course {}",
            self.n,
            self.prediction_rows,
            self.covered,
            100.0 * self.coverage,
            self.missing,
            self.unparsable,
            self.extra,
            if self.halved_course { "x2" } else { "as given" }
        )?;
        let d = &self.duplicates;
        if d.repeated_ids > 0 {
            writeln!(
                f,
                "repeated image_ids: {} (e.g. {}), --duplicates {}: {}",
                d.repeated_ids,
                d.examples.join(", "),
                d.mode.name(),
                if d.rows_dropped > 0 {
                    format!("{} rows not scored", d.rows_dropped)
                } else {
                    "every row scored".into()
                }
            )?;
        }
        writeln!(
            f,
            "over the {} predicted rows (RMSE and A_delta over these rows, as a peer that drops \
             failures reports):",
            self.speed.n
        )?;
        writeln!(f, "  speed   {}", self.speed)?;
        writeln!(f, "  course  {}", self.course)?;
        let repeats = self.all_rows.speed.n.saturating_sub(self.n);
        writeln!(
            f,
            "over all {} ground-truth rows{} (missing or unparsable = a miss; RMSE undefined \
             while any is):",
            self.n,
            if repeats > 0 {
                format!(" and {repeats} repeated predictions")
            } else {
                String::new()
            }
        )?;
        writeln!(f, "  speed   {}", self.all_rows.speed)?;
        write!(f, "  course  {}", self.all_rows.course)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GT: &str = r#"{"1": {"speed": 1.0, "course": 0.5}, "2": {"speed": 2.0, "course": 0.0},
                         "3": {"speed": 3.0, "course": 0.0}, "4": {"speed": 4.0, "course": 0.0}}"#;

    /// Id 1 twice (first off by 0.2, second exact), id 2 once, 3 unparsable, 4 missing, 9 extra.
    const PRED: &str = r#"[{"image_id": 1, "caption": "Speed: 1.2 Course: 0.5"},
                           {"image_id": "2", "caption": "Speed: 2.0 Course: 0.0"},
                           {"image_id": "1", "caption": "Speed: 1.0 Course: 0.5"},
                           {"image_id": 3, "caption": "I cannot tell"},
                           {"image_id": 9, "caption": "Speed: 1 Course: 1"}]"#;

    fn run(mode: Duplicates) -> Result<ControlReport, EvalError> {
        control(
            PRED,
            GT,
            &ControlOptions {
                halved_course: false,
                duplicates: mode,
            },
        )
    }

    #[test]
    fn coco_style_files() {
        let pred = r#"[{"image_id": "2010", "caption": "Speed: 2.22 Course: -0.14"},
                       {"image_id": 7, "caption": "I cannot tell"},
                       {"image_id": "99", "caption": "Speed: 1 Course: 1"}]"#;
        let gt = r#"{"2010": {"speed": 2.32, "course": -0.14}, "7": {"speed": 1.0, "course": 0.0},
                     "8": {"speed": 3.0, "course": 1.0}}"#;
        let r = control(pred, gt, &ControlOptions::default()).unwrap();
        assert_eq!((r.n, r.missing, r.unparsable, r.extra), (3, 1, 1, 1));
        assert_eq!((r.covered, r.speed.n, r.speed.failed), (1, 1, 0));
        assert!((r.speed.rmse.unwrap() - 0.1).abs() < 1e-9);
        assert_eq!((r.all_rows.speed.n, r.all_rows.speed.failed), (3, 2));
        let halved = control(
            pred,
            gt,
            &ControlOptions {
                halved_course: true,
                ..ControlOptions::default()
            },
        )
        .unwrap();
        assert_eq!(halved.course.rmse, Some(0.0));
        assert!(matches!(
            control("{", gt, &ControlOptions::default()),
            Err(EvalError::Json {
                file: "predictions",
                ..
            })
        ));
    }

    #[test]
    fn repeated_ids_are_refused_by_default_naming_the_flag() {
        let e = run(Duplicates::Error).unwrap_err();
        assert!(
            matches!(&e, EvalError::Duplicate { id, count: 2, ids: 1 } if id == "1"),
            "{e:?}"
        );
        assert!(e.to_string().contains("--duplicates first|last|all"), "{e}");
    }

    #[test]
    fn first_last_and_all_score_the_rows_a_peer_would() {
        let first = run(Duplicates::First).unwrap();
        let last = run(Duplicates::Last).unwrap();
        let all = run(Duplicates::All).unwrap();
        for r in [&first, &last, &all] {
            assert_eq!(
                (
                    r.n,
                    r.prediction_rows,
                    r.missing,
                    r.unparsable,
                    r.extra,
                    r.covered
                ),
                (4, 5, 1, 1, 1, 2)
            );
            assert_eq!(r.coverage, 0.5);
            assert_eq!(r.duplicates.repeated_ids, 1);
            assert_eq!(r.duplicates.examples, vec!["1"]);
        }
        assert_eq!(first.duplicates.rows_dropped, 1);
        assert_eq!(all.duplicates.rows_dropped, 0);
        // first: id 1 off by 0.2 and id 2 exact; last: both exact; all: three rows, one off.
        assert!((first.speed.rmse.unwrap() - (0.04f64 / 2.0).sqrt()).abs() < 1e-9);
        assert_eq!(last.speed.rmse, Some(0.0));
        assert_eq!(all.speed.n, 3);
        assert!((all.speed.rmse.unwrap() - (0.04f64 / 3.0).sqrt()).abs() < 1e-9);
        // A0.1 over the predicted rows vs over every ground-truth row (3 and 4 are misses).
        assert_eq!(first.speed.a_delta[0], (0.1, 50.0));
        assert_eq!(first.all_rows.speed.a_delta[0], (0.1, 25.0));
        assert_eq!(last.speed.a_delta[0], (0.1, 100.0));
        assert_eq!(last.all_rows.speed.a_delta[0], (0.1, 50.0));
        assert_eq!((all.all_rows.speed.n, all.all_rows.speed.failed), (5, 2));
        assert_eq!(all.all_rows.speed.a_delta[0], (0.1, 40.0));
        assert_eq!(all.all_rows.speed.rmse, None);
    }

    #[test]
    fn json_and_human_reports_show_both_views() {
        let r = run(Duplicates::Last).unwrap();
        let j = serde_json::to_value(&r).unwrap();
        assert_eq!(j["duplicates"]["mode"], "last");
        assert_eq!(j["duplicates"]["rows_dropped"], 1);
        assert_eq!(j["coverage"], 0.5);
        assert_eq!(j["speed"]["n"], 2);
        assert_eq!(j["speed"]["rmse"], 0.0);
        assert_eq!(j["all_rows"]["speed"]["n"], 4);
        assert_eq!(j["all_rows"]["speed"]["failed"], 2);
        assert!(j["all_rows"]["speed"]["rmse"].is_null());
        assert_eq!(j["all_rows"]["course"]["a_delta"][0][1], 50.0);
        let back: ControlReport = serde_json::from_value(j).unwrap();
        assert_eq!(back, r);
        let text = r.to_string();
        assert!(
            text.contains("covered 2 (50.0%), missing 1, unparsable 1, extra 1"),
            "{text}"
        );
        assert!(
            text.contains("repeated image_ids: 1 (e.g. 1), --duplicates last: 1 rows not scored"),
            "{text}"
        );
        assert!(text.contains("over the 2 predicted rows"), "{text}");
        assert!(text.contains("over all 4 ground-truth rows"), "{text}");
        assert!(text.contains("speed   RMSE 0.000  A0.1=100.0%"), "{text}");
        assert!(text.contains("speed   RMSE n/a  A0.1=50.0%"), "{text}");
        assert!(!run(Duplicates::All)
            .unwrap()
            .to_string()
            .contains("not scored"));
    }
}
