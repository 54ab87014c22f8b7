//! Unified embeddings: one vector per experience, compared by cosine.
//!
//! The [`Embedder`] trait is the seam where the trained projector (crate `safeauto-embed`)
//! replaces the [`Baseline`]. The baseline is documented so its numbers can be reproduced:
//!
//! 1. every present modality (each vector modality and the predicate bits as 0/1) is standardised
//!    with the collection's per-feature mean and standard deviation (a feature with zero variance
//!    standardises to 0), then L2-normalised;
//! 2. block `m` is scaled by `sqrt(w_m / W)` where `w` are the schema's fusion weights (0.4 video,
//!    0.4 control, 0.2 predicates) and `W` is the sum of the weights of the modalities present, then
//!    all blocks are concatenated (absent ones are zeros).
//!
//! The square root puts the weights on the *similarity*: for two experiences with the same
//! modalities, the cosine is the weighted mean of the per-modality cosines.

mod baseline;
mod projector;

use serde::{Deserialize, Serialize};

use safeauto_storage::{RowRef, Schema};

pub use baseline::{Baseline, Standardizer};
pub use projector::{to_inputs, ProjectorEmbedder};

/// What an embedder sees of one experience or query. Vectors follow the schema's modality order.
#[derive(Clone, Copy)]
pub struct EmbedInput<'a> {
    pub vectors: &'a [Option<&'a [f32]>],
    /// `None`: the query gave no predicates (the modality is absent, not "all false").
    pub predicates: Option<&'a [u64]>,
}

#[derive(Debug, thiserror::Error)]
pub enum EmbedError {
    #[error("embedder expects {expected} modalities, got {got}")]
    Arity { expected: usize, got: usize },
    #[error("projector model {model:?} could not embed")]
    Model {
        model: String,
        #[source]
        source: safeauto_embed::EmbedError,
    },
}

pub trait Embedder: Send + Sync {
    /// Short name reported in query responses (`baseline`, `projector:<id>`).
    fn name(&self) -> String;
    fn dim(&self) -> usize;
    /// Embed rows into `out` (`rows.len() x dim`, unit rows; a row with nothing present is zeros).
    fn embed_into(&self, rows: &[EmbedInput<'_>], out: &mut Vec<f32>) -> Result<(), EmbedError>;
    /// A description from which the same embedder can be rebuilt (stored with each index
    /// generation, whose vectors were made by it).
    fn spec(&self) -> EmbedderSpec;
}

/// How to rebuild an embedder. On disk: `{"kind": "baseline", "baseline": {...}}` (the fitted
/// statistics themselves) or `{"kind": "projector", "model": "<model id>"}`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EmbedderSpec {
    Baseline { baseline: Baseline },
    Projector { model: String },
}

/// The modality vectors of a stored row in schema order, as [`EmbedInput::vectors`] wants them.
pub fn row_vectors<'a>(schema: &Schema, row: &RowRef<'a>) -> Vec<Option<&'a [f32]>> {
    schema
        .modality_names()
        .map(|m| match row {
            RowRef::Seg(s, r) => s.vector(m, *r),
            RowRef::Mem(e, _) => e.vectors.get(m).map(Vec::as_slice),
        })
        .collect()
}
