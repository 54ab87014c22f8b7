//! The CLI-facing command functions on temporary files.

use safeauto_mln::commands::{check, eval, infer, learn, LearnArgs};
use safeauto_mln::learn::LearnConfig;
use safeauto_mln::MlnError;

const RULES: &str = "\
Keep(s)
Stop(s)
*HCSStop(s)
*StopSign(s)
StopSign(x) => Stop(x) v Keep(x) ^ !Keep(x).
1  HCSStop(x) => Stop(x)
-1  Keep(x)
";

fn write(dir: &std::path::Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn check_infer_learn_eval_roundtrip() {
    let dir = tempfile::tempdir().unwrap();
    let rules = write(dir.path(), "r.mln", RULES);
    let worlds = write(dir.path(), "r.worlds", "Keep\nStop\nnone\n");
    let c = check(&rules, Some(&worlds), None, false).unwrap();
    assert_eq!(
        (
            c.actions,
            c.observed,
            c.hard_formulas,
            c.soft_formulas,
            c.worlds
        ),
        (2, 2, 1, 2, 3)
    );
    assert_eq!(c.warnings.len(), 1, "the mixed ^/v rule is flagged");
    assert!(c.to_string().contains("warning"));
    assert!(matches!(
        check(&rules, Some(&worlds), None, true),
        Err(MlnError::Strict { .. })
    ));

    let ev = write(
        dir.path(),
        "e.json",
        r#"{"StopSign": true, "HCSStop": false}"#,
    );
    let inf = infer(&rules, Some(&worlds), None, &ev, false).unwrap();
    assert_eq!(inf.map_world, vec!["Stop"]);
    assert_eq!(inf.world_probabilities[0].probability, 0.0);
    let bad = write(dir.path(), "bad.json", r#"{"Fog": true}"#);
    let err = infer(&rules, Some(&worlds), None, &bad, false).unwrap_err();
    assert!(err.to_string().contains("Fog"), "{err}");

    // Stop is labelled exactly when HCSStop is observed; learning must make that rule count.
    let mut csv = String::from("Keep,Stop,HCSStop,StopSign\n");
    for i in 0..40 {
        csv.push_str(if i % 2 == 0 { "0,1,1,0\n" } else { "1,0,0,0\n" });
    }
    let data = write(dir.path(), "train.csv", &csv);
    let out = dir.path().join("r.weights");
    let args = LearnArgs {
        rules: rules.clone(),
        worlds: Some(worlds.clone()),
        weights: None,
        data: vec![data.clone()],
        simulate: None,
        sim_seed: 1,
        sim_fraction: None,
        config: LearnConfig::newton(0.1),
        out: Some(out.clone()),
    };
    let mut epochs = 0;
    let r = learn(&args, &mut |_| epochs += 1).unwrap();
    assert!(epochs > 0);
    assert_eq!(r.learn.examples_used, 40);
    assert!(r.learn.weights[0].weight > 1.0, "{:?}", r.learn.weights);
    assert!((r.learn.best_train_accuracy - 1.0).abs() < 1e-12);
    let e = eval(&rules, Some(&worlds), Some(&out), &data).unwrap();
    assert_eq!(e.report.exact_world_accuracy, 1.0);
    assert!(serde_json::to_value(&e)
        .unwrap()
        .get("exact_world_accuracy")
        .is_some());
    let untrained = eval(&rules, Some(&worlds), None, &data).unwrap();
    assert!(untrained.report.exact_world_accuracy < 1.0);

    // --simulate adds seeded simulated rows; a fraction caps them relative to the real rows.
    let sim = LearnArgs {
        simulate: Some(30),
        out: None,
        ..args.clone()
    };
    let r = learn(&sim, &mut |_| {}).unwrap();
    assert_eq!((r.real_examples, r.simulated_examples), (40, 30));
    let capped = LearnArgs {
        sim_fraction: Some(0.25),
        ..sim
    };
    assert_eq!(learn(&capped, &mut |_| {}).unwrap().simulated_examples, 10);
}
