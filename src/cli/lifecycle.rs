//! `drop`, `snapshot` and `restore`: a collection's lifecycle from the command line.

use std::path::{Path, PathBuf};

use clap::Args;
use serde_json::json;

use super::{emit, CliError, DataDir, JsonFlag};
use crate::api::snapshots::restore_limits;

/// `drop NAME`.
#[derive(Args, Debug)]
#[command(after_help = "Example: safeauto-db drop --data ./safeauto-data bx-old")]
pub struct DropArgs {
    #[command(flatten)]
    pub data: DataDir,
    /// The collection to drop (refused while an alias names it).
    pub name: String,
    #[command(flatten)]
    pub json: JsonFlag,
}

/// `snapshot --collection NAME`.
#[derive(Args, Debug)]
#[command(after_help = "Example: safeauto-db snapshot --data ./safeauto-data --collection bx")]
pub struct SnapshotArgs {
    #[command(flatten)]
    pub data: DataDir,
    /// The collection (or alias) to snapshot; the tar goes to `<data>/snapshots/<collection>/`.
    #[arg(long)]
    pub collection: String,
    #[command(flatten)]
    pub json: JsonFlag,
}

/// `restore --from FILE --name NEW`.
#[derive(Args, Debug)]
#[command(
    after_help = "Example: safeauto-db restore --data ./safeauto-data --from bx-1765850000000.tar --name bx-restored"
)]
pub struct RestoreArgs {
    #[command(flatten)]
    pub data: DataDir,
    /// The snapshot tar to restore.
    #[arg(long)]
    pub from: PathBuf,
    /// The new collection to create from it (must not exist).
    #[arg(long)]
    pub name: String,
    #[command(flatten)]
    pub json: JsonFlag,
}

pub fn drop_collection(a: DropArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    svc.drop_collection(&a.name).map_err(lifecycle)?;
    emit(a.json.json, &json!({"dropped": a.name}), || {
        format!("dropped {}", a.name)
    });
    Ok(())
}

pub fn snapshot(a: SnapshotArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    let info = svc.create_snapshot(&a.collection).map_err(lifecycle)?;
    let path = svc
        .snapshot_file(&info.collection, &info.name)
        .map_err(lifecycle)?;
    let v = json!({"snapshot": info, "path": path});
    emit(a.json.json, &v, || {
        format!(
            "snapshot {} of {} at lsn {}: {} bytes in {}",
            info.name,
            info.collection,
            info.lsn,
            info.size,
            path.display()
        )
    });
    Ok(())
}

/// Restore `from` into the new collection `name` of `data`; returns (experiences, manifest).
pub fn restore_file(
    svc: &safeauto_collection::Service,
    from: &Path,
    name: &str,
) -> Result<(usize, safeauto_storage::snapshot::SnapshotManifest), CliError> {
    let f = std::fs::File::open(from).map_err(|e| CliError::io(from, e))?;
    let r = std::io::BufReader::with_capacity(1 << 20, f);
    let (c, m) = svc
        .restore_snapshot(name, r, restore_limits())
        .map_err(lifecycle)?;
    let n = c.store().read().len();
    Ok((n, m))
}

pub fn restore(a: RestoreArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    let (n, m) = restore_file(&svc, &a.from, &a.name)?;
    let v = json!({"collection": a.name, "from": m.collection, "lsn": m.lsn, "experiences": n});
    emit(a.json.json, &v, || {
        format!(
            "restored {} ({} experiences, {} at lsn {})",
            a.name, n, m.collection, m.lsn
        )
    });
    Ok(())
}

/// The CLI's error for a lifecycle failure (its message is the layer's own).
pub fn lifecycle(e: safeauto_collection::service::LifecycleError) -> CliError {
    use safeauto_collection::service::LifecycleError as L;
    match e {
        L::Collection(c) => CliError::Collection(c),
        e => CliError::Other(safeauto_collection::generation::chain(&e)),
    }
}
