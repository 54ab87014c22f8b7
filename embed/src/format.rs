//! The projector's on-disk form: a folder with `model.safetensors` (the weights, named
//! `video.0.weight`, `fusion.3.bias`, ...) and `projector.json` ([`ProjectorMeta`]: schema name,
//! format version, the configuration, the control statistics and the training summary).
//! Training writes what this module defines and loading checks it; neither knows the other.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::{Backend, ProjectorConfig, TrainConfig};
use crate::error::EmbedError;
use crate::features::{control_feature_dim, ControlStats};

/// `schema` field of `projector.json`.
pub const SCHEMA_NAME: &str = "safeauto-projector";
/// Bumped whenever the file layout or the meaning of a field changes.
pub const FORMAT_VERSION: u32 = 1;
pub(crate) const WEIGHTS_FILE: &str = "model.safetensors";
pub(crate) const META_FILE: &str = "projector.json";

/// Everything in `projector.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ProjectorMeta {
    pub schema: String,
    pub format_version: u32,
    pub config: ProjectorConfig,
    /// Normalisation of the control features (identity for raw); `None` without control.
    pub control_stats: Option<ControlStats>,
    /// Name of the text encoder whose similarities the projector was trained to reproduce.
    pub text_encoder: String,
    pub summary: Option<TrainSummary>,
}

/// How a projector was trained: saved in the model and returned by training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    pub rows: usize,
    pub text_dim: usize,
    /// Effective batch size (`min(batch_size, rows)`).
    pub batch_size: usize,
    pub epochs: usize,
    pub steps: usize,
    pub loss_per_epoch: Vec<f32>,
    pub final_loss: f32,
    pub seconds: f64,
    pub examples_per_s: f64,
    pub parameters: usize,
    pub train_config: TrainConfig,
    /// Which implementation computed the gradients (`None` in files from before the choice).
    #[serde(default)]
    pub backend: Option<Backend>,
}

impl ProjectorMeta {
    /// The metadata of a freshly trained projector (no summary yet).
    pub(crate) fn new(
        config: ProjectorConfig,
        control_stats: Option<ControlStats>,
        text_encoder: &str,
    ) -> Self {
        ProjectorMeta {
            schema: SCHEMA_NAME.into(),
            format_version: FORMAT_VERSION,
            config,
            control_stats,
            text_encoder: text_encoder.to_string(),
            summary: None,
        }
    }

    /// Writes `dir/projector.json`.
    pub(crate) fn write(&self, dir: &Path) -> Result<(), EmbedError> {
        let path = dir.join(META_FILE);
        let json = serde_json::to_string_pretty(self).map_err(|e| EmbedError::json(&path, e))?;
        std::fs::write(&path, json).map_err(|e| EmbedError::io(&path, e))
    }

    /// Reads `dir/projector.json`, checking schema, version, configuration and control statistics.
    pub(crate) fn read(dir: &Path) -> Result<Self, EmbedError> {
        let path = dir.join(META_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| EmbedError::io(&path, e))?;
        let meta: ProjectorMeta =
            serde_json::from_str(&text).map_err(|e| EmbedError::json(&path, e))?;
        let bad = |reason: String| EmbedError::Model {
            path: path.clone(),
            reason,
        };
        if meta.schema != SCHEMA_NAME {
            return Err(bad(format!(
                "schema is {:?}, expected {SCHEMA_NAME:?}",
                meta.schema
            )));
        }
        if meta.format_version != FORMAT_VERSION {
            return Err(bad(format!(
                "format version {} is not supported (this build reads {FORMAT_VERSION})",
                meta.format_version
            )));
        }
        meta.config.validate()?;
        if meta.config.use_control
            && meta.control_stats.as_ref().map(|s| s.mean.len())
                != Some(control_feature_dim(&meta.config))
        {
            return Err(bad("control_stats do not match the control features".into()));
        }
        Ok(meta)
    }
}
