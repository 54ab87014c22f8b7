//! Quantised copies of the vectors (i8 with a per-row scale, or f16) and the scan over them.
//! A quantised scan over-fetches candidates and re-scores them with the f32 vectors, so the
//! returned scores are always exact; only the candidate set is approximate.

use crate::filter::RowFilter;
use crate::kernel;
use crate::topk::{Hit, TopK};
use half::slice::HalfFloatSliceExt;

/// Candidates kept from the compressed scan before the exact re-score.
pub(crate) fn overfetch(k: usize) -> usize {
    (4 * k).max(k + 32)
}

/// Symmetric per-row i8 codes: `v ≈ code * scale`.
pub(crate) fn encode_i8(data: &[f32], dim: usize) -> (Vec<i8>, Vec<f32>) {
    let mut codes = Vec::with_capacity(data.len());
    let mut scales = Vec::with_capacity(data.len() / dim.max(1));
    for row in data.chunks_exact(dim) {
        let (c, s) = encode_i8_row(row);
        codes.extend_from_slice(&c);
        scales.push(s);
    }
    (codes, scales)
}

pub(crate) fn encode_i8_row(row: &[f32]) -> (Vec<i8>, f32) {
    let max = row.iter().fold(0f32, |m, x| m.max(x.abs()));
    let scale = if max > 0.0 { max / 127.0 } else { 1.0 };
    let codes = row
        .iter()
        .map(|x| (x / scale).round().clamp(-127.0, 127.0) as i8)
        .collect();
    (codes, scale)
}

/// `128 * sum(code)`: the correction VNNI i8 kernels need (see `Kern::dot_i8`).
pub(crate) fn i8_bias(code: &[i8]) -> i32 {
    128 * code.iter().map(|&x| x as i32).sum::<i32>()
}

pub(crate) fn encode_f16(data: &[f32]) -> Vec<u16> {
    let mut out = vec![half::f16::ZERO; data.len()];
    out.convert_from_f32_slice(data);
    out.into_iter().map(half::f16::to_bits).collect()
}

/// The quantised sections of an opened index.
pub(crate) enum QuantView<'a> {
    I8 { codes: &'a [i8], scales: &'a [f32] },
    F16 { bits: &'a [u16] },
}

/// Rows scored per kernel call in the quantised scan.
const BLOCK: usize = 1024;

/// Top-`k` by quantised score, re-scored exactly with `exact_rows` (the f32 matrix).
pub(crate) fn scan(
    qv: &QuantView,
    exact_rows: &[f32],
    dim: usize,
    query: &[f32],
    k: usize,
    filter: Option<&RowFilter>,
) -> Vec<Hit> {
    let mut approx = TopK::new(overfetch(k));
    let ok = |r: u32| filter.is_none_or(|f| f.contains(r));
    let mut scores = vec![0f32; BLOCK];
    match qv {
        QuantView::I8 { codes, scales } => {
            let (qc, qs) = encode_i8_row(query);
            let mut dots = vec![0i32; BLOCK];
            for (b, block) in codes.chunks(BLOCK * dim).enumerate() {
                let rows = block.len() / dim;
                kernel::scores_i8_into(block, dim, &qc, &mut dots[..rows]);
                let base = b * BLOCK;
                for ((s, &d), &rs) in scores.iter_mut().zip(&dots[..rows]).zip(&scales[base..]) {
                    *s = d as f32 * rs * qs;
                }
                collect(&mut approx, &scores[..rows], base as u32, &ok);
            }
        }
        QuantView::F16 { bits } => {
            for (b, block) in bits.chunks(BLOCK * dim).enumerate() {
                let rows = block.len() / dim;
                kernel::scores_f16_into(block, dim, query, &mut scores[..rows]);
                collect(&mut approx, &scores[..rows], (b * BLOCK) as u32, &ok);
            }
        }
    }
    let dot = kernel::dot_fn();
    let mut top = TopK::new(k);
    for h in approx.into_sorted() {
        let r = h.row as usize;
        top.push(h.row, dot(&exact_rows[r * dim..(r + 1) * dim], query));
    }
    top.into_sorted()
}

/// Pushes the allowed rows of one scored block (rows `base..`) that can still enter `top`.
#[inline]
fn collect(top: &mut TopK, scores: &[f32], base: u32, ok: &impl Fn(u32) -> bool) {
    let th = top.threshold();
    for (i, &s) in scores.iter().enumerate() {
        let r = base + i as u32;
        if s >= th && ok(r) {
            top.push(r, s);
        }
    }
}
