//! Typed access to experience collections stored in a Milvus server (tested against Milvus
//! 2.3.5 standalone through the gRPC stubs of `milvus-sdk-rust` 3.0.3).
//!
//! - [`MilvusClient`]: connection, deadlines, bounded retries, collection admin (create with
//!   index and load, drop, describe, aliases for blue/green switches).
//! - [`RemoteCollection`]: rows: all-or-nothing upsert and delete batches, get, query, scroll, count,
//!   search, flush, index builds.
//! - [`CollectionSpec`] and [`Row`]: the schema (see `milvus/README.md`) and its typed rows.
//! - [`Expr`]: filters, rendered to Milvus expressions with one escaping rule ([`quote`]).
//! - [`MilvusError`]: typed errors with an [`ErrorKind`] that maps to an HTTP status.
//!
//! The crate knows Milvus and rows, nothing about the service that uses it.

mod client;
mod collection;
mod error;
pub mod filter;
mod row;
mod schema;
mod transport;

pub use collection::{Hit, Page, RemoteCollection, SearchParams, WriteOutcome, MAX_WINDOW};
pub use error::{ErrorKind, MilvusError};
pub use filter::{quote, CmpOp, Expr, Field, FilterError, Literal, PathSeg};
pub use row::{Fields, Row, Scalar};
pub use schema::{
    CollectionSpec, HnswParams, RawSpec, ScalarKind, ScalarSpec, MAX_ARRAY, MAX_DIM, MAX_ID_BYTES,
    MAX_JSON_BYTES, MAX_SHARDS, MAX_VARCHAR,
};
pub use transport::{ClientConfig, CollectionInfo, Consistency, IndexProgress, MilvusClient};
