//! BDD-X: a video clip's control history and observed predicates; the MLLM names the action and
//! its justification and predicts the next control; the MLN verifies the action's predicates.
//!
//! - [`drive`]: the family's query, retrieved view, prompt and drive;
//! - [`policy`]: training its learned policy on a collection.

pub mod drive;
pub mod policy;

pub use drive::Bddx;
