//! Training a ranking projector (crate `safeauto-embed`) on a collection's live experiences.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use safeauto_embed::{
    ControlFeatures, ControlNorm, ProjectorConfig, TextEncoder, TfIdf, TrainConfig, TrainTargets,
};
use safeauto_storage::{Collection as Store, FieldError, RowRef, Schema};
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
#[derive(Debug, Clone, Serialize, Deserialize)]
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

impl TrainRequest {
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
            Ok(Box::new(
                safeauto_embed::MiniLm::load(&dir)
                    .map_err(|e| bad(format!("{}: {e}", dir.display())))?,
            ))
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

/// The checks that must fail before a training job starts: enough experiences, a text (or a
/// text embedding of one dimension) for every one of them, a valid configuration.
pub fn precheck(
    store: &Store,
    conv: &dyn PayloadConventions,
    req: &TrainRequest,
) -> Result<(), FieldError> {
    check_config(&store.schema, req)?;
    let s = store.read();
    check_count(s.len())?;
    let rows: Vec<RowRef> = s.live().map(|(_, r)| r).collect();
    check_rows(conv, req, &rows)
}

/// A valid training configuration for the schema.
pub fn check_config(schema: &Schema, req: &TrainRequest) -> Result<(), FieldError> {
    let (pcfg, tcfg) = req.configs(schema);
    let cfg_bad = |m: String| FieldError::new("invalid_value", "config", m);
    if tcfg.epochs == 0
        || tcfg.batch_size < 2
        || tcfg.lr.is_nan()
        || tcfg.lr <= 0.0
        || [tcfg.tau, tcfg.fused_tau]
            .iter()
            .any(|v| v.is_nan() || *v <= 0.0)
    {
        return Err(cfg_bad(
            "epochs >= 1, batch >= 2, and lr, tau, fused_tau > 0 are required".into(),
        ));
    }
    if !(0.0..=1.0).contains(&tcfg.label_weight) {
        return Err(cfg_bad("label_weight must be in [0, 1]".into()));
    }
    if !(pcfg.use_video || pcfg.use_control || pcfg.use_predicates) || pcfg.hidden == 0 {
        return Err(cfg_bad(
            "at least one modality and hidden >= 1 are required".into(),
        ));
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

/// A text (or a text embedding of one dimension) for every row.
pub fn check_rows(
    conv: &dyn PayloadConventions,
    req: &TrainRequest,
    rows: &[RowRef<'_>],
) -> Result<(), FieldError> {
    let bad = |m: String| FieldError::new("invalid_training_data", "collection", m);
    let mut dim = None;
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
            _ => {
                if row_text(conv, r).is_none() {
                    return Err(bad(format!(
                        "experience {:?} has no text (and no payload action)",
                        r.id()
                    )));
                }
            }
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
