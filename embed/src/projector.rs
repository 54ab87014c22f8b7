//! A trained projector: embedding new rows, and its on-disk form (`model.safetensors` +
//! `projector.json`).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::config::ProjectorConfig;
use crate::error::EmbedError;
use crate::features::{control_feature_dim, control_features, ControlStats};
use crate::format::{ProjectorMeta, TrainSummary, WEIGHTS_FILE};
use crate::inputs::{Inputs, Presence};
use crate::model::{Batch, Net};

/// Rows per forward pass in `embed`: bounds memory on large collections.
const EMBED_CHUNK: usize = 4096;

/// A trained ranking projector.
pub struct Projector {
    pub(crate) meta: ProjectorMeta,
    pub(crate) net: Net,
}

/// Inputs turned into network features for all rows, batched on demand.
pub(crate) struct Prepared {
    /// Per modality: feature matrix and its width.
    feats: [Option<(Vec<f32>, usize)>; 3],
    /// Per modality: fusion coefficient of each row (0 where absent).
    coeff: [Vec<f32>; 3],
}

impl Prepared {
    pub(crate) fn new(
        cfg: &ProjectorConfig,
        stats: Option<&ControlStats>,
        inputs: &Inputs,
        presence: &Presence,
    ) -> Self {
        let n = inputs.n;
        let w = [
            cfg.weights.video,
            cfg.weights.control,
            cfg.weights.predicates,
        ];
        let mut coeff = [vec![0f32; n], vec![0f32; n], vec![0f32; n]];
        for r in 0..n {
            let total: f32 = (0..3).filter(|&m| presence[m][r]).map(|m| w[m]).sum();
            for m in 0..3 {
                if presence[m][r] {
                    coeff[m][r] = w[m] / total;
                }
            }
        }
        let used = |m: usize| presence[m].iter().any(|&p| p);
        let video = inputs
            .video
            .as_ref()
            .filter(|_| used(0))
            .map(|v| (v.values.clone(), cfg.video_dim));
        let control = inputs.control.as_ref().filter(|_| used(1)).map(|c| {
            let mut f = control_features(cfg, &c.values, n);
            if let Some(s) = stats {
                s.apply(&mut f);
            }
            (f, control_feature_dim(cfg))
        });
        let preds = inputs
            .predicates
            .as_ref()
            .filter(|_| used(2))
            .map(|p| (p.values.clone(), cfg.predicate_dim));
        Prepared {
            feats: [video, control, preds],
            coeff,
        }
    }

    /// Rows `idx` of modality `m` into `x` (`idx.len() x width`) and their fusion coefficients
    /// into `coeff`; false (buffers untouched) when no row of them has the modality.
    pub(crate) fn gather(
        &self,
        m: usize,
        idx: &[usize],
        x: &mut Vec<f32>,
        coeff: &mut Vec<f32>,
    ) -> bool {
        let Some((vals, d)) = &self.feats[m] else {
            return false;
        };
        if idx.iter().all(|&r| self.coeff[m][r] == 0.0) {
            return false;
        }
        coeff.clear();
        coeff.extend(idx.iter().map(|&r| self.coeff[m][r]));
        x.clear();
        x.extend(
            idx.iter()
                .flat_map(|&r| vals[r * d..(r + 1) * d].iter().copied()),
        );
        true
    }

    pub(crate) fn batch(&self, idx: &[usize], dev: &Device) -> Result<Batch, EmbedError> {
        let b = idx.len();
        let mut parts = [None, None, None];
        for (m, part) in parts.iter_mut().enumerate() {
            let (mut x, mut c) = (Vec::new(), Vec::new());
            if self.gather(m, idx, &mut x, &mut c) {
                let d = x.len() / b;
                *part = Some((
                    Tensor::from_vec(x, (b, d), dev)?,
                    Tensor::from_vec(c, (b, 1), dev)?,
                ));
            }
        }
        Ok(Batch { parts })
    }
}

impl Projector {
    pub fn config(&self) -> &ProjectorConfig {
        &self.meta.config
    }

    pub fn meta(&self) -> &ProjectorMeta {
        &self.meta
    }

    pub fn summary(&self) -> Option<&TrainSummary> {
        self.meta.summary.as_ref()
    }

    /// Output dimension (H).
    pub fn dim(&self) -> usize {
        self.meta.config.hidden
    }

    /// Number of trainable parameters.
    pub fn parameter_count(&self) -> usize {
        self.net
            .named()
            .iter()
            .map(|(_, v)| v.as_tensor().elem_count())
            .sum()
    }

    /// Unit-norm unified embeddings, `n x H` row-major, without dropout. A row whose network
    /// output is all zero (every ReLU dead) stays zero.
    pub fn embed(&self, inputs: &Inputs) -> Result<Vec<f32>, EmbedError> {
        let cfg = &self.meta.config;
        let presence = inputs.validate(cfg)?;
        let prep = Prepared::new(cfg, self.meta.control_stats.as_ref(), inputs, &presence);
        let dev = Device::Cpu;
        let mut out = Vec::with_capacity(inputs.n * cfg.hidden);
        let idx: Vec<usize> = (0..inputs.n).collect();
        for chunk in idx.chunks(EMBED_CHUNK) {
            let z = self.net.forward(&prep.batch(chunk, &dev)?, None)?;
            out.extend(z.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Writes `dir/model.safetensors` and `dir/projector.json` (creating `dir`).
    pub fn save(&self, dir: &Path) -> Result<(), EmbedError> {
        std::fs::create_dir_all(dir).map_err(|e| EmbedError::io(dir, e))?;
        let tensors: HashMap<String, Tensor> = self
            .net
            .named()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect();
        let wpath = dir.join(WEIGHTS_FILE);
        candle_core::safetensors::save(&tensors, &wpath).map_err(|e| EmbedError::Model {
            path: wpath.clone(),
            reason: e.to_string(),
        })?;
        self.meta.write(dir)
    }

    /// Reads a projector written by [`Projector::save`], checking schema, version and every tensor.
    pub fn load(dir: &Path) -> Result<Self, EmbedError> {
        let meta = ProjectorMeta::read(dir)?;
        let wpath = dir.join(WEIGHTS_FILE);
        let tensors = candle_core::safetensors::load(&wpath, &Device::Cpu).map_err(|e| {
            EmbedError::Model {
                path: wpath.clone(),
                reason: e.to_string(),
            }
        })?;
        let net =
            Net::from_tensors(&meta.config, &tensors).map_err(|reason| EmbedError::Model {
                path: wpath.clone(),
                reason,
            })?;
        Ok(Projector { meta, net })
    }
}
