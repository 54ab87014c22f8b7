//! DriveLM: six camera images and a multiple-choice behaviour question; the MLLM picks an option
//! and the MLN removes the options its rules out before asking again.
//!
//! - [`drive`]: the family's query, retrieved view, prompt and drive;
//! - [`policy`]: training its learned policy on a collection.

pub mod drive;
pub mod policy;

pub use drive::DriveLm;
