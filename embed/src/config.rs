//! Model and training configuration. Defaults follow the paper and the released SafeAuto code
//! (`retrieval/models.py`, `main.py` @3e37f7a); every departure is an option that is off by default.

use serde::{Deserialize, Serialize};

use crate::error::EmbedError;

/// How control signals enter the control projector.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ControlNorm {
    /// Per-feature z-score with the training set's mean/std, saved in the model (our default:
    /// raw speeds and courses differ by two orders of magnitude).
    #[default]
    Standardise,
    /// Raw values, as the released code feeds them.
    Raw,
}

/// Which control features the control projector sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ControlFeatures {
    /// The history as given (BDD-X: speed, curvature, acceleration, course x 7).
    #[default]
    History,
    /// The history plus, per channel, last value, last - first, mean and standard deviation:
    /// summary kinematics the small MLP otherwise has to discover from 100 steps of data.
    Kinematic,
}

/// Fusion weights of the modalities; renormalised over the modalities a row has.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModalityWeights {
    pub video: f32,
    pub control: f32,
    pub predicates: f32,
}

impl Default for ModalityWeights {
    fn default() -> Self {
        ModalityWeights {
            video: 0.4,
            control: 0.4,
            predicates: 0.2,
        }
    }
}

/// Shapes and inputs of the projector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProjectorConfig {
    pub video_dim: usize,
    pub control_dim: usize,
    /// Number of channels in the channel-major control vector (BDD-X 4, DriveLM 6); used by
    /// [`ControlFeatures::Kinematic`].
    pub control_channels: usize,
    pub predicate_dim: usize,
    /// Output dimension H of every projector and of the fused embedding.
    pub hidden: usize,
    pub weights: ModalityWeights,
    pub dropout: f32,
    pub use_video: bool,
    pub use_control: bool,
    pub use_predicates: bool,
    pub control_norm: ControlNorm,
    pub control_features: ControlFeatures,
}

impl ProjectorConfig {
    /// BDD-X: video 1024, control 28 (4 channels x 7), predicates 20 (12 env + 8 HCS).
    pub fn bddx() -> Self {
        ProjectorConfig {
            video_dim: 1024,
            control_dim: 28,
            control_channels: 4,
            predicate_dim: 20,
            hidden: 128,
            weights: ModalityWeights::default(),
            dropout: 0.2,
            use_video: true,
            use_control: true,
            use_predicates: true,
            control_norm: ControlNorm::Standardise,
            control_features: ControlFeatures::History,
        }
    }

    /// DriveLM: image 1024, control 42 (position, speed, orientation as (x, y) x 7), predicates 29.
    pub fn drivelm() -> Self {
        ProjectorConfig {
            control_dim: 42,
            control_channels: 6,
            predicate_dim: 29,
            ..Self::bddx()
        }
    }

    pub(crate) fn validate(&self) -> Result<(), EmbedError> {
        let bad = |m: &str| Err(EmbedError::Config(m.to_string()));
        if !(self.use_video || self.use_control || self.use_predicates) {
            return bad("no modality is used");
        }
        if self.hidden == 0 {
            return bad("hidden must be > 0");
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad("dropout must be in [0, 1)");
        }
        let w = self.weights;
        for (name, used, v) in [
            ("video", self.use_video, w.video),
            ("control", self.use_control, w.control),
            ("predicates", self.use_predicates, w.predicates),
        ] {
            if used && !(v.is_finite() && v > 0.0) {
                return Err(EmbedError::Config(format!(
                    "weight of used modality {name} must be > 0, got {v}"
                )));
            }
        }
        if self.use_video && self.video_dim == 0 {
            return bad("video_dim must be > 0");
        }
        if self.use_predicates && self.predicate_dim == 0 {
            return bad("predicate_dim must be > 0");
        }
        if self.use_control {
            if self.control_dim == 0 {
                return bad("control_dim must be > 0");
            }
            if self.control_features == ControlFeatures::Kinematic
                && (self.control_channels == 0
                    || !self.control_dim.is_multiple_of(self.control_channels))
            {
                return Err(EmbedError::Config(format!(
                    "control_dim {} is not a multiple of control_channels {}",
                    self.control_dim, self.control_channels
                )));
            }
        }
        Ok(())
    }
}

/// Which implementation computes the training gradients. Both train the same network from the
/// same initial weights with the same dropout masks and agree to rounding; inference is candle's
/// either way.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// The hand-written forward/backward on faer GEMMs with fused element-wise passes.
    #[default]
    Fused,
    /// candle's autograd: the reference the fused path is tested against (about twice as slow).
    Candle,
}

/// Optimisation settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Batch size; the last partial batch is dropped, but a batch larger than the data trains on
    /// all rows at once.
    pub batch_size: usize,
    pub lr: f64,
    /// Temperature of the text-side softmax (the fused side uses 1, as in the released code).
    pub tau: f32,
    pub seed: u64,
    /// Weight `a` of label similarity in the target logits: `(1 - a) * text_cos + a * [same label
    /// set]`. Labels shape the training target only; `embed` never sees them. 0 = the paper.
    pub label_weight: f32,
    /// Temperature of the fused side. The paper uses 1, which caps how sharp p can get: cosines of
    /// ReLU embeddings lie in [0, 1], so no neighbour can be more than e times likelier than another.
    pub fused_tau: f32,
    /// Epochs of pre-training the predicate projector on `TrainTargets::predicate_rows` (cross-
    /// entropy over action sets through a throwaway head) before the ranking loss. 0 = off.
    #[serde(default)]
    pub pretrain_predicate_epochs: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 100,
            batch_size: 2048,
            lr: 1e-3,
            tau: 0.5,
            seed: 0,
            label_weight: 0.0,
            fused_tau: 1.0,
            pretrain_predicate_epochs: 0,
        }
    }
}

impl TrainConfig {
    pub(crate) fn validate(&self) -> Result<(), EmbedError> {
        if self.epochs == 0 || self.batch_size < 2 {
            return Err(EmbedError::Config(
                "epochs must be >= 1 and batch_size >= 2".into(),
            ));
        }
        let pos = |v: f32| v.is_finite() && v > 0.0;
        if !(self.lr.is_finite() && self.lr > 0.0 && pos(self.tau) && pos(self.fused_tau)) {
            return Err(EmbedError::Config(
                "lr, tau and fused_tau must be > 0".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.label_weight) {
            return Err(EmbedError::Config("label_weight must be in [0, 1]".into()));
        }
        Ok(())
    }
}
