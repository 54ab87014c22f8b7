//! The verify-and-reprompt loop with a rule-based verifier double.

mod common;

use std::sync::Mutex;

use common::RuleVerifier;
use safeauto_pipeline::drive::{run, run_drivelm, DriveErrorKind, DriveFailure};
use safeauto_pipeline::eval::{drive as eval_drive, DriveEvalItem};
use safeauto_pipeline::mllm::{BoxFuture, Question};
use safeauto_pipeline::{
    DriveConfig, DriveLmQueryView, ExperienceView, Mllm, MllmError, MllmRequest, QueryView,
    RetrievalPolicy, Stage,
};

fn experience(id: &str, action: &str, speed: f32) -> ExperienceView {
    ExperienceView {
        id: id.into(),
        video_ref: Some(format!("{id}.mp4")),
        control: vec![1.0; 28],
        action: action.into(),
        justification: format!("because of {id}."),
        next_speed: speed,
        next_course: 0.5,
        action_predicates: Vec::new(),
    }
}

fn query(preds: &[&str]) -> QueryView {
    QueryView {
        id: Some("q".into()),
        video_ref: Some("q.mp4".into()),
        control: vec![2.0; 28],
        predicates: preds.iter().map(|s| s.to_string()).collect(),
        video: None,
    }
}

#[tokio::test]
async fn consistent_answer_is_not_reprompted() {
    let retrieved = vec![
        (experience("a", "The car accelerates", 10.0), 0.9),
        (experience("b", "The car accelerates", 12.0), 0.3),
    ];
    let out = run(
        &query(&["HCSKeep"]),
        &retrieved,
        &RetrievalPolicy::default(),
        &RuleVerifier,
        &DriveConfig::default(),
    )
    .await
    .unwrap();
    assert_eq!(out.action, "The car accelerates");
    assert!(!out.trace.reprompted);
    assert_eq!(out.trace.prompts.len(), 3);
    assert_eq!(out.trace.retrieved_ids, vec!["a", "b"]);
    assert_eq!(out.justification, "because of a.");
    // Similarity-weighted mean: (0.9*10 + 0.3*12) / 1.2.
    assert!((out.speed.unwrap() - 10.5).abs() < 1e-3, "{:?}", out.speed);
    assert!((out.course.unwrap() - 0.5).abs() < 1e-3);
}

#[tokio::test]
async fn red_light_violation_is_reprompted_with_the_suggestion() {
    let retrieved = vec![
        (experience("go", "The car accelerates", 10.0), 0.9),
        (experience("stop", "The car slows down to a stop", 0.5), 0.2),
    ];
    let out = run(
        &query(&["SolidRedLight"]),
        &retrieved,
        &RetrievalPolicy::default(),
        &RuleVerifier,
        &DriveConfig::default(),
    )
    .await
    .unwrap();
    assert!(out.trace.reprompted);
    assert_eq!(out.trace.predicates_before, vec!["Accelerate"]);
    assert_eq!(out.trace.predicates_after, vec!["Decelerate", "Stop"]);
    // The policy honoured the MLN with the matching neighbour's words, and its control follows.
    assert_eq!(out.action, "The car slows down to a stop");
    assert_eq!(out.justification, "because of stop.");
    assert!((out.speed.unwrap() - 0.5).abs() < 1e-3);
    assert!(out.trace.prompts[1]
        .contains("The ego vehicle should decelerate and stop.\nWhat is the action of ego car?"));
    assert!(!out.trace.prompts[0].contains("should decelerate"));
    assert_eq!(out.trace.verdicts.len(), 2);
    assert!(out.trace.verdicts[0].hard_violation && !out.trace.verdicts[1].hard_violation);

    let report = eval_drive(&[DriveEvalItem {
        outcome: Ok(out),
        gt_action_predicates: vec!["Stop".into(), "Decelerate".into()],
        gt_speed: 0.5,
        gt_course: 0.25,
        gt_action: Some("The car slows down to a stop".into()),
        gt_justification: None,
    }]);
    assert_eq!(report.action_accuracy_before, 0.0);
    assert_eq!(report.action_accuracy_after, 1.0);
    assert_eq!(
        (report.violation_rate_before, report.violation_rate_after),
        (1.0, 0.0)
    );
    assert_eq!(
        report.course.rmse,
        Some(0.5),
        "course compared x2: |1.0 - 0.5|"
    );
    assert!((report.action_text.unwrap().bleu4 - 1.0).abs() < 1e-9);
    assert!(report.justification_text.is_none());
}

#[tokio::test]
async fn without_matching_neighbour_the_policy_phrases_the_suggestion() {
    let retrieved = vec![(experience("go", "The car accelerates", 10.0), 0.9)];
    let out = run(
        &query(&["StopSign"]),
        &retrieved,
        &RetrievalPolicy::default(),
        &RuleVerifier,
        &DriveConfig::default(),
    )
    .await
    .unwrap();
    assert_eq!(out.action, "The car slows down and stops");
    assert_eq!(out.trace.predicates_after, vec!["Decelerate", "Stop"]);
}

#[tokio::test]
async fn zero_reprompts_keeps_the_first_answer() {
    let retrieved = vec![(experience("go", "The car accelerates", 10.0), 0.9)];
    let cfg = DriveConfig {
        reprompts: 0,
        ..DriveConfig::default()
    };
    let out = run(
        &query(&["SolidRedLight"]),
        &retrieved,
        &RetrievalPolicy::default(),
        &RuleVerifier,
        &cfg,
    )
    .await
    .unwrap();
    assert!(!out.trace.reprompted);
    assert!(out.trace.verdicts[0].hard_violation);
}

/// Answers from a script, or fails at a given question.
struct Scripted {
    answers: Mutex<Vec<String>>,
    fail_at: Option<Question>,
}

impl Mllm for Scripted {
    fn name(&self) -> String {
        "scripted".into()
    }
    fn answer<'a>(&'a self, r: MllmRequest<'a>) -> BoxFuture<'a, Result<String, MllmError>> {
        Box::pin(async move {
            if self.fail_at == Some(r.question) {
                return Err(MllmError::Timeout {
                    url: "http://x".into(),
                    timeout_ms: 5,
                    attempts: 1,
                });
            }
            Ok(self.answers.lock().unwrap().remove(0))
        })
    }
}

fn scripted(answers: &[&str], fail_at: Option<Question>) -> Scripted {
    Scripted {
        answers: Mutex::new(answers.iter().map(|s| s.to_string()).collect()),
        fail_at,
    }
}

#[tokio::test]
async fn failure_names_the_stage_and_keeps_the_trace() {
    let m = scripted(&["The car stops", "because."], Some(Question::Control));
    let e = run(
        &query(&["HCSStop"]),
        &[],
        &m,
        &RuleVerifier,
        &DriveConfig::default(),
    )
    .await
    .unwrap_err();
    assert_eq!(e.stage, Stage::Control);
    assert_eq!(e.kind(), DriveErrorKind::MllmTimeout);
    assert_eq!(
        e.trace_so_far.raw_answers,
        vec!["The car stops", "because."]
    );
    assert!(e.to_string().contains("Control"));

    let bad = run(
        &query(&["Fog"]),
        &[],
        &scripted(&["The car stops"], None),
        &RuleVerifier,
        &DriveConfig::default(),
    )
    .await
    .unwrap_err();
    assert_eq!(bad.stage, Stage::Verify);
    assert!(matches!(bad.source, DriveFailure::Verify(_)));
}

#[tokio::test]
async fn unparsable_answers_are_reported_not_dropped() {
    let m = scripted(&["I see a cat", "no idea", "fast"], None);
    let out = run(
        &query(&["HCSKeep"]),
        &[],
        &m,
        &RuleVerifier,
        &DriveConfig {
            reprompts: 0,
            ..DriveConfig::default()
        },
    )
    .await
    .unwrap();
    assert_eq!(out.trace.unparsable, vec![Stage::Action, Stage::Control]);
    assert_eq!(out.speed, None);
    let report = eval_drive(&[DriveEvalItem {
        outcome: Ok(out),
        gt_action_predicates: vec!["Keep".into()],
        gt_speed: 1.0,
        gt_course: 0.0,
        gt_action: None,
        gt_justification: Some("because it is clear".into()),
    }]);
    assert_eq!(
        (
            report.unparsable_actions,
            report.speed.failed,
            report.speed.n
        ),
        (1, 1, 1)
    );
    assert_eq!(report.speed.a_delta[4].1, 0.0);
}

#[tokio::test]
async fn retrieval_policy_needs_neighbours() {
    let e = run(
        &query(&[]),
        &[],
        &RetrievalPolicy::default(),
        &RuleVerifier,
        &DriveConfig::default(),
    )
    .await
    .unwrap_err();
    assert_eq!(e.stage, Stage::Action);
    assert_eq!(e.kind(), DriveErrorKind::MllmFailed);
}

#[tokio::test]
async fn drivelm_removes_ruled_out_options_and_asks_again() {
    // Under a red light the double allows only Decelerate/Stop worlds; DriveLM's "Stop" alone is
    // allowed, "Straight"+"Fast" is not.
    let q = DriveLmQueryView {
        id: Some("v".into()),
        images: vec!["f.jpg".into()],
        behavior_question: "Predict the behavior of the ego vehicle. Please select the correct answer from the following options: A. The ego vehicle is going straight. The ego vehicle is driving fast. B. The ego vehicle is not moving.".into(),
        control: vec![0.0; 42],
        predicates: vec!["SolidRedLight".into()],
    };
    struct Dlm;
    impl safeauto_pipeline::ActionVerifier for Dlm {
        fn verify(
            &self,
            a: &[String],
            p: &[String],
        ) -> Result<safeauto_pipeline::Verification, safeauto_pipeline::VerifyError> {
            let mapped: Vec<String> = a
                .iter()
                .map(|x| {
                    if x == "Stop" {
                        "Stop".to_string()
                    } else {
                        "Accelerate".to_string()
                    }
                })
                .collect();
            RuleVerifier.verify(&mapped, p)
        }
    }
    let m = scripted(&["Slow down.", "A", "A", "Position: []"], None);
    let out = run_drivelm(&q, &[], &m, &Dlm, &DriveConfig::default())
        .await
        .unwrap();
    assert_eq!(out.removed_options, vec!['A']);
    assert!(out.trace.reprompted);
    assert!(out.trace.prompts[2].ends_with("options: A. The ego vehicle is not moving."));
    // "A" in the shortened question is the original B.
    assert_eq!(out.behavior, Some('B'));
    assert_eq!(out.behavior_predicates, vec!["Stop"]);
}
