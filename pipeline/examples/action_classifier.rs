//! Trains the BDD-X action classifier on bddx-real `train.jsonl` (C and tau chosen by
//! cross-validation on that file alone) and prints its cross-validated accuracy; `--write`
//! replaces the committed model `pipeline/models/bddx_action_classifier.json`, which the crate
//! compiles in. Same data, same file: training is deterministic.
//!
//! `cargo run --release -p safeauto-pipeline --example action_classifier -- [--write] [--json]
//!  [--data DIR]`

use std::path::PathBuf;

use safeauto_pipeline::dataset::load_action_texts;
use safeauto_pipeline::parser::classifier::{train, TrainConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut data = root.join("../../shared/data/bddx-real");
    let (mut write, mut json) = (false, false);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--write" => write = true,
            "--json" => json = true,
            "--data" => data = PathBuf::from(args.next().ok_or("--data needs a value")?),
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let rows = load_action_texts(&data.join("train.jsonl"))?;
    let mut last = 0;
    let model = train(
        "bddx-real/train.jsonl",
        &rows,
        &TrainConfig::default(),
        &mut |p| {
            // Coarse progress on stderr; the report goes to stdout.
            if p.done * 10 / p.total > last {
                last = p.done * 10 / p.total;
                eprint!("{}% ", last * 10);
            }
        },
    )?;
    eprintln!();
    if write {
        let out = root.join("models/bddx_action_classifier.json");
        std::fs::write(&out, model.to_json())?;
        eprintln!("wrote {}", out.display());
    }
    if json {
        println!(
            "{}",
            serde_json::json!({
                "trained_from": model.trained_from(),
                "config": model.config(),
                "c": model.c(),
                "tau": model.tau(),
                "cv": model.cv(),
            })
        );
    } else {
        print!("{model}");
    }
    Ok(())
}
