//! The training step written out by hand: forward and backward of the modality towers and the
//! fusion MLP on faer GEMMs, each layer's bias, ReLU and dropout fused into one pass over its
//! output (and the ReLU/dropout gate and bias gradient into one pass on the way back), the
//! analytic ranking-loss gradient, and Adam, with every buffer kept from one step to the next.
//!
//! candle's autograd over the same network ([`crate::model::Net`]) is the reference this path is
//! tested against; the network is initialised there and copied back there for inference and
//! saving. The arithmetic follows candle's: ReLU passes the gradient where its input is >= 0,
//! dropout masks come from [`dropout_mask`] in the same order, Adam is candle's `AdamW` with no
//! weight decay, and a tower whose modality no row of a batch has is left untouched that step.

use candle_core::{Tensor, Var};
use faer::{Accum, MatMut, MatRef, Par};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;

use crate::error::EmbedError;
use crate::loss::{kl_rows_into, symmetrise_into};
use crate::model::{dropout_mask, Mlp, Net, NORM_EPS2};
use crate::projector::Prepared;

/// Rows per parallel task of the element-wise passes.
const ROWS_PER_TASK: usize = 64;

/// `dst (m x n) = a (m x k) * b (k x n)` over row-major slices; `a_t` / `b_t` say the slice holds
/// the transpose (`k x m` / `n x k`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    dst: &mut [f32],
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    m: usize,
    k: usize,
    n: usize,
) {
    let a = if a_t {
        MatRef::from_row_major_slice(&a[..k * m], k, m).transpose()
    } else {
        MatRef::from_row_major_slice(&a[..m * k], m, k)
    };
    let b = if b_t {
        MatRef::from_row_major_slice(&b[..n * k], n, k).transpose()
    } else {
        MatRef::from_row_major_slice(&b[..k * n], k, n)
    };
    let dst = MatMut::from_row_major_slice_mut(&mut dst[..m * n], m, n);
    faer::linalg::matmul::matmul(dst, Accum::Replace, a, b, 1.0f32, Par::rayon(0));
}

/// Adam's settings (candle's `AdamW` with weight decay 0).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Adam {
    pub(crate) lr: f64,
    pub(crate) beta1: f64,
    pub(crate) beta2: f64,
    pub(crate) eps: f64,
}

/// One parameter tensor with its gradient and Adam moments.
struct Param {
    value: Vec<f32>,
    grad: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Param {
    fn new(value: Vec<f32>) -> Self {
        let n = value.len();
        Param {
            value,
            grad: vec![0.0; n],
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// candle's `AdamW::step` for one variable, in the same f32 operations.
    fn adam(&mut self, a: &Adam, scale_m: f64, scale_v: f64) {
        let (b1, b2) = (a.beta1 as f32, a.beta2 as f32);
        let (c1, c2) = ((1.0 - a.beta1) as f32, (1.0 - a.beta2) as f32);
        let (sm, sv, eps, lr) = (scale_m as f32, scale_v as f32, a.eps as f32, a.lr as f32);
        const CHUNK: usize = 4096;
        self.value
            .par_chunks_mut(CHUNK)
            .zip(self.m.par_chunks_mut(CHUNK))
            .zip(self.v.par_chunks_mut(CHUNK))
            .zip(self.grad.par_chunks(CHUNK))
            .for_each(|(((w, m), v), g)| {
                for (((w, m), v), &g) in w.iter_mut().zip(m).zip(v).zip(g) {
                    *m = *m * b1 + g * c1;
                    *v = *v * b2 + g * g * c2;
                    let (mh, vh) = (*m * sm, *v * sv);
                    *w -= mh / (vh.sqrt() + eps) * lr;
                }
            });
    }
}

/// A dense layer and what the last forward pass left for the backward pass.
struct Layer {
    inputs: usize,
    outputs: usize,
    /// `outputs x inputs` row-major, as candle's `Linear`.
    weight: Param,
    bias: Param,
    /// `rows x outputs`: the layer's output after ReLU and dropout (the next layer's input).
    act: Vec<f32>,
    /// `rows x outputs`: d act / d pre-activation: the dropout scale where the pre-activation is
    /// >= 0, else 0.
    gate: Vec<f32>,
}

struct FusedMlp {
    layers: Vec<Layer>,
}

impl FusedMlp {
    fn from_candle(mlp: &Mlp) -> Result<Self, EmbedError> {
        let layers = mlp
            .layers()
            .iter()
            .map(|(w, b)| {
                let (outputs, inputs) = w.as_tensor().dims2()?;
                Ok(Layer {
                    inputs,
                    outputs,
                    weight: Param::new(w.as_tensor().flatten_all()?.to_vec1::<f32>()?),
                    bias: Param::new(b.as_tensor().to_vec1::<f32>()?),
                    act: Vec::new(),
                    gate: Vec::new(),
                })
            })
            .collect::<Result<_, EmbedError>>()?;
        Ok(FusedMlp { layers })
    }

    fn store(&self, mlp: &Mlp) -> Result<(), EmbedError> {
        for (l, (w, b)) in self.layers.iter().zip(mlp.layers()) {
            let dev = w.as_tensor().device();
            set(w, &l.weight.value, (l.outputs, l.inputs), dev)?;
            set(b, &l.bias.value, l.outputs, dev)?;
        }
        Ok(())
    }

    fn out(&self) -> &[f32] {
        self.layers.last().map_or(&[], |l| &l.act)
    }

    /// ReLU after every layer, dropout after all but the last (as [`Mlp::forward`]).
    fn forward(
        &mut self,
        x: &[f32],
        rows: usize,
        dropout: &mut Option<(f32, &mut Xoshiro256PlusPlus)>,
    ) {
        let last = self.layers.len() - 1;
        for l in 0..self.layers.len() {
            let (done, rest) = self.layers.split_at_mut(l);
            let input = done.last().map_or(x, |p| &p.act[..]);
            let layer = &mut rest[0];
            let (i, o) = (layer.inputs, layer.outputs);
            layer.act.resize(rows * o, 0.0);
            layer.gate.resize(rows * o, 0.0);
            matmul(
                &mut layer.act,
                input,
                false,
                &layer.weight.value,
                true,
                rows,
                i,
                o,
            );
            let masked = match dropout.as_mut() {
                Some((p, rng)) if l < last => {
                    dropout_mask(*p, rng, &mut layer.gate);
                    true
                }
                _ => false,
            };
            let bias = &layer.bias.value;
            layer
                .act
                .par_chunks_mut(ROWS_PER_TASK * o)
                .zip(layer.gate.par_chunks_mut(ROWS_PER_TASK * o))
                .for_each(|(act, gate)| {
                    for (a_row, g_row) in act.chunks_exact_mut(o).zip(gate.chunks_exact_mut(o)) {
                        for ((a, g), &b) in a_row.iter_mut().zip(g_row).zip(bias) {
                            let pre = *a + b;
                            let keep = if masked { *g } else { 1.0 };
                            *a = pre.max(0.0) * keep;
                            *g = if pre >= 0.0 { keep } else { 0.0 };
                        }
                    }
                });
        }
    }

    /// Backward from `d` (d loss / d output, `rows x outputs`, consumed) to every parameter's
    /// gradient, and to `d_input` (`rows x inputs`) when given. `scratch` is a second buffer;
    /// both are resized as needed.
    fn backward(
        &mut self,
        x: &[f32],
        rows: usize,
        d: &mut Vec<f32>,
        scratch: &mut Vec<f32>,
        mut d_input: Option<&mut Vec<f32>>,
    ) {
        for l in (0..self.layers.len()).rev() {
            let (below, rest) = self.layers.split_at_mut(l);
            let input = below.last().map_or(x, |p| &p.act[..]);
            let layer = &mut rest[0];
            let (i, o) = (layer.inputs, layer.outputs);
            // d pre-activation = d act * gate, and the bias gradient (its column sums) with it.
            let gb = d[..rows * o]
                .par_chunks_mut(ROWS_PER_TASK * o)
                .zip(layer.gate.par_chunks(ROWS_PER_TASK * o))
                .map(|(d, g)| {
                    let mut sums = vec![0f32; o];
                    for (d_row, g_row) in d.chunks_exact_mut(o).zip(g.chunks_exact(o)) {
                        for ((d, &g), s) in d_row.iter_mut().zip(g_row).zip(sums.iter_mut()) {
                            *d *= g;
                            *s += *d;
                        }
                    }
                    sums
                })
                .reduce(
                    || vec![0f32; o],
                    |mut a, b| {
                        a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                        a
                    },
                );
            layer.bias.grad.copy_from_slice(&gb);
            // d W = d_pre^T (o x rows) * input (rows x i)
            matmul(&mut layer.weight.grad, d, true, input, false, o, rows, i);
            let target = match (l, d_input.as_deref_mut()) {
                (0, None) => continue,
                (0, Some(di)) => di,
                _ => &mut *scratch,
            };
            target.resize(rows * i, 0.0);
            // d input = d_pre (rows x o) * W (o x i)
            matmul(target, d, false, &layer.weight.value, false, rows, o, i);
            if l > 0 {
                std::mem::swap(d, scratch);
            }
        }
    }

    fn adam(&mut self, a: &Adam, scale_m: f64, scale_v: f64) {
        for l in &mut self.layers {
            l.weight.adam(a, scale_m, scale_v);
            l.bias.adam(a, scale_m, scale_v);
        }
    }
}

fn set(
    var: &Var,
    values: &[f32],
    shape: impl Into<candle_core::Shape>,
    dev: &candle_core::Device,
) -> Result<(), EmbedError> {
    var.set(&Tensor::from_slice(values, shape, dev)?)?;
    Ok(())
}

/// `u = y / sqrt(|y|^2 + eps)` row by row (`rows x h`), keeping the norms.
fn normalise(y: &[f32], h: usize, u: &mut Vec<f32>, norm: &mut Vec<f32>) {
    let rows = y.len() / h;
    u.resize(rows * h, 0.0);
    norm.resize(rows, 0.0);
    u.par_chunks_mut(h)
        .zip(norm.par_iter_mut())
        .zip(y.par_chunks(h))
        .for_each(|((u, n), y)| {
            *n = (y.iter().map(|v| v * v).sum::<f32>() + NORM_EPS2 as f32).sqrt();
            u.iter_mut().zip(y).for_each(|(u, &y)| *u = y / *n);
        });
}

/// Backward of [`normalise`] with the upstream gradient scaled per row:
/// `d_y = (s d_u - u (u . s d_u)) / n` with `s = scale[row]` (1 when `scale` is empty).
fn normalise_backward(
    u: &[f32],
    norm: &[f32],
    d_u: &[f32],
    scale: &[f32],
    h: usize,
    d_y: &mut Vec<f32>,
) {
    d_y.resize(u.len(), 0.0);
    d_y.par_chunks_mut(h).enumerate().for_each(|(r, dy)| {
        let (u, du) = (&u[r * h..(r + 1) * h], &d_u[r * h..(r + 1) * h]);
        let s = scale.get(r).copied().unwrap_or(1.0);
        let dot: f32 = u.iter().zip(du).map(|(u, d)| u * d * s).sum();
        let n = norm[r];
        for ((dy, &u), &du) in dy.iter_mut().zip(u).zip(du) {
            *dy = (du * s - u * dot) / n;
        }
    });
}

/// Per tower, the batch it saw in the last forward pass.
#[derive(Default)]
struct TowerBatch {
    used: bool,
    x: Vec<f32>,
    coeff: Vec<f32>,
    /// Normalised output and its row norms.
    u: Vec<f32>,
    norm: Vec<f32>,
}

/// The network in plain buffers, trained one batch at a time by [`FusedNet::step`].
pub(crate) struct FusedNet {
    towers: [Option<FusedMlp>; 3],
    fusion: FusedMlp,
    hidden: usize,
    adam: Adam,
    steps: i32,
    batch: [TowerBatch; 3],
    fused: Vec<f32>,
    z: Vec<f32>,
    z_norm: Vec<f32>,
    /// `b x b` logits / loss gradient / its symmetric part.
    sim: Vec<f32>,
    grad: Vec<f32>,
    sym: Vec<f32>,
    /// Backward buffers: dL/dZ, the gradient flowing down an MLP and its partner, dL/d fused.
    d_z: Vec<f32>,
    d: Vec<f32>,
    scratch: Vec<f32>,
    d_fused: Vec<f32>,
}

impl FusedNet {
    pub(crate) fn from_candle(net: &Net, hidden: usize, adam: Adam) -> Result<Self, EmbedError> {
        let mut towers = [None, None, None];
        for (t, c) in towers.iter_mut().zip(&net.towers) {
            if let Some(c) = c {
                *t = Some(FusedMlp::from_candle(c)?);
            }
        }
        Ok(FusedNet {
            towers,
            fusion: FusedMlp::from_candle(&net.fusion)?,
            hidden,
            adam,
            steps: 0,
            batch: Default::default(),
            fused: Vec::new(),
            z: Vec::new(),
            z_norm: Vec::new(),
            sim: Vec::new(),
            grad: Vec::new(),
            sym: Vec::new(),
            d_z: Vec::new(),
            d: Vec::new(),
            scratch: Vec::new(),
            d_fused: Vec::new(),
        })
    }

    /// Copies the trained weights into `net`'s variables.
    pub(crate) fn store(&self, net: &Net) -> Result<(), EmbedError> {
        for (t, c) in self.towers.iter().zip(&net.towers) {
            if let (Some(t), Some(c)) = (t, c) {
                t.store(c)?;
            }
        }
        self.fusion.store(&net.fusion)
    }

    /// Unit-norm fused embeddings of the rows `idx` (`rows x hidden`, in `self.z`).
    fn forward(
        &mut self,
        prep: &Prepared,
        idx: &[usize],
        mut dropout: Option<(f32, &mut Xoshiro256PlusPlus)>,
    ) -> Result<(), EmbedError> {
        let (rows, h) = (idx.len(), self.hidden);
        self.fused.clear();
        self.fused.resize(rows * h, 0.0);
        let mut any = false;
        for (m, (tower, tb)) in self.towers.iter_mut().zip(&mut self.batch).enumerate() {
            tb.used = false;
            let Some(tower) = tower else { continue };
            if !prep.gather(m, idx, &mut tb.x, &mut tb.coeff) {
                continue;
            }
            tb.used = true;
            any = true;
            tower.forward(&tb.x, rows, &mut dropout);
            normalise(tower.out(), h, &mut tb.u, &mut tb.norm);
            let (u, coeff) = (&tb.u, &tb.coeff);
            self.fused
                .par_chunks_mut(h)
                .zip(u.par_chunks(h))
                .zip(coeff.par_iter())
                .for_each(|((f, u), &c)| f.iter_mut().zip(u).for_each(|(f, &u)| *f += u * c));
        }
        if !any {
            return Err(EmbedError::Config("batch has no modality".into()));
        }
        self.fusion.forward(&self.fused, rows, &mut dropout);
        normalise(self.fusion.out(), h, &mut self.z, &mut self.z_norm);
        Ok(())
    }

    /// Loss of the rows `idx` against target probabilities `q` (`b x b`), and the gradient of
    /// every parameter (left in the layers).
    pub(crate) fn loss_and_grads(
        &mut self,
        prep: &Prepared,
        idx: &[usize],
        q: &[f32],
        fused_tau: f32,
        dropout: Option<(f32, &mut Xoshiro256PlusPlus)>,
    ) -> Result<f32, EmbedError> {
        let (b, h) = (idx.len(), self.hidden);
        self.forward(prep, idx, dropout)?;
        // S_u / fused_tau, the KL gradient G, and dL/dZ = (G + G^T) Z / fused_tau.
        let inv_tau = (1.0 / fused_tau as f64) as f32;
        for buf in [&mut self.sim, &mut self.grad, &mut self.sym] {
            buf.resize(b * b, 0.0);
        }
        matmul(&mut self.sim, &self.z, false, &self.z, true, b, h, b);
        self.sim.par_iter_mut().for_each(|s| *s *= inv_tau);
        let loss = kl_rows_into(q, &self.sim, b, &mut self.grad);
        symmetrise_into(&self.grad, b, &mut self.sym);
        let mut d_z = std::mem::take(&mut self.d_z);
        d_z.resize(b * h, 0.0);
        matmul(&mut d_z, &self.sym, false, &self.z, false, b, b, h);
        d_z.par_iter_mut().for_each(|v| *v *= inv_tau);
        // Fusion MLP, then each tower with d u_m = coeff_m * d fused.
        let (mut d, mut scratch) = (
            std::mem::take(&mut self.d),
            std::mem::take(&mut self.scratch),
        );
        let mut d_fused = std::mem::take(&mut self.d_fused);
        normalise_backward(&self.z, &self.z_norm, &d_z, &[], h, &mut d);
        self.fusion
            .backward(&self.fused, b, &mut d, &mut scratch, Some(&mut d_fused));
        for (tower, tb) in self.towers.iter_mut().zip(&self.batch) {
            let Some(tower) = tower.as_mut().filter(|_| tb.used) else {
                continue;
            };
            normalise_backward(&tb.u, &tb.norm, &d_fused, &tb.coeff, h, &mut d);
            tower.backward(&tb.x, b, &mut d, &mut scratch, None);
        }
        (self.d_z, self.d, self.scratch) = (d_z, d, scratch);
        self.d_fused = d_fused;
        Ok(loss)
    }

    /// One Adam step on the gradients of [`FusedNet::loss_and_grads`]; towers that saw no row
    /// of the batch keep their weights and moments, as candle skips variables without gradient.
    pub(crate) fn adam_step(&mut self) {
        self.steps += 1;
        let scale_m = 1.0 / (1.0 - self.adam.beta1.powi(self.steps));
        let scale_v = 1.0 / (1.0 - self.adam.beta2.powi(self.steps));
        let a = self.adam;
        for (tower, tb) in self.towers.iter_mut().zip(&self.batch) {
            if let Some(t) = tower.as_mut().filter(|_| tb.used) {
                t.adam(&a, scale_m, scale_v);
            }
        }
        self.fusion.adam(&a, scale_m, scale_v);
    }

    /// Every parameter in [`Net::named`] order.
    #[cfg(test)]
    fn params_mut(&mut self) -> Vec<&mut Param> {
        let mlps = self.towers.iter_mut().flatten().chain([&mut self.fusion]);
        mlps.flat_map(|m| m.layers.iter_mut())
            .flat_map(|l| [&mut l.weight, &mut l.bias])
            .collect()
    }

    /// Gradients by safetensors name (`video.0.weight`, ...), for comparing with candle.
    #[cfg(test)]
    pub(crate) fn grads(&self) -> Vec<(String, &[f32])> {
        let mut out = Vec::new();
        let names = crate::model::MODALITIES.iter().copied().chain(["fusion"]);
        let mlps = self
            .towers
            .iter()
            .map(Option::as_ref)
            .chain([Some(&self.fusion)]);
        for (name, mlp) in names.zip(mlps) {
            let Some(mlp) = mlp else { continue };
            for (l, layer) in mlp.layers.iter().enumerate() {
                out.push((format!("{name}.{l}.weight"), &layer.weight.grad[..]));
                out.push((format!("{name}.{l}.bias"), &layer.bias.grad[..]));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ProjectorConfig;
    use crate::features::{control_feature_dim, control_features, ControlStats};
    use crate::loss::softmax_rows;
    use crate::synth::{generate, SynthConfig};
    use candle_core::Device;
    use rand::SeedableRng;

    /// A batch with every path the step has: video missing from every third row (so fusion
    /// coefficients vary by row), predicate rows that are all zero (ReLU inputs exactly 0 at the
    /// zero-initialised first bias), dropout on.
    fn setup(n: usize) -> (ProjectorConfig, Prepared, Vec<f32>) {
        let cfg = ProjectorConfig::bddx();
        let mut d = generate(
            &SynthConfig {
                n,
                ..SynthConfig::default()
            },
            &cfg,
        );
        if let Some(v) = d.inputs.video.as_mut() {
            v.present = (0..n).map(|r| r % 3 != 0).collect();
        }
        if let Some(p) = d.inputs.predicates.as_mut() {
            for r in (0..n).step_by(4) {
                p.values[r * cfg.predicate_dim..(r + 1) * cfg.predicate_dim].fill(0.0);
            }
        }
        let presence = d.inputs.validate(&cfg).unwrap();
        let stats = ControlStats::fit(
            cfg.control_norm,
            &control_features(&cfg, &d.inputs.control.as_ref().unwrap().values, n),
            control_feature_dim(&cfg),
            &presence[1],
        );
        let prep = Prepared::new(&cfg, Some(&stats), &d.inputs, &presence);
        // Target: a sharp softmax of a seeded random similarity.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
        let logits: Vec<f32> = (0..n * n)
            .map(|_| rand::Rng::random::<f32>(&mut rng))
            .collect();
        (cfg, prep, softmax_rows(&logits, n, 4.0))
    }

    /// The fused gradients of every parameter equal candle's autograd through the same network,
    /// with the same dropout masks, to 1e-4 of the tensor's largest gradient; the losses to 1e-6.
    #[test]
    fn fused_gradients_match_candle_autograd() {
        let n = 48;
        let (cfg, prep, q) = setup(n);
        let dev = Device::Cpu;
        let net = Net::init(&cfg, &mut Xoshiro256PlusPlus::seed_from_u64(1), &dev).unwrap();
        let idx: Vec<usize> = (0..n).collect();
        let fused_tau = 0.5;

        let mut rng = Xoshiro256PlusPlus::seed_from_u64(2);
        let z = net
            .forward(&prep.batch(&idx, &dev).unwrap(), Some((0.2, &mut rng)))
            .unwrap();
        let zd = z.detach();
        let su = (zd.matmul(&zd.t().unwrap()).unwrap() / fused_tau as f64).unwrap();
        let su = su.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (want_loss, g) = crate::loss::kl_rows(&q, &su, n);
        let mut sym = vec![0f32; n * n];
        symmetrise_into(&g, n, &mut sym);
        let gz = (Tensor::from_vec(sym, (n, n), &dev)
            .unwrap()
            .matmul(&zd)
            .unwrap()
            / fused_tau as f64)
            .unwrap();
        let grads = z.mul(&gz).unwrap().sum_all().unwrap().backward().unwrap();

        let adam = Adam {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        };
        let mut fused = FusedNet::from_candle(&net, cfg.hidden, adam).unwrap();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(2);
        let loss = fused
            .loss_and_grads(&prep, &idx, &q, fused_tau, Some((0.2, &mut rng)))
            .unwrap();
        assert!(
            (loss - want_loss).abs() < 1e-6,
            "loss {loss} vs candle {want_loss}"
        );

        let named = net.named();
        let got = fused.grads();
        assert_eq!(got.len(), named.len());
        for ((name, var), (gname, g)) in named.iter().zip(&got) {
            assert_eq!(name, gname);
            let want = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: candle has no gradient"))
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let scale = want.iter().fold(0f32, |a, v| a.max(v.abs()));
            let err = want
                .iter()
                .zip(*g)
                .fold(0f32, |a, (w, g)| a.max((w - g).abs()));
            assert!(
                err <= 1e-4 * scale + 1e-9,
                "{name}: max |fused - candle| = {err:e}, max |candle| = {scale:e}"
            );
        }
    }

    /// Given the same gradients, the fused Adam step moves every weight as candle's `AdamW`
    /// (three steps, checked on the weights written back into candle variables).
    #[test]
    fn fused_adam_step_matches_candle_adamw() {
        use candle_nn::{AdamW, Optimizer, ParamsAdamW};
        let n = 32;
        let (cfg, prep, q) = setup(n);
        let dev = Device::Cpu;
        let idx: Vec<usize> = (0..n).collect();
        let adam = Adam {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        };
        let reference = Net::init(&cfg, &mut Xoshiro256PlusPlus::seed_from_u64(3), &dev).unwrap();
        let mut opt = AdamW::new(
            reference.vars(),
            ParamsAdamW {
                lr: adam.lr,
                weight_decay: 0.0,
                ..ParamsAdamW::default()
            },
        )
        .unwrap();
        let net = Net::init(&cfg, &mut Xoshiro256PlusPlus::seed_from_u64(3), &dev).unwrap();
        let mut fused = FusedNet::from_candle(&net, cfg.hidden, adam).unwrap();
        for _ in 0..3 {
            let z = reference
                .forward(&prep.batch(&idx, &dev).unwrap(), None)
                .unwrap();
            let zd = z.detach();
            let su = zd.matmul(&zd.t().unwrap()).unwrap();
            let su = su.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let (_, g) = crate::loss::kl_rows(&q, &su, n);
            let mut sym = vec![0f32; n * n];
            symmetrise_into(&g, n, &mut sym);
            let gz = Tensor::from_vec(sym, (n, n), &dev)
                .unwrap()
                .matmul(&zd)
                .unwrap();
            let grads = z.mul(&gz).unwrap().sum_all().unwrap().backward().unwrap();
            opt.step(&grads).unwrap();
            // Marks every tower as used by the batch, then takes candle's gradients.
            fused.loss_and_grads(&prep, &idx, &q, 1.0, None).unwrap();
            let named = reference.named();
            for (param, (_, var)) in fused.params_mut().into_iter().zip(&named) {
                let g = grads.get(var.as_tensor()).unwrap();
                param.grad = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            }
            fused.adam_step();
        }
        fused.store(&net).unwrap();
        for ((name, want), (_, got)) in reference.named().iter().zip(net.named()) {
            let w = want
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let g = got
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let err = w
                .iter()
                .zip(&g)
                .fold(0f32, |a, (w, g)| a.max((w - g).abs()));
            assert!(err < 1e-6, "{name}: max |fused - candle| = {err:e}");
        }
    }
}
