//! Checks against `../shared/data/bddx-real` (skipped with a note when it is absent).

use std::path::PathBuf;

use safeauto_pipeline::eval::{parser, ParserRow};

fn data_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/bddx-real");
    if dir.join("train.jsonl").exists() && dir.join("dev.jsonl").exists() {
        Some(dir)
    } else {
        println!("skipped: {} not found", dir.display());
        None
    }
}

fn rows(dir: &std::path::Path, file: &str) -> Vec<ParserRow> {
    std::fs::read_to_string(dir.join(file))
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn parser_accuracy_on_every_labelled_row() {
    let Some(dir) = data_dir() else { return };
    let mut all = rows(&dir, "train.jsonl");
    all.extend(rows(&dir, "dev.jsonl"));
    let report = parser(&all, 10);
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
    assert_eq!(report.n, 2959);
    assert!(
        report.accuracy >= 0.9,
        "exact-set accuracy {}",
        report.accuracy
    );
}
