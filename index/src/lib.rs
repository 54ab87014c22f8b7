//! safeauto-index: memory-mapped vector index generations for safeauto-db.
//!
//! One immutable, checksummed file per generation holds the unit vectors (f32, optional i8/f16
//! copies), the row -> id table (plus an id-sorted row table for O(log n) lookups), and an HNSW
//! graph in a flat layout (fixed-stride level-0 blocks, CSR upper levels) that is searched
//! straight from the mmap: opening is O(1) in the number of points. The crate knows vectors, rows, ids and graphs, nothing about driving.
//!
//! Entry points: [`build()`], [`Index`], [`flat`], [`kernel`], [`RowFilter`],
//! [`IndexDir`]. The recall sweeps against peer libraries live in the safeauto-bench crate; the
//! seeded vector sets of the tests and benches in safeauto-datagen.
//!
//! Why our own HNSW construction instead of hnsw_rs: measured on this machine hnsw_rs took 134 s
//! for 100k x 256 (2 threads) and has an open upstream bug orphaning points (jean-pierreBoth/hnswlib-rs issue 37 on GitHub); its graph also cannot
//! be mmap'ed. Our builder writes straight into the layout we serve, repairs orphans, and its
//! build time is reported by safeauto-bench's `examples/recall.rs` next to hnswlib's in the same run.

mod build;
pub mod dir;
mod error;
mod filter;
pub mod flat;
mod format;
mod graph;
mod index;
pub mod kernel;
mod params;
mod quant;
mod topk;

pub use build::{build, BuildProgress, BuildReport, Phase, SectionSize};
pub use dir::{IndexDir, NewGeneration};
pub use error::IndexError;
pub use filter::RowFilter;
pub use index::{Index, Plan};
pub use params::{IndexMeta, IndexParams, Quantization};
pub use topk::{merge_hits, Hit};
