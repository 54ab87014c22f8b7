//! Reproduces the BDD-X numbers of the closing note: learn weights for the paper's rules and the
//! improved rules on `train_predicates.csv`, evaluate on `dev.jsonl`.
//!
//! `cargo run --release -p safeauto-mln --example bddx_report -- [--json] [--write-weights]`
//! (`--write-weights` refreshes schemas/bddx.weights and schemas/bddx-improved.weights).

use std::path::PathBuf;

use safeauto_mln::commands::{bddx_report, BddxReportArgs};

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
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
