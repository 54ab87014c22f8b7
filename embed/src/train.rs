//! Training: the paper's KL ranking objective with Adam, seeded, cancellable, with progress.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use rand::prelude::*;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::config::{Backend, ProjectorConfig, TrainConfig};
use crate::error::EmbedError;
use crate::features::{control_feature_dim, control_features, ControlStats};
use crate::format::{ProjectorMeta, TrainSummary};
use crate::fused::{matmul, Adam, FusedNet};
use crate::inputs::Inputs;
use crate::loss::{kl_rows, softmax_rows_into, symmetrise_into};
use crate::model::Net;
use crate::pretrain::{pretrain_tower, PredicateRows};
use crate::projector::{Prepared, Projector};

/// Fewer rows than this make a similarity distribution too coarse to learn from.
pub const MIN_ROWS: usize = 8;

/// What the fused embedding should reproduce.
#[derive(Clone, Copy, Debug)]
pub struct TrainTargets<'a> {
    /// `n x dim` unit-norm text embeddings, row-major (see [`crate::stack_rows`]).
    pub text: &'a [f32],
    /// Name of the encoder that made them, recorded in the model.
    pub text_encoder: &'a str,
    /// Ground-truth label sets per row; read only when `TrainConfig::label_weight > 0`, and only
    /// to shape the training target.
    pub labels: Option<&'a [BTreeSet<String>]>,
    /// Rows for pre-training the predicate projector; read only when
    /// `TrainConfig::pretrain_predicate_epochs > 0`.
    pub predicate_rows: Option<PredicateRows<'a>>,
}

/// Reported after every epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochProgress {
    pub epoch: usize,
    pub epochs: usize,
    /// Mean batch loss of the epoch.
    pub loss: f32,
    pub examples_per_s: f64,
}

fn validate_targets(n: usize, t: &TrainTargets) -> Result<usize, EmbedError> {
    if t.text.is_empty() {
        return Err(EmbedError::NoText(
            "the text embedding matrix is empty".into(),
        ));
    }
    if !t.text.len().is_multiple_of(n) {
        return Err(EmbedError::Shape {
            field: "text embeddings",
            rows: n,
            dim: t.text.len() / n,
            expected: n * (t.text.len() / n).max(1),
            got: t.text.len(),
        });
    }
    let dim = t.text.len() / n;
    if let Some(i) = t.text.iter().position(|v| !v.is_finite()) {
        return Err(EmbedError::NonFinite {
            field: "text embeddings",
            row: i / dim,
            col: i % dim,
        });
    }
    if t.text.iter().all(|&v| v == 0.0) {
        return Err(EmbedError::NoText("every text embedding is zero".into()));
    }
    if let Some(l) = t.labels {
        if l.len() != n {
            return Err(EmbedError::Shape {
                field: "labels",
                rows: n,
                dim: 1,
                expected: n,
                got: l.len(),
            });
        }
    }
    Ok(dim)
}

/// Reused buffers of [`target_probs`].
#[derive(Default)]
struct TargetBuffers {
    rows: Vec<f32>,
    sim: Vec<f32>,
    q: Vec<f32>,
}

/// Target probabilities of the rows `idx` (in `buf.q`, `b x b`): the row softmax at `tau` of the
/// text cosines, blended with label agreement when asked.
fn target_probs(
    text: &[f32],
    dim: usize,
    labels: Option<&[u32]>,
    idx: &[usize],
    cfg: &TrainConfig,
    buf: &mut TargetBuffers,
) {
    let b = idx.len();
    buf.rows.clear();
    buf.rows.extend(
        idx.iter()
            .flat_map(|&r| text[r * dim..(r + 1) * dim].iter().copied()),
    );
    buf.sim.resize(b * b, 0.0);
    buf.q.resize(b * b, 0.0);
    matmul(&mut buf.sim, &buf.rows, false, &buf.rows, true, b, dim, b);
    if let (Some(l), a) = (labels, cfg.label_weight) {
        if a > 0.0 {
            buf.sim
                .par_chunks_exact_mut(b)
                .enumerate()
                .for_each(|(i, row)| {
                    for (j, v) in row.iter_mut().enumerate() {
                        let same = (l[idx[i]] == l[idx[j]]) as u8 as f32;
                        *v = (1.0 - a) * *v + a * same;
                    }
                });
        }
    }
    softmax_rows_into(&buf.sim, b, 1.0 / cfg.tau, &mut buf.q);
}

/// One step of candle's autograd (the reference path): forward, the analytic loss gradient at
/// the fused embedding, backward through the MLPs, Adam.
#[allow(clippy::too_many_arguments)]
fn candle_step(
    net: &Net,
    opt: &mut AdamW,
    prep: &Prepared,
    idx: &[usize],
    q: &[f32],
    fused_tau: f32,
    dropout: Option<(f32, &mut Xoshiro256PlusPlus)>,
) -> Result<f32, EmbedError> {
    let dev = Device::Cpu;
    let b = idx.len();
    let batch = prep.batch(idx, &dev)?;
    let z = net.forward(&batch, dropout)?;
    let zd = z.detach();
    let su = (zd.matmul(&zd.t()?)? / fused_tau as f64)?;
    let (loss, g) = kl_rows(q, &su.flatten_all()?.to_vec1::<f32>()?, b);
    // Logits are S_u / fused_tau, so dL/dS_u = G / fused_tau. G + G^T is formed outside candle:
    // its element-wise ops on a transposed view walk a strided index one element at a time.
    let mut sym = vec![0f32; b * b];
    symmetrise_into(&g, b, &mut sym);
    let grad_z = (Tensor::from_vec(sym, (b, b), &dev)?.matmul(&zd)? / fused_tau as f64)?;
    // d/dtheta sum(Z * stop_grad(dL/dZ)) = dL/dtheta: candle backpropagates only the MLPs.
    let surrogate = z.mul(&grad_z)?.sum_all()?;
    opt.backward_step(&surrogate)?;
    Ok(loss)
}

enum Engine {
    Candle(AdamW),
    Fused(Box<FusedNet>),
}

/// Trains a projector on `inputs` to reproduce the similarity structure of `targets`, with the
/// default [`Backend`].
///
/// All input checks run before any work. `progress` is called after every epoch; setting `cancel`
/// stops at the next batch with [`EmbedError::Cancelled`] (the caller keeps its old model).
pub fn train(
    inputs: &Inputs,
    targets: &TrainTargets,
    pcfg: &ProjectorConfig,
    tcfg: &TrainConfig,
    progress: &mut dyn FnMut(EpochProgress),
    cancel: &AtomicBool,
) -> Result<(Projector, TrainSummary), EmbedError> {
    train_with(
        Backend::default(),
        inputs,
        targets,
        pcfg,
        tcfg,
        progress,
        cancel,
    )
}

/// [`train`] with the given [`Backend`].
pub fn train_with(
    backend: Backend,
    inputs: &Inputs,
    targets: &TrainTargets,
    pcfg: &ProjectorConfig,
    tcfg: &TrainConfig,
    progress: &mut dyn FnMut(EpochProgress),
    cancel: &AtomicBool,
) -> Result<(Projector, TrainSummary), EmbedError> {
    pcfg.validate()?;
    tcfg.validate()?;
    let n = inputs.n;
    if n < MIN_ROWS {
        return Err(EmbedError::TooFewRows { n, min: MIN_ROWS });
    }
    let text_dim = validate_targets(n, targets)?;
    let presence = inputs.validate(pcfg)?;
    let pretrain = match (tcfg.pretrain_predicate_epochs, targets.predicate_rows) {
        (0, _) => None,
        (_, None) => {
            return Err(EmbedError::Config(
                "pretrain_predicate_epochs > 0 needs predicate rows".into(),
            ))
        }
        (_, Some(_)) if !pcfg.use_predicates => {
            return Err(EmbedError::Config(
                "predicate pre-training needs the predicate projector".into(),
            ))
        }
        (e, Some(rows)) => {
            rows.validate(pcfg.predicate_dim)?;
            Some((e, rows))
        }
    };
    let start = Instant::now();
    let dev = Device::Cpu;

    let control_stats = pcfg.use_control.then(|| {
        let dim = control_feature_dim(pcfg);
        let feats = inputs
            .control
            .as_ref()
            .map(|c| control_features(pcfg, &c.values, n))
            .unwrap_or_default();
        ControlStats::fit(pcfg.control_norm, &feats, dim, &presence[1])
    });
    let prep = Prepared::new(pcfg, control_stats.as_ref(), inputs, &presence);
    let label_ids: Option<Vec<u32>> = targets.labels.map(|ls| {
        let mut ids = BTreeMap::new();
        ls.iter()
            .map(|l| {
                let next = ids.len() as u32;
                *ids.entry(l.clone()).or_insert(next)
            })
            .collect()
    });

    let mut rng = Xoshiro256PlusPlus::seed_from_u64(tcfg.seed);
    let net = Net::init(pcfg, &mut rng, &dev)?;
    if let (Some((epochs, rows)), Some(tower)) = (pretrain, net.towers[2].as_ref()) {
        let loss = pretrain_tower(tower, &rows, pcfg, epochs, &mut rng, cancel)?;
        tracing::info!(epochs, loss, "predicate projector pre-trained");
    }
    let adam = Adam {
        lr: tcfg.lr,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
    };
    let mut engine = match backend {
        Backend::Candle => Engine::Candle(AdamW::new(
            net.vars(),
            ParamsAdamW {
                lr: adam.lr,
                beta1: adam.beta1,
                beta2: adam.beta2,
                eps: adam.eps,
                weight_decay: 0.0,
            },
        )?),
        Backend::Fused => Engine::Fused(Box::new(FusedNet::from_candle(&net, pcfg.hidden, adam)?)),
    };
    let b = tcfg.batch_size.min(n);
    let full_batch = b == n;
    let mut order: Vec<usize> = (0..n).collect();
    let mut buf = TargetBuffers::default();
    // With one batch holding every row the target never changes: compute it once.
    if full_batch {
        target_probs(
            targets.text,
            text_dim,
            label_ids.as_deref(),
            &order,
            tcfg,
            &mut buf,
        );
    }
    let mut losses = Vec::with_capacity(tcfg.epochs);
    let mut steps = 0;
    for epoch in 1..=tcfg.epochs {
        let t0 = Instant::now();
        if !full_batch {
            order.shuffle(&mut rng);
        }
        let mut sum = 0f64;
        let batches = n / b;
        for idx in order.chunks_exact(b) {
            if cancel.load(Ordering::Relaxed) {
                return Err(EmbedError::Cancelled {
                    epochs_done: epoch - 1,
                });
            }
            if !full_batch {
                target_probs(
                    targets.text,
                    text_dim,
                    label_ids.as_deref(),
                    idx,
                    tcfg,
                    &mut buf,
                );
            }
            let drop = (pcfg.dropout > 0.0).then_some((pcfg.dropout, &mut rng));
            let loss = match &mut engine {
                Engine::Candle(opt) => {
                    candle_step(&net, opt, &prep, idx, &buf.q, tcfg.fused_tau, drop)?
                }
                Engine::Fused(f) => {
                    let loss = f.loss_and_grads(&prep, idx, &buf.q, tcfg.fused_tau, drop)?;
                    f.adam_step();
                    loss
                }
            };
            sum += loss as f64;
            steps += 1;
        }
        let loss = (sum / batches as f64) as f32;
        if !loss.is_finite() {
            return Err(EmbedError::Diverged { epoch, loss });
        }
        losses.push(loss);
        tracing::debug!(epoch, loss, "epoch done");
        progress(EpochProgress {
            epoch,
            epochs: tcfg.epochs,
            loss,
            examples_per_s: (batches * b) as f64 / t0.elapsed().as_secs_f64(),
        });
    }
    if let Engine::Fused(f) = &engine {
        f.store(&net)?;
    }
    let seconds = start.elapsed().as_secs_f64();
    let mut projector = Projector {
        meta: ProjectorMeta::new(pcfg.clone(), control_stats, targets.text_encoder),
        net,
    };
    let summary = TrainSummary {
        rows: n,
        text_dim,
        batch_size: b,
        epochs: tcfg.epochs,
        steps,
        final_loss: losses.last().copied().unwrap_or(f32::NAN),
        loss_per_epoch: losses,
        seconds,
        examples_per_s: (steps * b) as f64 / seconds,
        parameters: projector.parameter_count(),
        train_config: tcfg.clone(),
        backend: Some(backend),
    };
    projector.meta.summary = Some(summary.clone());
    Ok((projector, summary))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{generate, SynthConfig};

    /// The surrogate backward reaches every layer of every tower and of the fusion MLP.
    #[test]
    fn gradients_reach_every_projector() {
        let cfg = ProjectorConfig::bddx();
        let d = generate(
            &SynthConfig {
                n: 16,
                ..SynthConfig::default()
            },
            &cfg,
        );
        let presence = d.inputs.validate(&cfg).unwrap();
        let stats = ControlStats::fit(
            cfg.control_norm,
            &control_features(&cfg, &d.inputs.control.as_ref().unwrap().values, 16),
            control_feature_dim(&cfg),
            &presence[1],
        );
        let prep = Prepared::new(&cfg, Some(&stats), &d.inputs, &presence);
        let dev = Device::Cpu;
        let net = Net::init(&cfg, &mut Xoshiro256PlusPlus::seed_from_u64(1), &dev).unwrap();
        let idx: Vec<usize> = (0..16).collect();
        let z = net.forward(&prep.batch(&idx, &dev).unwrap(), None).unwrap();
        let zd = z.detach();
        let su = zd.matmul(&zd.t().unwrap()).unwrap();
        let su = su.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let q = crate::loss::softmax_rows(&vec![0.0; 256], 16, 2.0);
        let (_, g) = kl_rows(&q, &su, 16);
        let mut sym = vec![0f32; 256];
        symmetrise_into(&g, 16, &mut sym);
        let gz = Tensor::from_vec(sym, (16, 16), &dev)
            .unwrap()
            .matmul(&zd)
            .unwrap();
        let grads = z.mul(&gz).unwrap().sum_all().unwrap().backward().unwrap();
        let named = net.named();
        assert_eq!(named.len(), 4 * 8);
        for (name, var) in named {
            if name.ends_with("bias") {
                continue; // zero-init biases of dead units may legitimately get 0
            }
            let gr = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no grad"));
            let mag = gr
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(mag > 0.0 && mag.is_finite(), "{name}: |grad| = {mag}");
        }
    }
}
