//! safeauto-db: a multimodal retrieval database for driving experiences, and the safety layer
//! around it (SafeAuto, ICML 2025). This crate is the binary's edge: the typed [`api`], the REST
//! server ([`http`]), the command line ([`cli`]), the data formats and importers ([`data`]) and the
//! process's [`logging`].
//!
//! Dependencies point down: `safeauto-storage` <- `safeauto-collection` <- `safeauto-drive` <-
//! this crate. Inside it, `cli` and `http` use `api` and `data`; `api` uses `data`.

pub mod api;
pub mod cli;
pub mod data;
pub mod http;
pub mod logging;
