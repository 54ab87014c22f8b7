//! `check` over a data directory: the store's files (log records, segments, manifests; crate
//! `safeauto-storage`) plus the files this crate keeps in each collection: the index generation
//! named by `index/MANIFEST` (opened and CRC-verified by crate `safeauto-index`) with its
//! sidecar, and the trained models under `models/`. Nothing is changed and no lock is taken.
//!
//! Status follows what opening the collection would do: a damaged index generation is a
//! warning (it is set aside and queries scan until the next build); an unreadable index
//! manifest or a damaged *current* model is an error (the collection would not open).

use std::path::Path;

use safeauto_embed::Projector;
use safeauto_index::{dir::Manifest as IndexManifest, Index};
use safeauto_storage::check::{relative, CollectionReport, DirReport, FileReport, Status};

use crate::error::CollectionError;
use crate::generation::{chain, read_sidecar};

fn report(
    root: &Path,
    path: &Path,
    kind: &'static str,
    status: Status,
    detail: String,
) -> FileReport {
    let prefix = format!("{}/", root.display());
    FileReport {
        file: relative(root, path),
        kind,
        status,
        detail: detail.replace(&prefix, ""),
        log: None,
    }
}

fn check_index(root: &Path, coll: &Path, rep: &mut CollectionReport) {
    let dir = coll.join("index");
    let mpath = dir.join("MANIFEST");
    let bytes = match std::fs::read(&mpath) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return,
        Err(e) => {
            rep.push(report(root, &mpath, "index", Status::Error, e.to_string()));
            return;
        }
    };
    let m: IndexManifest = match serde_json::from_slice(&bytes) {
        Ok(m) => m,
        Err(e) => {
            rep.push(report(
                root,
                &mpath,
                "index",
                Status::Error,
                format!("unreadable index manifest (the collection does not open): {e}"),
            ));
            return;
        }
    };
    let file = dir.join(&m.file);
    let set_aside = "set aside at open; queries scan until the next build";
    match Index::open_verified(&file) {
        Ok(i) => rep.push(report(
            root,
            &file,
            "index",
            Status::Ok,
            format!(
                "generation {}: {} rows x {} dims",
                m.generation,
                i.len(),
                i.dim()
            ),
        )),
        Err(e) => {
            rep.push(report(
                root,
                &file,
                "index",
                Status::Warning,
                format!("{}; {set_aside}", chain(&e)),
            ));
            return;
        }
    }
    if let Err(e) = read_sidecar(&file) {
        rep.push(report(
            root,
            &file.with_file_name("safeauto.json"),
            "index",
            Status::Warning,
            format!("{}; {set_aside}", chain(&e)),
        ));
    }
}

fn check_models(root: &Path, coll: &Path, rep: &mut CollectionReport) {
    let dir = coll.join("models");
    let current = std::fs::read_to_string(dir.join("CURRENT"))
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty() && s != "baseline");
    let mut ids: Vec<String> = std::fs::read_dir(&dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .collect();
    ids.sort();
    for id in &ids {
        let p = dir.join(id);
        let is_current = current.as_deref() == Some(id.as_str());
        rep.push(match Projector::load(&p) {
            Ok(_) => report(
                root,
                &p,
                "model",
                Status::Ok,
                if is_current {
                    "current".into()
                } else {
                    String::new()
                },
            ),
            Err(e) => report(
                root,
                &p,
                "model",
                if is_current {
                    Status::Error
                } else {
                    Status::Warning
                },
                if is_current {
                    format!(
                        "{} (the current model: the collection does not open)",
                        chain(&e)
                    )
                } else {
                    format!("{} (not the current model)", chain(&e))
                },
            ),
        });
    }
    if let Some(c) = current.filter(|c| !ids.contains(c)) {
        rep.push(report(
            root,
            &dir.join("CURRENT"),
            "model",
            Status::Error,
            format!("names model {c:?}, which does not exist (the collection does not open)"),
        ));
    }
}

/// Check every file of every collection in `root`, or of collection `only`.
pub fn check(root: &Path, only: Option<&str>) -> Result<DirReport, CollectionError> {
    let mut rep = safeauto_storage::check::check_dir(root, only)?;
    for c in &mut rep.collections {
        let coll = root.join("collections").join(&c.name);
        check_index(root, &coll, c);
        check_models(root, &coll, c);
    }
    rep.refresh_status();
    Ok(rep)
}
