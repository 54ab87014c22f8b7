//! Discriminative weight learning: maximise Σ_t log P(y_t | o_t) − (λ/2)‖w‖².
//!
//! Gradient = observed minus expected formula counts, minus λw; Hessian = −Σ_t Cov_t(n) − λI, so
//! the objective is concave and Newton converges in a handful of steps. Examples are grouped by
//! their evidence: BDD-X's 16k training rows have only a few hundred distinct evidence vectors,
//! and the feature table is computed once per group.

use std::collections::HashMap;

use serde::Serialize;

use crate::compile::bit;
use crate::dataset::Example;
use crate::engine::{Engine, Features};
use crate::error::MlnError;
use crate::evidence::Evidence;

/// How the weights move.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Optimizer {
    /// The paper's full-batch gradient ascent on the *summed* objective (`w += lr·∇L`); early
    /// stopping on training accuracy, keeping the best-accuracy weights.
    GradientAscent { lr: f64 },
    /// Newton's method with the exact Hessian (Cholesky) and backtracking line search; stops when
    /// the objective no longer improves (relative 1e-12). Keeps the final (optimal) weights.
    Newton,
}

/// Where the weights start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InitWeights {
    /// All ones, as SafeAuto's code.
    Ones,
    /// The engine's current weights (rule file or weights file).
    FromEngine,
}

/// Learning settings; [`LearnConfig::paper`] are the paper's.
#[derive(Debug, Clone, Serialize)]
pub struct LearnConfig {
    pub optimizer: Optimizer,
    pub lambda: f64,
    pub epochs: usize,
    /// Gradient ascent stops after this many epochs without a training-accuracy gain of `min_improvement`.
    pub patience: usize,
    pub min_improvement: f64,
    pub init: InitWeights,
}

impl LearnConfig {
    /// lr 1e-5 on the summed objective, λ 1e-5, 300 epochs, early stop after 10 epochs without a
    /// 1e-6 gain in training accuracy, weights start at 1.
    pub fn paper() -> LearnConfig {
        LearnConfig {
            optimizer: Optimizer::GradientAscent { lr: 1e-5 },
            lambda: 1e-5,
            epochs: 300,
            patience: 10,
            min_improvement: 1e-6,
            init: InitWeights::Ones,
        }
    }

    /// Newton to the optimum of the same objective (with the given λ), from zero-information ones.
    pub fn newton(lambda: f64) -> LearnConfig {
        LearnConfig {
            optimizer: Optimizer::Newton,
            lambda,
            epochs: 100,
            ..LearnConfig::paper()
        }
    }
}

/// Reported once per epoch.
#[derive(Debug, Clone, Serialize)]
pub struct LearnProgress {
    pub epoch: usize,
    pub epochs: usize,
    pub objective: f64,
    pub train_accuracy: f64,
}

/// Examples not used for learning, by reason.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SkipReason {
    pub reason: String,
    pub count: usize,
    /// Up to five sources (file:line) of such examples.
    pub examples: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LearnedWeight {
    pub formula: String,
    pub weight: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct LearnReport {
    pub config: LearnConfig,
    pub weights: Vec<LearnedWeight>,
    pub epochs_run: usize,
    pub best_epoch: usize,
    /// Exact-world accuracy of the MAP world on the used training examples, with the kept weights.
    pub best_train_accuracy: f64,
    /// The objective (summed log-likelihood minus the L2 term) at the kept weights.
    pub objective: f64,
    pub examples_used: usize,
    pub examples_skipped: usize,
    pub skipped: Vec<SkipReason>,
    pub distinct_evidence: usize,
}

impl LearnReport {
    pub fn weight_values(&self) -> Vec<f64> {
        self.weights.iter().map(|w| w.weight).collect()
    }
}

/// Examples sharing one evidence vector.
struct Group {
    feats: Features,
    /// (world index, count) of the labels.
    labels: Vec<(usize, f64)>,
    total: f64,
    /// Soft-formula positions (into `engine.soft`) whose truth varies over the admissible worlds;
    /// the others add nothing to gradient or Hessian.
    varying: Vec<usize>,
    /// Admissible world indices.
    worlds: Vec<usize>,
}

pub(crate) struct Prepared {
    groups: Vec<Group>,
    skipped: Vec<SkipReason>,
    used: usize,
}

fn skip(skipped: &mut Vec<SkipReason>, reason: String, source: &str) {
    match skipped.iter_mut().find(|s| s.reason == reason) {
        Some(s) => {
            s.count += 1;
            if s.examples.len() < 5 {
                s.examples.push(source.into());
            }
        }
        None => skipped.push(SkipReason {
            reason,
            count: 1,
            examples: vec![source.into()],
        }),
    }
}

pub(crate) fn prepare(engine: &Engine, examples: &[Example]) -> Result<Prepared, MlnError> {
    let mut index: HashMap<Vec<bool>, usize> = HashMap::new();
    let mut groups: Vec<Group> = Vec::new();
    let mut skipped = Vec::new();
    let mut used = 0;
    for ex in examples {
        let obs =
            engine.resolve(&Evidence::from_true_names(&ex.evidence).with_field(&ex.source))?;
        let acts = ex
            .label
            .iter()
            .map(|a| engine.action_index(a, &ex.source))
            .collect::<Result<Vec<_>, _>>()?;
        let Some(k) = engine.world_index(&acts) else {
            skip(
                &mut skipped,
                format!("label {{{}}} is not an allowed world", ex.label.join(", ")),
                &ex.source,
            );
            continue;
        };
        let g = match index.get(&obs) {
            Some(&g) => g,
            None => {
                let feats = engine.features(&obs);
                let worlds: Vec<usize> = (0..engine.worlds.len())
                    .filter(|&w| bit(&feats.admissible, w))
                    .collect();
                let varying = (0..engine.soft.len())
                    .filter(|&j| {
                        let f = engine.soft[j];
                        let row = &feats.bits[f * engine.nwords..(f + 1) * engine.nwords];
                        let first = worlds.first().is_some_and(|&w| bit(row, w));
                        worlds.iter().any(|&w| bit(row, w) != first)
                    })
                    .collect();
                groups.push(Group {
                    feats,
                    labels: Vec::new(),
                    total: 0.0,
                    varying,
                    worlds,
                });
                index.insert(obs.clone(), groups.len() - 1);
                groups.len() - 1
            }
        };
        let group = &mut groups[g];
        if !bit(&group.feats.admissible, k) {
            let broken = engine
                .violated(&engine.worlds[k], &obs)
                .into_iter()
                .filter(|(_, hard)| *hard)
                .map(|(i, _)| engine.program.formulas[i].text.clone())
                .collect::<Vec<_>>()
                .join("; ");
            skip(
                &mut skipped,
                format!("label violates hard formula(s): {broken}"),
                &ex.source,
            );
            continue;
        }
        match group.labels.iter_mut().find(|(w, _)| *w == k) {
            Some(l) => l.1 += 1.0,
            None => group.labels.push((k, 1.0)),
        }
        group.total += 1.0;
        used += 1;
    }
    groups.retain(|g| g.total > 0.0);
    Ok(Prepared {
        groups,
        skipped,
        used,
    })
}

/// Objective, gradient (per soft formula) and, if asked, the negated Hessian (row-major).
struct Eval {
    objective: f64,
    grad: Vec<f64>,
    /// Diagonal of the negated Hessian (Σ_t Var_t(n_j) + λ), always computed.
    curvature: Vec<f64>,
    neg_hessian: Option<Vec<f64>>,
    correct: f64,
}

fn evaluate(engine: &Engine, prep: &Prepared, soft_w: &[f64], lambda: f64, hessian: bool) -> Eval {
    let m = engine.soft.len();
    let mut full = engine.weights.clone();
    for (j, &f) in engine.soft.iter().enumerate() {
        full[f] = soft_w[j];
    }
    let mut objective = -0.5 * lambda * soft_w.iter().map(|w| w * w).sum::<f64>();
    let mut grad: Vec<f64> = soft_w.iter().map(|w| -lambda * w).collect();
    let mut curvature = vec![lambda; m];
    let mut h = hessian.then(|| {
        let mut h = vec![0.0; m * m];
        (0..m).for_each(|j| h[j * m + j] = lambda);
        h
    });
    let mut correct = 0.0;
    let n = engine.nwords;
    for g in &prep.groups {
        let Some(post) = engine.posterior(&g.feats, &full) else {
            continue;
        };
        for &(k, c) in &g.labels {
            objective += c * (post.scores[k] - post.log_z);
            if k == post.map {
                correct += c;
            }
        }
        let feat = |j: usize, w: usize| {
            let f = engine.soft[j];
            bit(&g.feats.bits[f * n..(f + 1) * n], w)
        };
        let mut mean = vec![0.0; g.varying.len()];
        for &w in &g.worlds {
            let p = post.probs[w];
            for (a, &j) in g.varying.iter().enumerate() {
                if feat(j, w) {
                    mean[a] += p;
                }
            }
        }
        for (a, &j) in g.varying.iter().enumerate() {
            let observed: f64 = g
                .labels
                .iter()
                .filter(|(k, _)| feat(j, *k))
                .map(|(_, c)| c)
                .sum();
            grad[j] += observed - g.total * mean[a];
            curvature[j] += g.total * mean[a] * (1.0 - mean[a]);
        }
        if let Some(h) = h.as_mut() {
            let v = g.varying.len();
            let mut second = vec![0.0; v * v];
            for &w in &g.worlds {
                let p = post.probs[w];
                let on: Vec<usize> = (0..v).filter(|&a| feat(g.varying[a], w)).collect();
                for &a in &on {
                    for &b in &on {
                        second[a * v + b] += p;
                    }
                }
            }
            for a in 0..v {
                for b in 0..v {
                    let cov = second[a * v + b] - mean[a] * mean[b];
                    h[g.varying[a] * m + g.varying[b]] += g.total * cov;
                }
            }
        }
    }
    Eval {
        objective,
        grad,
        curvature,
        neg_hessian: h,
        correct,
    }
}

/// Gradient and curvature (negated Hessian diagonal) at `soft_weights`: what feature induction
/// needs to rank candidate formulas by their one-step Newton gain g²/(2c).
pub(crate) fn gradient_and_curvature(
    engine: &Engine,
    examples: &[Example],
    soft_weights: &[f64],
    lambda: f64,
) -> Result<(Vec<f64>, Vec<f64>), MlnError> {
    let prep = prepare(engine, examples)?;
    let e = evaluate(engine, &prep, soft_weights, lambda, false);
    Ok((e.grad, e.curvature))
}

/// Objective and gradient at the given soft weights (exposed for finite-difference checks).
pub fn objective_and_gradient(
    engine: &Engine,
    examples: &[Example],
    soft_weights: &[f64],
    lambda: f64,
) -> Result<(f64, Vec<f64>), MlnError> {
    let prep = prepare(engine, examples)?;
    let e = evaluate(engine, &prep, soft_weights, lambda, false);
    Ok((e.objective, e.grad))
}

/// Solves `a x = b` for symmetric positive definite `a` (n×n, row-major) by Cholesky.
fn cholesky_solve(a: &[f64], b: &[f64]) -> Option<Vec<f64>> {
    let n = b.len();
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum();
            if i == j {
                let d = a[i * n + i] - s;
                if d <= 0.0 || !d.is_finite() {
                    return None;
                }
                l[i * n + i] = d.sqrt();
            } else {
                l[i * n + j] = (a[i * n + j] - s) / l[j * n + j];
            }
        }
    }
    let mut y = vec![0.0; n];
    for i in 0..n {
        let s: f64 = (0..i).map(|k| l[i * n + k] * y[k]).sum();
        y[i] = (b[i] - s) / l[i * n + i];
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| l[k * n + i] * x[k]).sum();
        x[i] = (y[i] - s) / l[i * n + i];
    }
    Some(x)
}

/// Learns the soft weights of `engine` from `examples`. Deterministic: full-batch, no sampling.
pub fn learn(
    engine: &Engine,
    examples: &[Example],
    config: &LearnConfig,
    progress: &mut dyn FnMut(LearnProgress),
) -> Result<LearnReport, MlnError> {
    if !(config.lambda >= 0.0 && config.lambda.is_finite()) {
        return Err(MlnError::Learn(format!(
            "lambda must be >= 0, got {}",
            config.lambda
        )));
    }
    let prep = prepare(engine, examples)?;
    if prep.used == 0 {
        return Err(MlnError::Learn(format!(
            "no usable training example ({} skipped)",
            prep.skipped.iter().map(|s| s.count).sum::<usize>()
        )));
    }
    let total = prep.used as f64;
    let mut w = match config.init {
        InitWeights::Ones => vec![1.0; engine.soft.len()],
        InitWeights::FromEngine => engine.soft_weights(),
    };
    let mut cur = evaluate(
        engine,
        &prep,
        &w,
        config.lambda,
        config.optimizer == Optimizer::Newton,
    );
    let (mut best_w, mut best_acc, mut best_obj, mut best_epoch) =
        (w.clone(), cur.correct / total, cur.objective, 0);
    let mut since_best = 0;
    let mut epochs_run = 0;
    for epoch in 1..=config.epochs {
        epochs_run = epoch;
        match config.optimizer {
            Optimizer::GradientAscent { lr } => {
                w.iter_mut().zip(&cur.grad).for_each(|(w, g)| *w += lr * g);
                cur = evaluate(engine, &prep, &w, config.lambda, false);
            }
            Optimizer::Newton => {
                let h = cur.neg_hessian.as_deref().unwrap_or(&[]);
                // Ridge fallback when λ = 0 leaves the Hessian singular (constant features).
                let step = cholesky_solve(h, &cur.grad).or_else(|| {
                    let m = w.len();
                    let mut h2 = h.to_vec();
                    (0..m).for_each(|j| h2[j * m + j] += 1e-6);
                    cholesky_solve(&h2, &cur.grad)
                });
                let Some(step) = step else {
                    return Err(MlnError::Learn(
                        "Newton step: Hessian is not definite".into(),
                    ));
                };
                let mut t = 1.0;
                let mut accepted = None;
                for _ in 0..40 {
                    let trial: Vec<f64> = w.iter().zip(&step).map(|(w, s)| w + t * s).collect();
                    let e = evaluate(engine, &prep, &trial, config.lambda, false);
                    if e.objective >= cur.objective {
                        accepted = Some((trial, e));
                        break;
                    }
                    t *= 0.5;
                }
                let Some((trial, e)) = accepted else { break };
                let gain = e.objective - cur.objective;
                w = trial;
                cur = evaluate(engine, &prep, &w, config.lambda, true);
                debug_assert!(
                    (cur.objective - e.objective).abs() <= 1e-9 * e.objective.abs().max(1.0)
                );
                if gain <= 1e-12 * cur.objective.abs().max(1.0) {
                    best_w.clone_from(&w);
                    best_acc = cur.correct / total;
                    best_obj = cur.objective;
                    best_epoch = epoch;
                    progress(LearnProgress {
                        epoch,
                        epochs: config.epochs,
                        objective: cur.objective,
                        train_accuracy: best_acc,
                    });
                    break;
                }
            }
        }
        let acc = cur.correct / total;
        progress(LearnProgress {
            epoch,
            epochs: config.epochs,
            objective: cur.objective,
            train_accuracy: acc,
        });
        match config.optimizer {
            Optimizer::GradientAscent { .. } => {
                if acc > best_acc + config.min_improvement {
                    (best_w, best_acc, best_obj, best_epoch) =
                        (w.clone(), acc, cur.objective, epoch);
                    since_best = 0;
                } else {
                    since_best += 1;
                    if since_best >= config.patience {
                        break;
                    }
                }
            }
            Optimizer::Newton => {
                (best_w, best_acc, best_obj, best_epoch) = (w.clone(), acc, cur.objective, epoch);
            }
        }
    }
    tracing::debug!(epochs_run, best_epoch, best_acc, "mln learning done");
    Ok(LearnReport {
        config: config.clone(),
        weights: engine
            .soft
            .iter()
            .zip(&best_w)
            .map(|(&f, &weight)| LearnedWeight {
                formula: engine.program.formulas[f].text.clone(),
                weight,
            })
            .collect(),
        epochs_run,
        best_epoch,
        best_train_accuracy: best_acc,
        objective: best_obj,
        examples_used: prep.used,
        examples_skipped: prep.skipped.iter().map(|s| s.count).sum(),
        skipped: prep.skipped,
        distinct_evidence: prep.groups.len(),
    })
}
