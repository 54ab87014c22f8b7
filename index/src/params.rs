//! Build parameters and the serialisable metadata stored in every index file.

use serde::{Deserialize, Serialize};

/// Compressed copy of the vectors stored next to the f32 rows. Returned scores are always f32.
/// - `I8` (the default): per-row scaled i8 codes. Construction and every graph walk score the
///   codes (a quarter of the bytes per distance: walks are bound by memory latency) and a walk
///   re-scores its final beam with the f32 rows; [`crate::Index::scan_quantized`] scans them.
/// - `F16`: a half-precision copy for [`crate::Index::scan_quantized`] only; walks use f32.
/// - `None`: f32 rows only (a 20% smaller file at 128 dims, slower build and walks).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Quantization {
    None,
    F16,
    #[default]
    I8,
}

/// How to build an index. Defaults: m 16, ef_construction 200 (hnswlib's usual recall/speed balance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct IndexParams {
    /// Links per node on the upper levels; level 0 keeps up to `2 * m` (HNSW convention). 2..=64.
    pub m: usize,
    /// Beam width while inserting; higher builds slower and searches better.
    pub ef_construction: usize,
    /// Seeds the level draw. With `threads == 1` a build is fully reproducible from it.
    pub seed: u64,
    pub quantization: Quantization,
    /// Build threads; 0 = rayon's default (all cores).
    pub threads: usize,
}

impl Default for IndexParams {
    fn default() -> Self {
        IndexParams {
            m: 16,
            ef_construction: 200,
            seed: 0x5AFE_A070,
            quantization: Quantization::I8,
            threads: 0,
        }
    }
}

/// What the file says about itself (the META section, JSON). Cheap to read: no O(N) data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexMeta {
    pub format_version: u32,
    pub dim: usize,
    /// Always "cosine": dot product of L2-normalised vectors, higher is better.
    pub metric: String,
    pub count: usize,
    pub params: IndexParams,
    pub entry_point: u32,
    pub max_level: usize,
    pub level0_edges: u64,
    /// Points that were unreachable from the entry point after construction and got linked.
    pub unreachable_repaired: usize,
    pub build_seconds: f64,
    pub created_unix_s: u64,
}
