//! Accuracy of the MAP world against labelled examples.

use serde::Serialize;

use crate::dataset::Example;
use crate::engine::Engine;
use crate::error::MlnError;
use crate::evidence::Evidence;

/// Accuracies over all rows (rows whose label is not an allowed world count as misses).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    pub rows: usize,
    /// MAP world == the ground-truth action set.
    pub exact_world_accuracy: f64,
    /// At least one action of the MAP world is in the ground-truth set.
    pub in_set_accuracy: f64,
    /// Every action of the (non-empty) MAP world is in the ground-truth set.
    pub map_subset_accuracy: f64,
    /// The paper's metric: the MAP over the one-hot worlds (same weights) equals the first
    /// ground-truth action.
    pub one_hot_accuracy: f64,
    /// Rows whose label is not one of the allowed worlds (an exact match is impossible).
    pub labels_not_allowed: usize,
    /// Rows with no ground-truth action.
    pub empty_labels: usize,
    /// Rows whose label world breaks a hard formula under its evidence.
    pub labels_violating_hard_rules: usize,
    /// Mean probability the model gives the ground-truth world (0 where it is not allowed).
    pub mean_label_probability: f64,
}

/// Evaluates `engine` on `examples`.
pub fn evaluate(engine: &Engine, examples: &[Example]) -> Result<EvalReport, MlnError> {
    let one_hot = engine.one_hot()?;
    let (mut exact, mut in_set, mut subset, mut first, mut prob) = (0usize, 0, 0, 0, 0.0);
    let (mut not_allowed, mut empty, mut hard) = (0, 0, 0);
    for ex in examples {
        let evidence = Evidence::from_true_names(&ex.evidence).with_field(&ex.source);
        let obs = engine.resolve(&evidence)?;
        let label = ex
            .label
            .iter()
            .map(|a| engine.action_index(a, &ex.source))
            .collect::<Result<Vec<_>, _>>()?;
        empty += usize::from(label.is_empty());
        let (feats, post) = engine.posterior_for(&obs)?;
        let map = &engine.worlds[post.map];
        match engine.world_index(&label) {
            None => not_allowed += 1,
            Some(k) => {
                exact += usize::from(k == post.map);
                prob += post.probs[k];
                hard += usize::from(!crate::compile::bit(&feats.admissible, k));
            }
        }
        in_set += usize::from(map.iter().any(|a| label.contains(a)));
        subset += usize::from(!map.is_empty() && map.iter().all(|a| label.contains(a)));
        // A one-hot world set may lose every world to the hard rules; that row is a miss.
        if let Ok((_, post1)) = one_hot.posterior_for(&obs) {
            let top = one_hot.world_name(post1.map);
            first += usize::from(ex.label.first().is_some_and(|f| top.first() == Some(f)));
        }
    }
    let n = examples.len().max(1) as f64;
    Ok(EvalReport {
        rows: examples.len(),
        exact_world_accuracy: exact as f64 / n,
        in_set_accuracy: in_set as f64 / n,
        map_subset_accuracy: subset as f64 / n,
        one_hot_accuracy: first as f64 / n,
        labels_not_allowed: not_allowed,
        empty_labels: empty,
        labels_violating_hard_rules: hard,
        mean_label_probability: prob / n,
    })
}

/// The peer baseline: a lookup table over the exact evidence vector. Predicts the most frequent
/// training label world (among the worlds the hard rules allow under that evidence, if
/// `apply_hard_rules`, training on the rows learning would use), falling back to the overall
/// label frequencies, then to file order. It memorises every evidence pattern, so
/// it bounds what formulas over these predicates can reach; scored like [`evaluate`].
pub fn evaluate_lookup_baseline(
    engine: &Engine,
    train: &[Example],
    test: &[Example],
    apply_hard_rules: bool,
) -> Result<BaselineReport, MlnError> {
    use std::collections::HashMap;
    let labels = |ex: &Example| -> Result<(Vec<bool>, Option<usize>), MlnError> {
        let obs =
            engine.resolve(&Evidence::from_true_names(&ex.evidence).with_field(&ex.source))?;
        let acts = ex
            .label
            .iter()
            .map(|a| engine.action_index(a, &ex.source))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((obs, engine.world_index(&acts)))
    };
    let k = engine.worlds.len();
    let mut by_evidence: HashMap<Vec<bool>, Vec<f64>> = HashMap::new();
    let mut overall = vec![0.0f64; k];
    for ex in train {
        if let (obs, Some(w)) = labels(ex)? {
            if apply_hard_rules && !crate::compile::bit(&engine.features(&obs).admissible, w) {
                continue;
            }
            by_evidence.entry(obs).or_insert_with(|| vec![0.0; k])[w] += 1.0;
            overall[w] += 1.0;
        }
    }
    // Ties: the larger overall count, then file order.
    let (mut exact, mut in_set) = (0usize, 0usize);
    for ex in test {
        let (obs, label) = labels(ex)?;
        let feats = engine.features(&obs);
        let counts = by_evidence.get(&obs);
        let best = (0..k)
            .filter(|&w| !apply_hard_rules || crate::compile::bit(&feats.admissible, w))
            .max_by(|&a, &b| {
                let c = |w: usize| counts.map_or(0.0f64, |c| c[w]);
                c(a).total_cmp(&c(b))
                    .then(overall[a].total_cmp(&overall[b]))
                    .then(b.cmp(&a))
            });
        let Some(best) = best else { continue };
        exact += usize::from(label == Some(best));
        let acts: Vec<usize> = ex
            .label
            .iter()
            .filter_map(|a| engine.action_index(a, &ex.source).ok())
            .collect();
        in_set += usize::from(engine.worlds[best].iter().any(|a| acts.contains(a)));
    }
    let n = test.len().max(1) as f64;
    Ok(BaselineReport {
        rows: test.len(),
        exact_world_accuracy: exact as f64 / n,
        in_set_accuracy: in_set as f64 / n,
    })
}

/// Accuracies of the lookup-table baseline (same definitions as [`EvalReport`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BaselineReport {
    pub rows: usize,
    pub exact_world_accuracy: f64,
    pub in_set_accuracy: f64,
}
