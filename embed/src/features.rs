//! Control-signal feature extraction and normalisation; the statistics travel with the model so
//! that query-time features match training-time features exactly.

use serde::{Deserialize, Serialize};

use crate::config::{ControlFeatures, ControlNorm, ProjectorConfig};

/// Number of control features the control projector sees.
pub fn control_feature_dim(cfg: &ProjectorConfig) -> usize {
    match cfg.control_features {
        ControlFeatures::History => cfg.control_dim,
        // last, last - first, mean, std per channel
        ControlFeatures::Kinematic => cfg.control_dim + 4 * cfg.control_channels,
    }
}

/// Expands the raw `n x control_dim` history into the configured features (`n x feature_dim`).
pub fn control_features(cfg: &ProjectorConfig, raw: &[f32], n: usize) -> Vec<f32> {
    let d = cfg.control_dim;
    if cfg.control_features == ControlFeatures::History {
        return raw.to_vec();
    }
    let c = cfg.control_channels;
    let steps = d / c;
    let mut out = Vec::with_capacity(n * control_feature_dim(cfg));
    for row in raw.chunks_exact(d).take(n) {
        out.extend_from_slice(row);
        for ch in row.chunks_exact(steps) {
            let mean = ch.iter().sum::<f32>() / steps as f32;
            let var = ch.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / steps as f32;
            let last = ch[steps - 1];
            out.extend_from_slice(&[last, last - ch[0], mean, var.sqrt()]);
        }
    }
    out
}

/// Per-feature affine normalisation `(x - mean) / std`; identity for [`ControlNorm::Raw`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControlStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl ControlStats {
    /// Statistics over the rows flagged in `present`; a constant feature gets std 1 so it maps to 0.
    pub fn fit(norm: ControlNorm, feats: &[f32], dim: usize, present: &[bool]) -> Self {
        if norm == ControlNorm::Raw {
            return ControlStats {
                mean: vec![0.0; dim],
                std: vec![1.0; dim],
            };
        }
        let rows: Vec<&[f32]> = feats
            .chunks_exact(dim)
            .zip(present)
            .filter_map(|(r, &p)| p.then_some(r))
            .collect();
        let n = rows.len().max(1) as f64;
        let mut mean = vec![0f64; dim];
        for r in &rows {
            for (m, &v) in mean.iter_mut().zip(r.iter()) {
                *m += v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0f64; dim];
        for r in &rows {
            for ((s, &v), m) in var.iter_mut().zip(r.iter()).zip(&mean) {
                *s += (v as f64 - m).powi(2);
            }
        }
        let std = var
            .iter()
            .map(|s| {
                let sd = (s / n).sqrt();
                if sd > 1e-8 {
                    sd as f32
                } else {
                    1.0
                }
            })
            .collect();
        ControlStats {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std,
        }
    }

    pub fn apply(&self, feats: &mut [f32]) {
        let dim = self.mean.len();
        for row in feats.chunks_exact_mut(dim) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = (*v - m) / s;
            }
        }
    }
}
