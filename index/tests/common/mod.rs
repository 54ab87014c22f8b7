use safeauto_datagen::vectors::LowRank;
use safeauto_index::{build, BuildReport, IndexParams};
use std::path::Path;

pub const DIM: usize = 32;

pub fn data(n: usize, seed: u64) -> Vec<f32> {
    LowRank::new(DIM, 8, 0.5, 7).sample(n, seed)
}

pub fn ids(n: usize) -> Vec<String> {
    (0..n).map(|i| format!("exp-{i}")).collect()
}

pub fn build_small(path: &Path, v: &[f32], params: &IndexParams) -> BuildReport {
    build(path, v, DIM, &ids(v.len() / DIM), params, &mut |_| {}).unwrap()
}
