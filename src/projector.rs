//! The trained ranking projector (crate `safeauto-embed`) as a collection's embedder: training
//! from the store, model files inside the collection, and the choice of the current embedder.
//!
//! Layout: `<collection>/models/<id>/` (`model.safetensors` + `projector.json`, written by the
//! embed crate) and `<collection>/models/CURRENT` naming the model queries use (absent or
//! `baseline`: the baseline embedder).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use safeauto_embed::{
    ControlFeatures, ControlNorm, Inputs, ModalityInput, Projector, ProjectorConfig, TextEncoder,
    TfIdf, TrainConfig, TrainTargets,
};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::embedder::{EmbedError, EmbedInput, Embedder};
use crate::experience::FieldError;
use crate::query::row_vectors;
use crate::schema::Schema;
use crate::service::ServiceError;
use crate::store::{Collection, RowRef};

/// A trained projector serving as an [`Embedder`].
pub struct ProjectorEmbedder {
    pub id: String,
    model: Projector,
    /// Positions of `video` and `control` in the schema's modality order.
    video_at: Option<usize>,
    control_at: Option<usize>,
    num_predicates: usize,
    video_dim: usize,
    control_dim: usize,
}

impl ProjectorEmbedder {
    pub fn new(id: String, model: Projector, schema: &Schema) -> ProjectorEmbedder {
        let pos = |m: &str| schema.modality_names().position(|n| n == m);
        let cfg = model.config().clone();
        ProjectorEmbedder {
            id,
            video_at: pos("video"),
            control_at: pos("control"),
            num_predicates: schema.predicates.len(),
            video_dim: cfg.video_dim,
            control_dim: cfg.control_dim,
            model,
        }
    }

    pub fn model(&self) -> &Projector {
        &self.model
    }
}

/// Build the embed crate's matrices from rows (absent modalities are zeros, masked out).
pub fn to_inputs(
    rows: &[EmbedInput<'_>],
    video_at: Option<usize>,
    control_at: Option<usize>,
    video_dim: usize,
    control_dim: usize,
    num_predicates: usize,
) -> Inputs {
    let n = rows.len();
    let modality = |at: Option<usize>, dim: usize| -> ModalityInput {
        let mut values = vec![0f32; n * dim];
        let mut present = vec![false; n];
        if let Some(at) = at {
            for (i, r) in rows.iter().enumerate() {
                if let Some(Some(v)) = r.vectors.get(at) {
                    if v.len() == dim {
                        values[i * dim..(i + 1) * dim].copy_from_slice(v);
                        present[i] = true;
                    }
                }
            }
        }
        ModalityInput { values, present }
    };
    let mut pv = vec![0f32; n * num_predicates];
    let mut pp = vec![false; n];
    for (i, r) in rows.iter().enumerate() {
        if let Some(bits) = r.predicates {
            pp[i] = true;
            for j in 0..num_predicates {
                if bits.get(j / 64).is_some_and(|w| w & (1 << (j % 64)) != 0) {
                    pv[i * num_predicates + j] = 1.0;
                }
            }
        }
    }
    Inputs {
        n,
        video: Some(modality(video_at, video_dim)),
        control: Some(modality(control_at, control_dim)),
        predicates: Some(ModalityInput {
            values: pv,
            present: pp,
        }),
    }
}

impl Embedder for ProjectorEmbedder {
    fn name(&self) -> String {
        format!("projector:{}", self.id)
    }

    fn dim(&self) -> usize {
        self.model.dim()
    }

    fn embed_into(&self, rows: &[EmbedInput<'_>], out: &mut Vec<f32>) -> Result<(), EmbedError> {
        let d = self.dim();
        let cfg = self.model.config();
        let has = |r: &EmbedInput<'_>, at: Option<usize>| {
            at.and_then(|i| r.vectors.get(i).copied().flatten())
                .is_some()
        };
        // A row with none of the modalities the model uses embeds as zeros, like the baseline.
        let usable: Vec<bool> = rows
            .iter()
            .map(|r| {
                (cfg.use_video && has(r, self.video_at))
                    || (cfg.use_control && has(r, self.control_at))
                    || (cfg.use_predicates && r.predicates.is_some())
            })
            .collect();
        let keep: Vec<EmbedInput> = rows
            .iter()
            .zip(&usable)
            .filter(|(_, u)| **u)
            .map(|(r, _)| *r)
            .collect();
        let emb = if keep.is_empty() {
            Vec::new()
        } else {
            let inputs = to_inputs(
                &keep,
                self.video_at,
                self.control_at,
                self.video_dim,
                self.control_dim,
                self.num_predicates,
            );
            self.model
                .embed(&inputs)
                .map_err(|e| EmbedError::Model(e.to_string()))?
        };
        let start = out.len();
        out.resize(start + rows.len() * d, 0.0);
        let mut it = emb.chunks_exact(d);
        for (i, u) in usable.iter().enumerate() {
            if *u {
                if let Some(src) = it.next() {
                    out[start + i * d..start + (i + 1) * d].copy_from_slice(src);
                }
            }
        }
        Ok(())
    }

    fn spec(&self) -> Value {
        serde_json::json!({"kind": "projector", "model": self.id})
    }
}

fn models_dir(coll: &Collection) -> PathBuf {
    coll.dir().join("models")
}

/// Load a model of the collection by id.
pub fn load(coll: &Collection, id: &str) -> Result<ProjectorEmbedder, ServiceError> {
    if !crate::store::collection::valid_name(id) {
        return Err(ServiceError::Field(FieldError::new(
            "invalid_value",
            "model",
            format!("invalid model id {id:?}"),
        )));
    }
    let dir = models_dir(coll).join(id);
    if !dir.exists() {
        return Err(ServiceError::Field(FieldError::new(
            "unknown_model",
            "model",
            format!("collection {:?} has no model {id:?}", coll.name),
        )));
    }
    let model =
        Projector::load(&dir).map_err(|e| ServiceError::Internal(format!("model {id}: {e}")))?;
    Ok(ProjectorEmbedder::new(id.to_string(), model, &coll.schema))
}

/// The model named by `models/CURRENT`, if any.
pub fn current(coll: &Collection) -> Result<Option<ProjectorEmbedder>, ServiceError> {
    let p = models_dir(coll).join("CURRENT");
    match std::fs::read_to_string(&p) {
        Ok(s) if s.trim() != "baseline" && !s.trim().is_empty() => load(coll, s.trim()).map(Some),
        _ => Ok(None),
    }
}

/// Make `id` (or `baseline`) the collection's current embedder on disk.
pub fn set_current(coll: &Collection, id: &str) -> Result<(), ServiceError> {
    let dir = models_dir(coll);
    std::fs::create_dir_all(&dir)
        .map_err(|e| ServiceError::Store(crate::store::StoreError::io(&dir, e)))?;
    crate::store::write_atomic(&dir.join("CURRENT"), id.as_bytes())?;
    Ok(())
}

/// Model ids present in the collection.
pub fn list(coll: &Collection) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(models_dir(coll))
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .collect();
    v.sort();
    v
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
        let mut p = if schema
            .modalities
            .get("control")
            .is_some_and(|m| m.dim == 42)
        {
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

/// The text of a row for the ranking target: `text`, else action + " " + lower-cased justification.
pub fn row_text(r: &RowRef<'_>) -> Option<String> {
    if let Some(t) = r.text() {
        return Some(t.to_string());
    }
    let p: Value = serde_json::from_str(r.payload()).ok()?;
    let a = p.get("action")?.as_str()?;
    let j = p.get("justification").and_then(Value::as_str).unwrap_or("");
    Some(crate::import::scenario_text(a, j))
}

/// Ground-truth action labels of a row (from the payload), for training targets and evaluation.
pub fn row_labels(payload: &str) -> BTreeSet<String> {
    serde_json::from_str::<Value>(payload)
        .ok()
        .and_then(|p| p.get("action_predicates").cloned())
        .and_then(|v| v.as_array().cloned())
        .map(|a| {
            a.iter()
                .filter_map(|x| x.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default()
}

/// A text encoder by source, fitted on `texts` where it needs fitting.
pub fn text_encoder(
    src: TextSource,
    minilm_dir: Option<&Path>,
    texts: &[&str],
) -> Result<Box<dyn TextEncoder>, ServiceError> {
    let bad = |m: String| {
        ServiceError::Field(FieldError::new("invalid_training_data", "text_encoder", m))
    };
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

fn embed_err(e: safeauto_embed::EmbedError) -> ServiceError {
    use safeauto_embed::EmbedError as E;
    match e {
        E::Cancelled { .. } => ServiceError::Conflict(e.to_string()),
        E::TooFewRows { .. }
        | E::NoText(_)
        | E::RowDim { .. }
        | E::Shape { .. }
        | E::NonFinite { .. }
        | E::NoModality { .. }
        | E::Config(_) => ServiceError::Field(FieldError::new(
            "invalid_training_data",
            "collection",
            e.to_string(),
        )),
        other => ServiceError::Internal(other.to_string()),
    }
}

/// The checks that must fail before a training job starts: enough experiences, a text (or a
/// text embedding of one dimension) for every one of them, a valid configuration.
pub fn precheck(coll: &Collection, req: &TrainRequest) -> Result<(), ServiceError> {
    let bad =
        |m: String| ServiceError::Field(FieldError::new("invalid_training_data", "collection", m));
    let (pcfg, tcfg) = req.configs(&coll.schema);
    let cfg_bad = |m: String| ServiceError::Field(FieldError::new("invalid_value", "config", m));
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
    let s = coll.read();
    if s.len() < safeauto_embed::train::MIN_ROWS {
        return Err(bad(format!(
            "{} experiences; training needs at least {}",
            s.len(),
            safeauto_embed::train::MIN_ROWS
        )));
    }
    let mut dim = None;
    for (_, r) in s.live() {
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
                if row_text(&r).is_none() {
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

/// Train a projector on every live row of the collection and save it; the previous model stays
/// in service if anything fails or the run is cancelled.
pub fn train(
    coll: &Collection,
    req: &TrainRequest,
    progress: &mut dyn FnMut(safeauto_embed::EpochProgress),
    cancel: &AtomicBool,
) -> Result<(ProjectorEmbedder, TrainOutcome), ServiceError> {
    let schema = coll.schema.clone();
    let (pcfg, tcfg) = req.configs(&schema);
    let video_at = schema.modality_names().position(|n| n == "video");
    let control_at = schema.modality_names().position(|n| n == "control");
    let (inputs, texts, provided, labels) = {
        let s = coll.read();
        let rows: Vec<_> = s.live().map(|(_, r)| r).collect();
        let vecs: Vec<Vec<Option<&[f32]>>> = rows.iter().map(|r| row_vectors(&schema, r)).collect();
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
        let texts: Vec<Option<String>> = rows.iter().map(row_text).collect();
        let provided: Vec<Option<Vec<f32>>> = rows.iter().map(|r| r.text_embedding()).collect();
        let labels: Vec<BTreeSet<String>> = rows.iter().map(|r| row_labels(r.payload())).collect();
        (inputs, texts, provided, labels)
    };
    if inputs.n < safeauto_embed::train::MIN_ROWS {
        return Err(ServiceError::Field(FieldError::new(
            "invalid_training_data",
            "collection",
            format!(
                "{} experiences; training needs at least {}",
                inputs.n,
                safeauto_embed::train::MIN_ROWS
            ),
        )));
    }
    let bad =
        |m: String| ServiceError::Field(FieldError::new("invalid_training_data", "collection", m));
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
    let id = format!(
        "m{}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis())
            .unwrap_or(0)
    );
    let dir = models_dir(coll).join(&id);
    model
        .save(&dir)
        .map_err(|e| ServiceError::Internal(format!("saving model {id}: {e}")))?;
    if req.activate {
        set_current(coll, &id)?;
    }
    let outcome = TrainOutcome {
        model: id.clone(),
        activated: req.activate,
        text_encoder: encoder_name,
        rows: inputs.n,
        summary,
    };
    Ok((ProjectorEmbedder::new(id, model, &schema), outcome))
}
