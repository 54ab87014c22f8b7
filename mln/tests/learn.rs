//! Learning: gradient against finite differences, convergence, determinism, skip accounting;
//! probability properties (proptest); the simulator's label rule.

use proptest::prelude::*;
use safeauto_mln::dataset::Example;
use safeauto_mln::learn::{learn, objective_and_gradient, LearnConfig, Optimizer};
use safeauto_mln::simulate::{mix, simulate, SimConfig};
use safeauto_mln::{Engine, Evidence};

const RULES: &str = "\
A(s)
B(s)
C(s)
*E(s)
*F(s)
0.3  E(x) => A(x)
-0.2  F(x) => B(x) v C(x)
0.7  A(x) ^ C(x)
0.1  B(x)
F(x) => !A(x).
";
const WORLDS: &str = "A\nB\nC\nA, C\nnone\n";

fn engine() -> Engine {
    Engine::from_sources(RULES, "l.mln", Some((WORLDS, "l.worlds")), None, true)
        .unwrap()
        .0
}

fn ex(i: usize, label: &[&str], evidence: &[&str]) -> Example {
    Example {
        source: format!("t:{i}"),
        label: label.iter().map(|s| s.to_string()).collect(),
        evidence: evidence.iter().map(|s| s.to_string()).collect(),
    }
}

fn data() -> Vec<Example> {
    let rows: [(&[&str], &[&str]); 8] = [
        (&["A"], &["E"]),
        (&["A", "C"], &["E"]),
        (&["B"], &["F"]),
        (&["C"], &["F"]),
        (&[], &[]),
        (&["B"], &[]),
        (&["A"], &["E", "F"]), // breaks the hard rule: skipped
        (&["A", "B"], &["E"]), // not an allowed world: skipped
    ];
    rows.iter()
        .enumerate()
        .map(|(i, (l, e))| ex(i, l, e))
        .collect()
}

#[test]
fn gradient_matches_finite_differences() {
    let e = engine();
    let d = data();
    let w = [0.4, -0.3, 1.1, 0.2];
    let lambda = 0.5;
    let (_, g) = objective_and_gradient(&e, &d, &w, lambda).unwrap();
    for j in 0..w.len() {
        let h = 1e-6;
        let mut up = w;
        up[j] += h;
        let mut down = w;
        down[j] -= h;
        let fu = objective_and_gradient(&e, &d, &up, lambda).unwrap().0;
        let fd = objective_and_gradient(&e, &d, &down, lambda).unwrap().0;
        let numeric = (fu - fd) / (2.0 * h);
        assert!(
            (numeric - g[j]).abs() < 1e-6,
            "formula {j}: analytic {} numeric {numeric}",
            g[j]
        );
    }
}

#[test]
fn newton_reaches_the_optimum_and_gradient_ascent_improves() {
    let e = engine();
    let d = data();
    let r = learn(&e, &d, &LearnConfig::newton(0.1), &mut |_| {}).unwrap();
    let (obj, g) = objective_and_gradient(&e, &d, &r.weight_values(), 0.1).unwrap();
    assert!(
        g.iter().all(|x| x.abs() < 1e-6),
        "gradient at Newton's optimum: {g:?}"
    );
    assert!((obj - r.objective).abs() < 1e-9);
    assert_eq!(r.examples_used, 6);
    assert_eq!(r.examples_skipped, 2);
    assert!(r
        .skipped
        .iter()
        .any(|s| s.reason.contains("hard") && s.examples == ["t:6"]));
    assert!(r
        .skipped
        .iter()
        .any(|s| s.reason.contains("not an allowed world") && s.examples == ["t:7"]));

    // Plain gradient ascent from ones moves uphill and is deterministic.
    let cfg = LearnConfig {
        optimizer: Optimizer::GradientAscent { lr: 0.05 },
        lambda: 0.1,
        epochs: 50,
        patience: 1000,
        ..LearnConfig::paper()
    };
    let mut objectives = Vec::new();
    let g1 = learn(&e, &d, &cfg, &mut |p| objectives.push(p.objective)).unwrap();
    let g2 = learn(&e, &d, &cfg, &mut |_| {}).unwrap();
    assert_eq!(g1.weight_values(), g2.weight_values());
    assert_eq!(objectives.len(), 50);
    assert!(
        objectives.windows(2).all(|w| w[1] >= w[0] - 1e-12),
        "{objectives:?}"
    );
    assert!(objectives[49] <= r.objective + 1e-9);
}

#[test]
fn paper_early_stopping_keeps_the_best_accuracy_weights() {
    let e = engine();
    let d = data();
    let mut epochs = 0;
    let r = learn(&e, &d, &LearnConfig::paper(), &mut |_| epochs += 1).unwrap();
    // lr 1e-5 barely moves anything: accuracy cannot improve, so it stops after `patience` epochs
    // and keeps the initial (all-ones) weights.
    assert_eq!(epochs, 10);
    assert_eq!(r.best_epoch, 0);
    assert_eq!(r.weight_values(), vec![1.0; 4]);
}

fn arb_case() -> impl Strategy<Value = (Vec<f64>, bool, bool)> {
    (
        prop::collection::vec(-3.0f64..3.0, 4),
        any::<bool>(),
        any::<bool>(),
    )
}

proptest! {
    #[test]
    fn probabilities_sum_to_one_and_hard_rules_only_remove((w, e_on, f_on) in arb_case()) {
        let mut eng = engine();
        eng.set_soft_weights(&w).unwrap();
        let mut names = Vec::new();
        if e_on { names.push("E"); }
        if f_on { names.push("F"); }
        let ev = Evidence::from_true_names(&names);
        let before = eng.infer(&ev).unwrap();
        let total: f64 = before.world_probabilities.iter().map(|p| p.probability).sum();
        prop_assert!((total - 1.0).abs() < 1e-12);
        let marg_a = before.marginals.get("A").unwrap();
        let direct: f64 = before.world_probabilities.iter().filter(|p| p.world.contains(&"A".to_string())).map(|p| p.probability).sum();
        prop_assert!((marg_a - direct).abs() < 1e-12);

        // Adding the hard rule `!C(x)` removes every world with C; none of them gains probability,
        // and the kept worlds keep their relative odds.
        let (harder, _) = Engine::from_sources(&format!("{RULES}!C(x).\n"), "h.mln", Some((WORLDS, "l.worlds")), None, true).unwrap();
        let mut harder = harder;
        harder.set_soft_weights(&w).unwrap();
        let after = harder.infer(&ev).unwrap();
        for (b, a) in before.world_probabilities.iter().zip(&after.world_probabilities) {
            if b.world.contains(&"C".to_string()) {
                prop_assert_eq!(a.probability, 0.0);
            } else {
                prop_assert!(a.probability >= b.probability - 1e-15);
            }
        }
        let total: f64 = after.world_probabilities.iter().map(|p| p.probability).sum();
        prop_assert!((total - 1.0).abs() < 1e-12);
    }
}

#[test]
fn simulator_is_seeded_and_labels_obey_hard_rules() {
    let (e, _) = Engine::from_sources(
        &format!("{RULES}*HCSStop(s)\n*HCSKeep(s)\n*MLLMA(s)\n*MLLMB(s)\n*MLLMC(s)\n1  MLLMA(x) => A(x)\n"),
        "s.mln",
        Some((WORLDS, "l.worlds")),
        None,
        true,
    )
    .unwrap();
    let cfg = SimConfig {
        env_probability: 0.5,
        ..SimConfig::new(300, 42)
    };
    let (a, dropped) = simulate(&e, &cfg).unwrap();
    let (b, _) = simulate(&e, &cfg).unwrap();
    assert_eq!(a, b);
    assert_eq!(dropped, 0);
    assert_eq!(a.len(), 300);
    let (c, _) = simulate(
        &e,
        &SimConfig {
            seed: 43,
            ..cfg.clone()
        },
    )
    .unwrap();
    assert_ne!(a, c);
    let mut saw_rule_breaking_mllm = false;
    for x in &a {
        // Exactly one HCS velocity predicate (the default velocity group).
        assert_eq!(
            x.evidence.iter().filter(|v| v.starts_with("HCS")).count(),
            1,
            "{x:?}"
        );
        assert!(
            !e.is_hard_violation(&x.label, &x.evidence).unwrap(),
            "{x:?}"
        );
        saw_rule_breaking_mllm |=
            x.evidence.iter().any(|v| v == "F") && x.evidence.iter().any(|v| v == "MLLMA");
    }
    assert!(saw_rule_breaking_mllm);
    let real = data();
    assert_eq!(mix(&real, &a, 0.5).len(), real.len() + 4);
}
