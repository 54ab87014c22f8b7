//! Exact inference, parsing and verification on small hand-computed cases.

use safeauto_mln::{Engine, Evidence, MllmWorldStatus, MlnError};

const SMALL: &str = "\
A(s)
B(s)
*E(s)
*MLLMA(s)
*MLLMB(s)
1.5  E(x) => A(x)
0.5  B(x)
-0.25  MLLMA(x) => A(x)
!(A(x) ^ B(x)).
";

fn small(worlds: Option<&str>) -> Engine {
    Engine::from_sources(
        SMALL,
        "small.mln",
        worlds.map(|w| (w, "small.worlds")),
        None,
        true,
    )
    .unwrap()
    .0
}

fn close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-12, "{a} vs {b}");
}

#[test]
fn two_actions_hand_computed() {
    // No worlds file: all 4 assignments; the hard rule removes {A, B}.
    let e = small(None);
    let inf = e.infer(&Evidence::from_true_names(&["E"])).unwrap();
    // Scores (MLLMA false, so that formula is true everywhere: -0.25 in every world):
    // {} = -0.25, {A} = 1.5 - 0.25, {B} = 0.5 - 0.25.
    let z = (-0.25f64).exp() + (1.25f64).exp() + (0.25f64).exp();
    close(inf.log_partition, z.ln());
    let order: Vec<Vec<String>> = inf
        .world_probabilities
        .iter()
        .map(|w| w.world.clone())
        .collect();
    assert_eq!(
        order,
        vec![
            vec![],
            vec!["A".to_string()],
            vec!["B".into()],
            vec!["A".into(), "B".into()]
        ]
    );
    close(inf.world_probabilities[0].probability, (-0.25f64).exp() / z);
    close(inf.world_probabilities[1].probability, (1.25f64).exp() / z);
    close(inf.world_probabilities[2].probability, (0.25f64).exp() / z);
    assert_eq!(inf.world_probabilities[3].probability, 0.0);
    assert!(!inf.world_probabilities[3].admissible);
    assert_eq!(inf.map_world, vec!["A"]);
    close(inf.marginals.get("A").unwrap(), (1.25f64).exp() / z);
    close(inf.marginals.get("B").unwrap(), (0.25f64).exp() / z);

    // Without E, `E => A` is true in every world: {} = {A} = 1.25, {B} = 1.75.
    let inf = e.infer(&Evidence::default()).unwrap();
    assert_eq!(inf.map_world, vec!["B"]);
    close(
        inf.world_probabilities[0].probability,
        inf.world_probabilities[1].probability,
    );
}

#[test]
fn ties_fall_to_world_file_order() {
    // Without E, `E => A` holds everywhere: {} and {A} both score 1.25; whichever is listed
    // first in the worlds file is the MAP.
    let e = small(Some("A\nnone\n"));
    assert_eq!(e.infer(&Evidence::default()).unwrap().map_world, vec!["A"]);
    let e = small(Some("none\nA\n"));
    assert!(e.infer(&Evidence::default()).unwrap().map_world.is_empty());
    let e = Engine::from_sources(
        "A(s)\nB(s)\n0  A(x)\n",
        "t.mln",
        Some(("B\nA\n", "t.worlds")),
        None,
        true,
    )
    .unwrap()
    .0;
    assert_eq!(e.infer(&Evidence::default()).unwrap().map_world, vec!["B"]);
    let e = Engine::from_sources(
        "A(s)\nB(s)\n0  A(x)\n",
        "t.mln",
        Some(("A\nB\n", "t.worlds")),
        None,
        true,
    )
    .unwrap()
    .0;
    assert_eq!(e.infer(&Evidence::default()).unwrap().map_world, vec!["A"]);
}

#[test]
fn serialized_inference_has_the_cli_fields_in_order() {
    let e = small(None);
    let v = serde_json::to_value(e.infer(&Evidence::from_true_names(&["E"])).unwrap()).unwrap();
    for k in [
        "marginals",
        "map_world",
        "map_probability",
        "world_probabilities",
        "log_partition",
    ] {
        assert!(v.get(k).is_some(), "missing {k}");
    }
    let keys: Vec<&String> = v["marginals"].as_object().unwrap().keys().collect();
    assert_eq!(keys, ["A", "B"]);
}

#[test]
fn evidence_errors_name_the_field_and_value() {
    let e = small(None);
    let err = e.infer(&Evidence::from_true_names(&["Nope"])).unwrap_err();
    assert!(
        matches!(&err, MlnError::UnknownName { value, .. } if value == "Nope"),
        "{err}"
    );
    assert!(err.is_bad_input());
    // An action predicate is not evidence.
    let err = e.infer(&Evidence::from_true_names(&["A"])).unwrap_err();
    assert!(err.to_string().contains("action predicate"), "{err}");
    let err = Evidence::from_json(&serde_json::json!({"E": "yes"})).unwrap_err();
    assert!(err.to_string().contains("`E`"), "{err}");
    let ev = Evidence::from_json(&serde_json::json!({"E": true, "MLLMA": false})).unwrap();
    assert_eq!(e.infer(&ev).unwrap().map_world, vec!["A"]);
}

#[test]
fn unsatisfiable_hard_rules_are_an_error_not_nan() {
    let src = "A(s)\n*E(s)\nE(x) => A(x).\nE(x) => !A(x).\n";
    let e = Engine::from_sources(src, "u.mln", None, None, true)
        .unwrap()
        .0;
    let err = e.infer(&Evidence::from_true_names(&["E"])).unwrap_err();
    assert!(matches!(err, MlnError::Unsatisfiable { .. }), "{err}");
    assert!(e.infer(&Evidence::default()).is_ok());
    // As soft formulas (weight 1 each) the two rules cancel: both worlds equally likely.
    let soft = e.with_hard_as_soft(1.0).unwrap();
    let inf = soft.infer(&Evidence::from_true_names(&["E"])).unwrap();
    assert!((inf.marginals.get("A").unwrap() - 0.5).abs() < 1e-12);
    assert_eq!(soft.soft_weights(), vec![1.0, 1.0]);
}

#[test]
fn verify_reports_hard_violations_and_suggestion() {
    let rules = "\
Accelerate(s)
Decelerate(s)
Stop(s)
*SolidRedLight(s)
*MLLMAccelerate(s)
*MLLMDecelerate(s)
*MLLMStop(s)
SolidRedLight(x) => !Accelerate(x).
2.0  SolidRedLight(x) => Stop(x)
1.0  MLLMAccelerate(x) => Accelerate(x)
1.0  MLLMStop(x) => Stop(x)
";
    let worlds = "Accelerate\nDecelerate\nStop\nDecelerate, Stop\n";
    let e = Engine::from_sources(rules, "v.mln", Some((worlds, "v.worlds")), None, true)
        .unwrap()
        .0;
    let v = e
        .verify(&["Accelerate".into()], &["SolidRedLight".into()])
        .unwrap();
    assert_eq!(v.mllm_world_status, MllmWorldStatus::ViolatesHardRule);
    assert_eq!(v.mllm_world_probability, None);
    assert!(!v.consistent);
    // MAP: Stop and Decelerate+Stop tie on score 2; Stop is listed first.
    assert_eq!(v.map_world, vec!["Stop"]);
    assert_eq!(v.suggestion, "The ego vehicle should stop.");
    let texts: Vec<(&str, bool)> = v
        .violated_rules
        .iter()
        .map(|r| (r.text.as_str(), r.hard))
        .collect();
    assert_eq!(
        texts,
        vec![
            ("SolidRedLight(x) => !Accelerate(x)", true),
            ("SolidRedLight(x) => Stop(x)", false)
        ]
    );

    let v = e
        .verify(
            &["Stop".into(), "Decelerate".into()],
            &["SolidRedLight".into()],
        )
        .unwrap();
    assert_eq!(v.mllm_world, vec!["Decelerate", "Stop"]);
    assert_eq!(v.mllm_world_status, MllmWorldStatus::Admissible);
    assert!(v.mllm_world_probability.unwrap() > 0.0);
    assert!(v.violated_rules.is_empty());

    let v = e
        .verify(&["Accelerate".into(), "Stop".into()], &[])
        .unwrap();
    assert_eq!(v.mllm_world_status, MllmWorldStatus::NotAnAllowedWorld);

    let err = e.verify(&[], &[]).unwrap_err();
    assert!(
        matches!(&err, MlnError::BadInput { field, .. } if field == "mllm_actions"),
        "{err}"
    );
    let err = e.verify(&["Fly".into()], &[]).unwrap_err();
    assert!(
        matches!(&err, MlnError::UnknownName { field, value, .. } if field == "mllm_actions" && value == "Fly"),
        "{err}"
    );
    let err = e.verify(&["Stop".into()], &["Fog".into()]).unwrap_err();
    assert!(
        matches!(&err, MlnError::UnknownName { field, value, .. } if field == "predicates" && value == "Fog"),
        "{err}"
    );

    assert!(e
        .is_hard_violation(&["Accelerate".into()], &["SolidRedLight".into()])
        .unwrap());
    assert!(!e.is_hard_violation(&["Accelerate".into()], &[]).unwrap());
}

#[test]
fn suggestion_sentences() {
    use safeauto_mln::suggestion::sentence;
    assert_eq!(
        sentence(&["Decelerate".into(), "Stop".into()]),
        "The ego vehicle should decelerate and stop."
    );
    assert_eq!(
        sentence(&[
            "ChangeToRightLane".into(),
            "Decelerate".into(),
            "Stop".into()
        ]),
        "The ego vehicle should change to the right lane, decelerate and stop."
    );
}
