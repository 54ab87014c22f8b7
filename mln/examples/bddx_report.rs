//! Reproduces the BDD-X numbers of the closing note: learn weights for the paper's rules and the
//! improved rules on `train_predicates.csv`, evaluate on `dev.jsonl`.
//!
//! `cargo run --release -p safeauto-mln --example bddx_report -- [--json] [--write-weights]`
//! (`--write-rules` reruns the structure search and rewrites schemas/bddx-improved.mln;
//! `--write-weights` refreshes schemas/bddx.weights and schemas/bddx-improved.weights).

use std::path::PathBuf;

use safeauto_mln::commands::{bddx_report, improve_bddx_rules, BddxReportArgs};
use safeauto_mln::structure::StructureConfig;

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    if args.iter().any(|a| a == "--write-rules") {
        let out = root.join("schemas/bddx-improved.mln");
        match improve_bddx_rules(
            &root.join("schemas"),
            &root.join("../shared/data/bddx-real"),
            &StructureConfig::default(),
            Some(&out),
            &mut |_| {},
        ) {
            Ok(r) => eprintln!(
                "structure search: {} candidates, {} rounds run, {} kept (held-out exact by round {:.4?}), {} formulas added, train exact {:.4}; wrote {}",
                r.candidates,
                r.rounds_run,
                r.rounds_kept,
                r.validation_accuracy,
                r.added.len(),
                r.train_accuracy,
                out.display()
            ),
            Err(e) => {
                eprintln!("error: {e}");
                return std::process::ExitCode::FAILURE;
            }
        }
    }
    let report_args = BddxReportArgs {
        schemas: root.join("schemas"),
        data: root.join("../shared/data/bddx-real"),
        write_weights: args.iter().any(|a| a == "--write-weights"),
        sim_n: 20_000,
        sim_seed: 7,
        sim_fraction: 0.25,
    };
    match bddx_report(&report_args, &mut |_| {}) {
        Ok(r) => {
            if args.iter().any(|a| a == "--json") {
                match serde_json::to_string_pretty(&r) {
                    Ok(s) => println!("{s}"),
                    Err(e) => eprintln!("cannot serialize the report: {e}"),
                }
            } else {
                print!("{r}");
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
