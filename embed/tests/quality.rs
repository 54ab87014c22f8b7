//! Retrieval metrics on hand-made embeddings where the right answers are known.

use std::collections::BTreeSet;

use safeauto_embed::{evaluate, EvalSet};

fn set(s: &str) -> BTreeSet<String> {
    BTreeSet::from([s.to_string()])
}

#[test]
fn oracle_embedding_has_gain_one_and_exclusion_is_respected() {
    // Database texts: three orthogonal directions; queries sit on db texts 0 and 2.
    let db_text = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let q_text = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let db_labels = [set("Stop"), set("Go"), set("Turn")];
    let q_labels = [set("Stop"), set("Turn")];
    let db = EvalSet {
        emb: &db_text,
        text: &db_text,
        labels: &db_labels,
    };
    let q = EvalSet {
        emb: &q_text,
        text: &q_text,
        labels: &q_labels,
    };
    let r = evaluate(&q, &db, 3, 2, &|_, _| false).unwrap();
    assert_eq!((r.n, r.db), (2, 3));
    assert!((r.random - 1.0 / 3.0).abs() < 1e-9);
    assert_eq!(r.act_at_1, 1.0);
    let a1 = r.at_k(1).unwrap();
    assert!((a1.sim - 1.0).abs() < 1e-9 && (a1.gain - 1.0).abs() < 1e-9);
    assert!((r.at_k(2).unwrap().sim - 0.5).abs() < 1e-9);

    // An embedding that maps each query to the wrong row: act 0, sim 0, gain -1/2.
    let wrong = [0.0, 1.0, 0.0, 1.0, 0.0, 0.0];
    let r = evaluate(&EvalSet { emb: &wrong, ..q }, &db, 3, 1, &|_, _| false).unwrap();
    assert_eq!(r.act_at_1, 0.0);
    assert!((r.at[0].gain + 0.5).abs() < 1e-9, "{r:?}");

    // Excluding each query's true match: sim@1 drops to 0 for the oracle embedding too.
    let r = evaluate(&q, &db, 3, 1, &|qi, d| {
        (qi, d) == (0, 0) || (qi, d) == (1, 2)
    })
    .unwrap();
    assert_eq!(r.act_at_1, 0.0);
    assert!((r.random - 0.0).abs() < 1e-9 && r.at[0].sim.abs() < 1e-9);
    assert!(
        evaluate(&q, &db, 3, 3, &|_, d| d == 0).is_err(),
        "k above candidates"
    );
}
