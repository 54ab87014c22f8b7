//! The seam to the MLN engine: the root crate implements [`ActionVerifier`] with `safeauto-mln`,
//! tests use a rule-based double. Keeping it a trait keeps this crate free of the engine.
//!
//! Besides judging one answer, a verifier may score every allowed world given the observed
//! predicates. An answer that comes with its own probabilities over action sets (the learned
//! policy's posterior) is then combined with the MLN as a product of experts, [`combine`]: the
//! re-prompt suggests the world both agree on most, instead of the MLN's MAP world alone.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

/// The MLN's verdict on the MLLM's action world given the observed predicates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verification {
    /// The MAP world equals the MLLM's world and it breaks no hard rule.
    pub consistent: bool,
    /// Action predicates of the most probable world.
    pub map_world: Vec<String>,
    pub map_probability: f64,
    /// Probability of the MLLM's own world, when the engine can score it.
    pub mllm_world_probability: Option<f64>,
    /// Names of the rules the MLLM's world violates.
    pub violated_rules: Vec<String>,
    /// Whether one of the violated rules is a hard traffic rule.
    pub hard_violation: bool,
    /// Text to insert before the action question, e.g. "The ego vehicle should decelerate and stop."
    pub suggestion: String,
}

/// Why the verifier could not judge.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Serialize)]
pub enum VerifyError {
    #[error("predicate `{0}` is not in the MLN's vocabulary")]
    UnknownPredicate(String),
    #[error("MLN engine failed: {0}")]
    Engine(String),
}

/// One allowed world of the MLN and its probability given the observed predicates alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldProbability {
    /// The world's true action predicates.
    pub world: Vec<String>,
    pub probability: f64,
    /// False when a hard rule removes the world under this evidence (its probability is 0).
    pub admissible: bool,
    /// The re-prompt sentence for this world.
    pub suggestion: String,
}

/// Verifies an MLLM action world against the MLN.
pub trait ActionVerifier: Send + Sync {
    /// `mllm_actions`: predicates parsed from the MLLM's answer; `predicates`: the query's
    /// observed environment/HCS predicates.
    fn verify(
        &self,
        mllm_actions: &[String],
        predicates: &[String],
    ) -> Result<Verification, VerifyError>;

    /// P(world | observed predicates) for every allowed world, without the answer's own
    /// predicates as evidence: the answer's probabilities are the other expert of [`combine`],
    /// and counting them twice would let the answer outvote the rules. `None` when this
    /// verifier cannot score worlds; the drive then adopts the MAP world, as the paper does.
    fn world_probabilities(
        &self,
        _predicates: &[String],
    ) -> Result<Option<Vec<WorldProbability>>, VerifyError> {
        Ok(None)
    }
}

/// An answer's probabilities over action sets (e.g. the learned policy's posterior). The JSON
/// form, also the `/verify` request field `answer_probabilities`:
/// `[{"actions": ["Decelerate", "Stop"], "probability": 0.6}, {"actions": ["Stop"], "probability": 0.3}]`.
/// Probabilities need not sum to 1 (they are normalised); a set listed twice adds up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(transparent)]
pub struct ActionProbabilities(pub Vec<ActionSetProbability>);

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionSetProbability {
    pub actions: Vec<String>,
    pub probability: f64,
}

/// Why an answer's probabilities cannot be combined.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Serialize)]
pub enum ProbabilitiesError {
    #[error("answer_probabilities[{index}].probability is {value}; it must be finite and >= 0")]
    BadProbability { index: usize, value: f64 },
    #[error("answer_probabilities: the probabilities sum to 0 (give at least one positive)")]
    NoMass,
}

impl ActionProbabilities {
    /// Probabilities by sorted action set, normalised to sum 1.
    pub fn normalised(&self) -> Result<BTreeMap<BTreeSet<String>, f64>, ProbabilitiesError> {
        let mut out: BTreeMap<BTreeSet<String>, f64> = BTreeMap::new();
        for (index, s) in self.0.iter().enumerate() {
            if !s.probability.is_finite() || s.probability < 0.0 {
                return Err(ProbabilitiesError::BadProbability {
                    index,
                    value: s.probability,
                });
            }
            *out.entry(s.actions.iter().cloned().collect()).or_default() += s.probability;
        }
        let total: f64 = out.values().sum();
        if total <= 0.0 {
            return Err(ProbabilitiesError::NoMass);
        }
        out.values_mut().for_each(|p| *p /= total);
        Ok(out)
    }
}

/// How the answer's probabilities and the MLN's are multiplied.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CombineConfig {
    /// Exponent on the MLN's probabilities (1: a plain product of experts).
    pub mln_weight: f64,
    /// Share of the answer's mass spread evenly over the allowed worlds, so a world the answer
    /// never named can still win when the rules rule out everything it did name.
    pub smoothing: f64,
    /// How many of the best combined worlds the report lists.
    pub report_top: usize,
}

impl Default for CombineConfig {
    fn default() -> Self {
        CombineConfig {
            mln_weight: 1.0,
            smoothing: 0.01,
            report_top: 5,
        }
    }
}

/// One world in the combined report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CombinedWorld {
    pub world: Vec<String>,
    /// Normalised over the admissible worlds.
    pub probability: f64,
    pub mln_probability: f64,
    /// The answer's (unsmoothed) probability of exactly this set.
    pub answer_probability: f64,
}

/// The product of experts over the admissible worlds, best first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Combined {
    /// The best combined world (sorted action names) and its re-prompt sentence.
    pub world: Vec<String>,
    pub probability: f64,
    pub suggestion: String,
    /// The answer's mass on sets that are no allowed world (they cannot be chosen).
    pub answer_mass_outside_worlds: f64,
    pub top: Vec<CombinedWorld>,
}

fn sorted(world: &[String]) -> Vec<String> {
    let set: BTreeSet<&String> = world.iter().collect();
    set.into_iter().cloned().collect()
}

/// P(w) ∝ P_answer(w) · P_mln(w)^mln_weight over the admissible worlds, with the answer's
/// probabilities smoothed (`smoothing`) so that the product is never zero everywhere. `None`
/// when no world is admissible (the verifier reports that as an error before this is reached).
pub fn combine(
    worlds: &[WorldProbability],
    answer: &ActionProbabilities,
    cfg: &CombineConfig,
) -> Result<Option<Combined>, ProbabilitiesError> {
    let answer = answer.normalised()?;
    // Never exactly 0: with nothing smoothed a product could be zero for every world.
    let eps = cfg.smoothing.clamp(1e-12, 1.0);
    let uniform = eps / worlds.len().max(1) as f64;
    let mut inside = 0.0;
    let mut scored: Vec<(usize, f64, f64)> = Vec::new();
    for (k, w) in worlds.iter().enumerate() {
        let key: BTreeSet<String> = w.world.iter().cloned().collect();
        let a = answer.get(&key).copied().unwrap_or(0.0);
        inside += a;
        if !w.admissible || w.probability <= 0.0 {
            continue;
        }
        // In log space: small MLN probabilities raised to a weight underflow otherwise.
        let log = ((1.0 - eps) * a + uniform).ln() + cfg.mln_weight * w.probability.ln();
        scored.push((k, log, a));
    }
    let Some(best) = scored.iter().map(|s| s.1).reduce(f64::max) else {
        return Ok(None);
    };
    let total: f64 = scored.iter().map(|s| (s.1 - best).exp()).sum();
    // Stable: equal scores keep the verifier's world order, which breaks MAP ties too.
    scored.sort_by(|x, y| y.1.total_cmp(&x.1));
    let top: Vec<CombinedWorld> = scored
        .iter()
        .take(cfg.report_top.max(1))
        .map(|&(k, log, a)| CombinedWorld {
            world: sorted(&worlds[k].world),
            probability: (log - best).exp() / total,
            mln_probability: worlds[k].probability,
            answer_probability: a,
        })
        .collect();
    let k = scored[0].0;
    Ok(Some(Combined {
        world: sorted(&worlds[k].world),
        probability: top[0].probability,
        suggestion: worlds[k].suggestion.clone(),
        answer_mass_outside_worlds: (1.0 - inside).max(0.0),
        top,
    }))
}

/// Why a combined view could not be computed.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Serialize)]
pub enum CombineError {
    #[error(transparent)]
    Verify(#[from] VerifyError),
    #[error(transparent)]
    Probabilities(#[from] ProbabilitiesError),
}

/// The combined view of an answer's probabilities and the verifier's worlds for the observed
/// `predicates`: what the drive re-prompts with and what `/verify` reports when the caller sends
/// `answer_probabilities`. `None` when the verifier cannot score worlds or none is admissible.
pub fn combined_view(
    verifier: &dyn ActionVerifier,
    predicates: &[String],
    answer: &ActionProbabilities,
    cfg: &CombineConfig,
) -> Result<Option<Combined>, CombineError> {
    // Bad probabilities are the caller's error even when the verifier cannot score worlds.
    answer.normalised()?;
    match verifier.world_probabilities(predicates)? {
        Some(worlds) => Ok(combine(&worlds, answer, cfg)?),
        None => Ok(None),
    }
}

/// One row for choosing the MLN weight: the answer's probabilities for a situation the answerer
/// did not train on, the verifier's worlds for its evidence, and the true action set.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRow {
    pub answer: ActionProbabilities,
    pub worlds: Vec<WorldProbability>,
    pub label: Vec<String>,
}

/// MLN weights tried by [`choose_mln_weight`]; 0 keeps only the hard rules' mask.
pub const MLN_WEIGHT_GRID: [f64; 8] = [0.0, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0];

/// Which MLN weight made the combined world most often the true set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlnWeightChoice {
    pub weight: f64,
    /// Exact-set accuracy of the answer's own most probable set.
    pub accuracy_before: f64,
    /// (weight, exact-set accuracy of the combined world) for each weight tried.
    pub accuracy: Vec<(f64, f64)>,
}

/// Picks the weight of `grid` whose combined world matches the label most often; ties go to the
/// smaller weight (the answer's own evidence over the rules' soft part). Rows should be
/// out-of-sample for the answerer (e.g. cross-fitted), or the choice trusts it too much.
pub fn choose_mln_weight(
    rows: &[CalibrationRow],
    grid: &[f64],
    cfg: &CombineConfig,
) -> Result<MlnWeightChoice, ProbabilitiesError> {
    let n = rows.len().max(1) as f64;
    let mut before = 0usize;
    for r in rows {
        let probs = r.answer.normalised()?;
        let best = probs
            .iter()
            .fold(None::<(&BTreeSet<String>, f64)>, |b, (s, &p)| match b {
                Some((_, q)) if q >= p => b,
                _ => Some((s, p)),
            });
        let label: BTreeSet<String> = r.label.iter().cloned().collect();
        before += usize::from(best.is_some_and(|(s, _)| *s == label));
    }
    let mut accuracy = Vec::with_capacity(grid.len());
    let mut choice = (grid.first().copied().unwrap_or(cfg.mln_weight), -1.0);
    for &weight in grid {
        let c = CombineConfig {
            mln_weight: weight,
            ..*cfg
        };
        let mut hits = 0usize;
        for r in rows {
            if let Some(comb) = combine(&r.worlds, &r.answer, &c)? {
                hits += usize::from(comb.world == sorted(&r.label));
            }
        }
        let acc = hits as f64 / n;
        accuracy.push((weight, acc));
        if acc > choice.1 {
            choice = (weight, acc);
        }
    }
    Ok(MlnWeightChoice {
        weight: choice.0,
        accuracy_before: before as f64 / n,
        accuracy,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn w(names: &[&str], p: f64, admissible: bool) -> WorldProbability {
        WorldProbability {
            world: names.iter().map(|s| s.to_string()).collect(),
            probability: p,
            admissible,
            suggestion: format!("The ego vehicle should {}.", names.join(" and ")),
        }
    }

    fn answer(sets: &[(&[&str], f64)]) -> ActionProbabilities {
        ActionProbabilities(
            sets.iter()
                .map(|(a, p)| ActionSetProbability {
                    actions: a.iter().map(|s| s.to_string()).collect(),
                    probability: *p,
                })
                .collect(),
        )
    }

    #[test]
    fn product_prefers_agreement_and_skips_inadmissible_worlds() {
        let worlds = vec![
            w(&["Accelerate"], 0.0, false),
            w(&["Stop"], 0.2, true),
            w(&["Decelerate", "Stop"], 0.7, true),
            w(&["Keep"], 0.1, true),
        ];
        // The answer prefers Accelerate (ruled out), then Stop; the MLN prefers Decelerate+Stop.
        let a = answer(&[
            (&["Accelerate"], 0.5),
            (&["Stop"], 0.45),
            (&["Stop", "Decelerate"], 0.05),
        ]);
        let c = combine(&worlds, &a, &CombineConfig::default())
            .unwrap()
            .unwrap();
        // 0.45 * 0.2 = 0.09 beats 0.05 * 0.7 = 0.035.
        assert_eq!(c.world, vec!["Stop"]);
        assert_eq!(c.suggestion, "The ego vehicle should Stop.");
        assert!(c
            .top
            .iter()
            .all(|t| t.world != vec!["Accelerate".to_string()]));
        let sum: f64 = c.top.iter().map(|t| t.probability).sum();
        assert!(
            (sum - 1.0).abs() < 1e-9,
            "3 admissible worlds, all listed: {sum}"
        );
        // A heavier MLN flips it.
        let heavy = CombineConfig {
            mln_weight: 3.0,
            ..CombineConfig::default()
        };
        let c = combine(&worlds, &a, &heavy).unwrap().unwrap();
        assert_eq!(c.world, vec!["Decelerate", "Stop"]);
    }

    #[test]
    fn smoothing_lets_an_unnamed_world_win_and_mass_outside_is_reported() {
        let worlds = vec![w(&["Accelerate"], 0.0, false), w(&["Stop"], 1.0, true)];
        let a = answer(&[(&["Accelerate"], 0.7), (&["Keep", "Yield"], 0.3)]);
        let c = combine(&worlds, &a, &CombineConfig::default())
            .unwrap()
            .unwrap();
        assert_eq!(c.world, vec!["Stop"]);
        assert!((c.answer_mass_outside_worlds - 0.3).abs() < 1e-12);
        let none = vec![w(&["Accelerate"], 0.0, false)];
        assert_eq!(combine(&none, &a, &CombineConfig::default()).unwrap(), None);
    }

    #[test]
    fn bad_probabilities_are_typed() {
        let worlds = vec![w(&["Stop"], 1.0, true)];
        let bad = answer(&[(&["Stop"], 0.5), (&["Keep"], f64::NAN)]);
        assert!(matches!(
            combine(&worlds, &bad, &CombineConfig::default()),
            Err(ProbabilitiesError::BadProbability { index: 1, .. })
        ));
        assert_eq!(
            combine(
                &worlds,
                &answer(&[(&["Stop"], 0.0)]),
                &CombineConfig::default()
            ),
            Err(ProbabilitiesError::NoMass)
        );
        let parsed: ActionProbabilities = serde_json::from_str(
            r#"[{"actions": ["Stop"], "probability": 2}, {"actions": ["Stop"], "probability": 2}]"#,
        )
        .unwrap();
        let n = parsed.normalised().unwrap();
        assert_eq!(n.len(), 1, "a set listed twice adds up");
    }

    #[test]
    fn the_weight_that_fixes_most_rows_is_chosen() {
        // The answer leans Keep; the MLN knows better on the first row, not on the second.
        let rows = vec![
            CalibrationRow {
                answer: answer(&[(&["Keep"], 0.55), (&["Stop"], 0.45)]),
                worlds: vec![w(&["Keep"], 0.1, true), w(&["Stop"], 0.9, true)],
                label: vec!["Stop".into()],
            },
            CalibrationRow {
                answer: answer(&[(&["Keep"], 0.9), (&["Stop"], 0.1)]),
                worlds: vec![w(&["Keep"], 0.4, true), w(&["Stop"], 0.6, true)],
                label: vec!["Keep".into()],
            },
        ];
        let c = choose_mln_weight(&rows, &MLN_WEIGHT_GRID, &CombineConfig::default()).unwrap();
        assert_eq!(c.accuracy_before, 0.5);
        assert_eq!(c.accuracy[0], (0.0, 0.5));
        // Weight 0.1 already flips row 1 (0.55 * 0.1^0.1 < 0.45 * 0.9^0.1) and keeps row 2;
        // larger weights fix no more, so the smallest wins.
        assert_eq!(c.weight, 0.1);
        assert!(
            c.accuracy[1..].iter().all(|&(_, a)| a == 1.0),
            "{:?}",
            c.accuracy
        );
    }
}
