//! The learned half of the BDD-X action parser: TF-IDF over word unigrams and bigrams of the
//! normalised text, and one L2-regularised logistic regression per action predicate
//! (one-vs-rest; a set is the predicates with probability > 0.5, its probability the product of
//! the per-predicate ones). L-BFGS (argmin) fits the weights.
//!
//! [`train`] chooses the regularisation `C` and the combination threshold `tau` by k-fold
//! cross-validation on the training rows alone, then fits on all of them. The model shipped in
//! `pipeline/models/bddx_action_classifier.json` was trained on bddx-real `train.jsonl` and is
//! compiled in; `cargo run --release -p safeauto-pipeline --example action_classifier -- --write`
//! regenerates it (a test checks that the committed file is what that produces).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt;
use std::sync::OnceLock;

use argmin::core::{CostFunction, Executor, Gradient, State};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use super::{bddx_rule_actions, normalise, ParserRow, BDDX_ACTIONS};

/// Identifies the model file layout.
pub const MODEL_FORMAT: &str = "safeauto-bddx-action-classifier/1";

/// The committed model, compiled in.
const EMBEDDED: &str = include_str!("../../models/bddx_action_classifier.json");

#[derive(Debug, thiserror::Error)]
pub enum ClassifierError {
    #[error("action classifier model: {0}")]
    Json(#[from] serde_json::Error),
    #[error("action classifier model: {0}")]
    Invalid(String),
    #[error("training the action classifier: {0}")]
    Train(String),
    #[error("L-BFGS for predicate {predicate}: {source}")]
    Solver {
        predicate: String,
        #[source]
        source: argmin::core::Error,
    },
}

/// Training settings. Everything the model depends on is here and recorded in the model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// A term (unigram or bigram) enters the vocabulary when this many training texts hold it.
    pub min_df: usize,
    /// Candidate inverse regularisation strengths (sklearn's `C`).
    pub c_grid: Vec<f64>,
    /// Candidate combination thresholds: the classifier overrules the rules when the probability
    /// of its own set exceeds `tau` (1.0: only where the rules find nothing).
    pub tau_grid: Vec<f64>,
    pub folds: usize,
    /// Seed of the fold assignment.
    pub seed: u64,
    pub max_iters: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            min_df: 2,
            c_grid: vec![1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0],
            tau_grid: (10..=20).map(|k| f64::from(k) / 20.0).collect(),
            folds: 5,
            seed: 0,
            max_iters: 1000,
        }
    }
}

/// Which rows a model was trained from: their number and a CRC-32 of their texts and labels.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainingSet {
    pub source: String,
    pub rows: usize,
    pub fingerprint: String,
}

impl TrainingSet {
    pub fn of(source: &str, rows: &[ParserRow]) -> TrainingSet {
        let mut h = crc32fast::Hasher::new();
        for r in rows {
            h.update(r.action.as_bytes());
            h.update(b"\x1f");
            for p in r.action_predicates.iter().collect::<BTreeSet<_>>() {
                h.update(p.as_bytes());
                h.update(b",");
            }
            h.update(b"\x1e");
        }
        TrainingSet {
            source: source.to_string(),
            rows: rows.len(),
            fingerprint: format!("{:08x}", h.finalize()),
        }
    }
}

/// Cross-validated exact-set accuracy (every row scored by a model that did not see it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CvPoint {
    pub value: f64,
    pub accuracy: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CvReport {
    pub folds: usize,
    /// Classifier alone, per candidate `C`.
    pub classifier_by_c: Vec<CvPoint>,
    /// Rules + classifier with the chosen `C`, per candidate `tau`.
    pub combined_by_tau: Vec<CvPoint>,
    /// The rules on the same rows. Not held-out: the rules were written by reading these rows.
    pub rules_accuracy: f64,
}

/// The model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct ModelFile {
    format: String,
    trained_from: TrainingSet,
    config: TrainConfig,
    /// The chosen `C` and `tau`.
    c: f64,
    tau: f64,
    cv: CvReport,
    predicates: Vec<String>,
    terms: Vec<String>,
    idf: Vec<f64>,
    bias: Vec<f64>,
    /// One row per predicate, one column per term.
    weights: Vec<Vec<f64>>,
}

/// A trained classifier.
#[derive(Debug, Clone)]
pub struct ActionClassifier {
    file: ModelFile,
    /// Term -> column.
    index: HashMap<String, usize>,
    /// The model's predicates as the crate's static names.
    names: Vec<&'static str>,
}

impl PartialEq for ActionClassifier {
    fn eq(&self, other: &Self) -> bool {
        self.file == other.file
    }
}

/// What the classifier says about one text.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassifierPrediction {
    /// Predicates with probability > 0.5.
    pub set: BTreeSet<&'static str>,
    /// The probability of exactly that set (product over predicates).
    pub probability: f64,
    /// Per predicate, in the model's order.
    pub probabilities: Vec<(&'static str, f64)>,
    /// Words of the text outside the vocabulary: the classifier knows nothing of them, so the
    /// combination does not let it overrule the rules on such a text.
    pub unknown_words: usize,
}

impl ActionClassifier {
    /// The compiled-in model (`None` only if the committed file were broken; a test parses it).
    pub fn embedded() -> Option<&'static ActionClassifier> {
        static MODEL: OnceLock<Option<ActionClassifier>> = OnceLock::new();
        MODEL
            .get_or_init(|| match ActionClassifier::from_json(EMBEDDED) {
                Ok(m) => Some(m),
                Err(e) => {
                    tracing::error!(error = %e, "compiled-in action classifier unusable; rules only");
                    None
                }
            })
            .as_ref()
    }

    pub fn from_json(text: &str) -> Result<ActionClassifier, ClassifierError> {
        ActionClassifier::from_file(serde_json::from_str(text)?)
    }

    fn from_file(file: ModelFile) -> Result<ActionClassifier, ClassifierError> {
        let bad = |m: String| Err(ClassifierError::Invalid(m));
        if file.format != MODEL_FORMAT {
            return bad(format!(
                "format {:?}, expected {MODEL_FORMAT:?}",
                file.format
            ));
        }
        let v = file.terms.len();
        if file.idf.len() != v
            || file.bias.len() != file.predicates.len()
            || file.weights.len() != file.predicates.len()
            || file.weights.iter().any(|w| w.len() != v)
        {
            return bad(format!(
                "{} terms, {} idf values, {} predicates, {} biases, weight rows of {:?} columns",
                v,
                file.idf.len(),
                file.predicates.len(),
                file.bias.len(),
                file.weights.iter().map(Vec::len).collect::<BTreeSet<_>>()
            ));
        }
        let mut names = Vec::with_capacity(file.predicates.len());
        for p in &file.predicates {
            match BDDX_ACTIONS.iter().find(|a| *a == p) {
                Some(a) => names.push(*a),
                None => return bad(format!("unknown predicate {p:?}")),
            }
        }
        let index: HashMap<String, usize> = file
            .terms
            .iter()
            .enumerate()
            .map(|(i, t)| (t.clone(), i))
            .collect();
        if index.len() != v {
            return bad("repeated terms".into());
        }
        Ok(ActionClassifier { file, index, names })
    }

    /// The model file as JSON: one line per field, numbers rounded so the file stays small and
    /// diffs readably (the rounded model is the one that runs).
    pub fn to_json(&self) -> String {
        let f = &self.file;
        let nums = |v: &[f64], d: usize| -> String {
            let s: Vec<String> = v.iter().map(|x| format!("{x:.d$}")).collect();
            format!("[{}]", s.join(","))
        };
        let weights: Vec<String> = f.weights.iter().map(|w| nums(w, 5)).collect();
        format!(
            "{{\n\"format\": {},\n\"trained_from\": {},\n\"config\": {},\n\"c\": {},\n\"tau\": {},\n\"cv\": {},\n\"predicates\": {},\n\"terms\": {},\n\"idf\": {},\n\"bias\": {},\n\"weights\": [\n{}\n]\n}}\n",
            j(&f.format),
            j(&f.trained_from),
            j(&f.config),
            j(&f.c),
            j(&f.tau),
            j(&f.cv),
            j(&f.predicates),
            j(&f.terms),
            nums(&f.idf, 6),
            nums(&f.bias, 5),
            weights.join(",\n")
        )
    }

    pub fn trained_from(&self) -> &TrainingSet {
        &self.file.trained_from
    }

    pub fn config(&self) -> &TrainConfig {
        &self.file.config
    }

    pub fn c(&self) -> f64 {
        self.file.c
    }

    pub fn tau(&self) -> f64 {
        self.file.tau
    }

    pub fn cv(&self) -> &CvReport {
        &self.file.cv
    }

    /// How this model differs from `other` beyond `tolerance` in any number (empty: the same
    /// model). Retraining on another CPU or libm may move the last rounded digit.
    pub fn differences(&self, other: &ActionClassifier, tolerance: f64) -> Vec<String> {
        let (a, b) = (&self.file, &other.file);
        let mut out = Vec::new();
        let mut text = |what: &str, same: bool| {
            if !same {
                out.push(format!("{what} differ"));
            }
        };
        text("formats", a.format == b.format);
        text("training sets", a.trained_from == b.trained_from);
        text("configs", a.config == b.config);
        text("predicates", a.predicates == b.predicates);
        text("vocabularies", a.terms == b.terms);
        let mut num = |what: &str, x: &[f64], y: &[f64]| {
            let worst = x
                .iter()
                .zip(y)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
            if x.len() != y.len() || worst > tolerance {
                out.push(format!("{what} differ by up to {worst:e}"));
            }
        };
        num("C and tau", &[a.c, a.tau], &[b.c, b.tau]);
        num("idf", &a.idf, &b.idf);
        num("biases", &a.bias, &b.bias);
        let flat = |w: &[Vec<f64>]| w.iter().flatten().copied().collect::<Vec<_>>();
        num("weights", &flat(&a.weights), &flat(&b.weights));
        let cv = |c: &CvReport| {
            c.classifier_by_c
                .iter()
                .chain(&c.combined_by_tau)
                .map(|p| p.accuracy)
                .collect::<Vec<_>>()
        };
        num("cross-validated accuracies", &cv(&a.cv), &cv(&b.cv));
        out
    }

    pub fn predict(&self, text: &str) -> ClassifierPrediction {
        let x = vectorise(text, &self.index, &self.file.idf);
        let unknown_words = normalise(text)
            .split(' ')
            .filter(|w| !w.is_empty() && !self.index.contains_key(*w))
            .count();
        let mut set = BTreeSet::new();
        let mut probability = 1.0;
        let mut probabilities = Vec::with_capacity(self.names.len());
        for (k, name) in self.names.iter().enumerate() {
            let p = sigmoid(score(&x, &self.file.weights[k], self.file.bias[k]));
            if p > 0.5 {
                set.insert(*name);
                probability *= p;
            } else {
                probability *= 1.0 - p;
            }
            probabilities.push((*name, p));
        }
        ClassifierPrediction {
            set,
            probability,
            probabilities,
            unknown_words,
        }
    }

    /// The combined parser's decision: the rules' set, unless the classifier knows every word of
    /// the text and either the rules found nothing or the classifier's own (non-empty,
    /// different) set has probability above `tau`.
    pub fn combine(
        &self,
        rules: BTreeSet<&'static str>,
        prediction: &ClassifierPrediction,
    ) -> BTreeSet<&'static str> {
        combine_with(self.file.tau, rules, prediction)
    }
}

fn combine_with(
    tau: f64,
    rules: BTreeSet<&'static str>,
    prediction: &ClassifierPrediction,
) -> BTreeSet<&'static str> {
    let confident =
        !prediction.set.is_empty() && prediction.set != rules && prediction.probability > tau;
    if prediction.unknown_words == 0 && (rules.is_empty() || confident) {
        prediction.set.clone()
    } else {
        rules
    }
}

/// Compact JSON of a field: plain data (strings, numbers, derived structs), which cannot fail.
fn j<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

/// Unigrams and bigrams of the normalised text.
fn terms(text: &str) -> Vec<String> {
    let norm = normalise(text);
    let words: Vec<&str> = norm.split(' ').filter(|w| !w.is_empty()).collect();
    let mut out: Vec<String> = words.iter().map(|w| w.to_string()).collect();
    out.extend(words.windows(2).map(|w| format!("{} {}", w[0], w[1])));
    out
}

/// Sparse TF-IDF row (sublinear tf, L2-normalised), columns ascending.
fn vectorise(text: &str, index: &HashMap<String, usize>, idf: &[f64]) -> Vec<(usize, f64)> {
    let mut counts: BTreeMap<usize, f64> = BTreeMap::new();
    for t in terms(text) {
        if let Some(&i) = index.get(&t) {
            *counts.entry(i).or_default() += 1.0;
        }
    }
    let mut row: Vec<(usize, f64)> = counts
        .into_iter()
        .map(|(i, c)| (i, (1.0 + c.ln()) * idf[i]))
        .collect();
    let norm = row.iter().map(|(_, v)| v * v).sum::<f64>().sqrt();
    if norm > 0.0 {
        row.iter_mut().for_each(|(_, v)| *v /= norm);
    }
    row
}

fn score(x: &[(usize, f64)], w: &[f64], b: f64) -> f64 {
    b + x.iter().map(|&(i, v)| w[i] * v).sum::<f64>()
}

fn sigmoid(s: f64) -> f64 {
    1.0 / (1.0 + (-s).exp())
}

/// `ln(1 + e^s)` without overflow.
fn softplus(s: f64) -> f64 {
    s.max(0.0) + (-s.abs()).exp().ln_1p()
}

/// Vocabulary (terms in at least `min_df` texts, sorted) and smoothed idf, from `texts` alone.
fn vocabulary(texts: &[&str], min_df: usize) -> (Vec<String>, Vec<f64>) {
    let mut df: BTreeMap<String, usize> = BTreeMap::new();
    for t in texts {
        for term in terms(t).into_iter().collect::<BTreeSet<_>>() {
            *df.entry(term).or_default() += 1;
        }
    }
    let n = texts.len() as f64;
    df.into_iter()
        .filter(|(_, d)| *d >= min_df.max(1))
        .map(|(t, d)| (t, ((1.0 + n) / (1.0 + d as f64)).ln() + 1.0))
        .unzip()
}

/// One predicate's logistic regression: the summed log-loss plus `|theta|^2 / (2C)` (the bias
/// included, so a predicate that never occurs still gets a finite weight).
struct Logistic<'a> {
    x: &'a [Vec<(usize, f64)>],
    y: Vec<f64>,
    dim: usize,
    c: f64,
}

impl Logistic<'_> {
    /// `theta` = the weights, then the bias.
    fn scores(&self, theta: &[f64]) -> Vec<f64> {
        let (w, b) = theta.split_at(self.dim);
        let b = b.first().copied().unwrap_or(0.0);
        self.x.iter().map(|row| score(row, w, b)).collect()
    }
}

impl CostFunction for Logistic<'_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, theta: &Self::Param) -> Result<f64, argmin::core::Error> {
        let loss: f64 = self
            .scores(theta)
            .into_iter()
            .zip(&self.y)
            .map(|(s, &y)| softplus(s) - y * s)
            .sum();
        Ok(loss + theta.iter().map(|t| t * t).sum::<f64>() / (2.0 * self.c))
    }
}

impl Gradient for Logistic<'_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;

    fn gradient(&self, theta: &Self::Param) -> Result<Vec<f64>, argmin::core::Error> {
        let mut g: Vec<f64> = theta.iter().map(|t| t / self.c).collect();
        let scores = self.scores(theta);
        for ((row, s), &y) in self.x.iter().zip(scores).zip(&self.y) {
            let r = sigmoid(s) - y;
            for &(i, v) in row {
                g[i] += r * v;
            }
            g[self.dim] += r;
        }
        Ok(g)
    }
}

/// Fits one model on `rows` with a fixed `C` (no model selection; no `tau` or CV report yet).
fn fit(
    rows: &[&ParserRow],
    config: &TrainConfig,
    c: f64,
) -> Result<ActionClassifier, ClassifierError> {
    let texts: Vec<&str> = rows.iter().map(|r| r.action.as_str()).collect();
    let (terms, idf) = vocabulary(&texts, config.min_df);
    let index: HashMap<String, usize> = terms
        .iter()
        .enumerate()
        .map(|(i, t)| (t.clone(), i))
        .collect();
    let x: Vec<Vec<(usize, f64)>> = texts.iter().map(|t| vectorise(t, &index, &idf)).collect();
    let dim = terms.len();
    let (mut bias, mut weights) = (Vec::new(), Vec::new());
    for p in BDDX_ACTIONS {
        let y = rows
            .iter()
            .map(|r| f64::from(u8::from(r.action_predicates.iter().any(|q| q == p))))
            .collect();
        let problem = Logistic { x: &x, y, dim, c };
        let solver = LBFGS::new(MoreThuenteLineSearch::new(), 10)
            .with_tolerance_grad(1e-8)
            .and_then(|s| s.with_tolerance_cost(1e-12))
            .map_err(|source| ClassifierError::Solver {
                predicate: p.to_string(),
                source,
            })?;
        let result = Executor::new(problem, solver)
            .configure(|s| s.param(vec![0.0; dim + 1]).max_iters(config.max_iters))
            .run()
            .map_err(|source| ClassifierError::Solver {
                predicate: p.to_string(),
                source,
            })?;
        let mut theta = result
            .state()
            .get_best_param()
            .cloned()
            .ok_or_else(|| ClassifierError::Train(format!("no solution for {p}")))?;
        bias.push(theta.pop().unwrap_or(0.0));
        weights.push(theta);
    }
    ActionClassifier::from_file(ModelFile {
        format: MODEL_FORMAT.into(),
        trained_from: TrainingSet {
            source: String::new(),
            rows: rows.len(),
            fingerprint: String::new(),
        },
        config: config.clone(),
        c,
        tau: 1.0,
        cv: CvReport {
            folds: 0,
            classifier_by_c: vec![],
            combined_by_tau: vec![],
            rules_accuracy: 0.0,
        },
        predicates: BDDX_ACTIONS.iter().map(|s| s.to_string()).collect(),
        terms,
        idf,
        bias,
        weights,
    })
}

/// Progress of [`train`]: `done` of `total` model fits.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TrainProgress {
    pub done: usize,
    pub total: usize,
}

fn gold(r: &ParserRow) -> BTreeSet<&str> {
    r.action_predicates.iter().map(String::as_str).collect()
}

fn accuracy(hits: usize, n: usize) -> f64 {
    if n == 0 {
        0.0
    } else {
        hits as f64 / n as f64
    }
}

/// Picks the best candidate; ties go to the earlier one.
fn best(points: &[CvPoint]) -> Option<&CvPoint> {
    points
        .iter()
        .fold(None, |acc: Option<&CvPoint>, p| match acc {
            Some(a) if a.accuracy >= p.accuracy => Some(a),
            _ => Some(p),
        })
}

/// Chooses `C` (classifier alone) and then `tau` (rules + classifier) by `config.folds`-fold
/// cross-validation on `rows`, then fits the final model on all of `rows`. Ties go to the
/// smaller `C` and the smaller `tau` (the rules, written from these rows, look better here than
/// on unseen text).
pub fn train(
    source: &str,
    rows: &[ParserRow],
    config: &TrainConfig,
    progress: &mut dyn FnMut(TrainProgress),
) -> Result<ActionClassifier, ClassifierError> {
    if config.folds < 2 || rows.len() < config.folds || config.c_grid.is_empty() {
        return Err(ClassifierError::Train(format!(
            "need at least 2 folds, as many rows as folds and a C to try (folds {}, rows {}, C grid {:?})",
            config.folds,
            rows.len(),
            config.c_grid
        )));
    }
    let mut order: Vec<usize> = (0..rows.len()).collect();
    order.shuffle(&mut Xoshiro256PlusPlus::seed_from_u64(config.seed));
    let mut fold = vec![0usize; rows.len()];
    for (pos, &i) in order.iter().enumerate() {
        fold[i] = pos % config.folds;
    }
    let total = config.c_grid.len() * config.folds + 1;
    let mut done = 0;
    let rules: Vec<BTreeSet<&'static str>> =
        rows.iter().map(|r| bddx_rule_actions(&r.action)).collect();
    let mut classifier_by_c = Vec::new();
    let mut held_out: Vec<Vec<ClassifierPrediction>> = Vec::new();
    for &c in &config.c_grid {
        let mut preds: Vec<Option<ClassifierPrediction>> = vec![None; rows.len()];
        for k in 0..config.folds {
            let train_rows: Vec<&ParserRow> = rows
                .iter()
                .zip(&fold)
                .filter(|(_, &f)| f != k)
                .map(|(r, _)| r)
                .collect();
            let m = fit(&train_rows, config, c)?;
            for (i, r) in rows.iter().enumerate().filter(|(i, _)| fold[*i] == k) {
                preds[i] = Some(m.predict(&r.action));
            }
            done += 1;
            progress(TrainProgress { done, total });
        }
        let preds: Vec<ClassifierPrediction> = preds.into_iter().flatten().collect();
        let hits = preds
            .iter()
            .zip(rows)
            .filter(|(p, r)| p.set == gold(r))
            .count();
        classifier_by_c.push(CvPoint {
            value: c,
            accuracy: accuracy(hits, rows.len()),
        });
        held_out.push(preds);
    }
    let chosen = best(&classifier_by_c)
        .map(|p| p.value)
        .ok_or_else(|| ClassifierError::Train("no C".into()))?;
    let at = config.c_grid.iter().position(|&c| c == chosen).unwrap_or(0);
    let combined_by_tau: Vec<CvPoint> = config
        .tau_grid
        .iter()
        .map(|&tau| {
            let hits = rows
                .iter()
                .zip(&rules)
                .zip(&held_out[at])
                .filter(|((r, rs), p)| combine_with(tau, (*rs).clone(), p) == gold(r))
                .count();
            CvPoint {
                value: tau,
                accuracy: accuracy(hits, rows.len()),
            }
        })
        .collect();
    let tau = best(&combined_by_tau).map_or(1.0, |p| p.value);
    let rules_hits = rules
        .iter()
        .zip(rows)
        .filter(|(s, r)| **s == gold(r))
        .count();
    let all: Vec<&ParserRow> = rows.iter().collect();
    let mut m = fit(&all, config, chosen)?;
    progress(TrainProgress { done: total, total });
    m.file.trained_from = TrainingSet::of(source, rows);
    m.file.tau = tau;
    m.file.cv = CvReport {
        folds: config.folds,
        classifier_by_c,
        combined_by_tau,
        rules_accuracy: accuracy(rules_hits, rows.len()),
    };
    // The model that runs is the one the file holds: round-trip through the rounded text.
    ActionClassifier::from_json(&m.to_json())
}

impl fmt::Display for ActionClassifier {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = &self.file.trained_from;
        let cv = &self.file.cv;
        writeln!(
            f,
            "action classifier: {} terms, {} predicates, trained on {} ({} rows, crc {}), C {}, tau {}",
            self.file.terms.len(),
            self.file.predicates.len(),
            t.source,
            t.rows,
            t.fingerprint,
            self.file.c,
            self.file.tau
        )?;
        writeln!(
            f,
            "{}-fold cross-validated exact-set accuracy on the training rows (held-out folds):",
            cv.folds
        )?;
        for p in &cv.classifier_by_c {
            writeln!(f, "  classifier alone, C {:<6} {:.4}", p.value, p.accuracy)?;
        }
        for p in &cv.combined_by_tau {
            writeln!(
                f,
                "  rules + classifier, tau {:<5} {:.4}",
                p.value, p.accuracy
            )?;
        }
        writeln!(
            f,
            "  rules alone {:.4} (not held-out: the rules were written from these rows)",
            cv.rules_accuracy
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(text: &str, preds: &[&str]) -> ParserRow {
        ParserRow {
            id: String::new(),
            action: text.into(),
            action_predicates: preds.iter().map(|s| s.to_string()).collect(),
        }
    }

    fn toy() -> Vec<ParserRow> {
        let mut rows = Vec::new();
        for i in 0..12 {
            rows.push(row(&format!("the car slows down {i}"), &["Decelerate"]));
            rows.push(row(&format!("the car halts now {i}"), &["Stop"]));
            rows.push(row(&format!("the car cruises on {i}"), &["Keep"]));
        }
        rows
    }

    #[test]
    fn features_are_normalised_unigrams_and_bigrams() {
        assert_eq!(
            terms("The car isn't moving!"),
            vec![
                "the",
                "car",
                "is",
                "not",
                "moving",
                "the car",
                "car is",
                "is not",
                "not moving"
            ]
        );
        let (vocab, idf) = vocabulary(&["a b", "a c", "a"], 2);
        assert_eq!(vocab, vec!["a"]);
        // Smoothed idf of a term in every text: ln(4/4) + 1.
        assert!((idf[0] - 1.0).abs() < 1e-12);
        let index: HashMap<String, usize> = [("a".to_string(), 0), ("b".to_string(), 1)].into();
        let x = vectorise("a a b zzz", &index, &[1.0, 2.0]);
        let norm = x.iter().map(|(_, v)| v * v).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-12);
        assert!(x[0].1 / x[1].1 - (1.0 + 2f64.ln()) / 2.0 < 1e-12);
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let x = vec![vec![(0, 0.6), (1, 0.8)], vec![(1, 1.0)], vec![(0, 1.0)]];
        let p = Logistic {
            x: &x,
            y: vec![1.0, 0.0, 1.0],
            dim: 2,
            c: 3.0,
        };
        let theta = vec![0.3, -0.7, 0.1];
        let g = p.gradient(&theta).unwrap();
        for k in 0..3 {
            let mut up = theta.clone();
            let mut down = theta.clone();
            up[k] += 1e-6;
            down[k] -= 1e-6;
            let fd = (p.cost(&up).unwrap() - p.cost(&down).unwrap()) / 2e-6;
            assert!((fd - g[k]).abs() < 1e-6, "{k}: {fd} vs {}", g[k]);
        }
    }

    #[test]
    fn learns_held_out_wording_and_is_deterministic() {
        let rows = toy();
        let config = TrainConfig {
            folds: 3,
            c_grid: vec![1.0, 10.0],
            ..TrainConfig::default()
        };
        let mut calls = 0;
        let m = train("toy", &rows, &config, &mut |_| calls += 1).unwrap();
        assert_eq!(calls, 2 * 3 + 1);
        assert_eq!(m.trained_from().rows, 36);
        // Unseen numbers, known words.
        assert_eq!(
            m.predict("the car slows down 99").set,
            ["Decelerate"].into()
        );
        assert_eq!(m.predict("car halts").set, ["Stop"].into());
        let p = m.predict("the car cruises on");
        assert_eq!(p.set, ["Keep"].into());
        assert!(p.probability > 0.0 && p.probability <= 1.0, "{p:?}");
        assert_eq!(
            (p.unknown_words, m.predict("the car flies").unknown_words),
            (0, 1)
        );
        let again = train("toy", &rows, &config, &mut |_| {}).unwrap();
        assert_eq!(m.to_json(), again.to_json());
        let back = ActionClassifier::from_json(&m.to_json()).unwrap();
        assert_eq!(back, m);
        assert!(!m.cv().classifier_by_c.is_empty());
    }

    #[test]
    fn combination_keeps_the_rules_unless_unsure() {
        let pred = |set: &[&'static str], probability| ClassifierPrediction {
            set: set.iter().copied().collect(),
            probability,
            probabilities: vec![],
            unknown_words: 0,
        };
        let rules: BTreeSet<&'static str> = ["Keep"].into();
        // Confident and different: the classifier wins.
        assert_eq!(
            combine_with(0.8, rules.clone(), &pred(&["Stop"], 0.9)),
            ["Stop"].into()
        );
        // Not confident enough, or no set of its own: the rules stand.
        assert_eq!(
            combine_with(0.8, rules.clone(), &pred(&["Stop"], 0.7)),
            rules
        );
        assert_eq!(combine_with(0.8, rules.clone(), &pred(&[], 0.99)), rules);
        // The rules found nothing: whatever the classifier says.
        assert_eq!(
            combine_with(0.8, BTreeSet::new(), &pred(&["Stop"], 0.1)),
            ["Stop"].into()
        );
        // ...unless the text has words the classifier never saw.
        let unsure = ClassifierPrediction {
            unknown_words: 1,
            ..pred(&["Stop"], 0.99)
        };
        assert_eq!(combine_with(0.8, rules.clone(), &unsure), rules);
        assert_eq!(combine_with(0.8, BTreeSet::new(), &unsure), BTreeSet::new());
    }

    #[test]
    fn bad_model_files_are_refused() {
        let m = train(
            "toy",
            &toy(),
            &TrainConfig {
                folds: 2,
                c_grid: vec![1.0],
                ..TrainConfig::default()
            },
            &mut |_| {},
        )
        .unwrap();
        let mut file = m.file.clone();
        file.idf.pop();
        assert!(matches!(
            ActionClassifier::from_file(file),
            Err(ClassifierError::Invalid(_))
        ));
        let mut file = m.file.clone();
        file.predicates[0] = "Fly".into();
        assert!(ActionClassifier::from_file(file)
            .unwrap_err()
            .to_string()
            .contains("Fly"));
        let mut file = m.file.clone();
        file.format = "other/9".into();
        assert!(ActionClassifier::from_file(file).is_err());
        assert!(matches!(
            ActionClassifier::from_json("{"),
            Err(ClassifierError::Json(_))
        ));
    }

    #[test]
    fn embedded_model_loads() {
        let m = ActionClassifier::embedded().expect("the committed model parses");
        assert_eq!(m.trained_from().source, "bddx-real/train.jsonl");
        assert_eq!(
            m.predict("The car slows to a stop").set,
            ["Decelerate", "Stop"].into()
        );
    }
}
