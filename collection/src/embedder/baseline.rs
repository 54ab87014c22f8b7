//! The documented baseline embedder: standardised, L2-normalised, weighted modality blocks (see
//! the parent module's docs for the formula).

use serde::{Deserialize, Serialize};

use safeauto_storage::{RowRef, Schema, State};

use super::{row_vectors, EmbedError, EmbedInput, Embedder, EmbedderSpec};

/// Per-feature standardisation statistics of one block.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Standardizer {
    pub mean: Vec<f32>,
    /// Inverse standard deviation; 0 for constant features.
    pub inv_std: Vec<f32>,
}

impl Standardizer {
    fn fit<'a>(dim: usize, rows: impl Iterator<Item = &'a [f32]>) -> Standardizer {
        let mut n = 0f64;
        let mut sum = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for r in rows {
            n += 1.0;
            for (i, &x) in r.iter().enumerate().take(dim) {
                sum[i] += x as f64;
                sq[i] += (x as f64) * (x as f64);
            }
        }
        let mut mean = vec![0f32; dim];
        let mut inv_std = vec![0f32; dim];
        if n > 0.0 {
            for i in 0..dim {
                let m = sum[i] / n;
                let var = (sq[i] / n - m * m).max(0.0);
                mean[i] = m as f32;
                inv_std[i] = if var > 1e-12 {
                    (1.0 / var.sqrt()) as f32
                } else {
                    0.0
                };
            }
        }
        Standardizer { mean, inv_std }
    }

    /// Standardise and L2-normalise into `out`; returns false if the result is all zeros.
    fn apply(&self, x: &[f32], out: &mut [f32]) -> bool {
        let mut norm = 0f32;
        for i in 0..out.len() {
            let z = (x[i] - self.mean[i]) * self.inv_std[i];
            out[i] = z;
            norm += z * z;
        }
        if norm <= 1e-24 {
            out.iter_mut().for_each(|v| *v = 0.0);
            return false;
        }
        let inv = 1.0 / norm.sqrt();
        out.iter_mut().for_each(|v| *v *= inv);
        true
    }
}

/// The documented baseline embedder (see the module docs).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Baseline {
    /// (name, dim, weight, position in the schema's modality order) of every modality at least
    /// one fitted row had: a modality the collection never carries (video in bddx-real) takes no
    /// space in the unified vector.
    pub modalities: Vec<(String, usize, f32, usize)>,
    /// Number of modalities in the schema (the length of `EmbedInput::vectors`).
    pub schema_modalities: usize,
    pub predicate_weight: f32,
    pub num_predicates: usize,
    pub blocks: Vec<Standardizer>,
    pub predicates: Standardizer,
    /// Live rows the statistics were fitted on.
    pub fitted_rows: usize,
}

fn bits_to_f32(bits: &[u64], n: usize, out: &mut Vec<f32>) {
    out.clear();
    out.extend((0..n).map(|i| {
        if bits.get(i / 64).is_some_and(|w| w & (1 << (i % 64)) != 0) {
            1.0
        } else {
            0.0
        }
    }));
}

impl Baseline {
    /// Fit the statistics on rows (`vectors` in schema modality order).
    pub fn fit(schema: &Schema, rows: &[EmbedInput<'_>]) -> Baseline {
        let present = |mi: usize| {
            rows.iter()
                .any(|r| r.vectors.get(mi).copied().flatten().is_some())
        };
        let modalities: Vec<(String, usize, f32, usize)> = schema
            .modalities
            .iter()
            .enumerate()
            .filter(|(mi, _)| present(*mi))
            .map(|(mi, (n, m))| (n.clone(), m.dim, schema.weight_of(n), mi))
            .collect();
        let blocks = modalities
            .iter()
            .map(|(_, dim, _, mi)| {
                Standardizer::fit(
                    *dim,
                    rows.iter()
                        .filter_map(|r| r.vectors.get(*mi).copied().flatten()),
                )
            })
            .collect();
        let p = schema.predicates.len();
        let pred_rows: Vec<Vec<f32>> = rows
            .iter()
            .filter_map(|r| r.predicates)
            .map(|b| {
                let mut v = Vec::new();
                bits_to_f32(b, p, &mut v);
                v
            })
            .collect();
        let predicates = Standardizer::fit(p, pred_rows.iter().map(Vec::as_slice));
        Baseline {
            modalities,
            schema_modalities: schema.modalities.len(),
            predicate_weight: schema.weights.predicates,
            num_predicates: p,
            blocks,
            predicates,
            fitted_rows: rows.len(),
        }
    }
}

impl Embedder for Baseline {
    fn name(&self) -> String {
        "baseline".into()
    }

    fn dim(&self) -> usize {
        self.modalities.iter().map(|m| m.1).sum::<usize>() + self.num_predicates
    }

    fn spec(&self) -> EmbedderSpec {
        EmbedderSpec::Baseline {
            baseline: self.clone(),
        }
    }

    fn embed_into(&self, rows: &[EmbedInput<'_>], out: &mut Vec<f32>) -> Result<(), EmbedError> {
        let d = self.dim();
        let start = out.len();
        out.resize(start + rows.len() * d, 0.0);
        let mut pred = Vec::new();
        for (ri, r) in rows.iter().enumerate() {
            if r.vectors.len() != self.schema_modalities {
                return Err(EmbedError::Arity {
                    expected: self.schema_modalities,
                    got: r.vectors.len(),
                });
            }
            let row = &mut out[start + ri * d..start + (ri + 1) * d];
            let mut offset = 0;
            let mut weights = Vec::with_capacity(self.modalities.len() + 1);
            for (bi, (_, dim, w, mi)) in self.modalities.iter().enumerate() {
                if let Some(x) = r.vectors[*mi] {
                    self.blocks[bi].apply(x, &mut row[offset..offset + dim]);
                    weights.push((offset, *dim, *w));
                }
                offset += dim;
            }
            if let Some(bits) = r.predicates {
                bits_to_f32(bits, self.num_predicates, &mut pred);
                self.predicates
                    .apply(&pred, &mut row[offset..offset + self.num_predicates]);
                weights.push((offset, self.num_predicates, self.predicate_weight));
            }
            let total: f32 = weights.iter().map(|w| w.2).sum();
            if total <= 0.0 {
                row.iter_mut().for_each(|v| *v = 0.0);
                continue;
            }
            for (off, dim, w) in weights {
                let s = (w / total).sqrt();
                row[off..off + dim].iter_mut().for_each(|v| *v *= s);
            }
            // Blocks that standardised to zero leave the row short of unit length: renormalise.
            let norm: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm > 1e-12 {
                row.iter_mut().for_each(|v| *v /= norm);
            }
        }
        Ok(())
    }
}

impl Baseline {
    /// Fit the statistics on every live row of a collection.
    pub fn fit_live(schema: &Schema, s: &State) -> Baseline {
        type RowInputs<'a> = (Vec<Option<&'a [f32]>>, &'a [u64]);
        let rows: Vec<RowInputs<'_>> = s
            .live()
            .map(|(_, r)| {
                let preds = match &r {
                    RowRef::Seg(seg, i) => seg.predicates(*i),
                    RowRef::Mem(e, _) => e.predicates.as_slice(),
                };
                (row_vectors(schema, &r), preds)
            })
            .collect();
        let inputs: Vec<EmbedInput> = rows
            .iter()
            .map(|(v, p)| EmbedInput {
                vectors: v,
                predicates: Some(p),
            })
            .collect();
        Baseline::fit(schema, &inputs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schema() -> Schema {
        Schema::from_value(serde_json::json!({
            "name": "t",
            "modalities": {"control": {"dim": 2, "required": true}, "video": {"dim": 3}},
            "predicates": ["A", "B"],
        }))
        .unwrap()
    }

    #[test]
    fn cosine_is_the_weighted_mean_of_modality_cosines() {
        let s = schema();
        let rows_data = [
            ([1.0f32, 2.0], [1.0f32, 0.0, 0.0], 1u64),
            ([3.0, 1.0], [0.0, 1.0, 0.0], 2),
            ([2.0, 5.0], [0.0, 0.0, 1.0], 3),
            ([0.0, 0.0], [1.0, 1.0, 0.0], 0),
        ];
        let vecs: Vec<[Option<&[f32]>; 2]> = rows_data
            .iter()
            .map(|r| [Some(&r.0[..]), Some(&r.1[..])])
            .collect();
        let bits: Vec<[u64; 1]> = rows_data.iter().map(|r| [r.2]).collect();
        let inputs: Vec<EmbedInput> = vecs
            .iter()
            .zip(&bits)
            .map(|(v, b)| EmbedInput {
                vectors: v,
                predicates: Some(b),
            })
            .collect();
        let b = Baseline::fit(&s, &inputs);
        assert_eq!(b.dim(), 2 + 3 + 2);
        let mut out = Vec::new();
        b.embed_into(&inputs, &mut out).unwrap();
        let d = b.dim();
        let row = |i: usize| &out[i * d..(i + 1) * d];
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        for i in 0..4 {
            assert!(
                (dot(row(i), row(i)) - 1.0).abs() < 1e-5,
                "row {i} is not unit length"
            );
        }
        // Recompute the cosine of rows 0 and 1 per block by hand.
        let block = |i: usize, a: usize, len: usize| -> Vec<f32> {
            let v = &row(i)[a..a + len];
            let n = dot(v, v).sqrt();
            v.iter().map(|x| x / n).collect()
        };
        let (c_ctl, c_vid, c_pred) = (
            dot(&block(0, 0, 2), &block(1, 0, 2)),
            dot(&block(0, 2, 3), &block(1, 2, 3)),
            dot(&block(0, 5, 2), &block(1, 5, 2)),
        );
        let expect = 0.4 * c_ctl + 0.4 * c_vid + 0.2 * c_pred;
        assert!((dot(row(0), row(1)) - expect).abs() < 1e-5);
    }

    #[test]
    fn a_missing_modality_renormalises_the_weights() {
        let s = schema();
        let ctl = [1.0f32, 2.0];
        let ctl2 = [2.0f32, 1.0];
        let v: [Option<&[f32]>; 2] = [Some(&ctl), None];
        let v2: [Option<&[f32]>; 2] = [Some(&ctl2), None];
        let rows = [
            EmbedInput {
                vectors: &v,
                predicates: None,
            },
            EmbedInput {
                vectors: &v2,
                predicates: None,
            },
        ];
        let b = Baseline::fit(&s, &rows);
        let mut out = Vec::new();
        b.embed_into(&rows, &mut out).unwrap();
        let n: f32 = out[..b.dim()].iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-5);
        assert!(
            out[2..b.dim()].iter().all(|&x| x == 0.0),
            "absent video/predicates stay zero"
        );
    }
}
