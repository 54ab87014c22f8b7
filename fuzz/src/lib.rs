//! Fuzz targets of safeauto-db. The entry points live in [`harness`], which the main workspace's
//! regression test (`tests/fuzz_regressions.rs`) includes too, so a saved crashing input replays
//! through exactly the code the fuzzer ran, on stable.

pub mod harness;
