//! Pre-training the predicate projector on rows that have predicates and action labels but no
//! control history or text (BDD-X's `train_predicates.csv`: 16,390 rows, 8x the experiences).
//! The tower learns which predicate patterns go with which actions before the ranking loss
//! starts; the throwaway head is dropped afterwards, so nothing label-shaped reaches `embed`.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};

use rand::prelude::*;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::config::ProjectorConfig;
use crate::error::EmbedError;
use crate::model::{l2_normalise, Mlp};

/// Cosine-softmax temperature of the throwaway head.
const HEAD_TAU: f64 = 0.1;
const BATCH: usize = 256;

/// Extra rows for pre-training: `labels.len() x dim` predicate bits (schema order) and the action
/// label set of each row.
#[derive(Clone, Copy, Debug)]
pub struct PredicateRows<'a> {
    pub predicates: &'a [f32],
    pub labels: &'a [BTreeSet<String>],
}

impl PredicateRows<'_> {
    pub(crate) fn validate(&self, dim: usize) -> Result<(), EmbedError> {
        let n = self.labels.len();
        if n < BATCH || self.predicates.len() != n * dim {
            return Err(EmbedError::Config(format!(
                "predicate pre-training needs >= {BATCH} rows of {dim} bits; got {n} labels and {} values",
                self.predicates.len()
            )));
        }
        if let Some(i) = self.predicates.iter().position(|v| !v.is_finite()) {
            return Err(EmbedError::NonFinite {
                field: "pre-training predicates",
                row: i / dim,
                col: i % dim,
            });
        }
        Ok(())
    }
}

/// `epochs` passes of cross-entropy over label sets through `tower` and a cosine head.
pub(crate) fn pretrain_tower(
    tower: &Mlp,
    rows: &PredicateRows,
    pcfg: &ProjectorConfig,
    epochs: usize,
    rng: &mut Xoshiro256PlusPlus,
    cancel: &AtomicBool,
) -> Result<f32, EmbedError> {
    let (dim, hidden, dropout) = (pcfg.predicate_dim, pcfg.hidden, pcfg.dropout);
    let dev = Device::Cpu;
    let mut ids: BTreeMap<&BTreeSet<String>, u32> = BTreeMap::new();
    let y: Vec<u32> = rows
        .labels
        .iter()
        .map(|l| {
            let next = ids.len() as u32;
            *ids.entry(l).or_insert(next)
        })
        .collect();
    let std = (1.0 / hidden as f32).sqrt();
    let head: Vec<f32> = (0..ids.len() * hidden)
        .map(|_| rng.sample::<f32, _>(StandardNormal) * std)
        .collect();
    let head = Var::from_tensor(&Tensor::from_vec(head, (ids.len(), hidden), &dev)?)?;
    let mut vars = tower.vars();
    vars.push(head.clone());
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: 1e-3,
            weight_decay: 0.0,
            ..ParamsAdamW::default()
        },
    )?;
    let n = y.len();
    let x = Tensor::from_slice(rows.predicates, (n, dim), &dev)?;
    let mut order: Vec<usize> = (0..n).collect();
    let mut last = f32::NAN;
    for epoch in 0..epochs {
        order.shuffle(rng);
        let mut sum = 0f64;
        for idx in order.chunks_exact(BATCH) {
            if cancel.load(Ordering::Relaxed) {
                return Err(EmbedError::Cancelled { epochs_done: 0 });
            }
            let ix = Tensor::from_vec(idx.iter().map(|&i| i as u32).collect(), idx.len(), &dev)?;
            let yb = Tensor::from_vec(idx.iter().map(|&i| y[i]).collect(), idx.len(), &dev)?;
            let mut drop = (dropout > 0.0).then_some((dropout, &mut *rng));
            let z = l2_normalise(&tower.forward(&x.index_select(&ix, 0)?, &mut drop)?)?;
            let w = l2_normalise(head.as_tensor())?;
            let logits = (z.matmul(&w.t()?)? / HEAD_TAU)?;
            let loss = candle_nn::loss::cross_entropy(&logits, &yb)?;
            sum += loss.to_scalar::<f32>()? as f64;
            opt.backward_step(&loss)?;
        }
        last = (sum / (n / BATCH) as f64) as f32;
        if !last.is_finite() {
            return Err(EmbedError::Diverged {
                epoch: epoch + 1,
                loss: last,
            });
        }
        tracing::debug!(epoch, loss = last, "predicate pre-training epoch");
    }
    Ok(last)
}
