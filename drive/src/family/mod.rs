//! Dataset families: what differs between BDD-X and DriveLM, behind one trait.
//!
//! - [`dataset`]: the [`DatasetFamily`] trait (a family's query, retrieved view, answer and
//!   policy) and the preparation, prompt and drive written once over it;
//! - [`dispatch`]: the one place that picks the family of a collection's schema, the
//!   type-erased [`Preparation`] the front ends hold, and policy training;
//! - [`outcome`]: the answer of a drive of any family, as the front ends serialise it;
//! - [`bddx`], [`drivelm`]: the two families. Another dataset is one more folder here and one
//!   more arm in [`dispatch`].

pub mod bddx;
pub mod dataset;
pub mod dispatch;
pub mod drivelm;
pub mod outcome;

pub use bddx::Bddx;
pub use dataset::{prepare_as, retrieve, DatasetFamily, Prepared};
pub use dispatch::{
    policy_networks, prepare, train_policy, visit_family, with_family, FamilyVisitor, Preparation,
};
pub use drivelm::DriveLm;
pub use outcome::Outcome;
