//! SafeAuto's multimodal ranking projectors ("Multimodal RAG", ICML 2025) on candle, CPU.
//!
//! The crate knows matrices, not the store: callers hand over [`Inputs`] (video, control,
//! predicates as row-major `f32` matrices, each with a per-row presence mask) and unit-norm text
//! embeddings, and get back a [`Projector`] whose unified embeddings rank experiences the way their
//! texts rank each other. Text encoders ([`text`]) produce those targets; [`quality`] measures how
//! well an embedding retrieves.

pub mod ceiling;
pub mod config;
pub mod error;
pub mod features;
pub mod format;
mod fused;
pub mod inputs;
pub mod loss;
mod model;
pub mod pretrain;
pub mod projector;
pub mod quality;
pub mod retrieval;
pub mod synth;
pub mod text;
pub mod train;

pub use config::{
    Backend, ControlFeatures, ControlNorm, ModalityWeights, ProjectorConfig, TrainConfig,
};
pub use error::EmbedError;
pub use format::{ProjectorMeta, TrainSummary, FORMAT_VERSION, SCHEMA_NAME};
pub use inputs::{stack_rows, Inputs, ModalityInput};
pub use pretrain::PredicateRows;
pub use projector::Projector;
pub use quality::{evaluate, label_oracle, EvalSet, LabelOracle, QualityAtK, QualityReport};
pub use text::{minilm::MiniLm, provided::Provided, tfidf::TfIdf, TextEncoder};
pub use train::{train, train_with, EpochProgress, TrainTargets};

/// Makes glibc keep freed memory in the heap instead of returning it to the OS. candle allocates
/// a fresh buffer per tensor op; above glibc's mmap threshold each one is a new mapping that is
/// unmapped on free, so every training step faults its pages in again (measured: a quarter of an
/// epoch in page faults and TLB shootdowns, and 1.4x the examples/s once they are kept). Process
/// wide, so binaries call it once at start, before other threads exist; a no-op off glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}
