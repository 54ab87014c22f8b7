//! The hidden-label yardsticks: the label oracle and the label-set classifier.

use std::collections::BTreeSet;

use rand::prelude::*;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use safeauto_embed::ceiling::{label_classifier, ClassifierConfig};
use safeauto_embed::{label_oracle, EvalSet};

fn set(s: &str) -> BTreeSet<String> {
    s.split('+').map(str::to_string).collect()
}

#[test]
fn label_oracle_reads_the_label_sets() {
    // db texts 0,1 are "Stop" texts (same direction), 2 is "Go", 3 is "Go" with another text.
    let db_text = [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let db_labels = [set("Stop"), set("Stop"), set("Go"), set("Go")];
    // Embeddings point every query at db row 2 (a "Go" row).
    let db_emb = [0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0];
    let q_text = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0];
    let q_labels = [set("Stop"), set("Go"), set("Turn")];
    let q_emb = [1.0, 0.0, 1.0, 0.0, 1.0, 0.0];
    let db = EvalSet {
        emb: &db_emb,
        text: &db_text,
        labels: &db_labels,
    };
    let q = EvalSet {
        emb: &q_emb,
        text: &q_text,
        labels: &q_labels,
    };
    let o = label_oracle(&q, &db, 2, &|_, _| false).unwrap();
    assert!((o.covered - 2.0 / 3.0).abs() < 1e-9, "{o:?}");
    // random = mean of per-query means (1/2, 1/4, 1/4) = 1/3; oracle@1 = 1 for every query.
    // Same-set random rows: query 0 -> 1, query 1 -> (0 + 1) / 2, query 2 (no "Turn") -> random.
    let random = 1.0 / 3.0;
    let want = ((1.0 + 0.5 + random) / 3.0 - random) / (1.0 - random);
    assert!((o.gain_same_set_random - want).abs() < 1e-6, "{o:?}");
    // Nearest within the set by the embedding: query 0 -> row 2 is outside "Stop", so rows 0/1
    // (score 0 each; the tie goes to row 0, text 1); query 1 -> row 2 (text 0); query 2 falls back
    // to the whole database -> row 2 (text 1).
    let want = ((1.0 + 0.0 + 1.0) / 3.0 - random) / (1.0 - random);
    assert!((o.gain_same_set_nearest - want).abs() < 1e-6, "{o:?}");
}

/// Two features decide the label set; the classifier must find it and the unseen query set must
/// count as a miss.
#[test]
fn label_classifier_learns_a_separable_rule_and_counts_unseen_sets_as_misses() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    let label = |x: f32, y: f32| match (x > 0.0, y > 0.0) {
        (true, true) => set("Accelerate"),
        (true, false) => set("Decelerate+Stop"),
        (false, _) => set("Keep"),
    };
    let mut make = |n: usize| {
        let mut xs = Vec::new();
        let mut ls = Vec::new();
        for _ in 0..n {
            let (x, y) = (
                rng.sample::<f32, _>(StandardNormal),
                rng.sample::<f32, _>(StandardNormal),
            );
            xs.extend_from_slice(&[x, y, rng.sample::<f32, _>(StandardNormal)]);
            ls.push(label(x, y));
        }
        (xs, ls)
    };
    let (tx, tl) = make(600);
    let (mut qx, mut ql) = make(200);
    qx.extend_from_slice(&[1.0, 1.0, 0.0]);
    ql.push(set("UTurn"));
    let cfg = ClassifierConfig {
        epochs: 40,
        ..ClassifierConfig::default()
    };
    let r = label_classifier(&tx, &tl, &qx, &ql, 3, &cfg).unwrap();
    assert_eq!(r.classes, 3);
    assert!(r.train_accuracy > 0.95, "{r:?}");
    assert!(
        r.query_accuracy > 0.9 && r.query_accuracy < 200.0 / 201.0 + 1e-9,
        "{r:?}"
    );
    let keep = ql.iter().filter(|l| **l == set("Keep")).count() as f64 / ql.len() as f64;
    assert!(
        (r.majority_accuracy - keep).abs() < 1e-9,
        "{r:?} keep {keep}"
    );
    assert!(
        label_classifier(&tx, &tl, &qx, &ql, 4, &cfg).is_err(),
        "wrong dim"
    );
}
