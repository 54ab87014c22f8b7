//! What PDCE does, measured: a small autoregressive digit decoder (candle, CPU) reads the 28
//! control values and writes the next speed as "dd.ddd"; it is trained once with CE and once
//! with PDCE (same seed, init, batches and budget) and compared on dev with the kinematic
//! baseline (last speed + 0.5 s x last acceleration; last course), which needs no learning.

use std::path::Path;

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{Linear, Module, Optimizer};
use rand::distr::weighted::WeightedIndex;
use rand::distr::Distribution;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use safeauto_pipeline::eval::{signal_metrics, SignalMetrics};
use safeauto_pipeline::pdce::{loss_batch, sigma_at, DigitVocab};

const DOT: u32 = 10;
const VOCAB: usize = 11;
/// "dd.ddd": 5 digits and the dot.
const STEPS: usize = 6;
const INPUT: usize = 28;
const FEATURES: usize = INPUT + STEPS * VOCAB + STEPS;
const DIGITS: DigitVocab = DigitVocab {
    digits: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9],
    dot: DOT,
};

#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error(transparent)]
    Dataset(#[from] safeauto_pipeline::dataset::DatasetError),
    #[error("{0}")]
    Empty(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Pdce(#[from] safeauto_pipeline::pdce::PdceError),
    #[error("plot {file}: {detail}")]
    Plot { file: String, detail: String },
}

/// One bddx-real row as the experiment needs it.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub id: String,
    pub control: [f32; INPUT],
    pub next_speed: f32,
    pub next_course: f32,
}

/// Reads a bddx-real JSONL file into experiment rows.
pub fn load_rows(path: &Path) -> Result<Vec<Row>, ExperimentError> {
    Ok(safeauto_pipeline::dataset::load_bddx(path)?
        .into_iter()
        .map(|r| {
            let mut control = [0f32; INPUT];
            control.copy_from_slice(&r.control_vec());
            Row {
                id: r.id,
                control,
                next_speed: r.next.speed,
                next_course: r.next.course,
            }
        })
        .collect())
}

/// Budget and seed; the defaults train both models in well under a minute on 2 idle cores.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExperimentConfig {
    pub seed: u64,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub hidden: usize,
    /// Samples drawn for the distribution plot.
    pub samples: usize,
    /// Dev row whose sampled distribution is reported.
    pub plot_row: usize,
    /// Released weight compounding (`W_{i+1} = W_i^2 p_i`) instead of the paper's product.
    pub compat: bool,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        ExperimentConfig {
            seed: 7,
            epochs: 100,
            batch: 64,
            lr: 2e-3,
            hidden: 128,
            samples: 1000,
            plot_row: 0,
            compat: true,
        }
    }
}

/// Progress of one training run, for a progress bar.
#[derive(Debug, Clone, Serialize)]
pub struct Progress {
    pub model: &'static str,
    pub epoch: usize,
    pub epochs: usize,
    pub loss: f32,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelResult {
    pub name: &'static str,
    pub final_train_loss: f32,
    /// Greedy, format-constrained decoding of dev.
    pub speed: SignalMetrics,
}

#[derive(Debug, Clone, Serialize)]
pub struct SampledDistribution {
    pub row_id: String,
    pub ground_truth: f64,
    pub ce: Vec<f64>,
    pub pdce: Vec<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ExperimentReport {
    pub config: ExperimentConfig,
    pub train_rows: usize,
    pub dev_rows: usize,
    /// Targets outside [0, 99.999] clamped to fit "dd.ddd".
    pub clamped_targets: usize,
    pub kinematic_speed: SignalMetrics,
    /// Course x2 (undoing the halving), last value carried forward.
    pub kinematic_course: SignalMetrics,
    pub ce: ModelResult,
    pub pdce: ModelResult,
    /// RMSE ratio PDCE / CE and PDCE / kinematic (below 1 = PDCE better).
    pub pdce_over_ce_rmse: Option<f64>,
    pub pdce_over_kinematic_rmse: Option<f64>,
    pub distribution: SampledDistribution,
}

fn tokens(speed: f32) -> [u32; STEPS] {
    let s = safeauto_pipeline::format::number(f64::from(speed.clamp(0.0, 99.999)), 2, 3);
    let mut t = [0u32; STEPS];
    for (k, c) in s.bytes().take(STEPS).enumerate() {
        t[k] = if c == b'.' { DOT } else { u32::from(c - b'0') };
    }
    t
}

fn value(t: &[u32]) -> f64 {
    let d = |k: usize| f64::from(t[k]);
    10.0 * d(0) + d(1) + 0.1 * d(3) + 0.01 * d(4) + 0.001 * d(5)
}

/// Per-feature standardisation fitted on train.
struct Scaler {
    mean: [f32; INPUT],
    std: [f32; INPUT],
}

impl Scaler {
    fn fit(rows: &[Row]) -> Self {
        let n = rows.len() as f32;
        let mut mean = [0f32; INPUT];
        let mut std = [0f32; INPUT];
        for r in rows {
            for (m, &x) in mean.iter_mut().zip(&r.control) {
                *m += x / n;
            }
        }
        for r in rows {
            for ((s, &x), &m) in std.iter_mut().zip(&r.control).zip(&mean) {
                *s += (x - m).powi(2) / n;
            }
        }
        std.iter_mut().for_each(|s| *s = s.sqrt().max(1e-3));
        Scaler { mean, std }
    }
}

struct Decoder {
    layers: [Linear; 3],
    vars: Vec<Var>,
}

impl Decoder {
    /// Kaiming-normal init from the experiment's own RNG, so both models start identical.
    fn new(hidden: usize, rng: &mut Xoshiro256PlusPlus) -> Result<Self, ExperimentError> {
        let mut vars = Vec::new();
        let mut layer = |fan_in: usize, fan_out: usize| -> Result<Linear, ExperimentError> {
            let scale = (2.0 / fan_in as f64).sqrt();
            let w: Vec<f32> = (0..fan_in * fan_out)
                .map(|_| (rng.sample::<f64, _>(StandardNormal) * scale) as f32)
                .collect();
            let w = Var::from_tensor(&Tensor::from_vec(w, (fan_out, fan_in), &Device::Cpu)?)?;
            let b = Var::from_tensor(&Tensor::zeros(fan_out, DType::F32, &Device::Cpu)?)?;
            let l = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
            vars.push(w);
            vars.push(b);
            Ok(l)
        };
        let layers = [
            layer(FEATURES, hidden)?,
            layer(hidden, hidden)?,
            layer(hidden, VOCAB)?,
        ];
        Ok(Decoder { layers, vars })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor, ExperimentError> {
        let h = self.layers[0].forward(x)?.relu()?;
        let h = self.layers[1].forward(&h)?.relu()?;
        Ok(self.layers[2].forward(&h)?)
    }
}

/// Feature row for step `t` given the prefix tokens before it.
fn features(scaled: &[f32; INPUT], prefix: &[u32], t: usize, out: &mut Vec<f32>) {
    out.extend_from_slice(scaled);
    let base = out.len();
    out.resize(base + STEPS * VOCAB + STEPS, 0.0);
    for (j, &tok) in prefix.iter().enumerate().take(t) {
        out[base + j * VOCAB + tok as usize] = 1.0;
    }
    out[base + STEPS * VOCAB + t] = 1.0;
}

fn scale(row: &Row, s: &Scaler) -> [f32; INPUT] {
    let mut x = [0f32; INPUT];
    for (k, xk) in x.iter_mut().enumerate() {
        *xk = (row.control[k] - s.mean[k]) / s.std[k];
    }
    x
}

fn train(
    name: &'static str,
    rows: &[Row],
    scaler: &Scaler,
    cfg: &ExperimentConfig,
    pdce: bool,
    progress: &mut dyn FnMut(Progress),
) -> Result<(Decoder, f32), ExperimentError> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(cfg.seed);
    let model = Decoder::new(cfg.hidden, &mut rng)?;
    let mut opt = candle_nn::AdamW::new(
        model.vars.clone(),
        candle_nn::ParamsAdamW {
            lr: cfg.lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let scaled: Vec<[f32; INPUT]> = rows.iter().map(|r| scale(r, scaler)).collect();
    let targets: Vec<[u32; STEPS]> = rows.iter().map(|r| tokens(r.next_speed)).collect();
    let mut order: Vec<usize> = (0..rows.len()).collect();
    let steps_per_epoch = rows.len().div_ceil(cfg.batch.max(1));
    let max_step = (cfg.epochs * steps_per_epoch).max(1);
    let mut step = 0;
    let mut last = f32::NAN;
    for epoch in 0..cfg.epochs {
        order.shuffle(&mut rng);
        let mut sum = 0f32;
        for chunk in order.chunks(cfg.batch.max(1)) {
            let mut x = Vec::with_capacity(chunk.len() * STEPS * FEATURES);
            let mut y = Vec::with_capacity(chunk.len() * STEPS);
            for &i in chunk {
                for t in 0..STEPS {
                    features(&scaled[i], &targets[i], t, &mut x);
                }
                y.extend_from_slice(&targets[i]);
            }
            let x = Tensor::from_vec(x, (chunk.len() * STEPS, FEATURES), &Device::Cpu)?;
            let logits = model.forward(&x)?;
            // CE is PDCE at sigma 0; PDCE anneals sigma from 0.01 to 0.35 as the release does.
            let sigma = if pdce {
                sigma_at(step as f64 / max_step as f64)
            } else {
                0.0
            };
            let loss = loss_batch(&logits, &y, STEPS, &DIGITS, sigma, cfg.compat)?;
            opt.backward_step(&loss)?;
            sum += loss.to_scalar::<f32>()?;
            step += 1;
        }
        last = sum / steps_per_epoch as f32;
        progress(Progress {
            model: name,
            epoch: epoch + 1,
            epochs: cfg.epochs,
            loss: last,
        });
    }
    Ok((model, last))
}

/// Decodes "dd.ddd" for every input: greedy, or sampled at temperature 1 when `rng` is given.
/// The format is enforced (digits only at digit places, '.' at place 2).
fn decode(
    model: &Decoder,
    inputs: &[[f32; INPUT]],
    mut rng: Option<&mut Xoshiro256PlusPlus>,
) -> Result<Vec<f64>, ExperimentError> {
    let n = inputs.len();
    let mut seqs = vec![[0u32; STEPS]; n];
    for t in 0..STEPS {
        if t == 2 {
            seqs.iter_mut().for_each(|s| s[t] = DOT);
            continue;
        }
        let mut x = Vec::with_capacity(n * FEATURES);
        for (inp, s) in inputs.iter().zip(&seqs) {
            features(inp, s, t, &mut x);
        }
        let x = Tensor::from_vec(x, (n, FEATURES), &Device::Cpu)?;
        let digit_logits = model.forward(&x)?.narrow(1, 0, 10)?;
        let probs = candle_nn::ops::softmax(&digit_logits, D::Minus1)?.to_vec2::<f32>()?;
        for (s, p) in seqs.iter_mut().zip(&probs) {
            let greedy = || {
                p.iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map_or(0, |(k, _)| k as u32)
            };
            s[t] = match rng.as_deref_mut() {
                None => greedy(),
                // A softmax row always has a positive weight; greedy only if it were degenerate.
                Some(r) => WeightedIndex::new(p.iter().copied())
                    .map_or_else(|_| greedy(), |w| w.sample(r) as u32),
            };
        }
    }
    Ok(seqs.iter().map(|s| value(s)).collect())
}

/// Trains CE and PDCE on `train`, evaluates both and the kinematic baseline on `dev`.
pub fn run(
    train_rows: &[Row],
    dev: &[Row],
    cfg: &ExperimentConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<ExperimentReport, ExperimentError> {
    if train_rows.is_empty() || dev.is_empty() {
        return Err(ExperimentError::Empty(format!(
            "need train and dev rows, got {} and {}",
            train_rows.len(),
            dev.len()
        )));
    }
    let scaler = Scaler::fit(train_rows);
    let clamped = train_rows
        .iter()
        .chain(dev)
        .filter(|r| !(0.0..=99.999).contains(&r.next_speed))
        .count();
    let speed_gt: Vec<f64> = dev.iter().map(|r| f64::from(r.next_speed)).collect();
    let kin_speed: Vec<(f64, Option<f64>)> = dev
        .iter()
        .zip(&speed_gt)
        .map(|(r, &g)| {
            (
                g,
                Some(f64::from(r.control[6]) + 0.5 * f64::from(r.control[20])),
            )
        })
        .collect();
    let kin_course: Vec<(f64, Option<f64>)> = dev
        .iter()
        .map(|r| {
            (
                2.0 * f64::from(r.next_course),
                Some(2.0 * f64::from(r.control[27])),
            )
        })
        .collect();
    let inputs: Vec<[f32; INPUT]> = dev.iter().map(|r| scale(r, &scaler)).collect();
    let plot_row = cfg.plot_row.min(dev.len() - 1);
    let mut results = Vec::new();
    let mut samples = Vec::new();
    for (name, pdce) in [("ce", false), ("pdce", true)] {
        let (model, final_loss) = train(name, train_rows, &scaler, cfg, pdce, progress)?;
        let pred = decode(&model, &inputs, None)?;
        let pairs: Vec<(f64, Option<f64>)> = speed_gt
            .iter()
            .zip(&pred)
            .map(|(&g, &p)| (g, Some(p)))
            .collect();
        results.push(ModelResult {
            name,
            final_train_loss: final_loss,
            speed: signal_metrics(&pairs),
        });
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(cfg.seed ^ 0xD1CE);
        let many = vec![inputs[plot_row]; cfg.samples];
        samples.push(decode(&model, &many, Some(&mut rng))?);
    }
    let pdce_res = results
        .pop()
        .ok_or_else(|| ExperimentError::Empty("no PDCE result".into()))?;
    let ce_res = results
        .pop()
        .ok_or_else(|| ExperimentError::Empty("no CE result".into()))?;
    let kinematic_speed = signal_metrics(&kin_speed);
    let ratio = |a: Option<f64>, b: Option<f64>| Some(a? / b?);
    let pdce_samples = samples.pop().unwrap_or_default();
    let ce_samples = samples.pop().unwrap_or_default();
    Ok(ExperimentReport {
        config: cfg.clone(),
        train_rows: train_rows.len(),
        dev_rows: dev.len(),
        clamped_targets: clamped,
        pdce_over_ce_rmse: ratio(pdce_res.speed.rmse, ce_res.speed.rmse),
        pdce_over_kinematic_rmse: ratio(pdce_res.speed.rmse, kinematic_speed.rmse),
        kinematic_speed,
        kinematic_course: signal_metrics(&kin_course),
        distribution: SampledDistribution {
            row_id: dev[plot_row].id.clone(),
            ground_truth: speed_gt[plot_row],
            ce: ce_samples,
            pdce: pdce_samples,
        },
        ce: ce_res,
        pdce: pdce_res,
    })
}

/// Histogram of the sampled next-speed values of both models with the ground truth marked,
/// like the paper's Figure 2, as SVG.
pub fn plot_distribution(d: &SampledDistribution, path: &Path) -> Result<(), ExperimentError> {
    use plotters::prelude::*;
    let file = path.display().to_string();
    let err = |e: &dyn std::fmt::Display| ExperimentError::Plot {
        file: file.clone(),
        detail: e.to_string(),
    };
    let all = d.ce.iter().chain(&d.pdce).copied().chain([d.ground_truth]);
    let lo = all.clone().fold(f64::INFINITY, f64::min).floor() - 0.5;
    let hi = all.fold(f64::NEG_INFINITY, f64::max).ceil() + 0.5;
    let bins = 60usize;
    let width = (hi - lo) / bins as f64;
    let hist = |v: &[f64]| -> Vec<(f64, f64)> {
        let mut h = vec![0f64; bins];
        for &x in v {
            let b = (((x - lo) / width) as usize).min(bins - 1);
            h[b] += 1.0 / v.len().max(1) as f64;
        }
        h.iter()
            .enumerate()
            .map(|(i, &c)| (lo + (i as f64 + 0.5) * width, c))
            .collect()
    };
    let (hc, hp) = (hist(&d.ce), hist(&d.pdce));
    let top = hc
        .iter()
        .chain(&hp)
        .map(|p| p.1)
        .fold(0.0, f64::max)
        .max(0.01)
        * 1.1;
    let root = SVGBackend::new(path, (800, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Sampled next speed, dev row {} (truth {:.3} m/s)",
                d.row_id, d.ground_truth
            ),
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(lo..hi, 0.0..top)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("speed (m/s)")
        .y_desc("share of samples")
        .draw()
        .map_err(|e| err(&e))?;
    chart
        .draw_series(LineSeries::new(hc, &BLUE))
        .map_err(|e| err(&e))?
        .label("CE")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    chart
        .draw_series(LineSeries::new(hp, &RED))
        .map_err(|e| err(&e))?
        .label("PDCE")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    chart
        .draw_series(LineSeries::new(
            vec![(d.ground_truth, 0.0), (d.ground_truth, top)],
            &BLACK,
        ))
        .map_err(|e| err(&e))?
        .label("ground truth")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speed_tokens_roundtrip() {
        assert_eq!(tokens(4.632), [0, 4, DOT, 6, 3, 2]);
        assert!((value(&tokens(12.46)) - 12.46).abs() < 1e-9);
        assert_eq!(tokens(-0.5), [0, 0, DOT, 0, 0, 0]);
    }

    #[test]
    fn tiny_run_learns_something() -> Result<(), ExperimentError> {
        // Synthetic rows whose next speed equals the last speed: the decoder must beat a
        // constant guess after a short budget.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let rows: Vec<Row> = (0..256)
            .map(|i| {
                let mut control = [0f32; INPUT];
                let v: f32 = rng.random_range(0.0..20.0);
                control[..7].fill(v);
                Row {
                    id: format!("r{i}"),
                    control,
                    next_speed: v,
                    next_course: 0.0,
                }
            })
            .collect();
        let cfg = ExperimentConfig {
            epochs: 30,
            samples: 50,
            ..Default::default()
        };
        let r = run(&rows[..200], &rows[200..], &cfg, &mut |_| {})?;
        let mean = rows[200..]
            .iter()
            .map(|r| f64::from(r.next_speed))
            .sum::<f64>()
            / 56.0;
        let constant = (rows[200..]
            .iter()
            .map(|r| (f64::from(r.next_speed) - mean).powi(2))
            .sum::<f64>()
            / 56.0)
            .sqrt();
        assert!(
            r.ce.speed.rmse.unwrap() < 0.5 * constant,
            "{:?} vs {constant}",
            r.ce.speed.rmse
        );
        assert!(r.pdce.speed.rmse.unwrap() < 0.5 * constant);
        assert_eq!(r.distribution.ce.len(), 50);
        Ok(())
    }
}
