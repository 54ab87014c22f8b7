//! Retrieval quality of an embedding, measured against hidden texts and labels:
//! `act@1` (top-1 neighbour's action-label set equals the query's), `sim@k` (mean text cosine of
//! the k neighbours), and `gain@k = (sim@k - random) / (oracle@k - random)`, where `random` is the
//! mean query-to-database text cosine and `oracle@k` retrieves by the query's own text.

use std::cmp::Ordering;
use std::collections::BTreeSet;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::EmbedError;

/// One side (queries or database): `n` rows of embeddings, text embeddings and label sets.
#[derive(Clone, Copy, Debug)]
pub struct EvalSet<'a> {
    /// `n x dim` unit-norm embeddings under test.
    pub emb: &'a [f32],
    /// `n x text_dim` unit-norm text embeddings (hidden from retrieval).
    pub text: &'a [f32],
    /// Ground-truth label sets (hidden from retrieval).
    pub labels: &'a [BTreeSet<String>],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QualityAtK {
    pub k: usize,
    pub sim: f64,
    pub oracle: f64,
    pub gain: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QualityReport {
    /// Queries evaluated.
    pub n: usize,
    pub db: usize,
    pub act_at_1: f64,
    pub random: f64,
    /// One entry per k = 1..=K.
    pub at: Vec<QualityAtK>,
}

impl QualityReport {
    pub fn at_k(&self, k: usize) -> Option<&QualityAtK> {
        self.at.iter().find(|a| a.k == k)
    }
}

/// Eight independent accumulators so the compiler vectorises (a plain float `sum` may not be
/// reordered); dense TF-IDF texts have thousands of dimensions.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The `k` best database rows by `score`, highest first, ties to the lower index.
fn top_k(scores: &[(usize, f32)], k: usize) -> Vec<usize> {
    let mut s = scores.to_vec();
    let cmp = |a: &(usize, f32), b: &(usize, f32)| {
        b.1.partial_cmp(&a.1)
            .unwrap_or(Ordering::Equal)
            .then(a.0.cmp(&b.0))
    };
    if s.len() > k {
        s.select_nth_unstable_by(k - 1, cmp);
        s.truncate(k);
    }
    s.sort_by(cmp);
    s.into_iter().map(|(i, _)| i).collect()
}

/// One query's outcome: top-1 label hit, mean text cosine to the database, and the running mean
/// text cosine of its first 1..=k neighbours by embedding and by text (oracle).
struct PerQuery {
    act: f64,
    random: f64,
    sim: Vec<f64>,
    oracle: Vec<f64>,
}

fn dims(field: &'static str, s: &EvalSet, dim: usize) -> Result<usize, EmbedError> {
    let n = s.labels.len();
    if n == 0 {
        return Err(EmbedError::TooFewRows { n, min: 1 });
    }
    if s.emb.len() != n * dim {
        return Err(EmbedError::Shape {
            field,
            rows: n,
            dim,
            expected: n * dim,
            got: s.emb.len(),
        });
    }
    if s.text.is_empty() || !s.text.len().is_multiple_of(n) {
        return Err(EmbedError::Shape {
            field: "text embeddings",
            rows: n,
            dim: s.text.len() / n,
            expected: n * (s.text.len() / n).max(1),
            got: s.text.len(),
        });
    }
    Ok(s.text.len() / n)
}

/// Evaluates top-`k` retrieval of `query` rows in `db` by `dim`-dimensional embeddings;
/// `exclude(q, d)` removes pairs from every ranking and from `random` (e.g. the same source video).
pub fn evaluate(
    query: &EvalSet,
    db: &EvalSet,
    dim: usize,
    k: usize,
    exclude: &(dyn Fn(usize, usize) -> bool + Sync),
) -> Result<QualityReport, EmbedError> {
    evaluate_pool(query, db, dim, k, exclude, &|_, _| true)
}

/// [`evaluate`] where the embedding may only rank database rows with `pool(q, d)`; `random` and
/// the oracle still see every non-excluded row, so gains stay comparable. Rows outside the pool
/// fill the ranking only when the pool has fewer than `k`.
fn evaluate_pool(
    query: &EvalSet,
    db: &EvalSet,
    dim: usize,
    k: usize,
    exclude: &(dyn Fn(usize, usize) -> bool + Sync),
    pool: &(dyn Fn(usize, usize) -> bool + Sync),
) -> Result<QualityReport, EmbedError> {
    if k == 0 {
        return Err(EmbedError::Config("k must be >= 1".into()));
    }
    let td = dims("query embeddings", query, dim)?;
    if dims("database embeddings", db, dim)? != td {
        return Err(EmbedError::Config(format!(
            "query text dimension {td} differs from the database's {}",
            db.text.len() / db.labels.len()
        )));
    }
    let nq = query.labels.len();
    let nd = db.labels.len();
    let per: Vec<PerQuery> = (0..nq)
        .into_par_iter()
        .map(|q| {
            let qe = &query.emb[q * dim..(q + 1) * dim];
            let qt = &query.text[q * td..(q + 1) * td];
            let cand: Vec<usize> = (0..nd).filter(|&d| !exclude(q, d)).collect();
            if cand.len() < k {
                return Err(EmbedError::Config(format!(
                    "query {q} has only {} database rows left after exclusion, fewer than k = {k}",
                    cand.len()
                )));
            }
            let tsim: Vec<(usize, f32)> = cand
                .iter()
                .map(|&d| (d, dot(qt, &db.text[d * td..(d + 1) * td])))
                .collect();
            let pooled = cand.iter().filter(|&&d| pool(q, d)).count();
            let esim: Vec<(usize, f32)> = cand
                .iter()
                .map(|&d| {
                    let s = dot(qe, &db.emb[d * dim..(d + 1) * dim]);
                    // Out-of-pool rows rank below every pooled row (cosines are >= -1).
                    (
                        d,
                        if pooled >= k && !pool(q, d) {
                            s - 4.0
                        } else {
                            s
                        },
                    )
                })
                .collect();
            let text_of = |d: usize| dot(qt, &db.text[d * td..(d + 1) * td]) as f64;
            let cum = |ids: Vec<usize>| -> Vec<f64> {
                let mut acc = 0.0;
                ids.iter()
                    .enumerate()
                    .map(|(i, &d)| {
                        acc += text_of(d);
                        acc / (i + 1) as f64
                    })
                    .collect()
            };
            let hits = top_k(&esim, k);
            let act = (db.labels[hits[0]] == query.labels[q]) as u8 as f64;
            let random = tsim.iter().map(|x| x.1 as f64).sum::<f64>() / tsim.len() as f64;
            Ok(PerQuery {
                act,
                random,
                sim: cum(hits),
                oracle: cum(top_k(&tsim, k)),
            })
        })
        .collect::<Result<_, _>>()?;
    let mean = |f: &dyn Fn(&PerQuery) -> f64| per.iter().map(f).sum::<f64>() / nq as f64;
    let random = mean(&|p| p.random);
    let at = (0..k)
        .map(|i| {
            let sim = mean(&|p| p.sim[i]);
            let oracle = mean(&|p| p.oracle[i]);
            QualityAtK {
                k: i + 1,
                sim,
                oracle,
                gain: (sim - random) / (oracle - random),
            }
        })
        .collect();
    Ok(QualityReport {
        n: nq,
        db: nd,
        act_at_1: mean(&|p| p.act),
        random,
        at,
    })
}

/// References that read the hidden labels, to tell how far any retrieval on these inputs could
/// go; they are yardsticks, never methods.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelOracle {
    /// Fraction of queries whose exact label set occurs in the database: the act@1 of both
    /// references below.
    pub covered: f64,
    /// gain@1 when the top-1 is a uniformly random database row with the query's label set.
    pub gain_same_set_random: f64,
    /// gain@1 when the top-1 is the nearest row by the given embedding among those with the
    /// query's label set (the whole database when none has it).
    pub gain_same_set_nearest: f64,
}

/// Computes [`LabelOracle`] for `k = 1`, with the same `random` and oracle as [`evaluate`].
pub fn label_oracle(
    query: &EvalSet,
    db: &EvalSet,
    dim: usize,
    exclude: &(dyn Fn(usize, usize) -> bool + Sync),
) -> Result<LabelOracle, EmbedError> {
    let same = |q: usize, d: usize| query.labels[q] == db.labels[d];
    let nearest = evaluate_pool(query, db, dim, 1, exclude, &same)?;
    let td = query.text.len() / query.labels.len();
    let nd = db.labels.len();
    let per: Vec<Option<f64>> = (0..query.labels.len())
        .into_par_iter()
        .map(|q| {
            let qt = &query.text[q * td..(q + 1) * td];
            let (sum, n) = (0..nd)
                .filter(|&d| !exclude(q, d) && same(q, d))
                .fold((0f64, 0usize), |(s, n), d| {
                    (s + dot(qt, &db.text[d * td..(d + 1) * td]) as f64, n + 1)
                });
            (n > 0).then(|| sum / n as f64)
        })
        .collect();
    let nq = per.len() as f64;
    let covered = per.iter().filter(|p| p.is_some()).count() as f64 / nq;
    // A query with no same-set row contributes `random` (gain 0): no label can help it.
    let sim = per.iter().map(|p| p.unwrap_or(nearest.random)).sum::<f64>() / nq;
    let at1 = &nearest.at[0];
    Ok(LabelOracle {
        covered,
        gain_same_set_random: (sim - nearest.random) / (at1.oracle - nearest.random),
        gain_same_set_nearest: at1.gain,
    })
}
