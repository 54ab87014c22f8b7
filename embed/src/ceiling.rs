//! How well could any retrieval on these inputs do? The top-1 neighbour's label set is a function
//! of the query's inputs, so retrieval's act@1 is the accuracy of some classifier of label sets.
//! A classifier trained directly for that job on the same inputs therefore estimates the ceiling
//! of act@1 (an estimate, not a bound: a better classifier may exist). Labels are its training
//! targets, as they are for label-shaped projector targets; its inputs are the query's inputs only.

use std::collections::{BTreeMap, BTreeSet};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use serde::{Deserialize, Serialize};

use rand::prelude::*;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::config::{ControlFeatures, ControlNorm, ProjectorConfig};
use crate::error::EmbedError;
use crate::features::{control_feature_dim, control_features, ControlStats};
use crate::inputs::Inputs;
use crate::model::dropout_mask;

/// A small MLP classifier over the distinct label sets of the training rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassifierConfig {
    pub epochs: usize,
    pub batch_size: usize,
    pub hidden: usize,
    pub dropout: f32,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
}

impl Default for ClassifierConfig {
    /// Chosen on the bddx-real dev set (so the estimate is, if anything, optimistic).
    fn default() -> Self {
        ClassifierConfig {
            epochs: 50,
            batch_size: 128,
            hidden: 256,
            dropout: 0.2,
            lr: 1e-3,
            weight_decay: 1e-4,
            seed: 0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassifierReport {
    /// Distinct label sets in the training rows (the classes).
    pub classes: usize,
    pub train_accuracy: f64,
    /// Exact label-set accuracy on the queries: the act@1 estimate ceiling.
    pub query_accuracy: f64,
    /// act@1 of always answering the most common training label set.
    pub majority_accuracy: f64,
}

/// The classifier always sees the kinematic summaries, z-scored, whatever the projector uses.
fn kinematic(pcfg: &ProjectorConfig) -> ProjectorConfig {
    ProjectorConfig {
        control_features: ControlFeatures::Kinematic,
        control_norm: ControlNorm::Standardise,
        ..pcfg.clone()
    }
}

/// Classifier inputs: the control history with kinematic summaries, z-scored with `stats`, then
/// the predicate bits. Absent modalities are zeros.
pub fn classifier_features(pcfg: &ProjectorConfig, stats: &ControlStats, x: &Inputs) -> Vec<f32> {
    let cfg = kinematic(pcfg);
    let cd = control_feature_dim(&cfg);
    let mut control = match &x.control {
        Some(c) => control_features(&cfg, &c.values, x.n),
        None => vec![0.0; x.n * cd],
    };
    stats.apply(&mut control);
    let mut out = Vec::with_capacity(x.n * (cd + pcfg.predicate_dim));
    for r in 0..x.n {
        let present = x.control.as_ref().is_some_and(|c| c.is_present(r));
        let row = &control[r * cd..(r + 1) * cd];
        out.extend(row.iter().map(|&v| if present { v } else { 0.0 }));
        match &x.predicates {
            Some(p) if p.is_present(r) => out
                .extend_from_slice(&p.values[r * pcfg.predicate_dim..(r + 1) * pcfg.predicate_dim]),
            _ => out.extend(std::iter::repeat_n(0.0, pcfg.predicate_dim)),
        }
    }
    out
}

/// Fits the control statistics [`classifier_features`] needs on `train`.
pub fn classifier_stats(pcfg: &ProjectorConfig, train: &Inputs) -> ControlStats {
    let cfg = kinematic(pcfg);
    let dim = control_feature_dim(&cfg);
    let (feats, present) = match &train.control {
        Some(c) => (
            control_features(&cfg, &c.values, train.n),
            c.present.clone(),
        ),
        None => (vec![0.0; train.n * dim], vec![false; train.n]),
    };
    ControlStats::fit(cfg.control_norm, &feats, dim, &present)
}

struct Layer {
    w: Var,
    b: Var,
}

fn layer(
    i: usize,
    o: usize,
    rng: &mut Xoshiro256PlusPlus,
    dev: &Device,
) -> Result<Layer, EmbedError> {
    let std = (2.0 / i as f32).sqrt();
    let w: Vec<f32> = (0..o * i)
        .map(|_| rng.sample::<f32, _>(StandardNormal) * std)
        .collect();
    Ok(Layer {
        w: Var::from_tensor(&Tensor::from_vec(w, (o, i), dev)?)?,
        b: Var::zeros(o, DType::F32, dev)?,
    })
}

fn forward(
    layers: &[Layer],
    x: &Tensor,
    dropout: Option<(f32, &mut Xoshiro256PlusPlus)>,
) -> Result<Tensor, EmbedError> {
    let mut drop = dropout;
    let mut h = x.clone();
    for (l, Layer { w, b }) in layers.iter().enumerate() {
        h = h
            .matmul(&w.as_tensor().t()?)?
            .broadcast_add(b.as_tensor())?;
        if l + 1 < layers.len() {
            h = h.relu()?;
            if let Some((p, rng)) = drop.as_mut() {
                let (r, c) = h.dims2()?;
                let mut mask = vec![0f32; r * c];
                dropout_mask(*p, rng, &mut mask);
                h = h.mul(&Tensor::from_vec(mask, (r, c), h.device())?)?;
            }
        }
    }
    Ok(h)
}

fn accuracy(logits: &Tensor, want: &[Option<u32>]) -> Result<f64, EmbedError> {
    let got = logits.argmax(1)?.to_vec1::<u32>()?;
    let hits = got
        .iter()
        .zip(want)
        .filter(|(g, w)| Some(**g) == **w)
        .count();
    Ok(hits as f64 / want.len().max(1) as f64)
}

/// Trains a label-set classifier on `train_x` (`n x dim`) and reports its exact-set accuracy on
/// `query_x`. A query label set never seen in training counts as a miss.
pub fn label_classifier(
    train_x: &[f32],
    train_labels: &[BTreeSet<String>],
    query_x: &[f32],
    query_labels: &[BTreeSet<String>],
    dim: usize,
    cfg: &ClassifierConfig,
) -> Result<ClassifierReport, EmbedError> {
    let n = train_labels.len();
    if n < 2 || dim == 0 || train_x.len() != n * dim || query_x.len() != query_labels.len() * dim {
        return Err(EmbedError::Config(format!(
            "classifier inputs: {n} training rows, dim {dim}, {} training and {} query values",
            train_x.len(),
            query_x.len()
        )));
    }
    if cfg.epochs == 0
        || cfg.batch_size == 0
        || cfg.hidden == 0
        || !(0.0..1.0).contains(&cfg.dropout)
    {
        return Err(EmbedError::Config(
            "classifier: epochs, batch_size, hidden must be > 0 and dropout in [0, 1)".into(),
        ));
    }
    let mut ids: BTreeMap<&BTreeSet<String>, u32> = BTreeMap::new();
    let mut counts: BTreeMap<u32, usize> = BTreeMap::new();
    let y: Vec<u32> = train_labels
        .iter()
        .map(|l| {
            let next = ids.len() as u32;
            let id = *ids.entry(l).or_insert(next);
            *counts.entry(id).or_default() += 1;
            id
        })
        .collect();
    let classes = ids.len();
    let qy: Vec<Option<u32>> = query_labels.iter().map(|l| ids.get(l).copied()).collect();
    let majority = counts
        .iter()
        .max_by_key(|(id, c)| (**c, std::cmp::Reverse(**id)))
        .map(|(id, _)| *id);
    let majority_accuracy =
        qy.iter().filter(|w| **w == majority).count() as f64 / qy.len().max(1) as f64;

    let dev = Device::Cpu;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(cfg.seed);
    let layers = vec![
        layer(dim, cfg.hidden, &mut rng, &dev)?,
        layer(cfg.hidden, cfg.hidden, &mut rng, &dev)?,
        layer(cfg.hidden, classes, &mut rng, &dev)?,
    ];
    let vars: Vec<Var> = layers
        .iter()
        .flat_map(|l| [l.w.clone(), l.b.clone()])
        .collect();
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: cfg.lr,
            weight_decay: cfg.weight_decay,
            ..ParamsAdamW::default()
        },
    )?;
    let xt = Tensor::from_slice(train_x, (n, dim), &dev)?;
    let mut order: Vec<usize> = (0..n).collect();
    for _ in 0..cfg.epochs {
        order.shuffle(&mut rng);
        for idx in order.chunks(cfg.batch_size) {
            let ix = Tensor::from_vec(
                idx.iter().map(|&i| i as u32).collect::<Vec<_>>(),
                idx.len(),
                &dev,
            )?;
            let yb = Tensor::from_vec(
                idx.iter().map(|&i| y[i]).collect::<Vec<_>>(),
                idx.len(),
                &dev,
            )?;
            let drop = (cfg.dropout > 0.0).then_some((cfg.dropout, &mut rng));
            let logits = forward(&layers, &xt.index_select(&ix, 0)?, drop)?;
            let loss = candle_nn::loss::cross_entropy(&logits, &yb)?;
            opt.backward_step(&loss)?;
        }
    }
    let train_accuracy = accuracy(
        &forward(&layers, &xt, None)?,
        &y.iter().map(|&v| Some(v)).collect::<Vec<_>>(),
    )?;
    let qt = Tensor::from_slice(query_x, (query_labels.len(), dim), &dev)?;
    Ok(ClassifierReport {
        classes,
        train_accuracy,
        query_accuracy: accuracy(&forward(&layers, &qt, None)?, &qy)?,
        majority_accuracy,
    })
}
