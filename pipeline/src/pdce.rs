//! Position-Dependent Cross-Entropy (paper §3.1, released `llava_llama.py`): the digits of a
//! fixed-format number get soft targets from a Gaussian around the true digit, weighted so that
//! a wrong leading digit costs more than a wrong last one. Everything else gets plain CE.
//!
//! Both CE and PDCE are written as one soft-target matrix Q against `log_softmax(logits)`, so
//! sigma -> 0 gives exactly CE and the backward pass is candle's own.

use candle_core::{DType, Device, Tensor, D};

/// sigma annealing of the release: `0.01 * (0.35/0.01)^progress`, progress clamped to [0, 1].
pub fn sigma_at(progress: f64) -> f64 {
    const S0: f64 = 0.01;
    const S1: f64 = 0.35;
    S0 * (S1 / S0).powf(progress.clamp(0.0, 1.0))
}

/// Token ids of the characters PDCE looks at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DigitVocab {
    /// Token id of '0'..'9'.
    pub digits: [u32; 10],
    /// Token id of '.'.
    pub dot: u32,
}

impl DigitVocab {
    fn digit_of(&self, token: u32) -> Option<u8> {
        self.digits
            .iter()
            .position(|&d| d == token)
            .map(|p| p as u8)
    }
}

/// Standard normal CDF (erf by Abramowitz-Stegun 7.1.26, |error| < 1.5e-7).
fn phi(x: f64) -> f64 {
    let z = x / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-z * z).exp();
    0.5 * (1.0 + if z >= 0.0 { erf } else { -erf })
}

/// Soft target over 0..9 for one digit: Phi((k+.5-d)/sigma) - Phi((k-.5-d)/sigma), renormalised.
/// sigma <= 0 (or tiny) gives the one-hot target.
pub fn digit_target(digit: u8, sigma: f64) -> [f64; 10] {
    let mut p = [0.0; 10];
    if sigma <= 1e-6 {
        p[digit as usize] = 1.0;
        return p;
    }
    let d = f64::from(digit);
    for (k, pk) in p.iter_mut().enumerate() {
        let k = k as f64;
        *pk = phi((k + 0.5 - d) / sigma) - phi((k - 0.5 - d) / sigma);
    }
    let sum: f64 = p.iter().sum();
    p.iter_mut().for_each(|x| *x /= sum);
    p
}

/// Place weights W_i of a number's digits. Paper: W_0 = 1, W_i = prod_{j<i} p_j[d_j].
/// `compat`: the released code's W_{i+1} = W_i^2 * p_i[d_i] (exponents double).
pub fn place_weights(targets: &[[f64; 10]], digits: &[u8], compat: bool) -> Vec<f64> {
    let mut w = Vec::with_capacity(digits.len());
    let mut cur = 1.0;
    for (p, &d) in targets.iter().zip(digits) {
        w.push(cur);
        cur = if compat {
            cur * cur * p[d as usize]
        } else {
            cur * p[d as usize]
        };
    }
    w
}

/// Per-digit weighted targets of one number: q_i = (n / sum W) * W_i * p_i.
pub fn number_targets(digits: &[u8], sigma: f64, compat: bool) -> Vec<[f64; 10]> {
    let p: Vec<[f64; 10]> = digits.iter().map(|&d| digit_target(d, sigma)).collect();
    let w = place_weights(&p, digits, compat);
    let norm = digits.len() as f64 / w.iter().sum::<f64>();
    p.iter()
        .zip(&w)
        .map(|(pi, wi)| pi.map(|x| x * wi * norm))
        .collect()
}

/// Positions of digits of fixed-format numbers ("dd.dd" or "dd.ddd") in a target sequence:
/// runs of digit/'.' tokens (a leading '.' skipped) with exactly 2 integer and 2-3 fraction
/// digits. Unlike the release, a run at the very end gets the same format check.
pub fn number_spans(targets: &[u32], vocab: &DigitVocab) -> Vec<Vec<usize>> {
    let mut spans = Vec::new();
    let mut i = 0;
    while i < targets.len() {
        let numeric = |t: u32| t == vocab.dot || vocab.digit_of(t).is_some();
        if !numeric(targets[i]) || targets[i] == vocab.dot {
            i += 1;
            continue;
        }
        let start = i;
        while i < targets.len() && numeric(targets[i]) {
            i += 1;
        }
        let run = &targets[start..i];
        let dots: Vec<usize> = (0..run.len()).filter(|&k| run[k] == vocab.dot).collect();
        if dots.len() == 1 && dots[0] == 2 && (run.len() - 3 == 2 || run.len() - 3 == 3) {
            spans.push((start..i).filter(|&k| targets[k] != vocab.dot).collect());
        }
    }
    spans
}

/// The soft-target matrix [T, V]: one-hot rows for plain tokens, PDCE rows for number digits.
pub fn target_matrix(
    targets: &[u32],
    vocab_size: usize,
    vocab: &DigitVocab,
    sigma: f64,
    compat: bool,
) -> Vec<f32> {
    let mut q = vec![0f32; targets.len() * vocab_size];
    for (t, &tok) in targets.iter().enumerate() {
        q[t * vocab_size + tok as usize] = 1.0;
    }
    for span in number_spans(targets, vocab) {
        let digits: Vec<u8> = span
            .iter()
            .filter_map(|&k| vocab.digit_of(targets[k]))
            .collect();
        for (&k, qi) in span.iter().zip(number_targets(&digits, sigma, compat)) {
            let row = &mut q[k * vocab_size..(k + 1) * vocab_size];
            row.iter_mut().for_each(|x| *x = 0.0);
            for (d, &v) in qi.iter().enumerate() {
                row[vocab.digits[d] as usize] = v as f32;
            }
        }
    }
    q
}

/// Errors of the loss: shapes that do not match.
#[derive(Debug, thiserror::Error)]
pub enum PdceError {
    #[error("logits must be [T, V]; got {0:?}")]
    Shape(Vec<usize>),
    #[error("{targets} targets for {rows} logit rows")]
    Length { targets: usize, rows: usize },
    #[error("target token {token} at position {position} is outside the vocabulary of {vocab}")]
    Token {
        token: u32,
        position: usize,
        vocab: usize,
    },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Mean PDCE over the T supervised positions of one sequence:
/// `-(1/T) sum_t sum_v Q[t,v] log_softmax(logits)[t,v]`. With `sigma <= 1e-6` every row is
/// one-hot, which is cross-entropy.
pub fn loss(
    logits: &Tensor,
    targets: &[u32],
    vocab: &DigitVocab,
    sigma: f64,
    compat: bool,
) -> Result<Tensor, PdceError> {
    loss_batch(logits, targets, targets.len().max(1), vocab, sigma, compat)
}

/// [`loss`] over a batch of equally long sequences concatenated row-wise (numbers never run
/// across a sequence boundary).
pub fn loss_batch(
    logits: &Tensor,
    targets: &[u32],
    seq_len: usize,
    vocab: &DigitVocab,
    sigma: f64,
    compat: bool,
) -> Result<Tensor, PdceError> {
    let (rows, v) = logits
        .dims2()
        .map_err(|_| PdceError::Shape(logits.dims().to_vec()))?;
    if rows != targets.len() || seq_len == 0 || rows % seq_len != 0 {
        return Err(PdceError::Length {
            targets: targets.len(),
            rows,
        });
    }
    if let Some((position, &token)) = targets.iter().enumerate().find(|(_, &t)| t as usize >= v) {
        return Err(PdceError::Token {
            token,
            position,
            vocab: v,
        });
    }
    let q: Vec<f32> = targets
        .chunks(seq_len)
        .flat_map(|seq| target_matrix(seq, v, vocab, sigma, compat))
        .collect();
    let device: &Device = logits.device();
    let q = Tensor::from_vec(q, (rows, v), device)?.to_dtype(logits.dtype())?;
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let total = (q * logp)?.sum_all()?;
    Ok((total.neg()? / rows as f64)?.to_dtype(DType::F32)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() < tol
    }

    #[test]
    fn sigma_schedule_goldens() {
        for (p, s) in [
            (0.0, 0.01),
            (0.25, 0.02432),
            (0.5, 0.05916),
            (0.75, 0.14390),
            (1.0, 0.35),
        ] {
            assert!(close(sigma_at(p), s, 5e-5), "{p}: {}", sigma_at(p));
        }
        assert!(close(sigma_at(2.0), 0.35, 1e-12) && close(sigma_at(-1.0), 0.01, 1e-12));
    }

    #[test]
    fn first_digit_of_12_46() {
        let p = digit_target(1, 0.35);
        assert!(
            close(p[0], 0.0766, 1e-4) && close(p[1], 0.8469, 1e-4) && close(p[2], 0.0766, 1e-4)
        );
        assert!(p[3] < 1e-3 && p[9] < 1e-12);
        // Boundary digit 0: the mass beyond 0 is cut and renormalised.
        let p0 = digit_target(0, 0.35);
        assert!(close(p0[0], 0.9171, 1e-4) && close(p0[1], 0.0829, 1e-4));
    }

    #[test]
    fn released_weight_goldens() {
        let w = place_weights(
            &[1, 2, 4, 6].map(|d| digit_target(d, 0.35)),
            &[1, 2, 4, 6],
            true,
        );
        for (got, want) in w.iter().zip([1.0, 0.84688, 0.607382, 0.312422]) {
            assert!(close(*got, want, 1e-5), "{w:?}");
        }
        let q = number_targets(&[1, 2, 4, 6], 0.35, true);
        let norm = 4.0 / w.iter().sum::<f64>();
        assert!(close(norm, 1.445774, 1e-5));
        assert!(close(q[0][1], 0.8469 * 1.445774, 1e-3));
        let w = place_weights(
            &[0, 4, 6, 3, 2].map(|d| digit_target(d, 0.35)),
            &[0, 4, 6, 3, 2],
            true,
        );
        for (got, want) in w.iter().zip([1.0, 0.917088, 0.712263, 0.429634, 0.15632]) {
            assert!(close(*got, want, 1e-5), "{w:?}");
        }
        // The paper's product differs from the third digit on.
        let paper = place_weights(
            &[1, 2, 4, 6].map(|d| digit_target(d, 0.35)),
            &[1, 2, 4, 6],
            false,
        );
        assert!(close(paper[1], 0.84688, 1e-5) && close(paper[2], 0.84688 * 0.84688, 1e-4));
    }

    fn vocab() -> DigitVocab {
        DigitVocab {
            digits: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9],
            dot: 10,
        }
    }

    #[test]
    fn only_fixed_format_numbers_get_pdce() {
        // "12.46 x 123.4 .5 04.632" with x = 11 as a plain token.
        let t = [
            1, 2, 10, 4, 6, 11, 1, 2, 3, 10, 4, 11, 10, 5, 11, 0, 4, 10, 6, 3, 2,
        ];
        let spans = number_spans(&t, &vocab());
        assert_eq!(spans, vec![vec![0, 1, 3, 4], vec![15, 16, 18, 19, 20]]);
    }

    #[test]
    fn loss_equals_ce_as_sigma_vanishes_and_differs_otherwise() -> Result<(), PdceError> {
        let dev = Device::Cpu;
        let t: Vec<u32> = vec![1, 2, 10, 4, 6, 11];
        let logits = Tensor::randn(0f32, 1.0, (t.len(), 12), &dev)?;
        let pd = loss(&logits, &t, &vocab(), 1e-7, true)?.to_scalar::<f32>()?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?.to_vec2::<f32>()?;
        let ce: f32 = -t
            .iter()
            .enumerate()
            .map(|(i, &k)| logp[i][k as usize])
            .sum::<f32>()
            / t.len() as f32;
        assert!((pd - ce).abs() < 1e-5, "{pd} vs {ce}");
        let soft = loss(&logits, &t, &vocab(), 0.35, true)?.to_scalar::<f32>()?;
        assert!((soft - ce).abs() > 1e-4);
        assert!(matches!(
            loss(&logits, &t[..3], &vocab(), 0.1, true),
            Err(PdceError::Length { .. })
        ));
        Ok(())
    }

    #[test]
    fn near_miss_costs_less_than_far_miss() -> Result<(), PdceError> {
        // Logits peaked on '2' vs on '9' for a target digit '1' in "12.46".
        let dev = Device::Cpu;
        let t: Vec<u32> = vec![1, 2, 10, 4, 6];
        let peaked = |d: usize| -> Result<Tensor, PdceError> {
            let mut v = vec![0f32; 5 * 12];
            for (i, &k) in t.iter().enumerate() {
                v[i * 12 + k as usize] = 8.0;
            }
            v[d] = 9.0;
            v[1] = 0.0;
            Ok(Tensor::from_vec(v, (5, 12), &dev)?)
        };
        let near = loss(&peaked(2)?, &t, &vocab(), 0.35, false)?.to_scalar::<f32>()?;
        let far = loss(&peaked(9)?, &t, &vocab(), 0.35, false)?.to_scalar::<f32>()?;
        assert!(near < far, "{near} {far}");
        Ok(())
    }
}
