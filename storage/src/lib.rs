//! safeauto-storage: what an experience is and how it is kept.
//!
//! - [`schema`]: dataset schemas (modalities, dimensions, predicate and action vocabularies);
//! - [`experience`]: the validated [`Experience`] and its validation against a schema, with errors
//!   that name the field;
//! - [`batch`]: [`ValidBatch`], what a collection's write takes, made by validation alone;
//! - [`wal`], [`segment`], [`collection`], [`database`]: the write-ahead log, immutable
//!   memory-mapped segments, a collection (log + segments + in-memory tail) and a directory of
//!   collections;
//! - [`check`], [`repair`]: verify every file of a collection without changing anything, and
//!   salvage a damaged log (keep every intact record, move the damaged bytes aside).
//!
//! The crate knows nothing of embeddings, indexes or HTTP: it builds and its crash and replay tests
//! run without candle, faer or axum.

pub mod aliases;
pub mod batch;
pub mod check;
pub mod collection;
pub mod database;
pub mod durable;
pub mod error;
pub mod experience;
mod faults;
pub mod repair;
pub mod schema;
pub mod segment;
pub mod snapshot;
pub mod wal;

pub use batch::ValidBatch;
pub use collection::{CollectionStats, Loc, RowRef, State, Store};
pub use database::{CompactionPolicy, Database, DropError};
pub use durable::{fsync_dir, write_atomic};
pub use error::{client_path, is_storage_full, StoreError};
pub use experience::{Experience, FieldError};
pub use schema::{Schema, SchemaError};
