//! Training a ranking projector (crate `safeauto-embed`) on a collection's live experiences.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use safeauto_embed::{
    ControlFeatures, ControlNorm, ProjectorConfig, TextEncoder, TfIdf, TrainConfig, TrainTargets,
};
use safeauto_storage::{FieldError, RowRef, Schema, Store};
use serde::{Deserialize, Serialize};

use crate::conventions::{parse_payload, PayloadConventions};
use crate::embedder::{row_vectors, to_inputs, EmbedInput, ProjectorEmbedder};
use crate::models::{self, ModelError};

/// Why training did not produce a model.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The request or the collection's data cannot train (a 4xx before any work).
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error("training was cancelled")]
    Cancelled(#[source] safeauto_embed::EmbedError),
    #[error("training failed")]
    Failed(#[source] safeauto_embed::EmbedError),
    /// The run finished but its model ranks nothing (a non-finite loss, embeddings all zero or
    /// all alike): it is not saved or activated.
    #[error("training diverged: {0}")]
    Collapsed(String),
    /// The run's memory estimate is over the server's job budget.
    #[error("the job needs about {needed_mb} MiB, over the server's budget of {budget_mb} MiB (--job-memory-mb); lower {field}")]
    TooLarge {
        field: &'static str,
        needed_mb: u64,
        budget_mb: u64,
    },
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Which text embeddings train the projector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TextSource {
    /// TF-IDF fitted on the collection's texts (no download).
    #[default]
    Tfidf,
    /// all-MiniLM-L6-v2 from a sentence-transformers folder (`minilm_dir` or $SAFEAUTO_MINILM_DIR).
    Minilm,
    /// The experiences' own `text_embedding`s.
    Provided,
}

/// A training request (REST body and CLI flags).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainRequest {
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub tau: f32,
    pub hidden: usize,
    pub seed: u64,
    pub text_encoder: TextSource,
    pub minilm_dir: Option<PathBuf>,
    pub no_video: bool,
    pub no_control: bool,
    pub no_predicates: bool,
    /// Feed raw control values, as the released SafeAuto code does (default: standardised).
    pub raw_control: bool,
    /// Add kinematic features derived from the control history.
    pub kinematic: bool,
    /// Weight of same-label similarity in the training target (0 = the paper). Labels come from
    /// the payload's `action_predicates` and shape the target only; queries never see them.
    pub label_weight: f32,
    /// Fused-side temperature (1 = the paper).
    pub fused_tau: f32,
    /// Make the new model the collection's current embedder.
    pub activate: bool,
}

impl Default for TrainRequest {
    fn default() -> Self {
        let t = TrainConfig::default();
        TrainRequest {
            epochs: t.epochs,
            batch: t.batch_size,
            lr: t.lr,
            tau: t.tau,
            hidden: 128,
            seed: t.seed,
            text_encoder: TextSource::Tfidf,
            minilm_dir: None,
            no_video: false,
            no_control: false,
            no_predicates: false,
            raw_control: false,
            kinematic: false,
            label_weight: 0.0,
            fused_tau: 1.0,
            activate: true,
        }
    }
}

/// Presets `train` accepts: the paper's setup and the best measured variant (the default).
pub const PRESETS: [&str; 2] = ["paper", "contrastive"];

impl TrainRequest {
    /// The request a ranking preset of the embed crate trains with (`paper`: the paper's setup,
    /// [`TrainRequest::default`]; `contrastive`: the best measured variant on bddx-real dev).
    /// `None` for a name not in [`PRESETS`].
    pub fn preset(name: &str) -> Option<TrainRequest> {
        if !PRESETS.contains(&name) {
            return None;
        }
        let (p, t) = safeauto_embed::retrieval::preset(name)?.configs(&ProjectorConfig::bddx());
        Some(TrainRequest {
            epochs: t.epochs,
            batch: t.batch_size,
            lr: t.lr,
            tau: t.tau,
            seed: t.seed,
            raw_control: p.control_norm == ControlNorm::Raw,
            kinematic: p.control_features == ControlFeatures::Kinematic,
            label_weight: t.label_weight,
            fused_tau: t.fused_tau,
            ..TrainRequest::default()
        })
    }
}

/// The range of every training parameter: a request outside them is refused before any work,
/// with the parameter named in the error.
pub mod limits {
    pub const EPOCHS: (usize, usize) = (1, 10_000);
    pub const BATCH: (usize, usize) = (2, 8_192);
    pub const HIDDEN: (usize, usize) = (1, 4_096);
    pub const LR: (f64, f64) = (1e-7, 1.0);
    pub const TAU: (f32, f32) = (1e-3, 100.0);
    pub const FUSED_TAU: (f32, f32) = (1e-3, 100.0);
    pub const LABEL_WEIGHT: (f32, f32) = (0.0, 1.0);
    /// Longest `minilm_dir` a client may send, in bytes.
    pub const MINILM_DIR_LEN: usize = 4_096;
}

/// all-MiniLM-L6-v2's embedding dimension.
const MINILM_DIM: usize = 384;

/// The files a sentence-transformers folder must hold for the MiniLM encoder.
const MINILM_FILES: [&str; 3] = ["config.json", "tokenizer.json", "model.safetensors"];

fn out_of_range<T: std::fmt::Display>(field: &str, v: T, lo: T, hi: T) -> FieldError {
    FieldError::new(
        "invalid_value",
        field,
        format!("{field} must be in [{lo}, {hi}], got {v}"),
    )
}

fn in_range<T: PartialOrd + Copy + std::fmt::Display>(
    field: &str,
    v: T,
    (lo, hi): (T, T),
) -> Result<(), FieldError> {
    // `!(lo..=hi).contains` is also true for NaN.
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(out_of_range(field, v, lo, hi))
    }
}

/// What a training run will hold in memory, by part, in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct MemoryEstimate {
    /// Model inputs and text targets of every row.
    pub data: u64,
    /// Weights, gradients and Adam's two moments.
    pub parameters: u64,
    /// One batch's activations and its similarity matrices.
    pub batch: u64,
}

impl MemoryEstimate {
    pub fn total(&self) -> u64 {
        self.data + self.parameters + self.batch
    }

    /// The request parameter that drives the largest part.
    pub fn largest(&self) -> &'static str {
        if self.parameters >= self.data && self.parameters >= self.batch {
            "hidden"
        } else if self.batch >= self.data {
            "batch"
        } else {
            "collection"
        }
    }
}

/// The shape of the data a training run will see, from the precheck.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrainShape {
    pub rows: usize,
    /// Dimension of the text targets (for TF-IDF, an upper bound: the distinct words).
    pub text_dim: usize,
}

impl TrainRequest {
    /// Every parameter in its range ([`limits`]); errors name the parameter.
    pub fn validate(&self) -> Result<(), FieldError> {
        in_range("epochs", self.epochs, limits::EPOCHS)?;
        in_range("batch", self.batch, limits::BATCH)?;
        in_range("hidden", self.hidden, limits::HIDDEN)?;
        in_range("lr", self.lr, limits::LR)?;
        in_range("tau", self.tau, limits::TAU)?;
        in_range("fused_tau", self.fused_tau, limits::FUSED_TAU)?;
        in_range("label_weight", self.label_weight, limits::LABEL_WEIGHT)?;
        if let Some(d) = &self.minilm_dir {
            if d.as_os_str().len() > limits::MINILM_DIR_LEN {
                return Err(FieldError::new(
                    "invalid_value",
                    "minilm_dir",
                    format!("at most {} bytes", limits::MINILM_DIR_LEN),
                ));
            }
        }
        Ok(())
    }

    /// An estimate of the memory a run on data of `shape` holds at its peak.
    pub fn memory_estimate(&self, schema: &Schema, shape: TrainShape) -> MemoryEstimate {
        let (p, _) = self.configs(schema);
        const F32: u64 = 4;
        let n = shape.rows as u64;
        let h = self.hidden as u64;
        // Kinematic features and per-channel statistics add a few columns per control value.
        let inputs = (p.video_dim + 3 * p.control_dim + p.predicate_dim) as u64;
        let b = (self.batch as u64).min(n.max(1));
        MemoryEstimate {
            data: F32 * n * (inputs + shape.text_dim as u64),
            // One layer per tower in, a fusion layer, the text head: 4 copies for Adam.
            parameters: 4 * F32 * h * (inputs + 3 * h + shape.text_dim as u64),
            // Activations of each tower (kept for the backward pass) and the b x b targets.
            batch: F32 * (8 * b * h * 3 + 6 * b * b + b * shape.text_dim as u64),
        }
    }

    pub fn configs(&self, schema: &Schema) -> (ProjectorConfig, TrainConfig) {
        let mut p = if schema.name == "drivelm" {
            ProjectorConfig::drivelm()
        } else {
            ProjectorConfig::bddx()
        };
        p.video_dim = schema.modalities.get("video").map_or(0, |m| m.dim);
        p.control_dim = schema.modalities.get("control").map_or(0, |m| m.dim);
        p.control_channels = schema
            .modalities
            .get("control")
            .map_or(1, |m| m.channels.len().max(1) * if m.pairs { 2 } else { 1 });
        p.predicate_dim = schema.predicates.len();
        p.hidden = self.hidden;
        p.weights = safeauto_embed::ModalityWeights {
            video: schema.weights.video,
            control: schema.weights.control,
            predicates: schema.weights.predicates,
        };
        p.use_video = !self.no_video && p.video_dim > 0;
        p.use_control = !self.no_control && p.control_dim > 0;
        p.use_predicates = !self.no_predicates && p.predicate_dim > 0;
        p.control_norm = if self.raw_control {
            ControlNorm::Raw
        } else {
            ControlNorm::Standardise
        };
        p.control_features = if self.kinematic {
            ControlFeatures::Kinematic
        } else {
            ControlFeatures::History
        };
        let t = TrainConfig {
            epochs: self.epochs,
            batch_size: self.batch,
            lr: self.lr,
            tau: self.tau,
            seed: self.seed,
            label_weight: self.label_weight,
            fused_tau: self.fused_tau,
            pretrain_predicate_epochs: 0,
        };
        (p, t)
    }
}

/// The text of a row for the ranking target: its `text`, else what the conventions read from
/// its payload.
pub fn row_text(conv: &dyn PayloadConventions, r: &RowRef<'_>) -> Option<String> {
    if let Some(t) = r.text() {
        return Some(t.to_string());
    }
    conv.scenario_text(&parse_payload(r.payload()))
}

/// Ground-truth action labels of a row, for training targets and evaluation.
pub fn row_labels(conv: &dyn PayloadConventions, payload: &str) -> BTreeSet<String> {
    conv.action_labels(&parse_payload(payload))
}

/// A text encoder by source, fitted on `texts` where it needs fitting.
pub fn text_encoder(
    src: TextSource,
    minilm_dir: Option<&Path>,
    texts: &[&str],
) -> Result<Box<dyn TextEncoder>, FieldError> {
    let bad = |m: String| FieldError::new("invalid_training_data", "text_encoder", m);
    match src {
        TextSource::Tfidf => Ok(Box::new(TfIdf::fit(texts).map_err(|e| bad(e.to_string()))?)),
        TextSource::Minilm => {
            let dir = minilm_dir
                .map(Path::to_path_buf)
                .or_else(|| std::env::var_os("SAFEAUTO_MINILM_DIR").map(PathBuf::from))
                .ok_or_else(|| bad("minilm needs a model folder: minilm_dir or $SAFEAUTO_MINILM_DIR (see embed/README.md)".into()))?;
            // The cause names files under the folder: only the folder's own name is shown.
            Ok(Box::new(safeauto_embed::MiniLm::load(&dir).map_err(
                |_| {
                    bad(format!(
                        "{:?} could not be loaded as a sentence-transformers folder",
                        minilm_dir
                            .map_or("$SAFEAUTO_MINILM_DIR".into(), |d| d.display().to_string())
                    ))
                },
            )?))
        }
        TextSource::Provided => Err(bad(
            "provided embeddings are read from the experiences, not encoded".into(),
        )),
    }
}

/// What a training run produced.
#[derive(Debug, Clone, Serialize)]
pub struct TrainOutcome {
    pub model: String,
    pub activated: bool,
    pub text_encoder: String,
    pub rows: usize,
    pub summary: safeauto_embed::TrainSummary,
}

fn embed_err(e: safeauto_embed::EmbedError) -> TrainError {
    use safeauto_embed::EmbedError as E;
    match e {
        E::Cancelled { .. } => TrainError::Cancelled(e),
        E::TooFewRows { .. }
        | E::NoText(_)
        | E::RowDim { .. }
        | E::Shape { .. }
        | E::NonFinite { .. }
        | E::NoModality { .. }
        | E::Config(_) => TrainError::Invalid(FieldError::new(
            "invalid_training_data",
            "collection",
            e.to_string(),
        )),
        other => TrainError::Failed(other),
    }
}

/// Whether a MiniLM folder is usable, answering the same for a path that is missing, not a
/// folder, unreadable or incomplete, so that the answer does not tell a client which server
/// paths exist.
fn check_minilm_dir(req: &TrainRequest) -> Result<(), FieldError> {
    let (dir, field, shown) = match &req.minilm_dir {
        Some(d) => (d.clone(), "minilm_dir", format!("{:?}", d.display().to_string())),
        None => match std::env::var_os("SAFEAUTO_MINILM_DIR") {
            Some(d) => (
                PathBuf::from(d),
                "text_encoder",
                "the server's SAFEAUTO_MINILM_DIR".to_string(),
            ),
            None => {
                return Err(FieldError::new(
                    "invalid_training_data",
                    "text_encoder",
                    "minilm needs a model folder: minilm_dir or $SAFEAUTO_MINILM_DIR (see embed/README.md)",
                ))
            }
        },
    };
    let usable = MINILM_FILES.iter().all(|f| {
        std::fs::File::open(dir.join(f))
            .and_then(|h| h.metadata())
            .is_ok_and(|m| m.is_file())
    });
    if usable {
        Ok(())
    } else {
        Err(FieldError::new(
            "invalid_training_data",
            field,
            format!(
                "{shown} is not a readable sentence-transformers folder with {}",
                MINILM_FILES.join(", ")
            ),
        ))
    }
}

/// The checks that must fail before a training job starts: every parameter in range, enough
/// experiences, a text (or a text embedding of one dimension) for every one of them, a usable
/// text encoder. Returns the shape of the data the run will see.
pub fn precheck(
    store: &Store,
    conv: &dyn PayloadConventions,
    req: &TrainRequest,
) -> Result<TrainShape, FieldError> {
    check_config(&store.schema, req)?;
    let s = store.read();
    check_count(s.len())?;
    let rows: Vec<RowRef> = s.live().map(|(_, r)| r).collect();
    check_rows(conv, req, &rows)
}

/// A valid training configuration for the schema, and a usable text encoder.
pub fn check_config(schema: &Schema, req: &TrainRequest) -> Result<(), FieldError> {
    req.validate()?;
    let (pcfg, _) = req.configs(schema);
    if !(pcfg.use_video || pcfg.use_control || pcfg.use_predicates) {
        return Err(FieldError::new(
            "invalid_value",
            "no_video",
            "at least one modality must stay on (no_video, no_control, no_predicates)",
        ));
    }
    if req.text_encoder == TextSource::Minilm {
        check_minilm_dir(req)?;
    }
    Ok(())
}

/// Enough experiences to train on.
pub fn check_count(n: usize) -> Result<(), FieldError> {
    if n < safeauto_embed::train::MIN_ROWS {
        return Err(FieldError::new(
            "invalid_training_data",
            "collection",
            format!(
                "{n} experiences; training needs at least {}",
                safeauto_embed::train::MIN_ROWS
            ),
        ));
    }
    Ok(())
}

/// A text (or a text embedding of one dimension) for every row; the shape the run will see.
pub fn check_rows(
    conv: &dyn PayloadConventions,
    req: &TrainRequest,
    rows: &[RowRef<'_>],
) -> Result<TrainShape, FieldError> {
    let bad = |m: String| FieldError::new("invalid_training_data", "collection", m);
    let mut dim = None;
    let mut words = std::collections::HashSet::new();
    for r in rows {
        match req.text_encoder {
            TextSource::Provided => {
                let d = r
                    .text_embedding()
                    .map(|t| t.len())
                    .ok_or_else(|| bad(format!("experience {:?} has no text_embedding", r.id())))?;
                if *dim.get_or_insert(d) != d {
                    return Err(bad(format!(
                        "experience {:?} has a text_embedding of dimension {d}, others have {}",
                        r.id(),
                        dim.unwrap_or(0)
                    )));
                }
            }
            src => {
                let Some(t) = row_text(conv, r) else {
                    return Err(bad(format!(
                        "experience {:?} has no text (and no payload action)",
                        r.id()
                    )));
                };
                if src == TextSource::Tfidf {
                    words.extend(
                        t.split(|c: char| !c.is_alphanumeric())
                            .filter(|w| !w.is_empty())
                            .map(str::to_lowercase),
                    );
                }
            }
        }
    }
    let text_dim = match req.text_encoder {
        TextSource::Provided => dim.unwrap_or(0),
        TextSource::Minilm => MINILM_DIM,
        TextSource::Tfidf => words.len(),
    };
    Ok(TrainShape {
        rows: rows.len(),
        text_dim,
    })
}

/// The memory estimate of a run on data of `shape`, refused when it is over `budget` bytes.
pub fn check_memory(
    schema: &Schema,
    req: &TrainRequest,
    shape: TrainShape,
    budget: u64,
) -> Result<MemoryEstimate, TrainError> {
    let est = req.memory_estimate(schema, shape);
    if est.total() > budget {
        return Err(TrainError::TooLarge {
            field: est.largest(),
            needed_mb: est.total().div_ceil(1 << 20),
            budget_mb: budget >> 20,
        });
    }
    Ok(est)
}

/// The text dimension known before the rows are read: exact for MiniLM, a lower bound (0)
/// for the others.
pub fn known_text_dim(req: &TrainRequest) -> usize {
    match req.text_encoder {
        TextSource::Minilm => MINILM_DIM,
        TextSource::Provided | TextSource::Tfidf => 0,
    }
}

/// A model whose embeddings are not finite, or all (nearly) the same, ranks nothing: such a run
/// fails instead of replacing a working model.
fn check_not_collapsed(
    model: &safeauto_embed::Projector,
    inputs: &safeauto_embed::Inputs,
    summary: &safeauto_embed::TrainSummary,
) -> Result<(), TrainError> {
    let collapsed = |why: String| TrainError::Collapsed(why);
    if !summary.final_loss.is_finite() || summary.loss_per_epoch.iter().any(|l| !l.is_finite()) {
        return Err(collapsed(format!(
            "the loss is not finite ({}); try a smaller lr",
            summary.final_loss
        )));
    }
    let z = model.embed(inputs).map_err(TrainError::Failed)?;
    let h = model.dim().max(1);
    if z.iter().any(|v| !v.is_finite()) {
        return Err(collapsed("the model's embeddings are not finite".into()));
    }
    let rows: Vec<&[f32]> = z.chunks_exact(h).collect();
    let zero = rows
        .iter()
        .filter(|r| r.iter().map(|v| v * v).sum::<f32>() < 1e-12)
        .count();
    if zero * 2 > rows.len() {
        return Err(collapsed(format!(
            "{zero} of {} embeddings are all zero; try a smaller lr",
            rows.len()
        )));
    }
    // Unit-norm rows that all point the same way score every pair alike.
    let first = rows.iter().find(|r| r.iter().any(|v| *v != 0.0));
    if let Some(f) = first {
        let same = rows
            .iter()
            .all(|r| r.iter().zip(f.iter()).map(|(a, b)| a * b).sum::<f32>() > 1.0 - 1e-6);
        if same && rows.len() > 1 {
            return Err(collapsed(
                "every experience embeds to the same vector; try a smaller lr".into(),
            ));
        }
    }
    Ok(())
}

/// Train a projector on every live row of the collection and save it (`activate` also makes it
/// `CURRENT` on disk); the previous model stays in service if anything fails or the run is
/// cancelled.
pub fn train(
    store: &Store,
    conv: &dyn PayloadConventions,
    req: &TrainRequest,
    progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
    cancel: &AtomicBool,
) -> Result<(ProjectorEmbedder, TrainOutcome), TrainError> {
    let gathered = {
        let s = store.read();
        let rows: Vec<_> = s.live().map(|(_, r)| r).collect();
        gather(&store.schema, conv, req, &rows)
    };
    let out = fit(store, req, gathered, progress, cancel)?;
    if req.activate {
        models::set_current(store, &out.1.model)?;
    }
    Ok(out)
}

/// Train a projector on `rows` (experiences read from elsewhere, e.g. a Milvus backend) and
/// save it among the models of `store`'s collection; it is not made current on disk.
pub fn train_rows(
    store: &Store,
    conv: &dyn PayloadConventions,
    req: &TrainRequest,
    rows: &[RowRef<'_>],
    progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
    cancel: &AtomicBool,
) -> Result<(ProjectorEmbedder, TrainOutcome), TrainError> {
    let gathered = gather(&store.schema, conv, req, rows);
    fit(store, req, gathered, progress, cancel)
}

/// What training reads of the rows: model inputs, texts, provided text embeddings, labels.
struct Gathered {
    inputs: safeauto_embed::Inputs,
    texts: Vec<Option<String>>,
    provided: Vec<Option<Vec<f32>>>,
    labels: Vec<BTreeSet<String>>,
}

fn gather(
    schema: &Schema,
    conv: &dyn PayloadConventions,
    req: &TrainRequest,
    rows: &[RowRef<'_>],
) -> Gathered {
    let (pcfg, _) = req.configs(schema);
    let video_at = schema.modality_names().position(|n| n == "video");
    let control_at = schema.modality_names().position(|n| n == "control");
    {
        let vecs: Vec<Vec<Option<&[f32]>>> = rows.iter().map(|r| row_vectors(schema, r)).collect();
        let ins: Vec<EmbedInput> = rows
            .iter()
            .zip(&vecs)
            .map(|(r, v)| EmbedInput {
                vectors: v,
                predicates: Some(r.predicates()),
            })
            .collect();
        let inputs = to_inputs(
            &ins,
            video_at,
            control_at,
            pcfg.video_dim,
            pcfg.control_dim,
            pcfg.predicate_dim,
        );
        let texts: Vec<Option<String>> = rows.iter().map(|r| row_text(conv, r)).collect();
        let provided: Vec<Option<Vec<f32>>> = rows.iter().map(|r| r.text_embedding()).collect();
        let labels: Vec<BTreeSet<String>> =
            rows.iter().map(|r| row_labels(conv, r.payload())).collect();
        Gathered {
            inputs,
            texts,
            provided,
            labels,
        }
    }
}

fn fit(
    store: &Store,
    req: &TrainRequest,
    g: Gathered,
    progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
    cancel: &AtomicBool,
) -> Result<(ProjectorEmbedder, TrainOutcome), TrainError> {
    let Gathered {
        inputs,
        texts,
        provided,
        labels,
    } = g;
    let schema = store.schema.clone();
    let (pcfg, tcfg) = req.configs(&schema);
    let bad = |m: String| FieldError::new("invalid_training_data", "collection", m);
    if inputs.n < safeauto_embed::train::MIN_ROWS {
        return Err(bad(format!(
            "{} experiences; training needs at least {}",
            inputs.n,
            safeauto_embed::train::MIN_ROWS
        ))
        .into());
    }
    let (text, encoder_name) = match req.text_encoder {
        TextSource::Provided => {
            let rows: Vec<Vec<f32>> = provided
                .into_iter()
                .enumerate()
                .map(|(i, t)| {
                    t.ok_or_else(|| {
                        bad(format!(
                            "experience {i} has no text_embedding (text_encoder \"provided\")"
                        ))
                    })
                })
                .collect::<Result<_, _>>()?;
            let (_, flat) = safeauto_embed::Provided::accept(&rows).map_err(embed_err)?;
            (flat, "provided".to_string())
        }
        src => {
            let t: Vec<&str> = texts
                .iter()
                .enumerate()
                .map(|(i, t)| {
                    t.as_deref().ok_or_else(|| {
                        bad(format!(
                            "experience {i} has no text (and no payload action)"
                        ))
                    })
                })
                .collect::<Result<_, _>>()?;
            let enc = text_encoder(src, req.minilm_dir.as_deref(), &t)?;
            (enc.encode(&t).map_err(embed_err)?, enc.name().to_string())
        }
    };
    let targets = TrainTargets {
        predicate_rows: None,
        text: &text,
        text_encoder: &encoder_name,
        labels: (req.label_weight > 0.0).then_some(labels.as_slice()),
    };
    let (model, summary) = safeauto_embed::train(&inputs, &targets, &pcfg, &tcfg, progress, cancel)
        .map_err(embed_err)?;
    check_not_collapsed(&model, &inputs, &summary)?;
    let id = models::new_id();
    models::save(store, &id, &model)?;
    let outcome = TrainOutcome {
        model: id.clone(),
        activated: req.activate,
        text_encoder: encoder_name,
        rows: inputs.n,
        summary,
    };
    Ok((ProjectorEmbedder::new(id, model, &schema), outcome))
}

#[cfg(test)]
mod preset_tests {
    use super::TrainRequest;

    #[test]
    fn paper_preset_is_the_default_request_and_contrastive_differs_where_measured() {
        assert_eq!(TrainRequest::preset("paper"), Some(TrainRequest::default()));
        let c = TrainRequest::preset("contrastive").unwrap();
        assert_eq!(
            (
                c.epochs,
                c.batch,
                c.kinematic,
                c.label_weight,
                c.tau,
                c.fused_tau
            ),
            (300, 512, true, 0.8, 0.1, 0.1)
        );
        assert!(TrainRequest::preset("small-batch").is_none());
        assert!(TrainRequest::preset("nonesuch").is_none());
    }
}
