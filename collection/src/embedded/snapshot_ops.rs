//! Snapshots of a collection: the store's snapshot, told which index generations belong to it.

use std::path::Path;

use safeauto_storage::snapshot::{self, SnapshotError, SnapshotInfo};

use super::Collection;

/// `gen-<n>` -> n
fn generation_number(p: &Path) -> Option<u64> {
    p.file_name()?.to_str()?.strip_prefix("gen-")?.parse().ok()
}

impl Collection {
    /// Write a snapshot of this collection into `dir` as `<name>.tar` while writes go on.
    /// Retired index generations (kept only while a query still reads them) are left out; the
    /// current one and any newer one (a build committing meanwhile) go in, so the snapshot's
    /// index manifest always finds its generation.
    pub fn snapshot(&self, dir: &Path, name: &str) -> Result<SnapshotInfo, SnapshotError> {
        // Holding the generation keeps its files from being collected while they are copied.
        let _held = self.generation();
        let index_root = self.index_dir.root().to_path_buf();
        let current = self.index_dir.current_generation().unwrap_or(0);
        let retired = |p: &Path| {
            p.parent() == Some(index_root.as_path())
                && generation_number(p).is_some_and(|n| n < current)
        };
        snapshot::create(self.store(), dir, name, &retired)
    }
}
