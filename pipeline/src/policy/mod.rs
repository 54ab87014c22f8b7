//! A learned CPU driving policy: what the MLLM does in SafeAuto, from the query's inputs and its
//! retrieved experiences, without a language model.
//!
//! Inputs ([`features`]): the query's 28 control values with kinematic summaries, its observed
//! predicates, its video embedding when the collection has one, and the top-`k` retrieved
//! experiences: their similarity, their action labels (stored data, not the query's), and their
//! next-step speed and course as deltas from their own last values. Outputs ([`Prediction`]): a
//! posterior over the action sets seen in training, and the next speed and course as deltas from
//! the query's last values.
//!
//! The model: an ensemble of small MLPs (candle) with an action-set head and a speed-delta head,
//! and a ridge regression for course. Course is a per-frame heading change whose best prior is 0
//! (predicting 0 beats repeating the last value on bddx-real), so the ridge shrinks towards 0, not
//! towards the last value; its penalty is chosen by cross-validation over source videos.
//!
//! Train it with the retrieval it will meet at query time: each [`PolicyExample`]'s neighbours
//! must be retrieved with that row and every row of its source video excluded, or the policy
//! learns to trust neighbours that are near-copies of the query. [`LearnedPolicy`] answers as an
//! [`crate::Mllm`] (see `mllm/learned.rs`) and saves to a versioned file (`file.rs`).

mod drivelm;
pub mod features;
mod file;
mod net;
mod ridge;

use std::collections::{BTreeMap, BTreeSet};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

pub use drivelm::{
    train_drivelm, DriveLmExample, DriveLmPolicy, DriveLmTrainReport, DRIVELM_FORMAT_NAME,
};
pub use file::{PolicyFileError, FILE_EXTENSION, FORMAT_NAME, FORMAT_VERSION};
pub use ridge::{ridge_fit, Ridge, RidgeError};

use crate::parser::bddx_actions;
use crate::verify::{ActionProbabilities, ActionSetProbability};
use crate::view::{ExperienceView, QueryView, ViewError};
use features::FeatureMap;
use net::Mlp;

/// Training settings. The defaults were chosen by cross-validation over source videos on
/// bddx-real train.jsonl (never on dev).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PolicyConfig {
    /// Retrieved experiences the policy reads (the first `k` of those it is given).
    pub k: usize,
    pub hidden: usize,
    pub layers: usize,
    pub dropout: f32,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Dropout of the speed networks (`dropout` is the action networks').
    pub speed_dropout: f32,
    /// Scale of the pseudo-Huber speed loss (m/s): errors beyond it count linearly.
    pub huber: f64,
    /// Action and speed MLPs each trained from this many seeds; their posteriors and speeds
    /// are averaged.
    pub ensemble: usize,
    /// Ridge penalty of the course head; `None` chooses one by grouped cross-validation.
    pub course_lambda: Option<f64>,
    /// Course targets (halved) are clipped to +-this when fitting, if set.
    pub course_clip: Option<f32>,
    pub seed: u64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            k: 8,
            hidden: 256,
            layers: 2,
            dropout: 0.4,
            epochs: 50,
            batch_size: 128,
            lr: 1e-3,
            weight_decay: 1e-4,
            speed_dropout: 0.2,
            huber: 1.0,
            ensemble: 3,
            course_lambda: None,
            course_clip: None,
            seed: 0,
        }
    }
}

/// One training row: the query as the drive sees it, its honest neighbours and its labels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyExample {
    pub query: QueryView,
    /// Best first, retrieved with this row and its source video excluded.
    pub retrieved: Vec<(ExperienceView, f32)>,
    /// The row's ground-truth action labels (a training target, never an input). Empty: the row
    /// trains the speed and course heads only (e.g. a label the hard rules forbid, which the
    /// MLN would overrule at query time anyway).
    pub action_predicates: Vec<String>,
    pub next_speed: f32,
    /// Halved, as stored.
    pub next_course: f32,
    /// The row's source video: cross-validation folds never split one.
    pub group: Option<String>,
}

/// What the policy predicts for one query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// Action sets (sorted names) with their probability, most probable first.
    pub posterior: Vec<(Vec<String>, f64)>,
    pub speed_delta: f64,
    /// Halved, like the prompt's course.
    pub course_delta: f64,
    pub speed: f64,
    pub course: f64,
}

impl Prediction {
    /// The most probable action set.
    pub fn actions(&self) -> &[String] {
        self.posterior.first().map_or(&[], |(a, _)| a.as_slice())
    }

    /// The posterior in the form the verifier combines (and `/verify` accepts).
    pub fn probabilities(&self) -> ActionProbabilities {
        ActionProbabilities(
            self.posterior
                .iter()
                .map(|(actions, probability)| ActionSetProbability {
                    actions: actions.clone(),
                    probability: *probability,
                })
                .collect(),
        )
    }
}

/// What training measured (kept in the model file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub rows: usize,
    /// Distinct non-empty label sets of the training rows.
    pub classes: usize,
    pub feature_dim: usize,
    /// Exact-set accuracy (over the labelled rows) and speed RMSE of the ensemble on its own
    /// training rows.
    pub train_accuracy: f64,
    pub train_speed_rmse: f64,
    pub course_lambda: f64,
    /// Grouped cross-validation RMSE (un-halved) of the chosen course penalty; `None` when the
    /// penalty was given.
    pub course_cv_rmse: Option<f64>,
}

/// Why training or prediction failed.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("training needs at least {min} examples with a non-empty action set, got {got}")]
    TooFewExamples { min: usize, got: usize },
    #[error("policy config: {0}")]
    Config(String),
    #[error("example {index}: {source}")]
    Example {
        index: usize,
        #[source]
        source: ViewError,
    },
    #[error(transparent)]
    View(#[from] ViewError),
    #[error("example {index}: video embedding has {got} values, the other examples {want}")]
    VideoDim {
        index: usize,
        got: usize,
        want: usize,
    },
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Ridge(#[from] RidgeError),
}

/// Progress of a training run, for a caller's progress bar.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TrainProgress {
    /// Network `member` (0-based; the action networks first, then the speed networks, `ensemble`
    /// each) finished epoch `epoch` of `epochs`.
    Epoch {
        member: usize,
        epoch: usize,
        epochs: usize,
    },
    /// The course head is being fitted.
    Course,
}

/// A trained policy. Cheap to share (`Sync`); answers as an [`crate::Mllm`].
#[derive(Debug, Clone, PartialEq)]
pub struct LearnedPolicy {
    pub(crate) id: String,
    pub(crate) config: PolicyConfig,
    pub(crate) features: FeatureMap,
    /// Label sets, sorted names each; index = class of the action head.
    pub(crate) classes: Vec<Vec<String>>,
    pub(crate) action_members: Vec<Mlp>,
    pub(crate) speed_members: Vec<Mlp>,
    pub(crate) course: Ridge,
    /// Predicted deltas are clipped to what training saw: the MLP extrapolates wildly on inputs
    /// far from its data.
    pub(crate) speed_range: (f32, f32),
    pub(crate) course_range: (f32, f32),
    pub(crate) report: TrainReport,
    /// Exponent on the MLN's world probabilities in the product of experts, per rule set,
    /// chosen on cross-fitted training predictions ([`LearnedPolicy::set_mln_weight`]).
    pub(crate) mln_weights: BTreeMap<String, f64>,
}

/// The labels an experience carries: its stored ones, or those its action text parses to.
pub fn experience_actions(e: &ExperienceView) -> BTreeSet<String> {
    if e.action_predicates.is_empty() {
        bddx_actions(&e.action)
            .into_iter()
            .map(str::to_string)
            .collect()
    } else {
        e.action_predicates.iter().cloned().collect()
    }
}

/// Smallest training set that makes a classifier and a cross-validated ridge meaningful.
pub const MIN_EXAMPLES: usize = 10;

/// Trains a policy. `progress` is called after each epoch of each ensemble member.
pub fn train(
    examples: &[PolicyExample],
    config: &PolicyConfig,
    progress: &mut dyn FnMut(TrainProgress),
) -> Result<LearnedPolicy, PolicyError> {
    fit(examples, config, Heads::All, progress)
}

/// Which heads a fit trains: cross-fitting for the MLN weight needs only the action posterior.
#[derive(Clone, Copy, PartialEq)]
enum Heads {
    All,
    ActionOnly,
}

fn fit(
    examples: &[PolicyExample],
    config: &PolicyConfig,
    heads: Heads,
    progress: &mut dyn FnMut(TrainProgress),
) -> Result<LearnedPolicy, PolicyError> {
    check_config(config)?;
    let labelled = examples
        .iter()
        .filter(|e| !e.action_predicates.is_empty())
        .count();
    if labelled < MIN_EXAMPLES {
        return Err(PolicyError::TooFewExamples {
            min: MIN_EXAMPLES,
            got: labelled,
        });
    }
    let features = FeatureMap::fit(examples, config.k)?;
    let raw = features.raw_matrix(examples)?;
    let x = features.standardised(&raw);
    let dim = features.dim();
    let classes: Vec<Vec<String>> = examples
        .iter()
        .filter(|e| !e.action_predicates.is_empty())
        .map(|e| sorted(&e.action_predicates))
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let y_class: Vec<Option<u32>> = examples
        .iter()
        .map(|e| {
            let s = sorted(&e.action_predicates);
            classes.binary_search(&s).ok().map(|i| i as u32)
        })
        .collect();
    let last = |e: &PolicyExample, at: usize| e.query.control[at];
    let speed_delta: Vec<f32> = examples
        .iter()
        .map(|e| e.next_speed - last(e, features::LAST_SPEED))
        .collect();
    let course_delta: Vec<f32> = examples
        .iter()
        .map(|e| e.next_course - last(e, features::LAST_COURSE))
        .collect();
    let range = |v: &[f32]| {
        v.iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &x| {
                (lo.min(x), hi.max(x))
            })
    };
    let mut action_members = Vec::with_capacity(config.ensemble);
    let mut speed_members = Vec::with_capacity(config.ensemble);
    let networks = match heads {
        Heads::All => 2 * config.ensemble,
        Heads::ActionOnly => config.ensemble,
    };
    for m in 0..networks {
        let seed = config.seed.wrapping_add(m as u64);
        let mut on_epoch = |epoch| {
            progress(TrainProgress::Epoch {
                member: m,
                epoch,
                epochs: config.epochs,
            })
        };
        if m < config.ensemble {
            let task = net::Task::Action {
                classes: &y_class,
                n_classes: classes.len(),
            };
            let mlp = net::train(&x, dim, task, config.dropout, config, seed, &mut on_epoch)?;
            action_members.push(mlp);
        } else {
            let task = net::Task::Speed {
                delta: &speed_delta,
            };
            let mlp = net::train(
                &x,
                dim,
                task,
                config.speed_dropout,
                config,
                seed,
                &mut on_epoch,
            )?;
            speed_members.push(mlp);
        }
    }
    progress(TrainProgress::Course);
    let course_y: Vec<f32> = examples
        .iter()
        .map(|e| match config.course_clip {
            Some(c) => e.next_course.clamp(-c.abs(), c.abs()),
            None => e.next_course,
        })
        .collect();
    let groups = example_groups(examples);
    let (course, course_lambda, course_cv_rmse) = match (heads, config.course_lambda) {
        (Heads::ActionOnly, _) => (
            ridge_fit(&raw, dim, &course_y, ridge::LAMBDA_GRID[0])?,
            0.0,
            None,
        ),
        (Heads::All, Some(l)) => (ridge_fit(&raw, dim, &course_y, l)?, l, None),
        (Heads::All, None) => {
            let truth: Vec<f32> = examples.iter().map(|e| e.next_course).collect();
            let folds = group_folds(&groups, FOLDS, config.seed);
            let (l, cv) = ridge::choose_lambda(&raw, dim, &course_y, &truth, &folds)?;
            (ridge_fit(&raw, dim, &course_y, l)?, l, Some(2.0 * cv))
        }
    };
    let mut policy = LearnedPolicy {
        id: String::new(),
        config: config.clone(),
        features,
        classes,
        action_members,
        speed_members,
        course,
        speed_range: range(&speed_delta),
        course_range: range(&course_delta),
        report: TrainReport {
            rows: examples.len(),
            classes: 0,
            feature_dim: dim,
            train_accuracy: 0.0,
            train_speed_rmse: 0.0,
            course_lambda,
            course_cv_rmse,
        },
        mln_weights: BTreeMap::new(),
    };
    let (mut hits, mut se) = (0usize, 0.0f64);
    for (i, e) in examples.iter().enumerate() {
        let row = i * dim..(i + 1) * dim;
        let p = policy.predict_row(&x[row.clone()], &raw[row], &e.query.control);
        hits += usize::from(p.actions() == sorted(&e.action_predicates).as_slice());
        se += (p.speed - f64::from(e.next_speed)).powi(2);
    }
    policy.report.classes = policy.classes.len();
    policy.report.train_accuracy = hits as f64 / labelled as f64;
    policy.report.train_speed_rmse = (se / examples.len() as f64).sqrt();
    policy.id = file::content_id(&policy);
    Ok(policy)
}

/// Cross-validation folds of the source videos.
pub const FOLDS: usize = 5;

fn example_groups(examples: &[PolicyExample]) -> Vec<String> {
    examples
        .iter()
        .enumerate()
        .map(|(i, e)| e.group.clone().unwrap_or_else(|| format!("#{i}")))
        .collect()
}

/// A fold (0..folds) per row: groups shuffled with `seed`, then dealt round-robin, so rows of one
/// group always share a fold.
pub fn group_folds(groups: &[String], folds: usize, seed: u64) -> Vec<usize> {
    let mut names: Vec<&String> = groups.iter().collect::<BTreeSet<_>>().into_iter().collect();
    names.shuffle(&mut Xoshiro256PlusPlus::seed_from_u64(seed));
    let folds = folds.clamp(1, names.len().max(1));
    let fold_of: BTreeMap<&String, usize> = names
        .iter()
        .enumerate()
        .map(|(i, g)| (*g, i % folds))
        .collect();
    groups.iter().map(|g| fold_of[g]).collect()
}

/// Out-of-fold predictions for every example: `folds` policies, each trained without the rows
/// of its fold's source videos (and the neighbours as given, already honest). What the policy
/// will be like on rows it never saw, for calibrating how it combines with the MLN. Only the
/// action posterior is out-of-fold: the fold policies train no speed or course head (their
/// speed delta is 0 and their course a barely penalised ridge).
pub fn cross_fit(
    examples: &[PolicyExample],
    config: &PolicyConfig,
    folds: usize,
    progress: &mut dyn FnMut(usize, TrainProgress),
) -> Result<Vec<Prediction>, PolicyError> {
    let fold = group_folds(&example_groups(examples), folds, config.seed);
    let n_folds = fold.iter().copied().max().map_or(0, |m| m + 1);
    if n_folds < 2 {
        return Err(PolicyError::Config(
            "cross-fitting needs examples from at least 2 groups".into(),
        ));
    }
    let mut out: Vec<Option<Prediction>> = vec![None; examples.len()];
    for f in 0..n_folds {
        let train_rows: Vec<PolicyExample> = examples
            .iter()
            .zip(&fold)
            .filter(|(_, &g)| g != f)
            .map(|(e, _)| e.clone())
            .collect();
        let policy = fit(&train_rows, config, Heads::ActionOnly, &mut |p| {
            progress(f, p)
        })?;
        for (i, e) in examples.iter().enumerate().filter(|(i, _)| fold[*i] == f) {
            out[i] = Some(policy.predict(&e.query, &e.retrieved)?);
        }
    }
    // Every row lies in exactly one fold, so every slot was filled.
    Ok(out.into_iter().flatten().collect())
}

fn check_config(c: &PolicyConfig) -> Result<(), PolicyError> {
    let bad = |m: &str| Err(PolicyError::Config(m.to_string()));
    if c.hidden == 0 || c.layers == 0 || c.epochs == 0 || c.batch_size == 0 || c.ensemble == 0 {
        return bad("hidden, layers, epochs, batch_size and ensemble must be > 0");
    }
    if !(0.0..1.0).contains(&c.dropout) || !(0.0..1.0).contains(&c.speed_dropout) {
        return bad("dropout and speed_dropout must be in [0, 1)");
    }
    if !(c.lr > 0.0 && c.lr.is_finite() && c.huber > 0.0) {
        return bad("lr and huber must be > 0");
    }
    if c.course_lambda
        .is_some_and(|l| !(l >= 0.0 && l.is_finite()))
    {
        return bad("course_lambda must be finite and >= 0");
    }
    if c.course_clip.is_some_and(|v| v.is_nan() || v <= 0.0) {
        return bad("course_clip must be > 0");
    }
    Ok(())
}

pub(crate) fn sorted(names: &[String]) -> Vec<String> {
    names
        .iter()
        .cloned()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

impl LearnedPolicy {
    /// Content-derived: the same training gives the same id.
    pub fn id(&self) -> &str {
        &self.id
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    pub fn report(&self) -> &TrainReport {
        &self.report
    }

    /// The action sets the policy can answer (sorted names each).
    pub fn classes(&self) -> &[Vec<String>] {
        &self.classes
    }

    /// Predicts for a query and its retrieved experiences (best first; the first `k` are read).
    pub fn predict(
        &self,
        query: &QueryView,
        retrieved: &[(ExperienceView, f32)],
    ) -> Result<Prediction, PolicyError> {
        let raw = self.features.raw_row(query, retrieved)?;
        let x = self.features.standardised(&raw);
        Ok(self.predict_row(&x, &raw, &query.control))
    }

    /// The MLN weight chosen for `rules` (a rule-set name), if calibrated.
    pub fn mln_weight(&self, rules: &str) -> Option<f64> {
        self.mln_weights.get(rules).copied()
    }

    /// Records the MLN weight for `rules` (kept in the file; the id does not change).
    pub fn set_mln_weight(&mut self, rules: &str, weight: f64) {
        self.mln_weights.insert(rules.to_string(), weight);
    }

    fn predict_row(&self, x: &[f32], raw: &[f32], control: &[f32]) -> Prediction {
        let mut probs = vec![0.0f64; self.classes.len()];
        let n = self.action_members.len() as f64;
        for m in &self.action_members {
            let p = m.probabilities(x);
            probs
                .iter_mut()
                .zip(&p)
                .for_each(|(a, b)| *a += f64::from(*b) / n);
        }
        let n = self.speed_members.len() as f64;
        let speed: f64 = self
            .speed_members
            .iter()
            .map(|m| f64::from(m.forward(x)[0]) / n)
            .sum();
        let clamp = |v: f64, (lo, hi): (f32, f32)| v.clamp(f64::from(lo), f64::from(hi));
        let speed_delta = clamp(speed, self.speed_range);
        let last_speed = f64::from(control[features::LAST_SPEED]);
        let last_course = f64::from(control[features::LAST_COURSE]);
        let course_delta = clamp(
            f64::from(self.course.predict(raw)) - last_course,
            self.course_range,
        );
        let mut posterior: Vec<(Vec<String>, f64)> =
            self.classes.iter().cloned().zip(probs).collect();
        // Stable: ties keep the class order, so answers are reproducible.
        posterior.sort_by(|a, b| b.1.total_cmp(&a.1));
        Prediction {
            posterior,
            speed_delta,
            course_delta,
            speed: last_speed + speed_delta,
            course: last_course + course_delta,
        }
    }
}

/// A trained policy of either dataset, as a collection's models directory holds it (one file
/// extension; the file's format name says which).
#[derive(Debug, Clone, PartialEq)]
pub enum TrainedPolicy {
    Bddx(LearnedPolicy),
    DriveLm(DriveLmPolicy),
}

impl TrainedPolicy {
    pub fn id(&self) -> &str {
        match self {
            TrainedPolicy::Bddx(p) => p.id(),
            TrainedPolicy::DriveLm(p) => p.id(),
        }
    }

    pub fn config(&self) -> &PolicyConfig {
        match self {
            TrainedPolicy::Bddx(p) => p.config(),
            TrainedPolicy::DriveLm(p) => p.config(),
        }
    }

    /// The dataset whose experiences it drives (`bddx` or `drivelm`, the schemas' names).
    pub fn dataset(&self) -> &'static str {
        match self {
            TrainedPolicy::Bddx(_) => "bddx",
            TrainedPolicy::DriveLm(_) => "drivelm",
        }
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, PolicyFileError> {
        match self {
            TrainedPolicy::Bddx(p) => p.to_bytes(),
            TrainedPolicy::DriveLm(p) => p.to_bytes(),
        }
    }

    /// Reads a policy file of either kind.
    pub fn from_bytes(buf: &[u8]) -> Result<TrainedPolicy, PolicyFileError> {
        match file::format_of(buf)?.as_deref() {
            Some(DRIVELM_FORMAT_NAME) => DriveLmPolicy::from_bytes(buf).map(TrainedPolicy::DriveLm),
            _ => LearnedPolicy::from_bytes(buf).map(TrainedPolicy::Bddx),
        }
    }

    pub fn load(path: &std::path::Path) -> Result<TrainedPolicy, PolicyFileError> {
        TrainedPolicy::from_bytes(&file::read(path)?)
    }

    /// Writes `dir/<id>.policy.safetensors` (creating `dir`) and returns its path.
    pub fn save_in(&self, dir: &std::path::Path) -> Result<std::path::PathBuf, PolicyFileError> {
        file::write_in(dir, self.id(), &self.to_bytes()?)
    }
}
