//! safeauto-db: a multimodal retrieval database for driving experiences, and the safety layer
//! around it (SafeAuto, ICML 2025).
//!
//! Data flows one way: [`schema`] -> [`store`] -> [`embedder`] -> [`query`] -> HTTP/CLI.

pub mod experience;
pub mod schema;
pub mod store;
pub mod embedder;
pub mod query;
pub mod http;
pub mod service;
pub mod cli;
pub mod import;
pub mod synth;
