//! Dataset families: what differs between BDD-X and DriveLM, behind one trait.
//!
//! - [`dataset`]: the [`DatasetFamily`] trait (a family's query, retrieved view, answer and
//!   policy) and the preparation, prompt and drive written once over it;
//! - [`dispatch`]: the one place that picks the family of a collection's schema, and the
//!   type-erased [`Preparation`] and [`Outcome`] the front ends hold;
//! - [`bddx`], [`drivelm`]: the two families. Another dataset is one more folder here and one
//!   more arm in [`dispatch`].

pub mod bddx;
pub mod dataset;
pub mod dispatch;
pub mod drivelm;

pub use bddx::Bddx;
pub use dataset::{prepare_as, retrieve, DatasetFamily, Prepared};
pub use dispatch::{prepare, visit_family, with_family, FamilyVisitor, Outcome, Preparation};
pub use drivelm::DriveLm;
