//! Distance kernels and exact scans: `cargo bench -p safeauto-index --bench index_kernels`.
//! Compares the dispatched dot kernel with the portable one, and the single-query block scan with
//! faer's matrix-vector product over the same 100k x 128 matrix.

use criterion::{criterion_group, criterion_main, Criterion};
use faer::{Accum, MatMut, MatRef, Par};
use safeauto_index::bench::synth::LowRank;
use safeauto_index::{flat, kernel};
use std::hint::black_box;

fn kernels(c: &mut Criterion) {
    let dim = 128;
    let n = 100_000;
    let m = LowRank::new(dim, 32, 0.5, 1).sample(n, 2);
    let q = LowRank::new(dim, 32, 0.5, 1).sample(8, 3);
    let (a, b) = (&m[..dim], &m[dim..2 * dim]);
    c.bench_function("dot128/dispatched", |bn| {
        bn.iter(|| kernel::dot(black_box(a), black_box(b)))
    });
    c.bench_function("dot128/portable", |bn| {
        bn.iter(|| kernel::dot_portable(black_box(a), black_box(b)))
    });
    let mut out = vec![0f32; n];
    c.bench_function("scores_100k_x128/kernel", |bn| {
        bn.iter(|| kernel::scores_into(black_box(&m), dim, &q[..dim], &mut out))
    });
    c.bench_function("scores_100k_x128/faer_gemv", |bn| {
        bn.iter(|| {
            let v = MatRef::from_row_major_slice(&m, n, dim);
            let qq = MatRef::from_column_major_slice(&q[..dim], dim, 1);
            let o = MatMut::from_column_major_slice_mut(&mut out, n, 1);
            faer::linalg::matmul::matmul(o, Accum::Replace, v, qq, 1.0f32, Par::Seq);
        })
    });
    c.bench_function("top10_100k_x128/flat", |bn| {
        bn.iter(|| flat::top_k(black_box(&m), dim, &q[..dim], 10, None))
    });
    c.bench_function("top10_100k_x128/batch8_gemm", |bn| {
        bn.iter(|| flat::top_k_batch(black_box(&m), dim, &q, 8, 10, None))
    });
}

criterion_group!(benches, kernels);
criterion_main!(benches);
