//! safeauto-datagen: the seeded synthetic data of the workspace, in one place (as lance's
//! lance-datagen is for Lance). Nothing here is used to serve; it feeds tests, benches, the demo,
//! examples and the CLI's `synth`.
//!
//! - [`vectors`]: unit vectors with ANN structure (low-rank, overlapping clusters), for the
//!   index's tests and benches.
//! - [`experiences`]: BDD-X- and DriveLM-shaped experiences with a known latent structure.
//!
//! Every generator draws from `rand_xoshiro::Xoshiro256PlusPlus`, fixed by its seed across
//! versions and machines. The crate depends on `safeauto-storage` only (experience and schema
//! types), so every crate above storage can dev-depend on it without a cycle.

pub mod experiences;
pub mod vectors;
