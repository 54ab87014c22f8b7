//! Benchmark harness: library functions returning serialisable reports, so the CLI
//! (`safeauto-db bench recall`) and `examples/recall.rs` print the same numbers.

pub mod synth;
