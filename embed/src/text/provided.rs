//! Text embeddings the client computed itself ("provided"), of any dimension.

use super::{normalise_rows, TextEncoder};
use crate::error::EmbedError;
use crate::inputs::stack_rows;

/// Stands for client-computed embeddings: it encodes nothing, but checks and normalises them.
#[derive(Clone, Debug, PartialEq)]
pub struct Provided {
    dim: usize,
}

impl Provided {
    /// Stacks per-experience embeddings into `n x dim` unit rows, rejecting a dimension change,
    /// a non-finite value or an all-zero row (each error names the row).
    pub fn accept(rows: &[Vec<f32>]) -> Result<(Self, Vec<f32>), EmbedError> {
        let (mut v, dim) = stack_rows("text_embedding", rows)?;
        if dim == 0 {
            return Err(EmbedError::NoText("no provided text embeddings".into()));
        }
        for (row, r) in v.chunks_exact(dim).enumerate() {
            if let Some(col) = r.iter().position(|x| !x.is_finite()) {
                return Err(EmbedError::NonFinite {
                    field: "text_embedding",
                    row,
                    col,
                });
            }
            if r.iter().all(|&x| x == 0.0) {
                return Err(EmbedError::NoText(format!(
                    "text_embedding of row {row} is zero"
                )));
            }
        }
        normalise_rows(&mut v, dim);
        Ok((Provided { dim }, v))
    }
}

impl TextEncoder for Provided {
    fn name(&self) -> &str {
        "provided"
    }

    fn dim(&self) -> usize {
        self.dim
    }

    fn encode(&self, _texts: &[&str]) -> Result<Vec<f32>, EmbedError> {
        Err(EmbedError::Config(
            "provided text embeddings come from the client; there is no encoder to run".into(),
        ))
    }
}
