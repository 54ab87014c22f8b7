//! Structure learning by greedy feature induction (Della Pietra et al. 1997, as used for MLNs):
//! start from a base rule set, repeatedly add the candidate formulas with the largest estimated
//! gain in conditional log-likelihood, and refit all weights with Newton.
//!
//! Candidates are kept readable on purpose, so the learned rule file can be reviewed:
//! - priors: `A(x)` for each action, `A(x) ^ B(x)` for each multi-action world seen in the labels;
//! - conditioned: `C(x) => H(x)` where the context `C` is one observed (non-MLLM) predicate, an
//!   HCS velocity ∧ direction pair, or an environment predicate ∧ an HCS velocity predicate
//!   (∧ optionally an HCS direction), and the
//!   head `H` is an action or a multi-action world's conjunction.
//!
//! A candidate's gain is the one-step Newton estimate g²/(2c) (g = gradient, c = curvature at
//! weight 0 with the current model), which is exact for a single new feature to second order.

use serde::Serialize;

use crate::dataset::Example;
use crate::engine::Engine;
use crate::error::MlnError;
use crate::learn::{gradient_and_curvature, learn, InitWeights, LearnConfig, LearnProgress};

/// L2 strength for the improved rule set (a Gaussian prior with σ = 1 on each weight): it has
/// many rare conjunction formulas, which would otherwise take extreme weights.
pub const IMPROVED_LAMBDA: f64 = 1.0;

#[derive(Debug, Clone, Serialize)]
pub struct StructureConfig {
    pub rounds: usize,
    /// Formulas added per round.
    pub per_round: usize,
    /// A context or a multi-action head must hold in at least this many training examples.
    pub min_support: usize,
    /// Stop when no candidate's estimated gain (nats) reaches this.
    pub min_gain: f64,
    pub lambda: f64,
    /// The last this fraction of the examples is held out to choose how many rounds to keep
    /// (best held-out exact-world accuracy); the kept formulas are then refit on all examples.
    pub validation_fraction: f64,
}

impl Default for StructureConfig {
    fn default() -> Self {
        StructureConfig {
            rounds: 30,
            per_round: 10,
            min_support: 30,
            min_gain: 5.0,
            lambda: IMPROVED_LAMBDA,
            validation_fraction: 0.2,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct AddedFormula {
    pub formula: String,
    pub round: usize,
    /// Estimated log-likelihood gain when it was added.
    pub gain: f64,
    pub weight: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StructureReport {
    pub candidates: usize,
    pub rounds_run: usize,
    /// Rounds kept (best held-out accuracy) and the held-out exact accuracy after each round
    /// (index 0 = the base rule set).
    pub rounds_kept: usize,
    pub validation_accuracy: Vec<f64>,
    pub added: Vec<AddedFormula>,
    pub train_accuracy: f64,
    /// The full rule file: the base text plus the added formulas with their learned weights.
    #[serde(skip)]
    pub rules_text: String,
    /// Learned weights of every soft formula of `rules_text`, in order.
    #[serde(skip)]
    pub weights: Vec<f64>,
}

fn candidates(engine: &Engine, examples: &[Example], min_support: usize) -> Vec<String> {
    let observed = engine.observed_names();
    let actions = engine.action_names();
    let support = |need: &[&str]| {
        examples
            .iter()
            .filter(|e| need.iter().all(|n| e.evidence.iter().any(|v| v == n)))
            .count()
    };
    let dir = ["HCSStraight", "HCSLeft", "HCSRight"];
    let base: Vec<&str> = observed
        .iter()
        .map(String::as_str)
        .filter(|o| !o.starts_with("MLLM"))
        .collect();
    let vel: Vec<&str> = base
        .iter()
        .copied()
        .filter(|o| o.starts_with("HCS") && !dir.contains(o))
        .collect();
    let env: Vec<&str> = base
        .iter()
        .copied()
        .filter(|o| !o.starts_with("HCS"))
        .collect();
    let mut contexts: Vec<Vec<&str>> = base.iter().map(|o| vec![*o]).collect();
    for v in &vel {
        for d in dir.iter().filter(|d| base.contains(d)) {
            contexts.push(vec![v, d]);
        }
    }
    for e in &env {
        for v in &vel {
            contexts.push(vec![e, v]);
            for d in dir.iter().filter(|d| base.contains(d)) {
                contexts.push(vec![e, v, d]);
            }
        }
    }
    contexts.retain(|c| support(c) >= min_support);
    // Heads: single actions, and conjunctions for multi-action worlds frequent among the labels.
    let mut heads: Vec<String> = actions.iter().map(|a| format!("{a}(x)")).collect();
    for w in engine.world_names().iter().filter(|w| w.len() > 1) {
        let n = examples
            .iter()
            .filter(|e| e.label.len() == w.len() && w.iter().all(|a| e.label.contains(a)))
            .count();
        if n >= min_support {
            heads.push(
                w.iter()
                    .map(|a| format!("{a}(x)"))
                    .collect::<Vec<_>>()
                    .join(" ^ "),
            );
        }
    }
    let mut out: Vec<String> = heads.clone();
    for c in &contexts {
        let ctx = c
            .iter()
            .map(|p| format!("{p}(x)"))
            .collect::<Vec<_>>()
            .join(" ^ ");
        for h in &heads {
            let head = if h.contains('^') {
                format!("({h})")
            } else {
                h.clone()
            };
            out.push(format!("{ctx} => {head}"));
        }
    }
    out
}

fn build(
    base: &str,
    name: &str,
    worlds: (&str, &str),
    extra: &[(String, f64)],
) -> Result<Engine, MlnError> {
    let mut text = base.to_string();
    text.push_str("\n// --- learned by structure search ---\n");
    for (f, w) in extra {
        text.push_str(&format!("{w}  {f}\n"));
    }
    Ok(Engine::from_sources(&text, name, Some(worlds), None, false)?.0)
}

/// Greedy structure search from `base_rules` (text). Deterministic.
pub fn learn_structure(
    base_rules: &str,
    base_name: &str,
    worlds: (&str, &str),
    examples: &[Example],
    config: &StructureConfig,
    progress: &mut dyn FnMut(LearnProgress),
) -> Result<StructureReport, MlnError> {
    let all_examples = examples;
    let cut = ((1.0 - config.validation_fraction.clamp(0.0, 0.9)) * examples.len() as f64) as usize;
    let (examples, held_out) = examples.split_at(cut);
    let held_acc = |e: &Engine| -> Result<f64, MlnError> {
        if held_out.is_empty() {
            return Ok(0.0);
        }
        Ok(crate::eval::evaluate(e, held_out)?.exact_world_accuracy)
    };
    let base = build(base_rules, base_name, worlds, &[])?;
    let n_base = base.soft_weights().len();
    let pool = candidates(&base, examples, config.min_support);
    let fit = LearnConfig {
        init: InitWeights::FromEngine,
        ..LearnConfig::newton(config.lambda)
    };
    let mut chosen: Vec<(String, f64)> = Vec::new();
    let mut added: Vec<AddedFormula> = Vec::new();
    let mut rounds_run = 0;
    let mut engine = base;
    let mut report = learn(&engine, examples, &fit, progress)?;
    engine.set_soft_weights(&report.weight_values())?;
    let mut validation_accuracy = vec![held_acc(&engine)?];
    for round in 1..=config.rounds {
        let weights = report.weight_values();
        let base_w = &weights[..n_base];
        let rest: Vec<&String> = pool
            .iter()
            .filter(|c| !chosen.iter().any(|(f, _)| f == *c))
            .collect();
        let mut all: Vec<(String, f64)> = chosen
            .iter()
            .zip(&weights[n_base..])
            .map(|((f, _), &w)| (f.clone(), w))
            .collect();
        all.extend(rest.iter().map(|c| ((*c).clone(), 0.0)));
        let probe = build(base_rules, base_name, worlds, &all)?;
        let mut w0 = base_w.to_vec();
        w0.extend(all.iter().map(|(_, w)| *w));
        let (g, c) = gradient_and_curvature(&probe, examples, &w0, config.lambda)?;
        let offset = n_base + chosen.len();
        let mut gains: Vec<(usize, f64)> = (0..rest.len())
            .map(|i| (i, g[offset + i] * g[offset + i] / (2.0 * c[offset + i])))
            .filter(|(_, gain)| *gain >= config.min_gain)
            .collect();
        gains.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        gains.truncate(config.per_round);
        if gains.is_empty() {
            break;
        }
        rounds_run = round;
        let mut next: Vec<(String, f64)> = all[..chosen.len()].to_vec();
        for &(i, gain) in &gains {
            next.push((rest[i].clone(), 0.0));
            added.push(AddedFormula {
                formula: rest[i].clone(),
                round,
                gain,
                weight: 0.0,
            });
        }
        chosen = next;
        engine = build(base_rules, base_name, worlds, &chosen)?;
        let mut init = base_w.to_vec();
        init.extend(chosen.iter().map(|(_, w)| *w));
        engine.set_soft_weights(&init)?;
        report = learn(&engine, examples, &fit, progress)?;
        engine.set_soft_weights(&report.weight_values())?;
        validation_accuracy.push(held_acc(&engine)?);
        tracing::debug!(
            round,
            added = gains.len(),
            acc = report.best_train_accuracy,
            "structure round"
        );
    }
    // Keep the rounds up to the best held-out accuracy (first best on ties), refit on everything.
    let rounds_kept = validation_accuracy
        .iter()
        .enumerate()
        .fold(0, |best, (r, &a)| {
            if a > validation_accuracy[best] {
                r
            } else {
                best
            }
        });
    added.retain(|a| a.round <= rounds_kept);
    chosen.truncate(added.len());
    let engine = build(base_rules, base_name, worlds, &chosen)?;
    let report = learn(&engine, all_examples, &fit, progress)?;
    let weights = report.weight_values();
    let final_extra: Vec<(String, f64)> = chosen
        .iter()
        .zip(&weights[n_base..])
        .map(|((f, _), &w)| (f.clone(), w))
        .collect();
    for a in &mut added {
        if let Some((_, w)) = final_extra.iter().find(|(f, _)| *f == a.formula) {
            a.weight = *w;
        }
    }
    let mut rules_text = base_rules.to_string();
    rules_text.push_str("\n// --- learned by structure search (safeauto_mln::structure) ---\n");
    for (f, w) in &final_extra {
        rules_text.push_str(&format!("{w:.6}  {f}\n"));
    }
    Ok(StructureReport {
        candidates: pool.len(),
        rounds_run,
        rounds_kept,
        validation_accuracy,
        added,
        train_accuracy: report.best_train_accuracy,
        rules_text,
        weights,
    })
}
