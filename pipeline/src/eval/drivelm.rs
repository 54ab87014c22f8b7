//! DriveLM behaviour accuracy: the multiple-choice letter, and its speed and steering parts
//! separately (the paper's "overall / speed / steering" columns). Unanswered items count wrong.

use serde::{Deserialize, Serialize};

use crate::drive::{DriveError, DriveLmOutcome};
use crate::parser::drivelm_options;

const SPEED: [&str; 4] = ["Normal", "Fast", "Slow", "Stop"];
const STEERING: [&str; 3] = ["Left", "Right", "Straight"];

/// One evaluated DriveLM query.
#[derive(Debug, Clone)]
pub struct DriveLmEvalItem {
    pub outcome: Result<DriveLmOutcome, DriveError>,
    /// The behaviour question as asked (with its options) and the correct letter.
    pub question: String,
    pub answer: char,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DriveLmReport {
    pub n: usize,
    pub failed: usize,
    pub unanswered: usize,
    pub accuracy: f64,
    pub speed_accuracy: f64,
    pub steering_accuracy: f64,
    pub reprompt_rate: f64,
    /// Exact-option accuracy of the first answer, before the MLN removed options and re-asked.
    pub accuracy_before_mln: f64,
    /// Answers whose final option breaks a hard rule under the query's predicates.
    pub hard_violations_after: usize,
}

pub fn drivelm(items: &[DriveLmEvalItem]) -> DriveLmReport {
    let n = items.len();
    let rate = |k: usize| if n == 0 { 0.0 } else { k as f64 / n as f64 };
    let (mut exact, mut speed, mut steer, mut unanswered, mut failed, mut reprompted) =
        (0, 0, 0, 0, 0, 0);
    let (mut before, mut violations) = (0, 0);
    for item in items {
        let Ok(out) = &item.outcome else {
            failed += 1;
            continue;
        };
        reprompted += usize::from(out.trace.reprompted);
        let Some(letter) = out.behavior else {
            unanswered += 1;
            continue;
        };
        let options = drivelm_options(&item.question);
        let preds = |l: char| {
            options
                .iter()
                .find(|o| o.letter == l)
                .map(|o| o.predicates.clone())
                .unwrap_or_default()
        };
        let (got, want) = (preds(letter), preds(item.answer));
        let set = |p: &[String]| p.iter().cloned().collect::<std::collections::BTreeSet<_>>();
        before += usize::from(
            !out.trace.predicates_before.is_empty()
                && set(&out.trace.predicates_before) == set(&want),
        );
        violations += usize::from(out.trace.verdicts.last().is_some_and(|v| v.hard_violation));
        let part =
            |names: &[&str], p: &[String]| p.iter().find(|x| names.contains(&x.as_str())).cloned();
        exact += usize::from(letter == item.answer);
        speed +=
            usize::from(part(&SPEED, &got).is_some() && part(&SPEED, &got) == part(&SPEED, &want));
        steer += usize::from(
            part(&STEERING, &got).is_some() && part(&STEERING, &got) == part(&STEERING, &want),
        );
    }
    DriveLmReport {
        n,
        failed,
        unanswered,
        accuracy: rate(exact),
        speed_accuracy: rate(speed),
        steering_accuracy: rate(steer),
        reprompt_rate: rate(reprompted),
        accuracy_before_mln: rate(before),
        hard_violations_after: violations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::Trace;

    fn outcome(letter: Option<char>) -> Result<DriveLmOutcome, DriveError> {
        Ok(DriveLmOutcome {
            safe_actions: String::new(),
            behavior: letter,
            behavior_predicates: vec![],
            removed_options: vec![],
            motion: String::new(),
            trace: Trace::default(),
        })
    }

    #[test]
    fn parts_are_scored_separately() {
        let q = "Please select the correct answer from the following options: A. The ego vehicle is going straight. The ego vehicle is driving fast. B. The ego vehicle is going straight. The ego vehicle is not moving. C. The ego vehicle is steering to the left. The ego vehicle is driving fast.";
        let item = |l| DriveLmEvalItem {
            outcome: outcome(l),
            question: q.into(),
            answer: 'A',
        };
        let r = drivelm(&[
            item(Some('A')),
            item(Some('B')),
            item(Some('C')),
            item(None),
        ]);
        assert_eq!(r.n, 4);
        assert_eq!(r.unanswered, 1);
        assert_eq!(r.accuracy, 0.25);
        assert_eq!(r.steering_accuracy, 0.5); // A and B go straight
        assert_eq!(r.speed_accuracy, 0.5); // A and C drive fast
        assert_eq!((r.accuracy_before_mln, r.hard_violations_after), (0.0, 0));
    }

    #[test]
    fn the_first_answer_and_the_final_verdict_are_scored_too() {
        let q = "options: A. The ego vehicle is going straight. The ego vehicle is driving fast. B. The ego vehicle is going straight. The ego vehicle is not moving.";
        let verdict = |hard: bool| crate::verify::Verification {
            consistent: !hard,
            map_world: vec![],
            map_probability: 1.0,
            mllm_world_probability: None,
            violated_rules: vec![],
            hard_violation: hard,
            suggestion: String::new(),
        };
        // Right at first (A), moved to B after a hard violation; and wrong at first, kept.
        let mut fixed = outcome(Some('B')).unwrap();
        fixed.trace.predicates_before = vec!["Fast".into(), "Straight".into()];
        fixed.trace.verdicts = vec![verdict(true), verdict(false)];
        let mut kept = outcome(Some('B')).unwrap();
        kept.trace.predicates_before = vec!["Straight".into(), "Stop".into()];
        kept.trace.verdicts = vec![verdict(true)];
        let item = |o| DriveLmEvalItem {
            outcome: Ok(o),
            question: q.into(),
            answer: 'A',
        };
        let r = drivelm(&[item(fixed), item(kept)]);
        assert_eq!(r.accuracy, 0.0);
        assert_eq!(r.accuracy_before_mln, 0.5);
        assert_eq!(r.hard_violations_after, 1);
    }
}
