//! Retrieval evaluation of embedders: given a database and a query set (inputs, hidden texts,
//! hidden labels), train projector variants on the database, embed both sides, score act@1 /
//! sim@k / gain@k ([`crate::quality`]) per variant and seed, and compute the yardsticks that read
//! the hidden labels (the label-set classifier of [`crate::ceiling`] and [`label_oracle`]).
//!
//! The named projector variants ([`PRESETS`]: `paper`, `paper-raw`, `no-predicates`, `control-only`,
//! `contrastive`, ...) are defined here once; callers add their own precomputed embeddings (a
//! baseline) as [`Method::Embeddings`].

use std::collections::BTreeSet;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::ceiling::{
    classifier_features, classifier_stats, label_classifier, ClassifierConfig, ClassifierReport,
};
use crate::config::{ControlFeatures, ControlNorm, ProjectorConfig, TrainConfig};
use crate::error::EmbedError;
use crate::inputs::Inputs;
use crate::pretrain::PredicateRows;
use crate::quality::{evaluate, label_oracle, EvalSet, LabelOracle, QualityReport};
use crate::train::{train, EpochProgress, TrainTargets};

/// One side of the evaluation (the database or the queries).
#[derive(Clone, Copy, Debug)]
pub struct Side<'a> {
    pub inputs: &'a Inputs,
    /// `n x text_dim` unit-norm text embeddings: the similarity sim@k and gain@k measure, and the
    /// training target of projector variants (database side). Hidden from retrieval.
    pub text: &'a [f32],
    /// Ground-truth label sets (hidden from retrieval; shape label-weighted training targets).
    pub labels: &'a [BTreeSet<String>],
    /// Source video of each row, for [`RetrievalRequest::exclude_same_video`]; `None` (for the
    /// side or a row) means unknown, never excluded.
    pub videos: Option<&'a [Option<String>]>,
}

/// Embeddings computed outside this module, `n x dim` row-major per side.
#[derive(Clone, Copy, Debug)]
pub struct Embeddings<'a> {
    pub database: &'a [f32],
    pub queries: &'a [f32],
    pub dim: usize,
}

/// How a variant embeds.
#[derive(Clone, Debug)]
pub enum Method<'a> {
    /// Train one projector per seed on the database and embed both sides with it.
    Train {
        projector: ProjectorConfig,
        /// Its `seed` is replaced by each of the request's seeds.
        train: TrainConfig,
        /// Training-target text embeddings of the database rows and their encoder's name, when
        /// they are not the evaluation texts ([`Side::text`]).
        targets: Option<(&'a [f32], &'a str)>,
        /// Inputs (database, queries) replacing the request's for this variant, e.g. with extra
        /// columns.
        inputs: Option<(&'a Inputs, &'a Inputs)>,
    },
    /// Precomputed embeddings (e.g. a baseline); evaluated once, whatever the seeds.
    Embeddings(Embeddings<'a>),
}

#[derive(Clone, Debug)]
pub struct Variant<'a> {
    pub name: String,
    pub note: String,
    pub method: Method<'a>,
}

/// The yardsticks: references that read the hidden labels, to tell how far any retrieval on
/// these inputs could go. They are not methods.
#[derive(Clone, Debug)]
pub struct Yardsticks {
    /// Dimensions of the inputs the label-set classifier reads (it always sees the control
    /// history with kinematic summaries, z-scored, and the predicate bits).
    pub shape: ProjectorConfig,
    /// Its `seed` is replaced by each of the request's seeds.
    pub classifier: ClassifierConfig,
    /// The [`Method::Embeddings`] variant whose ranking picks the nearest row with the query's
    /// label set in the label oracle.
    pub nearest_by: String,
}

#[derive(Clone, Debug)]
pub struct RetrievalRequest<'a> {
    pub database: Side<'a>,
    pub queries: Side<'a>,
    /// Name of the encoder of [`Side::text`], recorded with the trained models and the report.
    pub text_encoder: &'a str,
    /// sim@k and gain@k for k = 1..=k.
    pub k: usize,
    /// Never retrieve a row of the query's own source video.
    pub exclude_same_video: bool,
    pub variants: Vec<Variant<'a>>,
    /// Every trained variant and the classifier run once per seed; results give mean and sd.
    pub seeds: Vec<u64>,
    /// Rows for variants that pre-train the predicate projector.
    pub predicate_rows: Option<PredicateRows<'a>>,
    pub yardsticks: Option<Yardsticks>,
}

/// Reported after every training epoch and after every finished run.
#[derive(Clone, Debug, PartialEq)]
pub struct RetrievalProgress {
    /// Runs finished (a trained variant runs once per seed, any other once, the yardsticks once).
    pub runs_done: usize,
    pub runs: usize,
    pub variant: String,
    pub seed: Option<u64>,
    /// The epoch just finished, while a projector trains.
    pub epoch: Option<EpochProgress>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanSd {
    pub mean: f64,
    /// Sample standard deviation over seeds (0 for a single value).
    pub sd: f64,
}

impl MeanSd {
    pub fn of(v: &[f64]) -> MeanSd {
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = if v.len() > 1 {
            v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        MeanSd {
            mean,
            sd: var.sqrt(),
        }
    }
}

/// The configuration a trained variant ran with (its seed is the first seed's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainedWith {
    pub projector: ProjectorConfig,
    pub train: TrainConfig,
    pub text_encoder: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VariantReport {
    pub name: String,
    pub note: String,
    /// `None` for precomputed embeddings.
    pub trained: Option<TrainedWith>,
    pub act_at_1: MeanSd,
    /// Index i holds k = i + 1.
    pub sim_at: Vec<MeanSd>,
    pub gain_at: Vec<MeanSd>,
    /// Mean training time per seed (0 for precomputed embeddings).
    pub train_seconds: f64,
    /// Wall time of the whole variant: training, embedding and scoring, every seed.
    pub seconds: f64,
    /// One per seed (one for precomputed embeddings).
    pub reports: Vec<QualityReport>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct YardstickReport {
    pub note: String,
    /// Exact label-set accuracy of the classifier on the queries: retrieval's act@1 is the
    /// accuracy of some classifier of label sets, so this estimates its ceiling on these inputs.
    pub classifier_act_at_1: MeanSd,
    /// One per seed.
    pub classifier: Vec<ClassifierReport>,
    pub nearest_by: String,
    pub label_oracle: LabelOracle,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RetrievalReport {
    pub database: usize,
    pub queries: usize,
    pub k: usize,
    pub text_encoder: String,
    pub exclude_same_video: bool,
    pub seeds: Vec<u64>,
    /// Mean query-to-database text cosine and the text oracle's sim@k (k = 1..=K): the two ends
    /// of every gain.
    pub random: f64,
    pub oracle_at: Vec<f64>,
    pub variants: Vec<VariantReport>,
    pub yardsticks: Option<YardstickReport>,
}

const YARDSTICK_NOTE: &str = "these read the hidden labels: yardsticks for what retrieval on these inputs could reach, not methods";

fn check_side(what: &'static str, s: &Side) -> Result<(), EmbedError> {
    let n = s.inputs.n;
    let mismatch = |field: &'static str, got: usize| EmbedError::Shape {
        field,
        rows: n,
        dim: 1,
        expected: n,
        got,
    };
    if s.labels.len() != n {
        return Err(mismatch(what, s.labels.len()));
    }
    if let Some(v) = s.videos.filter(|v| v.len() != n) {
        return Err(mismatch("source videos", v.len()));
    }
    Ok(())
}

/// Runs every variant (trained ones once per seed) and the yardsticks.
///
/// Input checks run before any training. `progress` is called after every epoch and every run;
/// setting `cancel` stops the training under way with [`EmbedError::Cancelled`].
pub fn run(
    req: &RetrievalRequest,
    progress: &mut dyn FnMut(RetrievalProgress),
    cancel: &AtomicBool,
) -> Result<RetrievalReport, EmbedError> {
    check_side("database labels", &req.database)?;
    check_side("query labels", &req.queries)?;
    if req.seeds.is_empty() {
        return Err(EmbedError::Config("at least one seed is needed".into()));
    }
    let mut names = BTreeSet::new();
    for v in &req.variants {
        if !names.insert(v.name.as_str()) {
            return Err(EmbedError::Config(format!(
                "variant {:?} is listed twice",
                v.name
            )));
        }
    }
    let nearest = match &req.yardsticks {
        Some(y) => Some(
            req.variants
                .iter()
                .find_map(|v| match &v.method {
                    Method::Embeddings(e) if v.name == y.nearest_by => Some(*e),
                    _ => None,
                })
                .ok_or_else(|| {
                    EmbedError::Config(format!(
                        "yardsticks: nearest_by {:?} names no precomputed-embeddings variant",
                        y.nearest_by
                    ))
                })?,
        ),
        None => None,
    };
    let (db, q) = (&req.database, &req.queries);
    let exclude = |qi: usize, di: usize| {
        req.exclude_same_video
            && match (q.videos, db.videos) {
                (Some(qv), Some(dv)) => qv[qi].is_some() && qv[qi] == dv[di],
                _ => false,
            }
    };
    let eval = |e: &Embeddings| {
        evaluate(
            &EvalSet {
                emb: e.queries,
                text: q.text,
                labels: q.labels,
            },
            &EvalSet {
                emb: e.database,
                text: db.text,
                labels: db.labels,
            },
            e.dim,
            req.k,
            &exclude,
        )
    };
    let runs = req
        .variants
        .iter()
        .map(|v| match v.method {
            Method::Train { .. } => req.seeds.len(),
            Method::Embeddings(_) => 1,
        })
        .sum::<usize>()
        + req.yardsticks.is_some() as usize;
    let mut done = 0;
    let mut variants = Vec::with_capacity(req.variants.len());
    for v in &req.variants {
        let t0 = Instant::now();
        let (reports, trained, train_seconds) = match &v.method {
            Method::Embeddings(e) => {
                let r = eval(e)?;
                done += 1;
                progress(RetrievalProgress {
                    runs_done: done,
                    runs,
                    variant: v.name.clone(),
                    seed: None,
                    epoch: None,
                });
                (vec![r], None, 0.0)
            }
            Method::Train {
                projector,
                train: tcfg,
                targets,
                inputs,
            } => {
                let (db_in, q_in) = inputs.unwrap_or((db.inputs, q.inputs));
                let (text, text_encoder) = targets.unwrap_or((db.text, req.text_encoder));
                let mut reports = Vec::with_capacity(req.seeds.len());
                let mut secs = 0.0;
                for &seed in &req.seeds {
                    let tcfg = TrainConfig {
                        seed,
                        ..tcfg.clone()
                    };
                    let t = TrainTargets {
                        text,
                        text_encoder,
                        labels: Some(db.labels),
                        predicate_rows: req.predicate_rows,
                    };
                    let (model, summary) = train(
                        db_in,
                        &t,
                        projector,
                        &tcfg,
                        &mut |e| {
                            progress(RetrievalProgress {
                                runs_done: done,
                                runs,
                                variant: v.name.clone(),
                                seed: Some(seed),
                                epoch: Some(e),
                            })
                        },
                        cancel,
                    )?;
                    secs += summary.seconds;
                    let (de, qe) = (model.embed(db_in)?, model.embed(q_in)?);
                    reports.push(eval(&Embeddings {
                        database: &de,
                        queries: &qe,
                        dim: model.dim(),
                    })?);
                    done += 1;
                    progress(RetrievalProgress {
                        runs_done: done,
                        runs,
                        variant: v.name.clone(),
                        seed: Some(seed),
                        epoch: None,
                    });
                }
                let trained = TrainedWith {
                    projector: projector.clone(),
                    train: TrainConfig {
                        seed: req.seeds[0],
                        ..tcfg.clone()
                    },
                    text_encoder: text_encoder.to_string(),
                };
                (reports, Some(trained), secs / req.seeds.len() as f64)
            }
        };
        let over = |f: &dyn Fn(&QualityReport) -> f64| {
            MeanSd::of(&reports.iter().map(f).collect::<Vec<_>>())
        };
        variants.push(VariantReport {
            name: v.name.clone(),
            note: v.note.clone(),
            trained,
            act_at_1: over(&|r| r.act_at_1),
            sim_at: (0..req.k).map(|i| over(&|r| r.at[i].sim)).collect(),
            gain_at: (0..req.k).map(|i| over(&|r| r.at[i].gain)).collect(),
            train_seconds,
            seconds: t0.elapsed().as_secs_f64(),
            reports,
        });
    }
    let yardsticks = match (&req.yardsticks, nearest) {
        (Some(y), Some(nearest)) => {
            let r = yardsticks(req, y, &nearest, &exclude)?;
            done += 1;
            progress(RetrievalProgress {
                runs_done: done,
                runs,
                variant: "yardsticks".into(),
                seed: None,
                epoch: None,
            });
            Some(r)
        }
        _ => None,
    };
    let first = variants.first().and_then(|v| v.reports.first());
    Ok(RetrievalReport {
        database: db.inputs.n,
        queries: q.inputs.n,
        k: req.k,
        text_encoder: req.text_encoder.to_string(),
        exclude_same_video: req.exclude_same_video,
        seeds: req.seeds.clone(),
        random: first.map_or(f64::NAN, |r| r.random),
        oracle_at: first.map_or_else(Vec::new, |r| r.at.iter().map(|a| a.oracle).collect()),
        variants,
        yardsticks,
    })
}

fn yardsticks(
    req: &RetrievalRequest,
    y: &Yardsticks,
    nearest: &Embeddings,
    exclude: &(dyn Fn(usize, usize) -> bool + Sync),
) -> Result<YardstickReport, EmbedError> {
    let (db, q) = (&req.database, &req.queries);
    let oracle = label_oracle(
        &EvalSet {
            emb: nearest.queries,
            text: q.text,
            labels: q.labels,
        },
        &EvalSet {
            emb: nearest.database,
            text: db.text,
            labels: db.labels,
        },
        nearest.dim,
        exclude,
    )?;
    let stats = classifier_stats(&y.shape, db.inputs);
    let xt = classifier_features(&y.shape, &stats, db.inputs);
    let xq = classifier_features(&y.shape, &stats, q.inputs);
    let dim = xt.len() / db.inputs.n.max(1);
    let classifier = req
        .seeds
        .iter()
        .map(|&seed| {
            let cfg = ClassifierConfig {
                seed,
                ..y.classifier.clone()
            };
            label_classifier(&xt, db.labels, &xq, q.labels, dim, &cfg)
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(YardstickReport {
        note: YARDSTICK_NOTE.into(),
        classifier_act_at_1: MeanSd::of(
            &classifier
                .iter()
                .map(|c| c.query_accuracy)
                .collect::<Vec<_>>(),
        ),
        classifier,
        nearest_by: y.nearest_by.clone(),
        label_oracle: oracle,
    })
}

impl RetrievalReport {
    /// The report as a plain-text table, one row per variant, then the yardsticks.
    pub fn table(&self) -> String {
        let k = self.k;
        let mut s = format!(
            "retrieval: {} queries against {} database rows, k = {k}, text similarity {}, exclude same video: {}, seeds {:?}\n",
            self.queries, self.database, self.text_encoder, self.exclude_same_video, self.seeds
        );
        let w = self
            .variants
            .iter()
            .map(|v| v.name.len())
            .max()
            .unwrap_or(7)
            .max(7);
        s.push_str(&format!(
            "{:<w$} {:>13} {:>7} {:>13} {:>7} {:>7} {:>7}  note\n",
            "variant",
            "act@1",
            "sim@1",
            "gain@1",
            format!("sim@{k}"),
            format!("gain@{k}"),
            "sec"
        ));
        for v in &self.variants {
            let last = |m: &[MeanSd]| m.last().map_or(f64::NAN, |x| x.mean);
            s.push_str(&format!(
                "{:<w$} {:>6.3} ±{:.3} {:>7.3} {:>6.3} ±{:.3} {:>7.3} {:>7.3} {:>7.1}  {}\n",
                v.name,
                v.act_at_1.mean,
                v.act_at_1.sd,
                v.sim_at.first().map_or(f64::NAN, |x| x.mean),
                v.gain_at.first().map_or(f64::NAN, |x| x.mean),
                v.gain_at.first().map_or(f64::NAN, |x| x.sd),
                last(&v.sim_at),
                last(&v.gain_at),
                v.seconds,
                v.note
            ));
        }
        let oracle: Vec<String> = self
            .oracle_at
            .iter()
            .enumerate()
            .map(|(i, o)| format!("oracle@{} {o:.3}", i + 1))
            .collect();
        s.push_str(&format!(
            "random {:.3}, {}\n",
            self.random,
            oracle.join(", ")
        ));
        if let Some(y) = &self.yardsticks {
            let first = y.classifier.first();
            s.push_str(&format!(
                "yardsticks ({})\n  label-set classifier on the same inputs: act@1 {:.3} ±{:.3} (train {:.3}, majority {:.3}, {} classes)\n",
                y.note,
                y.classifier_act_at_1.mean,
                y.classifier_act_at_1.sd,
                first.map_or(f64::NAN, |c| c.train_accuracy),
                first.map_or(f64::NAN, |c| c.majority_accuracy),
                first.map_or(0, |c| c.classes),
            ));
            let o = &y.label_oracle;
            s.push_str(&format!(
                "  top-1 with the query's true label set ({:.3} of queries have one): gain@1 {:.3} for a random such row, {:.3} for the nearest by {}\n",
                o.covered, o.gain_same_set_random, o.gain_same_set_nearest, y.nearest_by
            ));
        }
        s
    }
}

/// A named projector variant: an edit of the paper's settings on the caller's input shape.
pub struct Preset {
    pub name: &'static str,
    pub note: &'static str,
    /// Trains on text embeddings of another encoder than the evaluation's; the caller supplies
    /// them in [`Method::Train::targets`].
    pub other_text_targets: bool,
    edit: fn(&mut ProjectorConfig, &mut TrainConfig),
}

impl Preset {
    /// The configurations on `shape` (its dimensions, weights and modalities); every training
    /// setting starts from [`TrainConfig::default`], the paper's.
    pub fn configs(&self, shape: &ProjectorConfig) -> (ProjectorConfig, TrainConfig) {
        let (mut p, mut t) = (shape.clone(), TrainConfig::default());
        (self.edit)(&mut p, &mut t);
        (p, t)
    }

    /// A [`Method::Train`] variant on `shape`, trained on the evaluation texts.
    pub fn variant<'a>(&self, shape: &ProjectorConfig) -> Variant<'a> {
        let (projector, train) = self.configs(shape);
        Variant {
            name: self.name.into(),
            note: self.note.into(),
            method: Method::Train {
                projector,
                train,
                targets: None,
                inputs: None,
            },
        }
    }
}

fn paper(p: &mut ProjectorConfig, _: &mut TrainConfig) {
    p.control_norm = ControlNorm::Standardise;
    p.control_features = ControlFeatures::History;
}
fn small_batch(p: &mut ProjectorConfig, t: &mut TrainConfig) {
    paper(p, t);
    t.batch_size = 128;
}
fn kinematic(p: &mut ProjectorConfig, t: &mut TrainConfig) {
    small_batch(p, t);
    p.control_features = ControlFeatures::Kinematic;
}
fn sharp(p: &mut ProjectorConfig, t: &mut TrainConfig) {
    paper(p, t);
    t.fused_tau = 0.1;
}
fn sharp_label(p: &mut ProjectorConfig, t: &mut TrainConfig) {
    sharp(p, t);
    t.label_weight = 0.5;
}
fn sharp_label_kin(p: &mut ProjectorConfig, t: &mut TrainConfig) {
    sharp_label(p, t);
    p.control_features = ControlFeatures::Kinematic;
}
fn sharp_label_kin_b512(p: &mut ProjectorConfig, t: &mut TrainConfig) {
    sharp_label_kin(p, t);
    t.batch_size = 512;
}
fn contrastive(p: &mut ProjectorConfig, t: &mut TrainConfig) {
    sharp_label_kin_b512(p, t);
    t.label_weight = 0.8;
    t.tau = 0.1;
    t.epochs = 300;
}

const fn named(
    name: &'static str,
    note: &'static str,
    edit: fn(&mut ProjectorConfig, &mut TrainConfig),
) -> Preset {
    Preset {
        name,
        note,
        other_text_targets: false,
        edit,
    }
}

/// Every named projector variant. The modalities a preset does not switch off are the shape's.
pub const PRESETS: &[Preset] = &[
    named(
        "paper",
        "the paper's projector (RAG w/ EP): standardised control, 100 epochs, batch 2048",
        paper,
    ),
    named(
        "paper-raw",
        "as paper, raw control values (released code)",
        |p, t| {
            paper(p, t);
            p.control_norm = ControlNorm::Raw;
        },
    ),
    named(
        "no-predicates",
        "RAG w/o EP: no predicate projector",
        |p, t| {
            paper(p, t);
            p.use_predicates = false;
        },
    ),
    named(
        "control-only",
        "control signals only",
        |p, t| {
            paper(p, t);
            p.use_predicates = false;
            p.use_video = false;
        },
    ),
    named(
        "predicates-only",
        "predicates only",
        |p, t| {
            paper(p, t);
            p.use_control = false;
            p.use_video = false;
        },
    ),
    named(
        "small-batch",
        "paper, batch 128",
        small_batch,
    ),
    named(
        "kinematic",
        "small-batch + kinematic control features",
        kinematic,
    ),
    named(
        "label-target",
        "small-batch + target = 0.5 text cos + 0.5 same action set (training only)",
        |p, t| {
            small_batch(p, t);
            t.label_weight = 0.5;
        },
    ),
    named(
        "kinematic+label",
        "kinematic + label-target",
        |p, t| {
            kinematic(p, t);
            t.label_weight = 0.5;
        },
    ),
    named(
        "sharp",
        "paper + fused-side temperature 0.1",
        sharp,
    ),
    named(
        "sharp+label",
        "sharp + label weight 0.5",
        sharp_label,
    ),
    named(
        "sharp+label+kin",
        "sharp+label + kinematic features",
        sharp_label_kin,
    ),
    named(
        "sharp+label+kin-b512",
        "sharp+label+kin, batch 512",
        sharp_label_kin_b512,
    ),
    named(
        "contrastive",
        "beyond the paper: kinematic features, batch 512, target 0.2 text + 0.8 same action set (training only) at tau 0.1, fused tau 0.1, 300 epochs",
        contrastive,
    ),
    named(
        "contrastive+pretrain",
        "contrastive after 10 epochs of predicate-projector pre-training on extra predicate rows",
        |p, t| {
            contrastive(p, t);
            t.pretrain_predicate_epochs = 10;
        },
    ),
    named(
        "contrastive-0.5",
        "as contrastive, label weight 0.5",
        |p, t| {
            contrastive(p, t);
            t.label_weight = 0.5;
        },
    ),
    Preset {
        other_text_targets: true,
        ..named(
            "minilm-target",
            "sharp+label+kin trained on MiniLM text targets (evaluated with the request's texts)",
            sharp_label_kin,
        )
    },
];

/// The preset called `name`.
pub fn preset(name: &str) -> Option<&'static Preset> {
    PRESETS.iter().find(|p| p.name == name)
}

/// The names of every preset, for error messages and help texts.
pub fn preset_names() -> Vec<&'static str> {
    PRESETS.iter().map(|p| p.name).collect()
}
