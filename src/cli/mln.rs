//! `safeauto-db mln`: check, infer with, learn and evaluate Markov logic networks.

use std::path::PathBuf;

use clap::Subcommand;

use safeauto_mln::commands as mln_cmd;
use safeauto_mln::learn::LearnConfig;

use super::{emit, to_json, CliError, JsonFlag, Progress};

impl From<safeauto_mln::MlnError> for CliError {
    fn from(e: safeauto_mln::MlnError) -> Self {
        CliError::Input(e.to_string())
    }
}

#[derive(Subcommand, Debug)]
pub enum MlnCmd {
    /// Parse a rule file and list its warnings (errors under --strict).
    #[command(
        after_help = "Example: safeauto-db mln check schemas/bddx.mln --worlds schemas/bddx.worlds --strict"
    )]
    Check {
        /// The MLN rule file (`.mln`).
        rules: PathBuf,
        /// The possible-worlds file (default: every assignment of the action predicates).
        #[arg(long)]
        worlds: Option<PathBuf>,
        /// A weights file (overrides the weights written in the rule file).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Treat warnings as errors.
        #[arg(long)]
        strict: bool,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Exact inference: marginals, MAP world, world probabilities, log Z.
    #[command(
        after_help = "Example: safeauto-db mln infer --rules schemas/bddx.mln --worlds schemas/bddx.worlds --evidence evidence.json --json"
    )]
    Infer {
        /// The MLN rule file (`.mln`).
        #[arg(long)]
        rules: PathBuf,
        /// The possible-worlds file (default: every assignment of the action predicates).
        #[arg(long)]
        worlds: Option<PathBuf>,
        /// A weights file (overrides the weights written in the rule file).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// JSON object of observed predicate -> true/false (unnamed ones are false), or a list.
        #[arg(long)]
        evidence: PathBuf,
        /// Treat warnings as errors.
        #[arg(long)]
        strict: bool,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Learn the soft weights (conditional log-likelihood) and write a weights file.
    #[command(
        after_help = "Example: safeauto-db mln learn --rules schemas/bddx.mln --data ../shared/data/bddx-real/train_predicates.csv --out learned.weights"
    )]
    Learn {
        /// The MLN rule file (`.mln`).
        #[arg(long)]
        rules: PathBuf,
        /// The possible-worlds file (default: every assignment of the action predicates).
        #[arg(long)]
        worlds: Option<PathBuf>,
        /// Starting weights.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Training data: predicate CSV or bddx-real JSONL (repeatable).
        #[arg(long, required = true)]
        data: Vec<PathBuf>,
        /// Mix in N simulated examples.
        #[arg(long)]
        simulate: Option<usize>,
        /// Seed of the simulated examples.
        #[arg(long, default_value_t = 0)]
        sim_seed: u64,
        /// Share of simulated examples in the mix (default: all of them added).
        #[arg(long)]
        sim_fraction: Option<f64>,
        /// `paper` (gradient ascent, the paper's settings) or `newton`.
        #[arg(long, default_value = "newton")]
        optimizer: String,
        /// L2 penalty on the weights.
        #[arg(long, default_value_t = 1e-5)]
        lambda: f64,
        /// Write the learned weights to this weights file (default: only report them).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Accuracy of the MAP world against labels on a held-out file, or (--bddx-report) the full
    /// BDD-X table over the shipped rule sets.
    #[command(
        after_help = "Example: safeauto-db mln eval --bddx-report --data ../shared/data/bddx-real --json"
    )]
    Eval {
        /// The MLN rule file (`.mln`).
        #[arg(long, required_unless_present = "bddx_report")]
        rules: Option<PathBuf>,
        /// The possible-worlds file (default: every assignment of the action predicates).
        #[arg(long)]
        worlds: Option<PathBuf>,
        /// A weights file (overrides the weights written in the rule file).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Labelled file; with --bddx-report, the folder holding train_predicates.csv and dev.jsonl.
        #[arg(long)]
        data: PathBuf,
        /// Print the full BDD-X table over the shipped rule sets instead.
        #[arg(long)]
        bddx_report: bool,
        /// Folder of the shipped rule files (for --bddx-report).
        #[arg(long, default_value = "schemas")]
        schemas: PathBuf,
        /// --bddx-report: simulated examples generated, their seed and their share of the mix
        /// (the defaults are those of `cargo run -p safeauto-mln --example bddx_report`).
        #[arg(long, default_value_t = 20_000)]
        sim_n: usize,
        /// Seed of the simulated examples.
        #[arg(long, default_value_t = 7)]
        sim_seed: u64,
        /// Share of simulated examples in the mix.
        #[arg(long, default_value_t = 0.25)]
        sim_fraction: f64,
        #[command(flatten)]
        json: JsonFlag,
    },
}

pub fn mln(cmd: MlnCmd) -> Result<(), CliError> {
    match cmd {
        MlnCmd::Check {
            rules,
            worlds,
            weights,
            strict,
            json,
        } => {
            let r = mln_cmd::check(&rules, worlds.as_deref(), weights.as_deref(), strict)?;
            emit(json.json, &to_json(&r), || r.to_string());
        }
        MlnCmd::Infer {
            rules,
            worlds,
            weights,
            evidence,
            strict,
            json,
        } => {
            let r = mln_cmd::infer(
                &rules,
                worlds.as_deref(),
                weights.as_deref(),
                &evidence,
                strict,
            )?;
            emit(json.json, &to_json(&r), || r.to_string());
        }
        MlnCmd::Learn {
            rules,
            worlds,
            weights,
            data,
            simulate,
            sim_seed,
            sim_fraction,
            optimizer,
            lambda,
            out,
            json,
        } => {
            let config = match optimizer.as_str() {
                "paper" => LearnConfig {
                    lambda,
                    ..LearnConfig::paper()
                },
                "newton" => LearnConfig::newton(lambda),
                other => {
                    return Err(CliError::Input(format!(
                        "--optimizer: expected paper or newton, got {other:?}"
                    )))
                }
            };
            let args = mln_cmd::LearnArgs {
                rules,
                worlds,
                weights,
                data,
                simulate,
                sim_seed,
                sim_fraction,
                config,
                out,
            };
            let mut bar = EpochBar::default();
            let r = mln_cmd::learn(&args, &mut |p| bar.show(p.epoch, p.epochs))?;
            bar.finish();
            emit(json.json, &to_json(&r), || r.to_string());
        }
        MlnCmd::Eval {
            rules,
            worlds,
            weights,
            data,
            bddx_report,
            schemas,
            sim_n,
            sim_seed,
            sim_fraction,
            json,
        } => {
            if bddx_report {
                let args = mln_cmd::BddxReportArgs {
                    schemas,
                    data,
                    write_weights: false,
                    sim_n,
                    sim_seed,
                    sim_fraction,
                };
                let mut bar = EpochBar::default();
                let r = mln_cmd::bddx_report(&args, &mut |p| bar.show(p.epoch, p.epochs))?;
                bar.finish();
                emit(json.json, &to_json(&r), || r.to_string());
            } else {
                let rules = rules.ok_or_else(|| CliError::Input("--rules is required".into()))?;
                let r = mln_cmd::eval(&rules, worlds.as_deref(), weights.as_deref(), &data)?;
                emit(json.json, &to_json(&r), || r.to_string());
            }
        }
    }
    Ok(())
}

/// A progress bar for learning epochs, created when the total is first known.
#[derive(Default)]
struct EpochBar(Option<Progress>);

impl EpochBar {
    fn show(&mut self, epoch: usize, epochs: usize) {
        self.0
            .get_or_insert_with(|| Progress::new(epochs as u64, "epochs"))
            .set(epoch as u64);
    }

    fn finish(self) {
        if let Some(b) = self.0 {
            b.finish();
        }
    }
}
