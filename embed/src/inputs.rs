//! Projector inputs as plain row-major matrices, checked once before any work starts.

use crate::config::ProjectorConfig;
use crate::error::EmbedError;

/// One modality for `n` rows: `values` is `n x dim` row-major; rows whose `present` flag is false
/// are ignored (their values may be anything finite, zeros by convention). An empty `present`
/// means every row has the modality.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ModalityInput {
    pub values: Vec<f32>,
    pub present: Vec<bool>,
}

impl ModalityInput {
    /// Every row present.
    pub fn dense(values: Vec<f32>) -> Self {
        ModalityInput {
            values,
            present: Vec::new(),
        }
    }

    pub fn is_present(&self, row: usize) -> bool {
        self.present.is_empty() || self.present[row]
    }
}

/// The inputs of `n` experiences. A modality that is `None` is absent from every row (bddx-real
/// ships no video); the fused embedding is renormalised over the modalities a row has.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Inputs {
    pub n: usize,
    pub video: Option<ModalityInput>,
    pub control: Option<ModalityInput>,
    pub predicates: Option<ModalityInput>,
}

/// Which modalities a row has, in the order video, control, predicates.
pub(crate) type Presence = [Vec<bool>; 3];

impl Inputs {
    /// Checks shapes, masks and finiteness against `cfg`, and that every row has at least one
    /// modality the projector uses. Returns the per-row presence of each used modality.
    pub(crate) fn validate(&self, cfg: &ProjectorConfig) -> Result<Presence, EmbedError> {
        let n = self.n;
        let check = |field: &'static str,
                     m: &Option<ModalityInput>,
                     dim: usize,
                     used: bool|
         -> Result<Vec<bool>, EmbedError> {
            let Some(m) = m.as_ref().filter(|_| used) else {
                return Ok(vec![false; n]);
            };
            if m.values.len() != n * dim {
                return Err(EmbedError::Shape {
                    field,
                    rows: n,
                    dim,
                    expected: n * dim,
                    got: m.values.len(),
                });
            }
            if !m.present.is_empty() && m.present.len() != n {
                return Err(EmbedError::Shape {
                    field: "presence mask",
                    rows: n,
                    dim: 1,
                    expected: n,
                    got: m.present.len(),
                });
            }
            if let Some(i) = m.values.iter().position(|v| !v.is_finite()) {
                return Err(EmbedError::NonFinite {
                    field,
                    row: i / dim,
                    col: i % dim,
                });
            }
            Ok((0..n).map(|r| m.is_present(r)).collect())
        };
        let p = [
            check("video", &self.video, cfg.video_dim, cfg.use_video)?,
            check("control", &self.control, cfg.control_dim, cfg.use_control)?,
            check(
                "predicates",
                &self.predicates,
                cfg.predicate_dim,
                cfg.use_predicates,
            )?,
        ];
        if let Some(row) = (0..n).find(|&r| !(p[0][r] || p[1][r] || p[2][r])) {
            return Err(EmbedError::NoModality { row });
        }
        Ok(p)
    }

    /// The rows `idx` of these inputs (for batching and splitting).
    pub fn select(&self, idx: &[usize]) -> Inputs {
        let pick = |m: &Option<ModalityInput>| {
            m.as_ref().map(|m| {
                let dim = m.values.len() / self.n.max(1);
                ModalityInput {
                    values: idx
                        .iter()
                        .flat_map(|&r| m.values[r * dim..(r + 1) * dim].iter().copied())
                        .collect(),
                    present: if m.present.is_empty() {
                        Vec::new()
                    } else {
                        idx.iter().map(|&r| m.present[r]).collect()
                    },
                }
            })
        };
        Inputs {
            n: idx.len(),
            video: pick(&self.video),
            control: pick(&self.control),
            predicates: pick(&self.predicates),
        }
    }
}

/// Stacks per-row vectors (e.g. text embeddings a client sent) into one row-major matrix,
/// naming the first row whose dimension differs from row 0's.
pub fn stack_rows(field: &'static str, rows: &[Vec<f32>]) -> Result<(Vec<f32>, usize), EmbedError> {
    let dim = rows.first().map_or(0, Vec::len);
    let mut out = Vec::with_capacity(rows.len() * dim);
    for (row, r) in rows.iter().enumerate() {
        if r.len() != dim {
            return Err(EmbedError::RowDim {
                field,
                row,
                expected: dim,
                got: r.len(),
            });
        }
        out.extend_from_slice(r);
    }
    Ok((out, dim))
}
