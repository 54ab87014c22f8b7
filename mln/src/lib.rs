//! Markov Logic Network engine for SafeAuto's post-safety verification.
//!
//! Propositional MLNs over one scenario constant: an Alchemy-style rule file, an ordered list of
//! allowed action worlds, exact inference by enumeration (compiled to bit operations), the
//! verification verdict on an MLLM's actions, discriminative weight learning, a seeded simulator
//! of rare situations, data loaders and evaluation on BDD-X.

pub mod commands;
mod compile;
pub mod dataset;
pub mod engine;
pub mod error;
pub mod eval;
pub mod evidence;
pub mod learn;
pub mod program;
pub mod simulate;
pub mod structure;
pub mod suggestion;
pub mod syntax;
pub mod verify;
pub mod weights;
pub mod worlds;

pub use engine::{Engine, Inference, NamedValues, WorldProbability};
pub use error::{Location, MlnError, Warning};
pub use evidence::Evidence;
pub use verify::{MllmWorldStatus, Verdict, ViolatedRule};
