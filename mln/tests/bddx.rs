//! The shipped rule files, and the learned MLN on the real BDD-X data (skipped without ../shared).

use std::path::PathBuf;

use safeauto_mln::dataset::{load_bddx_jsonl, load_predicate_csv, parse_predicate_csv};
use safeauto_mln::eval::evaluate;
use safeauto_mln::learn::{learn, LearnConfig};
use safeauto_mln::{Engine, MllmWorldStatus};

fn schemas() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../schemas")
}

fn shared() -> Option<PathBuf> {
    safeauto_testing::shared_data("bddx-real", &["train_predicates.csv", "dev.jsonl"])
}

fn load(rules: &str, worlds: &str, weights: Option<&str>) -> Engine {
    let s = schemas();
    let w = weights.map(|w| s.join(w));
    Engine::from_files(&s.join(rules), Some(&s.join(worlds)), w.as_deref(), true)
        .unwrap()
        .0
}

#[test]
fn shipped_files_match_the_paper_appendix() {
    let bddx = load("bddx.mln", "bddx.worlds", Some("bddx.weights"));
    assert_eq!(bddx.program().formulas.len(), 35);
    assert_eq!(
        bddx.program()
            .formulas
            .iter()
            .filter(|f| f.is_hard())
            .count(),
        10
    );
    assert_eq!(bddx.world_names().len(), 76);
    assert_eq!(bddx.action_names().len(), 16);
    assert_eq!(bddx.observed_names().len(), 36);
    let schema: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(schemas().join("bddx.json")).unwrap())
            .unwrap();
    let names = |k: &str| -> Vec<String> {
        schema[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(bddx.action_names(), names("actions"));
    assert_eq!(bddx.observed_names()[..20], names("predicates")[..]);
    assert!(bddx.observed_names()[20..]
        .iter()
        .zip(names("actions"))
        .all(|(m, a)| *m == format!("MLLM{a}")));

    let drivelm = load("drivelm.mln", "drivelm.worlds", None);
    assert_eq!(drivelm.program().formulas.len(), 29);
    assert_eq!(drivelm.world_names().len(), 12);
    let schema: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(schemas().join("drivelm.json")).unwrap())
            .unwrap();
    let preds: Vec<&str> = schema["predicates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(drivelm.observed_names()[..29], preds[..]);

    let improved = load(
        "bddx-improved.mln",
        "bddx.worlds",
        Some("bddx-improved.weights"),
    );
    assert!(improved.program().formulas.len() > 35);
    assert_eq!(
        improved
            .program()
            .formulas
            .iter()
            .filter(|f| f.is_hard())
            .count(),
        10
    );
}

#[test]
fn paper_case_study_red_light_rejects_acceleration() {
    // The paper's case study: a solid red light, the MLLM says accelerate.
    for (rules, weights) in [
        ("bddx.mln", "bddx.weights"),
        ("bddx-improved.mln", "bddx-improved.weights"),
    ] {
        let e = load(rules, "bddx.worlds", Some(weights));
        let v = e
            .verify(
                &["Accelerate".into()],
                &[
                    "SolidRedLight".into(),
                    "HCSDecelerate".into(),
                    "HCSStraight".into(),
                ],
            )
            .unwrap();
        assert_eq!(
            v.mllm_world_status,
            MllmWorldStatus::ViolatesHardRule,
            "{rules}"
        );
        assert!(!v.consistent);
        assert!(v
            .violated_rules
            .iter()
            .any(|r| r.hard && r.text.starts_with("SolidRedLight")));
        assert!(!v.map_world.contains(&"Accelerate".to_string()));
        assert!(v.suggestion.starts_with("The ego vehicle should"));
        assert!(e
            .is_hard_violation(&["Accelerate".into()], &["SolidRedLight".into()])
            .unwrap());
    }
}

#[test]
fn predicate_csv_errors_name_line_and_column() {
    let actions = vec!["Keep".to_string()];
    let err = parse_predicate_csv("Keep,StopSign\n1,0\n0,2\n", "p.csv", &actions).unwrap_err();
    assert!(
        err.to_string().contains("line 3, column `StopSign`"),
        "{err}"
    );
    let err = parse_predicate_csv("Keep,StopSign\n1\n", "p.csv", &actions).unwrap_err();
    assert!(err.to_string().contains("line 2"), "{err}");
    let ok = parse_predicate_csv("Keep,StopSign\n1,1\n", "p.csv", &actions).unwrap();
    assert_eq!(
        (ok[0].label.clone(), ok[0].evidence.clone()),
        (vec!["Keep".into()], vec!["StopSign".into()])
    );
}

#[test]
fn learned_paper_rules_land_near_the_numpy_reference() {
    let Some(data) = shared() else { return };
    let e = load("bddx.mln", "bddx.worlds", None);
    let train = load_predicate_csv(&data.join("train_predicates.csv"), &e.action_names()).unwrap();
    let dev = load_bddx_jsonl(&data.join("dev.jsonl")).unwrap();
    assert_eq!((train.len(), dev.len()), (16390, 1040));
    let r = learn(&e, &train, &LearnConfig::newton(1e-5), &mut |_| {}).unwrap();
    assert_eq!(r.examples_used + r.examples_skipped, 16390);
    let mut learned = e.clone();
    learned.set_soft_weights(&r.weight_values()).unwrap();
    let rep = evaluate(&learned, &dev).unwrap();
    // numpy reference of the paper's formulas: exact 0.30, in-set 0.45, one-hot 0.43.
    assert!((rep.exact_world_accuracy - 0.30).abs() < 0.02, "{rep:?}");
    assert!((rep.in_set_accuracy - 0.45).abs() < 0.02, "{rep:?}");
    assert!((rep.one_hot_accuracy - 0.43).abs() < 0.03, "{rep:?}");
    // The shipped weights are these.
    let shipped = load("bddx.mln", "bddx.worlds", Some("bddx.weights"));
    for (a, b) in shipped.soft_weights().iter().zip(r.weight_values()) {
        assert!(
            (a - b).abs() < 1e-9,
            "{a} vs {b}: regenerate schemas/bddx.weights"
        );
    }
}

#[test]
fn improved_rules_beat_the_paper_rules_on_dev() {
    let Some(data) = shared() else { return };
    let dev = load_bddx_jsonl(&data.join("dev.jsonl")).unwrap();
    let paper = evaluate(&load("bddx.mln", "bddx.worlds", Some("bddx.weights")), &dev).unwrap();
    let improved = evaluate(
        &load(
            "bddx-improved.mln",
            "bddx.worlds",
            Some("bddx-improved.weights"),
        ),
        &dev,
    )
    .unwrap();
    assert!(
        improved.exact_world_accuracy > paper.exact_world_accuracy + 0.1,
        "{paper:?} {improved:?}"
    );
    assert!(improved.in_set_accuracy >= 0.60, "{improved:?}");
    assert!(improved.exact_world_accuracy >= 0.47, "{improved:?}");
    // ...and match the lookup-table peer under the same hard rules (it memorises every pattern).
    let e = load("bddx.mln", "bddx.worlds", None);
    let train = load_predicate_csv(&data.join("train_predicates.csv"), &e.action_names()).unwrap();
    let lookup = safeauto_mln::eval::evaluate_lookup_baseline(&e, &train, &dev, true).unwrap();
    assert!(
        improved.exact_world_accuracy >= lookup.exact_world_accuracy - 0.01,
        "{lookup:?}"
    );
}

#[test]
fn drivelm_rules_verify_speed_and_steering() {
    let e = load("drivelm.mln", "drivelm.worlds", None);
    let v = e
        .verify(
            &["Fast".into(), "Left".into()],
            &[
                "SolidRedLight".into(),
                "HCSSlow".into(),
                "HCSStraight".into(),
            ],
        )
        .unwrap();
    assert_eq!(v.mllm_world_status, MllmWorldStatus::ViolatesHardRule);
    // Hard rules forbid Fast; HCS and MLLM rules (weight 1 each) pull toward Slow/Straight vs Left.
    assert!(!v.map_world.contains(&"Fast".to_string()));
    assert_eq!(v.map_world.len(), 2);
    let p: f64 = v
        .marginals
        .0
        .iter()
        .filter(|(a, _)| ["Normal", "Fast", "Slow", "Stop"].contains(&a.as_str()))
        .map(|(_, p)| p)
        .sum();
    assert!((p - 1.0).abs() < 1e-12, "exactly one speed per world");
    assert!(
        e.hard_violations(
            &["Normal".into(), "Left".into()],
            &["NoLeftTurnSign".into()]
        )
        .unwrap()
            == ["NoLeftTurnSign(x) => !Left(x)"]
    );
}

#[test]
fn engine_is_shareable_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Engine>();
}
