//! The network: one 4-layer ReLU MLP per modality, L2-normalised outputs, a weighted fusion
//! renormalised over the modalities a row has, and a 4-layer fusion MLP (SafeAuto `FusionModel`).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};

use rand::prelude::*;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::config::ProjectorConfig;
use crate::error::EmbedError;
use crate::features::control_feature_dim;

/// `sqrt(sum z^2 + EPS2)`: the epsilon sits inside the root so an all-zero ReLU output has a finite
/// gradient (the released `||z|| + 1e-16` gives 0 * inf = NaN there).
pub(crate) const NORM_EPS2: f64 = 1e-24;

/// Modality names, in the fixed order video, control, predicates (also the safetensors prefixes).
pub(crate) const MODALITIES: [&str; 3] = ["video", "control", "predicates"];

pub(crate) struct Mlp {
    /// `(weight out x in, bias out)` per layer.
    layers: Vec<(Var, Var)>,
}

impl Mlp {
    /// Kaiming-normal init, fan_out mode, ReLU gain (std = sqrt(2 / out)); zero biases.
    fn init(
        dims: &[usize],
        rng: &mut Xoshiro256PlusPlus,
        dev: &Device,
    ) -> Result<Self, EmbedError> {
        let mut layers = Vec::with_capacity(dims.len() - 1);
        for w in dims.windows(2) {
            let (i, o) = (w[0], w[1]);
            let std = (2.0 / o as f32).sqrt();
            let wv: Vec<f32> = (0..o * i)
                .map(|_| rng.sample::<f32, _>(StandardNormal) * std)
                .collect();
            layers.push((
                Var::from_tensor(&Tensor::from_vec(wv, (o, i), dev)?)?,
                Var::zeros(o, DType::F32, dev)?,
            ));
        }
        Ok(Mlp { layers })
    }

    /// `(weight out x in, bias out)` per layer.
    pub(crate) fn layers(&self) -> &[(Var, Var)] {
        &self.layers
    }

    pub(crate) fn vars(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }

    /// ReLU after every layer including the last; dropout (when given) after all but the last.
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        dropout: &mut Option<(f32, &mut Xoshiro256PlusPlus)>,
    ) -> Result<Tensor, EmbedError> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (l, (w, b)) in self.layers.iter().enumerate() {
            h = h
                .matmul(&w.as_tensor().t()?)?
                .broadcast_add(b.as_tensor())?
                .relu()?;
            if l < last {
                if let Some((p, rng)) = dropout.as_mut() {
                    let (rows, cols) = h.dims2()?;
                    let mut mask = vec![0f32; rows * cols];
                    dropout_mask(*p, rng, &mut mask);
                    h = h.mul(&Tensor::from_vec(mask, (rows, cols), h.device())?)?;
                }
            }
        }
        Ok(h)
    }
}

/// Inverted-dropout mask in row-major order: 0 with probability `p`, else `1 / (1 - p)`. Every
/// training path draws its masks here, so equal seeds give equal masks.
pub(crate) fn dropout_mask(p: f32, rng: &mut Xoshiro256PlusPlus, out: &mut [f32]) {
    let keep = 1.0 / (1.0 - p);
    for v in out {
        *v = if rng.random::<f32>() < p { 0.0 } else { keep };
    }
}

/// Row-wise L2 normalisation.
pub(crate) fn l2_normalise(z: &Tensor) -> Result<Tensor, EmbedError> {
    let norm = (z.sqr()?.sum_keepdim(1)? + NORM_EPS2)?.sqrt()?;
    Ok(z.broadcast_div(&norm)?)
}

/// One batch, ready for the network: per used modality its input rows and its fusion
/// coefficient per row (`w_m * present / sum of present w`, shape `b x 1`; `None` when no row of
/// the batch has the modality).
pub(crate) struct Batch {
    pub(crate) parts: [Option<(Tensor, Tensor)>; 3],
}

pub(crate) struct Net {
    pub(crate) towers: [Option<Mlp>; 3],
    pub(crate) fusion: Mlp,
}

impl Net {
    pub(crate) fn input_dims(cfg: &ProjectorConfig) -> [Option<usize>; 3] {
        [
            cfg.use_video.then_some(cfg.video_dim),
            cfg.use_control.then(|| control_feature_dim(cfg)),
            cfg.use_predicates.then_some(cfg.predicate_dim),
        ]
    }

    fn tower_dims(modality: usize, input: usize, h: usize) -> Vec<usize> {
        if modality == 0 {
            vec![input, 1024, 512, 256, h]
        } else {
            vec![input, 64, 128, 256, h]
        }
    }

    pub(crate) fn init(
        cfg: &ProjectorConfig,
        rng: &mut Xoshiro256PlusPlus,
        dev: &Device,
    ) -> Result<Self, EmbedError> {
        let h = cfg.hidden;
        let mut towers = [None, None, None];
        for (m, d) in Self::input_dims(cfg).into_iter().enumerate() {
            if let Some(d) = d {
                towers[m] = Some(Mlp::init(&Self::tower_dims(m, d, h), rng, dev)?);
            }
        }
        let fusion = Mlp::init(&[h, 256, 256, 256, h], rng, dev)?;
        Ok(Net { towers, fusion })
    }

    /// Every trainable variable.
    pub(crate) fn vars(&self) -> Vec<Var> {
        self.named().into_iter().map(|(_, v)| v.clone()).collect()
    }

    /// Variables by their safetensors name (`video.0.weight`, `fusion.3.bias`, ...).
    pub(crate) fn named(&self) -> Vec<(String, &Var)> {
        let mut out = Vec::new();
        let towers = self
            .towers
            .iter()
            .zip(MODALITIES)
            .filter_map(|(t, name)| t.as_ref().map(|t| (name, t)));
        for (name, mlp) in towers.chain(std::iter::once(("fusion", &self.fusion))) {
            for (l, (w, b)) in mlp.layers.iter().enumerate() {
                out.push((format!("{name}.{l}.weight"), w));
                out.push((format!("{name}.{l}.bias"), b));
            }
        }
        out
    }

    /// Rebuilds the network from saved tensors, checking every expected name and shape.
    pub(crate) fn from_tensors(
        cfg: &ProjectorConfig,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<Self, String> {
        let h = cfg.hidden;
        let load = |name: &str, dims: &[usize]| -> Result<Mlp, String> {
            let mut layers = Vec::new();
            for (l, w) in dims.windows(2).enumerate() {
                let get = |suffix: &str, shape: &[usize]| -> Result<Var, String> {
                    let key = format!("{name}.{l}.{suffix}");
                    let t = tensors
                        .get(&key)
                        .ok_or_else(|| format!("tensor {key} is missing"))?;
                    if t.dims() != shape {
                        return Err(format!(
                            "tensor {key} has shape {:?}, expected {shape:?}",
                            t.dims()
                        ));
                    }
                    let t = t.to_dtype(DType::F32).map_err(|e| e.to_string())?;
                    Var::from_tensor(&t).map_err(|e| e.to_string())
                };
                layers.push((get("weight", &[w[1], w[0]])?, get("bias", &[w[1]])?));
            }
            Ok(Mlp { layers })
        };
        let mut towers = [None, None, None];
        for (m, d) in Self::input_dims(cfg).into_iter().enumerate() {
            if let Some(d) = d {
                towers[m] = Some(load(MODALITIES[m], &Self::tower_dims(m, d, h))?);
            }
        }
        let fusion = load("fusion", &[h, 256, 256, 256, h])?;
        Ok(Net { towers, fusion })
    }

    /// Unit-norm fused embeddings (`b x H`); dropout only when `dropout` is given (training).
    pub(crate) fn forward(
        &self,
        batch: &Batch,
        mut dropout: Option<(f32, &mut Xoshiro256PlusPlus)>,
    ) -> Result<Tensor, EmbedError> {
        let mut fused: Option<Tensor> = None;
        for (tower, part) in self.towers.iter().zip(&batch.parts) {
            let (Some(tower), Some((x, coeff))) = (tower, part) else {
                continue;
            };
            let z = l2_normalise(&tower.forward(x, &mut dropout)?)?.broadcast_mul(coeff)?;
            fused = Some(match fused {
                Some(f) => (f + z)?,
                None => z,
            });
        }
        let fused = fused.ok_or_else(|| EmbedError::Config("batch has no modality".into()))?;
        l2_normalise(&self.fusion.forward(&fused, &mut dropout)?)
    }
}
