//! One ensemble member: an MLP with either an action-set head (softmax over the training label
//! sets) or a speed-delta head, trained with candle (AdamW, seeded init, shuffles and dropout
//! masks). The two are separate networks: the classifier wants more dropout than the regressor. After training the
//! weights live in plain vectors: a forward pass for one query is a few small matrix-vector
//! products, cheaper than building tensors, and bit-identical after a save/load round trip.

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::PolicyConfig;

/// A dense layer, `w` row-major `out x inp`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Dense {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    pub inp: usize,
    pub out: usize,
}

/// Lanes of the dot product: independent partial sums the compiler keeps in one SIMD register
/// (a single running sum is a serial chain it may not reorder).
const LANES: usize = 8;

fn dot(w: &[f32], x: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (wc, xc) = (w.chunks_exact(LANES), x.chunks_exact(LANES));
    let tail: f32 = wc
        .remainder()
        .iter()
        .zip(xc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in wc.zip(xc) {
        for l in 0..LANES {
            acc[l] += a[l] * b[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

impl Dense {
    fn apply(&self, x: &[f32], out: &mut Vec<f32>) {
        out.clear();
        out.extend(
            self.b
                .iter()
                .zip(self.w.chunks_exact(self.inp))
                .map(|(b, row)| b + dot(row, x)),
        );
    }
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Mlp {
    pub hidden: Vec<Dense>,
    pub head: Dense,
}

impl Mlp {
    /// The head's outputs for one standardised feature row.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut h = x.to_vec();
        let mut next = Vec::new();
        for layer in &self.hidden {
            layer.apply(&h, &mut next);
            next.iter_mut().for_each(|v| *v = v.max(0.0));
            std::mem::swap(&mut h, &mut next);
        }
        self.head.apply(&h, &mut next);
        next
    }

    /// Class probabilities of an action member.
    pub fn probabilities(&self, x: &[f32]) -> Vec<f32> {
        let mut logits = self.forward(x);
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        logits.iter_mut().for_each(|v| *v = (*v - max).exp());
        let sum: f32 = logits.iter().sum();
        logits.iter_mut().for_each(|v| *v /= sum);
        logits
    }
}

/// What a member learns: the action set (cross-entropy over classes) or the speed delta.
pub(crate) enum Task<'a> {
    /// `classes[i]` is `None` for a row without an action label (it is left out).
    Action {
        classes: &'a [Option<u32>],
        n_classes: usize,
    },
    Speed {
        delta: &'a [f32],
    },
}

struct Layer {
    w: Var,
    b: Var,
    inp: usize,
    out: usize,
}

fn layer(
    inp: usize,
    out: usize,
    rng: &mut Xoshiro256PlusPlus,
    dev: &Device,
) -> candle_core::Result<Layer> {
    // He init for ReLU; `inp >= 1`, so the standard deviation is finite and positive.
    let normal = Normal::new(0.0f32, (2.0 / inp as f32).sqrt())
        .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    let w: Vec<f32> = (0..out * inp).map(|_| normal.sample(rng)).collect();
    Ok(Layer {
        w: Var::from_tensor(&Tensor::from_vec(w, (out, inp), dev)?)?,
        b: Var::zeros(out, DType::F32, dev)?,
        inp,
        out,
    })
}

fn dense(l: &Layer) -> candle_core::Result<Dense> {
    Ok(Dense {
        w: l.w.as_tensor().flatten_all()?.to_vec1()?,
        b: l.b.as_tensor().to_vec1()?,
        inp: l.inp,
        out: l.out,
    })
}

fn linear(x: &Tensor, l: &Layer) -> candle_core::Result<Tensor> {
    x.matmul(&l.w.as_tensor().t()?)?
        .broadcast_add(l.b.as_tensor())
}

/// Trains one member on `x` (`n x dim`, standardised) for `task`, with dropout `dropout`.
pub(crate) fn train(
    x: &[f32],
    dim: usize,
    task: Task<'_>,
    dropout: f32,
    cfg: &PolicyConfig,
    seed: u64,
    on_epoch: &mut dyn FnMut(usize),
) -> candle_core::Result<Mlp> {
    let n = x.len() / dim.max(1);
    let dev = Device::Cpu;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut hidden = Vec::with_capacity(cfg.layers);
    let mut width = dim;
    for _ in 0..cfg.layers {
        hidden.push(layer(width, cfg.hidden, &mut rng, &dev)?);
        width = cfg.hidden;
    }
    let outputs = match &task {
        Task::Action { n_classes, .. } => *n_classes,
        Task::Speed { .. } => 1,
    };
    let head = layer(width, outputs, &mut rng, &dev)?;
    let vars: Vec<Var> = hidden
        .iter()
        .chain([&head])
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
    let xt = Tensor::from_slice(x, (n, dim), &dev)?;
    let huber2 = cfg.huber * cfg.huber;
    let keep = 1.0 / (1.0 - dropout);
    let mut order: Vec<usize> = match &task {
        // Unlabelled rows teach the classifier nothing.
        Task::Action { classes, .. } => (0..n).filter(|&i| classes[i].is_some()).collect(),
        Task::Speed { .. } => (0..n).collect(),
    };
    for epoch in 0..cfg.epochs {
        order.shuffle(&mut rng);
        for idx in order.chunks(cfg.batch_size) {
            let b = idx.len();
            let ix = Tensor::from_vec(idx.iter().map(|&i| i as u32).collect::<Vec<_>>(), b, &dev)?;
            let mut h = xt.index_select(&ix, 0)?;
            for l in &hidden {
                h = linear(&h, l)?.relu()?;
                if dropout > 0.0 {
                    let mask: Vec<f32> = (0..b * l.out)
                        .map(|_| {
                            if rng.random::<f32>() < dropout {
                                0.0
                            } else {
                                keep
                            }
                        })
                        .collect();
                    h = h.mul(&Tensor::from_vec(mask, (b, l.out), &dev)?)?;
                }
            }
            let out = linear(&h, &head)?;
            let loss = match &task {
                Task::Action { classes, .. } => {
                    let target: Vec<u32> = idx.iter().map(|&i| classes[i].unwrap_or(0)).collect();
                    let logp = candle_nn::ops::log_softmax(&out, D::Minus1)?;
                    let picked = logp.gather(&Tensor::from_vec(target, (b, 1), &dev)?, 1)?;
                    (picked.mean_all()? * -1.0)?
                }
                Task::Speed { delta } => {
                    // Pseudo-Huber: quadratic near 0, linear beyond `huber`, smooth everywhere.
                    let y: Vec<f32> = idx.iter().map(|&i| delta[i]).collect();
                    let err = out.squeeze(1)?.sub(&Tensor::from_vec(y, b, &dev)?)?;
                    let hub = (((err.sqr()? / huber2)? + 1.0)?.sqrt()? - 1.0)?;
                    (hub.mean_all()? * huber2)?
                }
            };
            opt.backward_step(&loss)?;
        }
        on_epoch(epoch + 1);
    }
    Ok(Mlp {
        hidden: hidden
            .iter()
            .map(dense)
            .collect::<candle_core::Result<_>>()?,
        head: dense(&head)?,
    })
}
