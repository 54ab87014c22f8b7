//! Distance kernels and exact scans: `cargo bench -p safeauto-index --bench index_kernels`.
//! Compares the dispatched dot kernel with the portable one, and the dispatched block scans
//! (single query, 4 queries per pass, i8, f16) with the portable 16-accumulator loop and faer's
//! matrix-vector product, over 100k x 128 and 100k x 1072 matrices.

use criterion::{criterion_group, criterion_main, Criterion};
use faer::{Accum, MatMut, MatRef, Par};
use safeauto_datagen::vectors::LowRank;
use safeauto_index::{flat, kernel};
use std::hint::black_box;

/// The row-by-row loop a caller without SIMD dispatch writes (16 accumulators, baseline x86-64),
/// as the root crate's query engine scanned before it used this crate's kernels.
fn dot_loop(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let ca = a.chunks_exact(16);
    let cb = b.chunks_exact(16);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

fn scans(c: &mut Criterion, dim: usize) {
    let n = 100_000;
    let dist = LowRank::new(dim, 32, 0.5, 1);
    let m = dist.sample(n, 2);
    let q = dist.sample(4, 3);
    let mut out = vec![0f32; n];
    let mut g = c.benchmark_group(format!("scores_100k_x{dim}"));
    g.sample_size(20);
    g.bench_function("dispatched", |bn| {
        bn.iter(|| kernel::scores_into(black_box(&m), dim, &q[..dim], &mut out))
    });
    g.bench_function("portable", |bn| {
        bn.iter(|| kernel::scores_portable_into(black_box(&m), dim, &q[..dim], &mut out))
    });
    g.bench_function("row_loop", |bn| {
        bn.iter(|| {
            for (row, o) in black_box(&m).chunks_exact(dim).zip(out.iter_mut()) {
                *o = dot_loop(row, &q[..dim]);
            }
        })
    });
    g.bench_function("faer_gemv", |bn| {
        bn.iter(|| {
            let v = MatRef::from_row_major_slice(black_box(&m), n, dim);
            let qq = MatRef::from_column_major_slice(&q[..dim], dim, 1);
            let o = MatMut::from_column_major_slice_mut(&mut out, n, 1);
            faer::linalg::matmul::matmul(o, Accum::Replace, v, qq, 1.0f32, Par::Seq);
        })
    });
    let mut out4 = vec![0f32; 4 * n];
    g.bench_function("batch4_dispatched", |bn| {
        bn.iter(|| kernel::scores_batch_into(black_box(&m), dim, &q, &mut out4))
    });
    let codes: Vec<i8> = m
        .iter()
        .map(|x| (x * 127.0 * 4.0).round().clamp(-127.0, 127.0) as i8)
        .collect();
    let qc: Vec<i8> = codes[..dim].to_vec();
    let mut outi = vec![0i32; n];
    g.bench_function("i8_dispatched", |bn| {
        bn.iter(|| kernel::scores_i8_into(black_box(&codes), dim, &qc, &mut outi))
    });
    let bits: Vec<u16> = m
        .iter()
        .map(|&x| half::f16::from_f32(x).to_bits())
        .collect();
    g.bench_function("f16_dispatched", |bn| {
        bn.iter(|| kernel::scores_f16_into(black_box(&bits), dim, &q[..dim], &mut out))
    });
    g.bench_function("top10_flat", |bn| {
        bn.iter(|| flat::top_k(black_box(&m), dim, &q[..dim], 10, None))
    });
    g.finish();
}

fn kernels(c: &mut Criterion) {
    let dim = 128;
    let m = LowRank::new(dim, 32, 0.5, 1).sample(2, 2);
    let (a, b) = (&m[..dim], &m[dim..2 * dim]);
    c.bench_function("dot128/dispatched", |bn| {
        bn.iter(|| kernel::dot(black_box(a), black_box(b)))
    });
    c.bench_function("dot128/portable", |bn| {
        bn.iter(|| kernel::dot_portable(black_box(a), black_box(b)))
    });
    scans(c, 128);
    scans(c, 1072);
}

criterion_group!(benches, kernels);
criterion_main!(benches);
