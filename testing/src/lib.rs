//! Helpers shared by the integration tests of the workspace's crates (a dev-dependency only).
//!
//! It depends on no crate of the workspace, so any crate's integration tests may use it: what
//! needs a crate's own types (an in-process server, a test double, rows of a schema) stays in
//! that crate's `tests/common`.
//!
//! - [`http`]: requests answering `(status, JSON body)`, the error envelope, job polling;
//! - [`process`]: a built binary run for its JSON report, or serving on a loopback port;
//! - [`data`]: the workspace root, the data sets of `../shared` (or a skip saying why), the
//!   committed excerpt in their place;
//! - [`fs`]: a size-limited tmpfs to fill.

pub mod data;
pub mod fs;
pub mod http;
pub mod process;

pub use data::{bddx_files, env_or_skip, shared_data, workspace_root};
pub use fs::Tmpfs;
pub use http::{assert_error, delete, get, post, post_raw, put, wait_job_at};
pub use process::{run_json, spawn_serve};
