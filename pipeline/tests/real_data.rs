//! Checks against `../shared/data/bddx-real` (skipped with a note when it is absent).

use std::path::{Path, PathBuf};

use safeauto_pipeline::dataset::load_action_texts;
use safeauto_pipeline::eval::{compare_parsers, parser, ParserRow};
use safeauto_pipeline::parser::classifier::{train, TrainConfig};
use safeauto_pipeline::parser::{ActionClassifier, ActionParser};

fn data_dir() -> Option<PathBuf> {
    safeauto_testing::shared_data("bddx-real", &["train.jsonl", "dev.jsonl"])
}

fn rows(dir: &Path, file: &str) -> Vec<ParserRow> {
    load_action_texts(&dir.join(file)).unwrap()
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

#[test]
fn parsers_on_dev_rows_the_classifier_never_saw() {
    let Some(dir) = data_dir() else { return };
    let model = ActionClassifier::embedded().expect("committed model");
    let files = vec![
        ("train.jsonl".to_string(), rows(&dir, "train.jsonl")),
        ("dev.jsonl".to_string(), rows(&dir, "dev.jsonl")),
    ];
    let r = compare_parsers(&files, 10, ActionParser::Combined, Some(model));
    println!("{r}");
    assert!(r.files[0].classifier_training_file);
    assert!(!r.files[1].classifier_training_file);
    let dev = &r.files[1].accuracy;
    // The classifier never saw dev; the combination must not fall below what either part
    // reaches alone, and reach 0.90.
    assert!(dev["combined"] >= 0.90, "{dev:?}");
    assert!(dev["combined"] >= dev["rules"], "{dev:?}");
    assert!(dev["classifier"] >= 0.85, "{dev:?}");
}

#[test]
fn committed_classifier_is_what_training_produces() {
    let Some(dir) = data_dir() else { return };
    let committed = ActionClassifier::embedded().expect("committed model");
    let fresh = train(
        "bddx-real/train.jsonl",
        &rows(&dir, "train.jsonl"),
        &TrainConfig::default(),
        &mut |_| {},
    )
    .unwrap();
    // One unit in the last written digit (weights carry 5 decimals).
    let diff = committed.differences(&fresh, 1.5e-5);
    assert!(
        diff.is_empty(),
        "{diff:?}: regenerate with `cargo run --release -p safeauto-pipeline --example action_classifier -- --write`"
    );
}
