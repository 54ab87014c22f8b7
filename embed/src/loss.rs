//! The ranking loss and its analytic gradient.
//!
//! loss = mean over rows i of KL(q_i || p_i), q_i = softmax(S_t[i] / tau), p_i = softmax(S_u[i]),
//! S_u = Z Z^T (fused cosine), S_t = the target similarity (text cosine, optionally blended with
//! label agreement). With G = (P - Q) / b the gradient is dL/dS_u = G and dL/dZ = (G + G^T) Z.
//! We compute it by hand: candle's autograd over a b x b softmax is 4-6x slower than torch, and its
//! fast `softmax_last_dim` has no backward at all.

use rayon::prelude::*;
use wide::f32x8;

/// Row-wise softmax of `logits * scale` (`b x b` row-major).
pub fn softmax_rows(logits: &[f32], b: usize, scale: f32) -> Vec<f32> {
    let mut out = vec![0f32; b * b];
    softmax_rows_into(logits, b, scale, &mut out);
    out
}

/// [`softmax_rows`] into `out` (`b x b`).
pub fn softmax_rows_into(logits: &[f32], b: usize, scale: f32, out: &mut [f32]) {
    out.par_chunks_mut(b)
        .zip(logits.par_chunks(b))
        .for_each(|(o, l)| {
            let m = row_max(l) * scale;
            let s = exp_into(l, scale, m, o);
            let inv = (1.0 / s) as f32;
            o.iter_mut().for_each(|v| *v *= inv);
        });
}

fn row_max(l: &[f32]) -> f32 {
    l.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v))
}

/// `out[j] = exp(l[j] * scale - shift)`, eight lanes at a time (libm's scalar `exp` made the
/// row softmaxes the most expensive part of a training step); returns the sum.
fn exp_into(l: &[f32], scale: f32, shift: f32, out: &mut [f32]) -> f64 {
    let (sc, sh) = (f32x8::splat(scale), f32x8::splat(shift));
    let mut acc = f32x8::ZERO;
    let mut lc = l.chunks_exact(8);
    let mut oc = out.chunks_exact_mut(8);
    for (l, o) in (&mut lc).zip(&mut oc) {
        let x = f32x8::new([l[0], l[1], l[2], l[3], l[4], l[5], l[6], l[7]]);
        let e = (x * sc - sh).exp();
        o.copy_from_slice(&e.to_array());
        acc += e;
    }
    let mut sum = acc.to_array().iter().map(|&v| v as f64).sum::<f64>();
    for (&l, o) in lc.remainder().iter().zip(oc.into_remainder()) {
        *o = (l * scale - shift).exp();
        sum += *o as f64;
    }
    sum
}

/// `sum q ln q` of one row (0 ln 0 = 0).
fn neg_entropy(q: &[f32]) -> f64 {
    let tiny = f32x8::splat(f32::MIN_POSITIVE);
    let mut acc = f32x8::ZERO;
    let mut qc = q.chunks_exact(8);
    for q in &mut qc {
        let x = f32x8::new([q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7]]);
        acc += x * x.max(tiny).ln();
    }
    let tail: f64 = qc
        .remainder()
        .iter()
        .filter(|&&q| q > 0.0)
        .map(|&q| q as f64 * (q as f64).ln())
        .sum();
    acc.to_array().iter().map(|&v| v as f64).sum::<f64>() + tail
}

/// KL(q || softmax(logits)) averaged over the `b` rows, and its gradient with respect to the
/// logits, `(softmax(logits) - q) / b`.
pub fn kl_rows(q: &[f32], logits: &[f32], b: usize) -> (f32, Vec<f32>) {
    let mut grad = vec![0f32; b * b];
    let loss = kl_rows_into(q, logits, b, &mut grad);
    (loss, grad)
}

/// [`kl_rows`] writing the gradient into `grad` (`b x b`).
pub fn kl_rows_into(q: &[f32], logits: &[f32], b: usize, grad: &mut [f32]) -> f32 {
    let total: f64 = grad
        .par_chunks_mut(b)
        .zip(q.par_chunks(b).zip(logits.par_chunks(b)))
        .map(|(g, (q, l))| {
            let m = row_max(l);
            // g = exp(l - m) first, then the gradient in place.
            let s = exp_into(l, 1.0, m, g);
            let lse = m as f64 + s.ln();
            // KL = sum q ln q - sum q (l - lse)
            let (mut ql, mut qs) = (0f64, 0f64);
            let inv = (1.0 / s) as f32;
            let inv_b = 1.0 / b as f32;
            for ((g, &q), &l) in g.iter_mut().zip(q).zip(l) {
                ql += (q * l) as f64;
                qs += q as f64;
                *g = (*g * inv - q) * inv_b;
            }
            neg_entropy(q) - (ql - lse * qs)
        })
        .sum();
    (total / b as f64) as f32
}

/// `out = g + g^T` for a `b x b` row-major `g` (`dL/dZ = (G + G^T) Z`).
pub fn symmetrise_into(g: &[f32], b: usize, out: &mut [f32]) {
    out.par_chunks_mut(b).enumerate().for_each(|(i, row)| {
        for (j, v) in row.iter_mut().enumerate() {
            *v = g[i * b + j] + g[j * b + i];
        }
    });
}

/// Dense `a (r x k) * b^T (c x k)` in f32 with f64 accumulation; for the small matrices of tests
/// and of the target similarities built outside candle.
pub fn gram(a: &[f32], b: &[f32], k: usize) -> Vec<f32> {
    a.par_chunks(k)
        .flat_map_iter(|ra| {
            b.chunks(k).map(move |rb| {
                ra.iter()
                    .zip(rb)
                    .map(|(&x, &y)| x as f64 * y as f64)
                    .sum::<f64>() as f32
            })
        })
        .collect()
}

/// The loss of `b` embeddings `z` (`b x h`) against target similarities `s_t` (`b x b`).
pub fn ranking_loss(z: &[f32], h: usize, s_t: &[f32], tau: f32) -> f32 {
    let b = z.len() / h;
    let q = softmax_rows(s_t, b, 1.0 / tau);
    kl_rows(&q, &gram(z, z, h), b).0
}
