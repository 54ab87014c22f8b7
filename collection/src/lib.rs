//! safeauto-collection: the database as a library.
//!
//! A [`Service`] holds a data directory's collections; a [`Collection`] serves one of them:
//! validated writes go to its store (crate `safeauto-storage`), queries embed with its current
//! [`embedder`] (the documented baseline or a trained projector), scan the cached embeddings of
//! rows no index generation covers and search the current [`generation`] (crate
//! `safeauto-index`) for the rest. Index builds and projector training run as background
//! [`jobs`].
//!
//! A collection's experiences live in the embedded store or in a Milvus cluster ([`milvus`],
//! crate `safeauto-milvus`); both serve the [`Backend`] trait the layers above use.
//!
//! Dependencies point down: this crate knows the store, the index, the embed and the milvus
//! crates; HTTP, the CLI and the driving pipeline sit above it.

pub mod backend;
pub mod backend_types;
pub mod check;
pub mod conventions;
pub mod embedded;
pub mod embedder;
pub mod error;
pub mod eval;
pub mod generation;
pub mod jobs;
pub mod milvus;
pub mod models;
pub mod reads;
pub mod search;
pub mod service;
pub mod status;
pub mod train;

pub use backend::{Backend, BackendInfo, BackendSpec, IndexOutcome};
pub use conventions::{Payload, PayloadConventions};
pub use embedded::{Collection, CollectionInfo, IndexInfo};
pub use error::CollectionError;
pub use jobs::{JobKind, JobOutput, JobState, JobStatus, Jobs};
pub use milvus::{MilvusCollection, MilvusSpec};
pub use reads::Reads;
pub use search::{Answered, Filter, Hit, Query, QueryResult, SearchError};
pub use service::Service;
pub use status::{CollectionState, CollectionStatus};
pub use train::{TextSource, TrainOutcome, TrainRequest};
