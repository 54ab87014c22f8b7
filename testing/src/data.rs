//! Where the tests find their files, and the skips (saying why) when what they need is absent.

use std::path::{Path, PathBuf};

/// The workspace root (the root package's directory).
pub fn workspace_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the testing crate sits in the workspace root")
}

/// The data set `../shared/data/<set>` beside this checkout when every file of `files` is there;
/// `None`, after saying why the caller skips, when it is absent (a user's clone has no shared data).
pub fn shared_data(set: &str, files: &[&str]) -> Option<PathBuf> {
    let dir = workspace_root().join("../shared/data").join(set);
    if files.iter().all(|f| dir.join(f).exists()) {
        Some(dir)
    } else {
        println!(
            "skipping: {} is absent (a user's clone has no shared data)",
            dir.display()
        );
        None
    }
}

/// The full bddx-real data if this checkout sits next to `shared/`, else the committed excerpt.
pub fn bddx_files() -> (PathBuf, PathBuf, bool) {
    let full = workspace_root().join("../shared/data/bddx-real");
    if full.join("train.jsonl").exists() {
        (full.join("train.jsonl"), full.join("dev.jsonl"), true)
    } else {
        eprintln!("note: ../shared/data/bddx-real is absent; using the committed excerpt instead");
        let ex = workspace_root().join("examples/data");
        (
            ex.join("bddx-real-excerpt-train.jsonl"),
            ex.join("bddx-real-excerpt-dev.jsonl"),
            false,
        )
    }
}

/// The value of the environment variable `var`, or `None` (after saying that `test` is skipped
/// and `how` to set it up) when it is unset or empty.
pub fn env_or_skip(var: &str, test: &str, how: &str) -> Option<String> {
    match std::env::var(var) {
        Ok(v) if !v.is_empty() => Some(v),
        _ => {
            eprintln!("skipping {test}: {var} is not set ({how})");
            None
        }
    }
}
