//! The typed requests and responses of the REST API, shared by the HTTP handlers and the CLI.
//!
//! Bodies are deserialised straight into these structs (`deny_unknown_fields`, with the path of
//! a failure tracked by `serde_path_to_error`) and converted here into the collection and drive
//! layers' own types; only semantic checks (dimensions, predicate names, ranges, finite values)
//! are written by hand. Every failure is a [`FieldError`](safeauto_storage::FieldError) naming
//! the field, e.g. `experiences[3].control`.

pub mod collections;
pub mod decode;
pub mod doc_schemas;
pub mod drive;
pub mod export;
pub mod filter;
pub mod index;
pub mod ingest;
pub mod lifecycle;
pub mod payload_index;
pub mod query;
pub mod reads;
pub mod snapshots;
pub mod train;
