//! The one error type of the crate: every variant names what was wrong and where.

use std::path::PathBuf;

/// Errors of training, embedding, encoding text, evaluation and model files.
#[derive(Debug, thiserror::Error)]
pub enum EmbedError {
    #[error("too few rows to train: {n} (need at least {min})")]
    TooFewRows { n: usize, min: usize },
    #[error("no text targets: {0}")]
    NoText(String),
    #[error("{field}: expected {expected} values ({rows} rows x {dim}), got {got}")]
    Shape {
        field: &'static str,
        rows: usize,
        dim: usize,
        expected: usize,
        got: usize,
    },
    #[error(
        "{field}: row {row} has dimension {got}, expected {expected} (the dimension of row 0)"
    )]
    RowDim {
        field: &'static str,
        row: usize,
        expected: usize,
        got: usize,
    },
    #[error("{field}: non-finite value at row {row}, column {col}")]
    NonFinite {
        field: &'static str,
        row: usize,
        col: usize,
    },
    #[error("row {row} has none of the modalities the projector uses")]
    NoModality { row: usize },
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("training cancelled after {epochs_done} epochs")]
    Cancelled { epochs_done: usize },
    #[error("training diverged at epoch {epoch}: loss is {loss}")]
    Diverged { epoch: usize, loss: f32 },
    #[error("tensor computation: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: {reason}")]
    Model { path: PathBuf, reason: String },
    #[error("tokenizer: {0}")]
    Tokenizer(String),
}

impl EmbedError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EmbedError::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn json(path: impl Into<PathBuf>, source: serde_json::Error) -> Self {
        EmbedError::Json {
            path: path.into(),
            source,
        }
    }
}
