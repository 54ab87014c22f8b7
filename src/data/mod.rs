//! Data formats: the BDD-X dataset's conventions and row format, DriveLM's payload fields, experiences as Arrow record
//! batches. The synthetic generator is safeauto-datagen's `experiences`.

pub mod bddx;
pub mod columnar;
pub mod drivelm;
pub mod files;

use std::path::Path;
use std::sync::Arc;

use safeauto_collection::{CollectionError, Service};

/// Open a database directory as this binary serves it: with the BDD-X payload conventions.
pub fn open(dir: &Path) -> Result<Service, CollectionError> {
    Service::open_with(dir, Arc::new(bddx::Bddx))
}

/// [`open`] with the collections compacting by `compaction` (`serve --compact-rows`).
pub fn open_with(
    dir: &Path,
    compaction: safeauto_storage::CompactionPolicy,
) -> Result<Service, CollectionError> {
    Service::open_with_compaction(dir, Arc::new(bddx::Bddx), compaction)
}

/// How the drive pipeline reads a collection's stored experiences, by its schema's family.
pub fn reader_for(schema: &safeauto_storage::Schema) -> Arc<dyn safeauto_drive::ExperienceReader> {
    match safeauto_drive::Family::of(schema) {
        Some(safeauto_drive::Family::DriveLm) => Arc::new(drivelm::DriveLm),
        _ => Arc::new(bddx::Bddx),
    }
}
