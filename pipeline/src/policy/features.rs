//! The policy's input vector for one query, and its standardisation (fitted on training rows).
//!
//! Layout: the 28 control values; per channel last, last - first, mean, std; the kinematic
//! speed (last speed + 0.5 s x last acceleration); course summaries (sum, sum of the last 3, the
//! largest |value|, last curvature x last speed, and the sum again for a car that barely moves,
//! where heading glitches cancel out over the next frames); the predicate bits; the video
//! embedding and a presence bit when training had video; then the neighbours: share present, top
//! and mean similarity, similarity-weighted action bits, similarity-weighted next-step speed and
//! course deltas (each relative to the neighbour's own last value) and the top neighbour's deltas.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};

use super::{experience_actions, PolicyError, PolicyExample};
use crate::parser::BDDX_ACTIONS;
use crate::view::{bddx_channels, ExperienceView, QueryView, BDDX_STEPS};

/// Indices into the 28-value control vector.
pub const LAST_SPEED: usize = BDDX_STEPS - 1;
pub const LAST_CURVATURE: usize = 2 * BDDX_STEPS - 1;
pub const LAST_ACCELERATION: usize = 3 * BDDX_STEPS - 1;
pub const LAST_COURSE: usize = 4 * BDDX_STEPS - 1;

/// Standardised features are clipped to +-this, so one wild input cannot dominate the MLP.
const CLIP: f32 = 8.0;
/// Mean speeds (m/s) under which the car counts as (nearly) standing for the course summaries.
const SLOW: [f32; 2] = [1.0, 3.0];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureMap {
    /// Observed predicate vocabulary (sorted) of the training queries; unseen names are ignored.
    pub predicates: Vec<String>,
    /// Action names of the neighbour vote: BDD-X's 16 and any other the training labels use.
    pub actions: Vec<String>,
    pub k: usize,
    /// 0 when no training query had video.
    pub video_dim: usize,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// The raw feature rows of `examples` (row-major, `dim` each) as `raw` appends them; a bad view
/// names its example.
pub(crate) fn raw_rows<E>(
    examples: &[E],
    dim: usize,
    mut raw: impl FnMut(&E, &mut Vec<f32>) -> Result<(), PolicyError>,
) -> Result<Vec<f32>, PolicyError> {
    let mut out = Vec::with_capacity(examples.len() * dim);
    for (index, e) in examples.iter().enumerate() {
        raw(e, &mut out).map_err(|err| match err {
            PolicyError::View(source) => PolicyError::Example { index, source },
            other => other,
        })?;
    }
    Ok(out)
}

/// Mean and standard deviation of each column of the row-major `raw` (`dim` columns). Bits too:
/// a rare predicate at 0/1 would be drowned by the z-scored columns.
pub(crate) fn column_stats(raw: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (raw.len() / dim.max(1)).max(1) as f64;
    let (mut mean, mut std) = (vec![0.0f32; dim], vec![1.0f32; dim]);
    for j in 0..dim {
        let col = raw.iter().skip(j).step_by(dim).map(|&v| f64::from(v));
        let m = col.clone().sum::<f64>() / n;
        let var = col.map(|v| (v - m) * (v - m)).sum::<f64>() / n;
        mean[j] = m as f32;
        // A constant feature maps to 0 instead of dividing by ~0.
        std[j] = if var.sqrt() > 1e-6 {
            var.sqrt() as f32
        } else {
            1.0
        };
    }
    (mean, std)
}

/// Rows standardised by [`column_stats`] and clipped to +-[`CLIP`].
pub(crate) fn standardise(raw: &[f32], mean: &[f32], std: &[f32]) -> Vec<f32> {
    raw.chunks_exact(mean.len().max(1))
        .flat_map(|row| {
            row.iter()
                .zip(mean)
                .zip(std)
                .map(|((v, m), s)| ((v - m) / s).clamp(-CLIP, CLIP))
        })
        .collect()
}

/// 28 values + 16 channel summaries + kinematic speed + 6 course summaries.
const CONTROL_BLOCK: usize = 4 * BDDX_STEPS + 16 + 1 + 6;

impl FeatureMap {
    pub fn dim(&self) -> usize {
        CONTROL_BLOCK
            + self.predicates.len()
            + if self.video_dim > 0 {
                self.video_dim + 1
            } else {
                0
            }
            + 3
            + self.actions.len()
            + 4
    }

    /// Vocabularies from the examples, then the standardisation over their raw features.
    pub(crate) fn fit(examples: &[PolicyExample], k: usize) -> Result<FeatureMap, PolicyError> {
        let predicates: BTreeSet<String> = examples
            .iter()
            .flat_map(|e| e.query.predicates.iter().cloned())
            .collect();
        let mut actions: Vec<String> = BDDX_ACTIONS.iter().map(|s| s.to_string()).collect();
        let extra: BTreeSet<String> = examples
            .iter()
            .flat_map(|e| e.retrieved.iter().take(k))
            .flat_map(|(n, _)| experience_actions(n))
            .filter(|a| !actions.contains(a))
            .collect();
        actions.extend(extra);
        let mut video_dim = 0;
        for (index, e) in examples.iter().enumerate() {
            if let Some(v) = &e.query.video {
                if video_dim == 0 {
                    video_dim = v.len();
                } else if v.len() != video_dim {
                    return Err(PolicyError::VideoDim {
                        index,
                        got: v.len(),
                        want: video_dim,
                    });
                }
            }
        }
        let mut map = FeatureMap {
            predicates: predicates.into_iter().collect(),
            actions,
            k: k.max(1),
            video_dim,
            mean: Vec::new(),
            std: Vec::new(),
        };
        let raw = map.raw_matrix(examples)?;
        (map.mean, map.std) = column_stats(&raw, map.dim());
        Ok(map)
    }

    /// Raw features of the examples, row-major.
    pub(crate) fn raw_matrix(&self, examples: &[PolicyExample]) -> Result<Vec<f32>, PolicyError> {
        raw_rows(examples, self.dim(), |e, out| {
            self.raw(&e.query, &e.retrieved, out)
        })
    }

    /// Raw features of one query.
    pub(crate) fn raw_row(
        &self,
        query: &QueryView,
        retrieved: &[(ExperienceView, f32)],
    ) -> Result<Vec<f32>, PolicyError> {
        let mut out = Vec::with_capacity(self.dim());
        self.raw(query, retrieved, &mut out)?;
        Ok(out)
    }

    /// The MLP's view of raw rows: standardised and clipped. (The ridge reads raw rows: the
    /// heading glitches it learns from are exactly the outliers clipping would flatten.)
    pub(crate) fn standardised(&self, raw: &[f32]) -> Vec<f32> {
        standardise(raw, &self.mean, &self.std)
    }

    fn raw(
        &self,
        query: &QueryView,
        retrieved: &[(ExperienceView, f32)],
        out: &mut Vec<f32>,
    ) -> Result<(), PolicyError> {
        let id = query.id.as_deref().unwrap_or("query");
        let channels = bddx_channels(id, &query.control)?;
        out.extend_from_slice(&query.control);
        for ch in channels {
            let n = ch.len() as f32;
            let mean = ch.iter().sum::<f32>() / n;
            let var = ch.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
            let last = ch[ch.len() - 1];
            out.extend_from_slice(&[last, last - ch[0], mean, var.sqrt()]);
        }
        let c = &query.control;
        out.push(c[LAST_SPEED] + 0.5 * c[LAST_ACCELERATION]);
        let course = channels[3];
        let sum: f32 = course.iter().sum();
        let mean_speed = channels[0].iter().sum::<f32>() / BDDX_STEPS as f32;
        out.extend_from_slice(&[
            sum,
            course[BDDX_STEPS - 3..].iter().sum(),
            course.iter().fold(0.0f32, |m, v| m.max(v.abs())),
            c[LAST_CURVATURE] * c[LAST_SPEED],
        ]);
        for slow in SLOW {
            out.push(if mean_speed < slow { sum } else { 0.0 });
        }
        let held: BTreeSet<&str> = query.predicates.iter().map(String::as_str).collect();
        out.extend(
            self.predicates
                .iter()
                .map(|p| f32::from(u8::from(held.contains(p.as_str())))),
        );
        if self.video_dim > 0 {
            match &query.video {
                Some(v) if v.len() == self.video_dim => {
                    out.extend_from_slice(v);
                    out.push(1.0);
                }
                Some(v) => {
                    return Err(PolicyError::VideoDim {
                        index: 0,
                        got: v.len(),
                        want: self.video_dim,
                    })
                }
                None => out.extend(std::iter::repeat_n(0.0, self.video_dim + 1)),
            }
        }
        self.neighbours(retrieved, out)
    }

    fn neighbours(
        &self,
        retrieved: &[(ExperienceView, f32)],
        out: &mut Vec<f32>,
    ) -> Result<(), PolicyError> {
        let used = &retrieved[..retrieved.len().min(self.k)];
        let mut deltas = Vec::with_capacity(used.len());
        for (e, _) in used {
            let ch = bddx_channels(&e.id, &e.control)?;
            deltas.push((
                e.next_speed - ch[0][BDDX_STEPS - 1],
                e.next_course - ch[3][BDDX_STEPS - 1],
            ));
        }
        let total: f32 = used.iter().map(|(_, s)| s.max(0.0)).sum();
        let weight = |s: f32| {
            if total > 0.0 {
                s.max(0.0) / total
            } else {
                1.0 / used.len().max(1) as f32
            }
        };
        let sims: Vec<f32> = used.iter().map(|(_, s)| *s).collect();
        out.push(used.len() as f32 / self.k as f32);
        out.push(sims.first().copied().unwrap_or(0.0));
        out.push(sims.iter().sum::<f32>() / sims.len().max(1) as f32);
        let mut votes = vec![0.0f32; self.actions.len()];
        let (mut speed, mut course) = (0.0f32, 0.0f32);
        for ((e, s), (ds, dc)) in used.iter().zip(&deltas) {
            let w = weight(*s);
            for a in experience_actions(e) {
                if let Some(i) = self.actions.iter().position(|x| *x == a) {
                    votes[i] += w;
                }
            }
            speed += w * ds;
            course += w * dc;
        }
        out.extend_from_slice(&votes);
        let top = deltas.first().copied().unwrap_or((0.0, 0.0));
        out.extend_from_slice(&[speed, course, top.0, top.1]);
        Ok(())
    }
}
