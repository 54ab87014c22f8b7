//! TF-IDF text encoder with scikit-learn's defaults (`TfidfVectorizer()`: lower-case, tokens of
//! two or more word characters, smooth idf `ln((1 + N) / (1 + df)) + 1`, raw counts, L2 rows), the
//! measure RAG-Driver used for the same purpose. Needs no download; fitted on the collection.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{normalise_rows, TextEncoder};
use crate::error::EmbedError;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TfIdf {
    /// Term -> column.
    vocab: BTreeMap<String, usize>,
    idf: Vec<f32>,
}

/// scikit-learn's `(?u)\b\w\w+\b` after lower-casing.
fn tokens(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !(c.is_alphanumeric() || c == '_'))
        .filter(|t| t.chars().count() >= 2)
        .map(str::to_lowercase)
}

impl TfIdf {
    /// Fits vocabulary and idf on `texts`; fails when they contain no token at all.
    pub fn fit(texts: &[&str]) -> Result<Self, EmbedError> {
        let mut df: BTreeMap<String, usize> = BTreeMap::new();
        for t in texts {
            let mut seen: Vec<String> = tokens(t).collect();
            seen.sort_unstable();
            seen.dedup();
            for w in seen {
                *df.entry(w).or_default() += 1;
            }
        }
        if df.is_empty() {
            return Err(EmbedError::NoText(format!(
                "{} texts contain no word of two or more characters",
                texts.len()
            )));
        }
        let n = texts.len() as f64;
        let idf = df
            .values()
            .map(|&d| (((1.0 + n) / (1.0 + d as f64)).ln() + 1.0) as f32)
            .collect();
        let vocab = df.into_keys().enumerate().map(|(i, w)| (w, i)).collect();
        Ok(TfIdf { vocab, idf })
    }

    pub fn save(&self, path: &Path) -> Result<(), EmbedError> {
        let json = serde_json::to_string(self).map_err(|e| EmbedError::json(path, e))?;
        std::fs::write(path, json).map_err(|e| EmbedError::io(path, e))
    }

    pub fn load(path: &Path) -> Result<Self, EmbedError> {
        let text = std::fs::read_to_string(path).map_err(|e| EmbedError::io(path, e))?;
        let t: TfIdf = serde_json::from_str(&text).map_err(|e| EmbedError::json(path, e))?;
        if t.idf.len() != t.vocab.len() || t.vocab.values().any(|&i| i >= t.idf.len()) {
            return Err(EmbedError::Model {
                path: path.into(),
                reason: "vocabulary and idf lengths disagree".into(),
            });
        }
        Ok(t)
    }
}

impl TextEncoder for TfIdf {
    fn name(&self) -> &str {
        "tfidf"
    }

    fn dim(&self) -> usize {
        self.idf.len()
    }

    fn encode(&self, texts: &[&str]) -> Result<Vec<f32>, EmbedError> {
        let d = self.dim();
        let mut out = vec![0f32; texts.len() * d];
        for (row, t) in out.chunks_exact_mut(d).zip(texts) {
            for w in tokens(t) {
                if let Some(&i) = self.vocab.get(&w) {
                    row[i] += self.idf[i];
                }
            }
        }
        normalise_rows(&mut out, d);
        Ok(out)
    }
}
