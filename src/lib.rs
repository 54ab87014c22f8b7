//! safeauto-db: a multimodal retrieval database for driving experiences, and the safety layer
//! around it (SafeAuto, ICML 2025).
//!
//! Data flows one way: [`schema`] -> [`store`] -> [`embedder`] -> [`query`] -> HTTP/CLI.

pub mod ann;
pub mod cli;
pub mod drive;
pub mod embedder;
pub mod experience;
pub mod http;
pub mod import;
pub mod jobs;
pub mod projector;
pub mod query;
pub mod schema;
pub mod service;
pub mod store;
pub mod synth;
pub mod verify;
