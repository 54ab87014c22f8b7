//! One function per `safeauto-db mln` subcommand: plain arguments in, a `Serialize` + `Display`
//! report out, so the CLI wiring is argument parsing and printing only.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::dataset::{load_examples, Example};
use crate::engine::{Engine, Inference};
use crate::error::{io_err, MlnError, Warning};
use crate::eval::{evaluate, EvalReport};
use crate::evidence::Evidence;
use crate::learn::{learn as learn_weights, LearnConfig, LearnProgress, LearnReport};
use crate::simulate::{mix, simulate, SimConfig};
use crate::structure::IMPROVED_LAMBDA;
use crate::weights::format_weights;

/// `mln check RULES [--worlds W] [--weights F] [--strict]`.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    pub rules: String,
    pub actions: usize,
    pub observed: usize,
    pub hard_formulas: usize,
    pub soft_formulas: usize,
    pub worlds: usize,
    pub warnings: Vec<Warning>,
}

impl fmt::Display for CheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {} actions, {} observed predicates, {} hard + {} soft formulas, {} worlds",
            self.rules,
            self.actions,
            self.observed,
            self.hard_formulas,
            self.soft_formulas,
            self.worlds
        )?;
        for w in &self.warnings {
            writeln!(f, "{w}")?;
        }
        if self.warnings.is_empty() {
            writeln!(f, "no warnings")?;
        }
        Ok(())
    }
}

pub fn check(
    rules: &Path,
    worlds: Option<&Path>,
    weights: Option<&Path>,
    strict: bool,
) -> Result<CheckReport, MlnError> {
    let (engine, warnings) = Engine::from_files(rules, worlds, weights, strict)?;
    let p = engine.program();
    Ok(CheckReport {
        rules: rules.display().to_string(),
        actions: engine.action_names().len(),
        observed: engine.observed_names().len(),
        hard_formulas: p.formulas.iter().filter(|f| f.is_hard()).count(),
        soft_formulas: p.formulas.iter().filter(|f| !f.is_hard()).count(),
        worlds: engine.world_names().len(),
        warnings,
    })
}

impl fmt::Display for Inference {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "MAP world: ({})  p = {:.4}   log Z = {:.4}",
            self.map_world.join(", "),
            self.map_probability,
            self.log_partition
        )?;
        writeln!(f, "marginals:")?;
        for (a, p) in &self.marginals.0 {
            writeln!(f, "  {a:<20} {p:.4}")?;
        }
        Ok(())
    }
}

/// `mln infer --rules R [--worlds W] [--weights F] --evidence E.json`.
pub fn infer(
    rules: &Path,
    worlds: Option<&Path>,
    weights: Option<&Path>,
    evidence: &Path,
    strict: bool,
) -> Result<Inference, MlnError> {
    let (engine, _) = Engine::from_files(rules, worlds, weights, strict)?;
    let text = std::fs::read_to_string(evidence).map_err(|e| io_err(evidence, e))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| MlnError::Data {
        file: evidence.display().to_string(),
        message: format!("invalid JSON: {e}"),
    })?;
    let ev = Evidence::from_json(&value)?.with_field(&evidence.display().to_string());
    engine.infer(&ev)
}

/// Arguments of `mln learn`.
#[derive(Debug, Clone)]
pub struct LearnArgs {
    pub rules: PathBuf,
    pub worlds: Option<PathBuf>,
    /// Initial weights file (used with `InitWeights::FromEngine`).
    pub weights: Option<PathBuf>,
    /// Training files: predicate CSV or bddx-real JSONL.
    pub data: Vec<PathBuf>,
    /// Simulate this many examples and add them (all, or `sim_fraction` × the real rows).
    pub simulate: Option<usize>,
    pub sim_seed: u64,
    pub sim_fraction: Option<f64>,
    pub config: LearnConfig,
    /// Where to write the weights file.
    pub out: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LearnCommandReport {
    pub real_examples: usize,
    pub simulated_examples: usize,
    pub simulated_dropped: usize,
    pub learn: LearnReport,
    pub out: Option<String>,
}

impl fmt::Display for LearnCommandReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let l = &self.learn;
        writeln!(
            f,
            "{} real + {} simulated examples; used {}, skipped {} ({} distinct evidence vectors)",
            self.real_examples,
            self.simulated_examples,
            l.examples_used,
            l.examples_skipped,
            l.distinct_evidence
        )?;
        for s in &l.skipped {
            writeln!(
                f,
                "  skipped {:>5}: {} (e.g. {})",
                s.count,
                s.reason,
                s.examples.join(", ")
            )?;
        }
        writeln!(
            f,
            "{} epochs (best {}), train exact-world accuracy {:.4}, objective {:.3}",
            l.epochs_run, l.best_epoch, l.best_train_accuracy, l.objective
        )?;
        for w in &l.weights {
            writeln!(f, "  {:>10.4}  {}", w.weight, w.formula)?;
        }
        if let Some(o) = &self.out {
            writeln!(f, "weights written to {o}")?;
        }
        Ok(())
    }
}

fn load_all(engine: &Engine, data: &[PathBuf]) -> Result<Vec<Example>, MlnError> {
    let actions = engine.action_names();
    let mut out = Vec::new();
    for p in data {
        out.extend(load_examples(p, &actions)?);
    }
    Ok(out)
}

/// Learns weights and, with `out`, writes them as a weights file next to the rules.
pub fn learn(
    args: &LearnArgs,
    progress: &mut dyn FnMut(LearnProgress),
) -> Result<LearnCommandReport, MlnError> {
    let (engine, _) = Engine::from_files(
        &args.rules,
        args.worlds.as_deref(),
        args.weights.as_deref(),
        false,
    )?;
    let real = load_all(&engine, &args.data)?;
    let (sim, dropped) = match args.simulate {
        Some(n) => simulate(&engine, &SimConfig::new(n, args.sim_seed))?,
        None => (Vec::new(), 0),
    };
    let examples = match args.sim_fraction {
        Some(f) => mix(&real, &sim, f),
        None => real.iter().chain(&sim).cloned().collect(),
    };
    let report = learn_weights(&engine, &examples, &args.config, progress)?;
    if let Some(out) = &args.out {
        let header = format!(
            "weights for {} learned by safeauto-mln from {} ({} real + {} simulated examples, {:?}, lambda {})",
            args.rules.display(),
            args.data.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
            real.len(),
            examples.len() - real.len(),
            args.config.optimizer,
            args.config.lambda
        );
        std::fs::write(
            out,
            format_weights(engine.program(), &report.weight_values(), &header),
        )
        .map_err(|e| io_err(out, e))?;
    }
    Ok(LearnCommandReport {
        real_examples: real.len(),
        simulated_examples: examples.len() - real.len(),
        simulated_dropped: dropped,
        learn: report,
        out: args.out.as_ref().map(|p| p.display().to_string()),
    })
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalCommandReport {
    pub rules: String,
    pub data: String,
    #[serde(flatten)]
    pub report: EvalReport,
}

impl fmt::Display for EvalCommandReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{} on {}:", self.rules, self.data)?;
        write!(f, "{}", self.report)
    }
}

impl fmt::Display for EvalReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "  rows {}  exact world {:.4}  MAP action in set {:.4}  MAP subset {:.4}  one-hot (paper) {:.4}",
            self.rows,
            self.exact_world_accuracy,
            self.in_set_accuracy,
            self.map_subset_accuracy,
            self.one_hot_accuracy
        )?;
        writeln!(
            f,
            "  labels not an allowed world {}, empty labels {}, labels breaking a hard rule {}, mean P(label) {:.4}",
            self.labels_not_allowed,
            self.empty_labels,
            self.labels_violating_hard_rules,
            self.mean_label_probability
        )
    }
}

/// `mln eval --rules R [--worlds W] [--weights F] --data FILE`.
pub fn eval(
    rules: &Path,
    worlds: Option<&Path>,
    weights: Option<&Path>,
    data: &Path,
) -> Result<EvalCommandReport, MlnError> {
    let (engine, _) = Engine::from_files(rules, worlds, weights, false)?;
    let examples = load_all(&engine, &[data.to_path_buf()])?;
    Ok(EvalCommandReport {
        rules: rules.display().to_string(),
        data: data.display().to_string(),
        report: evaluate(&engine, &examples)?,
    })
}

/// Arguments of the BDD-X report (`mln eval` over the shipped rule sets).
#[derive(Debug, Clone)]
pub struct BddxReportArgs {
    /// Folder with bddx.mln, bddx.worlds, bddx-improved.mln.
    pub schemas: PathBuf,
    /// Folder with train_predicates.csv and dev.jsonl.
    pub data: PathBuf,
    /// Write the learned weights next to the rules (bddx.weights, bddx-improved.weights).
    pub write_weights: bool,
    pub sim_n: usize,
    pub sim_seed: u64,
    pub sim_fraction: f64,
}

/// One learned rule set evaluated on dev.
#[derive(Debug, Clone, Serialize)]
pub struct BddxRun {
    pub name: String,
    pub rules: String,
    pub optimizer: String,
    pub train: LearnReportSummary,
    pub dev: EvalReport,
}

/// The learning report without the weight list (that goes to the weights file).
#[derive(Debug, Clone, Serialize)]
pub struct LearnReportSummary {
    pub examples_used: usize,
    pub examples_skipped: usize,
    pub simulated_examples: usize,
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub best_train_accuracy: f64,
    pub skipped: Vec<crate::learn::SkipReason>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BddxReport {
    pub train_file: String,
    pub dev_file: String,
    pub runs: Vec<BddxRun>,
    /// The peer: a lookup table over the exact 20-bit evidence vector, restricted to the worlds
    /// the hard rules allow (the same ones every run uses).
    pub lookup_baseline: crate::eval::BaselineReport,
    /// The same lookup table ignoring the hard rules, so the rules' own effect on it shows.
    pub lookup_baseline_without_hard_rules: crate::eval::BaselineReport,
}

impl fmt::Display for BddxReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "train {}  dev {}", self.train_file, self.dev_file)?;
        writeln!(
            f,
            "peer: lookup table over the evidence vector (hard rules applied): exact world {:.4}  MAP action in set {:.4}",
            self.lookup_baseline.exact_world_accuracy, self.lookup_baseline.in_set_accuracy
        )?;
        writeln!(
            f,
            "peer: the same lookup table ignoring the hard rules:                 exact world {:.4}  MAP action in set {:.4}",
            self.lookup_baseline_without_hard_rules.exact_world_accuracy,
            self.lookup_baseline_without_hard_rules.in_set_accuracy
        )?;
        for r in &self.runs {
            writeln!(
                f,
                "{} [{}; {}] train: used {} skipped {} (+{} simulated), {} epochs, train exact {:.4}",
                r.name,
                r.rules,
                r.optimizer,
                r.train.examples_used,
                r.train.examples_skipped,
                r.train.simulated_examples,
                r.train.epochs_run,
                r.train.best_train_accuracy
            )?;
            write!(f, "{}", r.dev)?;
        }
        Ok(())
    }
}

/// Learns and evaluates the shipped BDD-X rule sets: the paper's rules with the paper's optimiser
/// (and with Newton), the improved rules with Newton, and the improved rules with simulated data.
pub fn bddx_report(
    args: &BddxReportArgs,
    progress: &mut dyn FnMut(LearnProgress),
) -> Result<BddxReport, MlnError> {
    let train_path = args.data.join("train_predicates.csv");
    let dev_path = args.data.join("dev.jsonl");
    let worlds = args.schemas.join("bddx.worlds");
    let mut runs = Vec::new();
    // The paper's early stopping keeps the initial weights (training accuracy never beats them),
    // so the shipped bddx.weights are Newton's optimum of the same objective.
    struct Plan {
        name: &'static str,
        rules: &'static str,
        config: LearnConfig,
        simulated: bool,
        hard_as_soft: bool,
        weights_out: Option<&'static str>,
    }
    let plan = |name, rules, config| Plan {
        name,
        rules,
        config,
        simulated: false,
        hard_as_soft: false,
        weights_out: None,
    };
    let plans = [
        plan(
            "paper rules, paper optimiser",
            "bddx.mln",
            LearnConfig::paper(),
        ),
        Plan {
            weights_out: Some("bddx.weights"),
            ..plan("paper rules, Newton", "bddx.mln", LearnConfig::newton(1e-5))
        },
        Plan {
            hard_as_soft: true,
            ..plan(
                "paper rules, traffic rules soft (as SafeAuto's numpy code), Newton",
                "bddx.mln",
                LearnConfig::newton(1e-5),
            )
        },
        Plan {
            weights_out: Some("bddx-improved.weights"),
            ..plan(
                "improved rules, Newton",
                "bddx-improved.mln",
                LearnConfig::newton(IMPROVED_LAMBDA),
            )
        },
        Plan {
            simulated: true,
            ..plan(
                "improved rules + simulated, Newton",
                "bddx-improved.mln",
                LearnConfig::newton(IMPROVED_LAMBDA),
            )
        },
    ];
    for Plan {
        name,
        rules,
        config,
        simulated: with_sim,
        hard_as_soft,
        weights_out,
    } in plans
    {
        let rules_path = args.schemas.join(rules);
        let (mut engine, _) = Engine::from_files(&rules_path, Some(&worlds), None, false)?;
        if hard_as_soft {
            engine = engine.with_hard_as_soft(1.0)?;
        }
        let real = load_all(&engine, std::slice::from_ref(&train_path))?;
        let examples = if with_sim {
            let (sim, _) = simulate(&engine, &SimConfig::new(args.sim_n, args.sim_seed))?;
            mix(&real, &sim, args.sim_fraction)
        } else {
            real.clone()
        };
        let report = learn_weights(&engine, &examples, &config, progress)?;
        engine.set_soft_weights(&report.weight_values())?;
        if let (true, Some(out)) = (args.write_weights, weights_out) {
            let out = args.schemas.join(out);
            let header = format!(
                "weights for {rules} + bddx.worlds learned from bddx-real/train_predicates.csv \
                 ({} rows used, {} skipped) with {:?}, lambda {}, {} epochs;\n\
                 regenerate: cargo run --release -p safeauto-mln --example bddx_report -- --write-weights",
                report.examples_used, report.examples_skipped, config.optimizer, config.lambda, report.epochs_run
            );
            std::fs::write(
                &out,
                format_weights(engine.program(), &report.weight_values(), &header),
            )
            .map_err(|e| io_err(&out, e))?;
        }
        let dev = load_all(&engine, std::slice::from_ref(&dev_path))?;
        runs.push(BddxRun {
            name: name.into(),
            rules: rules.into(),
            optimizer: format!("{:?}, lambda {}", config.optimizer, config.lambda),
            train: LearnReportSummary {
                examples_used: report.examples_used,
                examples_skipped: report.examples_skipped,
                simulated_examples: examples.len() - real.len(),
                epochs_run: report.epochs_run,
                best_epoch: report.best_epoch,
                best_train_accuracy: report.best_train_accuracy,
                skipped: report.skipped,
            },
            dev: evaluate(&engine, &dev)?,
        });
    }
    let (paper, _) =
        Engine::from_files(&args.schemas.join("bddx.mln"), Some(&worlds), None, false)?;
    let train = load_all(&paper, std::slice::from_ref(&train_path))?;
    let dev = load_all(&paper, std::slice::from_ref(&dev_path))?;
    Ok(BddxReport {
        lookup_baseline: crate::eval::evaluate_lookup_baseline(&paper, &train, &dev, true)?,
        lookup_baseline_without_hard_rules: crate::eval::evaluate_lookup_baseline(
            &paper, &train, &dev, false,
        )?,
        train_file: train_path.display().to_string(),
        dev_file: dev_path.display().to_string(),
        runs,
    })
}

/// Runs the structure search from `schemas/bddx.mln` on `train_predicates.csv` and, if `out` is
/// given, writes the improved rule file there (`schemas/bddx-improved.mln`).
pub fn improve_bddx_rules(
    schemas: &Path,
    data: &Path,
    config: &crate::structure::StructureConfig,
    out: Option<&Path>,
    progress: &mut dyn FnMut(LearnProgress),
) -> Result<crate::structure::StructureReport, MlnError> {
    let rules_path = schemas.join("bddx.mln");
    let worlds_path = schemas.join("bddx.worlds");
    let read = |p: &Path| std::fs::read_to_string(p).map_err(|e| io_err(p, e));
    let rules = read(&rules_path)?;
    let worlds = read(&worlds_path)?;
    let (engine, _) = Engine::from_sources(
        &rules,
        &rules_path.display().to_string(),
        Some((&worlds, &worlds_path.display().to_string())),
        None,
        false,
    )?;
    let examples = load_all(&engine, &[data.join("train_predicates.csv")])?;
    let header = "// BDD-X improved rule set: the paper's 35 formulas (bddx.mln, copied below unchanged)\n\
                  // plus formulas found by greedy structure search on bddx-real/train_predicates.csv\n\
                  // (safeauto_mln::structure: readable priors and `context => action` formulas).\n\
                  // Generated; regenerate with\n\
                  //   cargo run --release -p safeauto-mln --example bddx_report -- --write-rules --write-weights\n\n";
    let report = crate::structure::learn_structure(
        &rules,
        "bddx-improved.mln",
        (&worlds, &worlds_path.display().to_string()),
        &examples,
        config,
        progress,
    )?;
    if let Some(out) = out {
        let text = format!("{header}{}", report.rules_text);
        std::fs::write(out, text).map_err(|e| io_err(out, e))?;
    }
    Ok(report)
}
