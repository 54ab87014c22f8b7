//! The route handlers, one file per resource. Each handler parses its input, calls one
//! function of the collection or drive layer, and renders the answer.

pub mod collections;
pub mod export;
pub mod jobs;
pub mod lifecycle;
pub mod payload_index;
pub mod pipeline;
pub mod points;
pub mod reads;
pub mod search;
pub mod snapshots;
