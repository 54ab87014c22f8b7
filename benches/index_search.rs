//! Graph search vs exact scan on a built 20k x 128 index:
//! `cargo bench -p safeauto-index --bench index_search`.

use criterion::{criterion_group, criterion_main, Criterion};
use safeauto_datagen::vectors::LowRank;
use safeauto_index::{build, Index, IndexParams, RowFilter};
use std::hint::black_box;

fn search(c: &mut Criterion) {
    let (n, dim) = (20_000, 128);
    let dist = LowRank::new(dim, 32, 0.5, 1);
    let v = dist.sample(n, 2);
    let q = dist.sample(1, 3);
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("bench.sai");
    let ids: Vec<String> = (0..n).map(|i| i.to_string()).collect();
    build(&path, &v, dim, &ids, &IndexParams::default(), &mut |_| {}).expect("build");
    let idx = Index::open(&path).expect("open");
    for ef in [32, 64, 128] {
        c.bench_function(&format!("hnsw_20k_x128/ef{ef}"), |b| {
            b.iter(|| idx.search(black_box(&q), 10, ef, None))
        });
    }
    let mut half = RowFilter::all(n);
    (0..n as u32).step_by(2).for_each(|r| half.deny(r));
    c.bench_function("hnsw_20k_x128/ef64_half_filtered", |b| {
        b.iter(|| idx.search(black_box(&q), 10, 64, Some(&half)))
    });
    c.bench_function("exact_20k_x128", |b| {
        b.iter(|| idx.exact(black_box(&q), 10, None))
    });
    c.bench_function("open_20k", |b| b.iter(|| Index::open(&path).expect("open")));
}

criterion_group!(benches, search);
criterion_main!(benches);
