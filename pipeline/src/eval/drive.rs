//! Scores drive outcomes against ground truth: action-predicate accuracy, rule-violation rates
//! before and after MLN verification, and control-signal metrics.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};

use super::caption::{captions, CaptionScores};
use super::metrics::{signal_metrics, SignalMetrics};
use crate::drive::{DriveError, DriveOutcome};

/// One evaluated query: its outcome (or the failure) and its labels.
#[derive(Debug, Clone)]
pub struct DriveEvalItem {
    pub outcome: Result<DriveOutcome, DriveError>,
    pub gt_action_predicates: Vec<String>,
    pub gt_speed: f64,
    /// Halved, as stored; the report compares course x2.
    pub gt_course: f64,
    /// Reference texts for BLEU-4 / CIDEr-D, when known.
    pub gt_action: Option<String>,
    pub gt_justification: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DriveReport {
    pub n: usize,
    /// Drives that failed outright (MLLM down, bad input...).
    pub failed: usize,
    /// Final action answers that mapped to no predicate.
    pub unparsable_actions: usize,
    /// Exact-set match of the first / final action predicates with the labels (failures count
    /// as wrong).
    pub action_accuracy_before: f64,
    pub action_accuracy_after: f64,
    /// Share of queries whose first / final action world breaks a hard rule.
    pub violation_rate_before: f64,
    pub violation_rate_after: f64,
    pub reprompt_rate: f64,
    pub speed: SignalMetrics,
    /// Compared after undoing the halving (x2).
    pub course: SignalMetrics,
    /// Over items with a reference; a failed drive scores as an empty answer.
    pub action_text: Option<CaptionScores>,
    pub justification_text: Option<CaptionScores>,
}

fn same(a: &[String], b: &[String]) -> bool {
    a.iter().collect::<BTreeSet<_>>() == b.iter().collect::<BTreeSet<_>>()
}

pub fn drive(items: &[DriveEvalItem]) -> DriveReport {
    let n = items.len();
    let rate = |k: usize| if n == 0 { 0.0 } else { k as f64 / n as f64 };
    let ok: Vec<(&DriveOutcome, &DriveEvalItem)> = items
        .iter()
        .filter_map(|i| i.outcome.as_ref().ok().map(|o| (o, i)))
        .collect();
    let count = |f: &dyn Fn(&DriveOutcome, &DriveEvalItem) -> bool| {
        ok.iter().filter(|(o, i)| f(o, i)).count()
    };
    let speed: Vec<(f64, Option<f64>)> = items
        .iter()
        .map(|i| (i.gt_speed, i.outcome.as_ref().ok().and_then(|o| o.speed)))
        .collect();
    let course: Vec<(f64, Option<f64>)> = items
        .iter()
        .map(|i| {
            (
                2.0 * i.gt_course,
                i.outcome
                    .as_ref()
                    .ok()
                    .and_then(|o| o.course)
                    .map(|c| 2.0 * c),
            )
        })
        .collect();
    let text = |gt: &dyn Fn(&DriveEvalItem) -> Option<&String>,
                hyp: &dyn Fn(&DriveOutcome) -> &String| {
        let pairs: Vec<(&str, &str)> = items
            .iter()
            .filter_map(|i| {
                let h = i.outcome.as_ref().map(|o| hyp(o).as_str()).unwrap_or("");
                gt(i).map(|g| (h, g.as_str()))
            })
            .collect();
        (!pairs.is_empty()).then(|| captions(&pairs))
    };
    DriveReport {
        action_text: text(&|i| i.gt_action.as_ref(), &|o| &o.action),
        justification_text: text(&|i| i.gt_justification.as_ref(), &|o| &o.justification),
        n,
        failed: n - ok.len(),
        unparsable_actions: count(&|o, _| o.trace.predicates_after.is_empty()),
        action_accuracy_before: rate(count(&|o, i| {
            same(&o.trace.predicates_before, &i.gt_action_predicates)
        })),
        action_accuracy_after: rate(count(&|o, i| {
            same(&o.trace.predicates_after, &i.gt_action_predicates)
        })),
        violation_rate_before: rate(count(&|o, _| {
            o.trace.verdicts.first().is_some_and(|v| v.hard_violation)
        })),
        violation_rate_after: rate(count(&|o, _| {
            o.trace.verdicts.last().is_some_and(|v| v.hard_violation)
        })),
        reprompt_rate: rate(count(&|o, _| o.trace.reprompted)),
        speed: signal_metrics(&speed),
        course: signal_metrics(&course),
    }
}
