//! Data formats: the BDD-X dataset's conventions and row format, experiences as Arrow record
//! batches, and the synthetic generator.

pub mod bddx;
pub mod columnar;
pub mod synth;

use std::path::Path;
use std::sync::Arc;

use safeauto_collection::{CollectionError, Service};

/// Open a database directory as this binary serves it: with the BDD-X payload conventions.
pub fn open(dir: &Path) -> Result<Service, CollectionError> {
    Service::open_with(dir, Arc::new(bddx::Bddx))
}
