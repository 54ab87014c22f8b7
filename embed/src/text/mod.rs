//! Text encoders: they turn experience texts into the unit-norm target embeddings whose
//! similarities the projector learns to reproduce, and score `sim@k` in evaluation.

pub mod minilm;
pub mod provided;
pub mod tfidf;

use crate::error::EmbedError;

/// A text encoder. `encode` returns `texts.len() x dim()` row-major, each row unit norm (a text
/// the encoder cannot represent at all, e.g. only unknown words for TF-IDF, gives a zero row).
pub trait TextEncoder: Send + Sync {
    fn name(&self) -> &str;
    fn dim(&self) -> usize;
    fn encode(&self, texts: &[&str]) -> Result<Vec<f32>, EmbedError>;
}

/// In-place row-wise L2 normalisation; zero rows stay zero.
pub(crate) fn normalise_rows(v: &mut [f32], dim: usize) {
    for row in v.chunks_exact_mut(dim) {
        let n = row.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        if n > 0.0 {
            row.iter_mut().for_each(|x| *x = (*x as f64 / n) as f32);
        }
    }
}
