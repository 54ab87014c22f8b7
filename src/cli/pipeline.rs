//! CLI commands of the downstream stages: `mln`, `drive`, `eval`.

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand, ValueEnum};
use serde_json::{json, Value};

use safeauto_mln::commands as mln_cmd;
use safeauto_mln::learn::LearnConfig;
use safeauto_pipeline::eval::{ControlOptions, Duplicates, ParserRow, SignalMetrics};
use safeauto_pipeline::mllm::VoteMode;
use safeauto_pipeline::parser::{ActionClassifier, ActionParser};
use safeauto_pipeline::policy::TrainProgress;
use safeauto_pipeline::Mllm;

use std::sync::Arc;

use safeauto_drive::drive::{MAX_K, MAX_REPROMPTS};
use safeauto_drive::{
    CollectionRetriever, DriveOptions, DriveRequest, LabelledSituation, MllmChoice, Situation,
};

use super::{emit, CliError, DataDir, JsonFlag, Progress};
use crate::api;
use crate::data::bddx;

impl From<safeauto_mln::MlnError> for CliError {
    fn from(e: safeauto_mln::MlnError) -> Self {
        CliError::Input(e.to_string())
    }
}

/// The BDD-X rule sets, as a flag.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum RuleSet {
    /// The paper's 35 formulas (`schemas/bddx.mln`) with learned weights.
    Paper,
    /// Same hard rules plus learned evidence-combining formulas (`schemas/bddx-improved.mln`).
    Improved,
}

impl From<RuleSet> for safeauto_drive::RuleSet {
    fn from(r: RuleSet) -> Self {
        match r {
            RuleSet::Paper => safeauto_drive::RuleSet::Paper,
            RuleSet::Improved => safeauto_drive::RuleSet::Improved,
        }
    }
}

/// Retrieval from a collection of `svc`, read with its dataset's conventions.
fn retriever(
    svc: &safeauto_collection::Service,
    name: &str,
) -> Result<CollectionRetriever, CliError> {
    let collection = svc.backend(name)?;
    safeauto_drive::drive::supported(collection.schema())?;
    Ok(CollectionRetriever {
        reader: crate::data::reader_for(collection.schema()),
        collection,
    })
}

#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum MllmKind {
    /// Built-in policy answering from the retrieved experiences (no model needed).
    Retrieval,
    /// An OpenAI-compatible chat-completions endpoint.
    Openai,
    /// The policy trained on the collection with `train-policy` (its newest, or `--policy ID`;
    /// under `serve`, each collection's newest, or the request's `"policy"`).
    Learned,
}

#[derive(ValueEnum, Debug, Clone, Copy)]
pub enum Vote {
    /// Similarity-weighted vote over the neighbours' action predicates.
    Weighted,
    /// Action and justification of the best neighbour.
    Best,
}

/// Which MLLM drives (shared by `serve`, `drive` and `eval drive`).
#[derive(Args, Debug, Clone)]
pub struct MllmArgs {
    /// Which MLLM answers: the built-in retrieval policy, an OpenAI-compatible endpoint, or the learned policy.
    #[arg(long, env = "SAFEAUTO_MLLM", value_enum, default_value = "retrieval")]
    pub mllm: MllmKind,
    /// Base URL of the OpenAI-compatible API ("/chat/completions" is appended).
    #[arg(
        long,
        env = "SAFEAUTO_MLLM_URL",
        default_value = "http://127.0.0.1:8000/v1"
    )]
    pub mllm_url: String,
    /// Model name sent to the OpenAI-compatible endpoint.
    #[arg(
        long,
        env = "SAFEAUTO_MLLM_MODEL",
        default_value = "safeauto-video-llava"
    )]
    pub mllm_model: String,
    /// Name of the environment variable holding the API key (none sent if unset).
    #[arg(long, env = "SAFEAUTO_MLLM_API_KEY_ENV")]
    pub mllm_api_key_env: Option<String>,
    /// Seconds one MLLM request may take.
    #[arg(long, env = "SAFEAUTO_MLLM_TIMEOUT_S", default_value_t = 60.0)]
    pub mllm_timeout_s: f64,
    /// Extra attempts after a failed request (with exponential backoff).
    #[arg(long, env = "SAFEAUTO_MLLM_RETRIES", default_value_t = 2)]
    pub mllm_retries: u32,
    /// How the retrieval policy answers.
    #[arg(long, env = "SAFEAUTO_VOTE", value_enum, default_value = "weighted")]
    pub vote: Vote,
    /// With `--mllm learned`: the policy id (default: the collection's newest).
    #[arg(long, env = "SAFEAUTO_POLICY")]
    pub policy: Option<String>,
}

impl MllmArgs {
    /// What a server drives with: one back-end for every collection, or (`--mllm learned`)
    /// each collection's newest trained policy; a request may name another (`"policy"`).
    pub fn pipeline(&self) -> Result<crate::http::PipelineConfig, CliError> {
        if self.mllm == MllmKind::Learned {
            if self.policy.is_some() {
                return Err(CliError::Input(
                    "serve --policy: a policy id belongs to one collection; a /drive request names it (\"policy\")".into(),
                ));
            }
            return Ok(crate::http::PipelineConfig::learned());
        }
        crate::http::PipelineConfig::new(&self.choice()?)
            .map_err(|e| CliError::Input(format!("--mllm: {e}")))
    }

    /// A back-end that serves every collection alike (not the learned policy, which belongs to
    /// one collection: see [`MllmArgs::backend`]).
    fn choice(&self) -> Result<MllmChoice, CliError> {
        Ok(match self.mllm {
            MllmKind::Learned => {
                return Err(CliError::Input(
                    "--mllm learned: a policy belongs to one collection".into(),
                ))
            }
            MllmKind::Retrieval => MllmChoice::Retrieval(match self.vote {
                Vote::Weighted => VoteMode::WeightedVote,
                Vote::Best => VoteMode::BestNeighbour,
            }),
            MllmKind::Openai => MllmChoice::OpenAi(safeauto_drive::openai_config(
                &self.mllm_url,
                &self.mllm_model,
                self.mllm_api_key_env.clone(),
                self.mllm_timeout_s,
                self.mllm_retries,
            )),
        })
    }

    /// The back-end that drives situations of `retriever`'s collection, and how many neighbours
    /// it reads when it says (the learned policy reads the `k` it was trained with: fewer would
    /// leave its inputs empty, so the drive retrieves at least that many).
    fn backend(
        &self,
        retriever: &CollectionRetriever,
    ) -> Result<(Arc<dyn Mllm>, Option<usize>), CliError> {
        let (choice, k) = match self.mllm {
            MllmKind::Learned => {
                let policy = safeauto_drive::load_policy(retriever, self.policy.as_deref())
                    .map_err(|e| CliError::Input(format!("--mllm learned: {}", chain(&e))))?;
                let k = policy.config().k;
                (MllmChoice::Learned(Arc::new(policy)), Some(k))
            }
            _ => (self.choice()?, None),
        };
        let backend = safeauto_drive::build_mllm(&choice)
            .map_err(|e| CliError::Input(format!("--mllm: {e}")))?;
        Ok((backend, k))
    }
}

/// `eval drive` on a DriveLM collection: the query rows are experiences in the ingest format
/// whose payload carries the behaviour question and its answer letter (what `synth --schema
/// drivelm` writes); the retrieval answerer drives the same rows as the peer.
fn eval_drivelm(
    retriever: &CollectionRetriever,
    collection: &str,
    rows: &[Value],
    mut options: DriveOptions,
    mllm: &MllmArgs,
    json: bool,
) -> Result<(), CliError> {
    let schema = retriever.collection.schema();
    let situations = rows
        .iter()
        .enumerate()
        .map(|(i, row)| {
            let experience = safeauto_storage::experience::parse_experience(
                row,
                &format!("queries[{i}]"),
                schema,
            )
            .map_err(|e| CliError::Input(format!("{}: {}", e.field, e.message)))?;
            let answer = row["payload"]["behavior_answer"]
                .as_str()
                .and_then(safeauto_pipeline::parser::drivelm_choice);
            Ok(safeauto_drive::LabelledDriveLm {
                situation: Situation {
                    id: row.get("id").and_then(Value::as_str).map(str::to_string),
                    experience,
                },
                answer,
            })
        })
        .collect::<Result<Vec<_>, CliError>>()?;
    let (backend, reads) = mllm.backend(retriever)?;
    options.k = options.k.max(reads.unwrap_or(0)).min(MAX_K);
    let peer = (mllm.mllm != MllmKind::Retrieval)
        .then(|| safeauto_pipeline::RetrievalPolicy::new(VoteMode::default()));
    let bar = Progress::new(situations.len() as u64, "drive");
    let r = runtime()?.block_on(safeauto_drive::eval_drivelm(
        retriever,
        collection,
        &situations,
        backend.as_ref(),
        peer.as_ref().map(|p| p as &dyn Mllm),
        &options,
        &mut |i| bar.set(i as u64),
    ))?;
    bar.finish();
    emit(json, &to_json(&r), || {
        let line = |name: &str, r: &safeauto_pipeline::eval::DriveLmReport| {
            format!(
                "{name}: behaviour {:.3} (speed {:.3}, steering {:.3}), before the MLN {:.3}, {} hard-rule violations after, re-asked {:.1}%",
                r.accuracy,
                r.speed_accuracy,
                r.steering_accuracy,
                r.accuracy_before_mln,
                r.hard_violations_after,
                100.0 * r.reprompt_rate
            )
        };
        let mut out = format!(
            "{} DriveLM rows of {collection:?} ({} unlabelled)\n{}",
            r.report.n,
            r.unlabelled,
            line(&r.mllm, &r.report)
        );
        if let Some(p) = &r.peer {
            out += &format!("\n{}", line(&format!("peer {}", p.mllm), &p.report));
        }
        out
    });
    Ok(())
}

/// An error and its causes, one after the other.
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        // Some messages already quote their cause.
        let text = c.to_string();
        if !s.contains(&text) {
            s += &format!(": {text}");
        }
        cur = c.source();
    }
    s
}

/// Drive options as flags.
#[derive(Args, Debug, Clone)]
pub struct DriveFlags {
    /// Retrieved experiences per prompt (with `--mllm learned`, at least the policy's own k).
    #[arg(long, default_value_t = 2)]
    pub k: usize,
    /// BDD-X rule set of the MLN.
    #[arg(long, value_enum, default_value = "paper")]
    pub rules: RuleSet,
    /// Re-prompts after a failed verification.
    #[arg(long, default_value_t = 1)]
    pub reprompts: u32,
}

impl DriveFlags {
    fn options(&self) -> Result<DriveOptions, CliError> {
        if self.k == 0 || self.k > MAX_K {
            return Err(CliError::Input(format!("--k must be in 1..={MAX_K}")));
        }
        Ok(DriveOptions {
            k: self.k,
            rules: self.rules.into(),
            reprompts: self.reprompts.min(MAX_REPROMPTS),
            exclude_same_video: true,
        })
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

#[derive(Subcommand, Debug)]
pub enum EvalCmd {
    /// Retrieval quality (act@1, sim@k, gain@k) of the baseline and projector variants.
    #[command(
        after_help = "Example: safeauto-db eval retrieval --data ./db --collection bx --queries ../shared/data/bddx-real/dev.jsonl --k 2"
    )]
    Retrieval(super::train::RetrievalArgs),
    /// Exact-set accuracy of the action-text parsers (rules alone, the learned classifier alone,
    /// and their combination) against `action_predicates`, per file and over all rows.
    ///
    /// Which numbers are honest (held-out): the classifier and the combination on any file other
    /// than bddx-real train.jsonl, which the compiled-in classifier was trained on (its C and tau
    /// were chosen by cross-validation on train.jsonl alone; the report flags the training file
    /// and prints those cross-validated numbers). Not held-out: the rules on bddx-real
    /// train.jsonl and dev.jsonl, which they were written from, and so the rules' share of the
    /// combination there; every number on train.jsonl.
    #[command(
        after_help = "Example: safeauto-db eval parser --queries ../shared/data/bddx-real/dev.jsonl --json"
    )]
    Parser {
        /// bddx-real JSONL files (repeatable).
        #[arg(long, required = true)]
        queries: Vec<PathBuf>,
        /// The parser whose confusions are listed and whose numbers are the report's top level.
        #[arg(long, value_enum, default_value = "combined")]
        parser: ParserChoice,
        /// Confusions to list.
        #[arg(long, default_value_t = 10)]
        top: usize,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Drive every row of a file against a collection and score the outcomes: bddx-real rows
    /// on a `bddx` collection; on a `drivelm` one, experiences in the ingest format whose payload
    /// carries `behavior_question` and `behavior_answer` (as `synth --schema drivelm` writes),
    /// with the retrieval answerer on the same rows as the peer.
    #[command(
        after_help = "Example: safeauto-db eval drive --data ./db --collection bx --queries ../shared/data/bddx-real/dev.jsonl --limit 50 --json"
    )]
    Drive {
        #[command(flatten)]
        data: DataDir,
        /// Collection name.
        #[arg(long)]
        collection: String,
        /// Query rows (JSONL, not in the collection).
        #[arg(long)]
        queries: PathBuf,
        /// Only the first N rows.
        #[arg(long)]
        limit: Option<usize>,
        #[command(flatten)]
        drive: DriveFlags,
        #[command(flatten)]
        mllm: MllmArgs,
        #[command(flatten)]
        json: JsonFlag,
    },
    /// Score external control predictions (COCO-caption style) against ground truth.
    #[command(
        after_help = "Example: safeauto-db eval control --pred predictions.json --gt ground_truth.json --halved-course"
    )]
    Control {
        /// Predictions file (JSON).
        #[arg(long)]
        pred: PathBuf,
        /// Ground-truth file (JSON).
        #[arg(long)]
        gt: PathBuf,
        /// Both files hold halved course (SafeAuto's convention): compare x2.
        #[arg(long)]
        halved_course: bool,
        /// A predictions file that repeats an image_id: refuse it (error), score the first or the
        /// last row of each id, or score every row (what a peer that loops over its predictions
        /// reports).
        #[arg(long, value_enum, default_value = "error")]
        duplicates: DuplicatesChoice,
        #[command(flatten)]
        json: JsonFlag,
    },
}

#[derive(ValueEnum, Debug, Clone, Copy)]
pub enum ParserChoice {
    /// The keyword grammar alone.
    Rules,
    /// The learned text classifier alone.
    Classifier,
    /// The rules, overruled by the classifier where they are unsure.
    Combined,
}

impl From<ParserChoice> for ActionParser {
    fn from(c: ParserChoice) -> Self {
        match c {
            ParserChoice::Rules => ActionParser::Rules,
            ParserChoice::Classifier => ActionParser::Classifier,
            ParserChoice::Combined => ActionParser::Combined,
        }
    }
}

#[derive(ValueEnum, Debug, Clone, Copy)]
pub enum DuplicatesChoice {
    Error,
    First,
    Last,
    All,
}

impl From<DuplicatesChoice> for Duplicates {
    fn from(c: DuplicatesChoice) -> Self {
        match c {
            DuplicatesChoice::Error => Duplicates::Error,
            DuplicatesChoice::First => Duplicates::First,
            DuplicatesChoice::Last => Duplicates::Last,
            DuplicatesChoice::All => Duplicates::All,
        }
    }
}

/// `safeauto-db drive`: drive bddx-real rows or one request body against a collection.
#[derive(Args, Debug)]
pub struct DriveArgs {
    #[command(flatten)]
    data: DataDir,
    /// Collection name.
    #[arg(long)]
    collection: String,
    /// bddx-real JSONL rows to drive.
    #[arg(long, conflicts_with = "body", required_unless_present = "body")]
    bddx_real: Option<PathBuf>,
    /// With --bddx-real: only the first N rows.
    #[arg(long, default_value_t = 1)]
    limit: usize,
    /// A `/drive` request body (JSON file).
    #[arg(long)]
    body: Option<PathBuf>,
    #[command(flatten)]
    drive: DriveFlags,
    #[command(flatten)]
    mllm: MllmArgs,
    #[command(flatten)]
    json: JsonFlag,
}

fn read(path: &Path) -> Result<String, CliError> {
    std::fs::read_to_string(path).map_err(|e| CliError::io(path, e))
}

/// JSON lines of a file, naming file and line on a bad one.
fn jsonl(path: &Path) -> Result<Vec<Value>, CliError> {
    read(path)?
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| CliError::Input(format!("{} line {}: {e}", path.display(), i + 1)))
        })
        .collect()
}

fn runtime() -> Result<tokio::runtime::Runtime, CliError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Other(format!("tokio runtime: {e}")))
}

fn to_json<T: serde::Serialize>(v: &T) -> Value {
    serde_json::to_value(v).unwrap_or(Value::Null)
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

fn signal_line(name: &str, m: &SignalMetrics) -> String {
    format!("  {name:<7} {m}")
}

fn ratio(r: Option<f64>) -> String {
    r.map_or("n/a".into(), |r| format!("{r:.3}"))
}

fn drive_human(r: &safeauto_drive::EvalDriveReport) -> String {
    let d = &r.report;
    format!(
        "drive eval on {} with {} (k={}, rules {:?}): n={} failed={} unparsable actions={}\n  \
         action accuracy  before MLN {:.4}  after {:.4}\n  \
         violation rate   before MLN {:.4}  after {:.4}\n  re-prompt rate {:.4}\n{}\n{}\n\
         kinematic baseline on the same rows (RMSE ratio pipeline/kinematic: speed {}, course {}):\n{}\n{}",
        r.collection,
        r.mllm,
        r.options.k,
        r.options.rules,
        d.n,
        d.failed,
        d.unparsable_actions,
        d.action_accuracy_before,
        d.action_accuracy_after,
        d.violation_rate_before,
        d.violation_rate_after,
        d.reprompt_rate,
        signal_line("speed", &d.speed),
        signal_line("course", &d.course),
        ratio(r.kinematic.speed_rmse_ratio),
        ratio(r.kinematic.course_rmse_ratio),
        signal_line("speed", &r.kinematic.speed),
        signal_line("course", &r.kinematic.course),
    )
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

pub fn eval(cmd: EvalCmd) -> Result<(), CliError> {
    match cmd {
        EvalCmd::Retrieval(a) => super::train::eval_retrieval(a)?,
        EvalCmd::Parser {
            queries,
            parser,
            top,
            json,
        } => {
            let mut files = Vec::new();
            for f in &queries {
                let mut rows = Vec::new();
                for (i, v) in jsonl(f)?.into_iter().enumerate() {
                    let row: ParserRow = serde_json::from_value(v).map_err(|e| {
                        CliError::Input(format!("{} row {}: {e}", f.display(), i + 1))
                    })?;
                    rows.push(row);
                }
                files.push((f.display().to_string(), rows));
            }
            let r = safeauto_pipeline::eval::compare_parsers(
                &files,
                top,
                parser.into(),
                ActionClassifier::embedded(),
            );
            emit(json.json, &to_json(&r), || r.to_string());
        }
        EvalCmd::Drive {
            data,
            collection,
            queries,
            limit,
            drive: flags,
            mllm,
            json,
        } => {
            let mut options = flags.options()?;
            let mut rows = jsonl(&queries)?;
            if let Some(n) = limit {
                rows.truncate(n);
            }
            let svc = crate::data::open(&data.data)?;
            let retriever = retriever(&svc, &collection)?;
            let schema = retriever.collection.schema().clone();
            if safeauto_drive::Family::of(&schema) == Some(safeauto_drive::Family::DriveLm) {
                return eval_drivelm(&retriever, &collection, &rows, options, &mllm, json.json);
            }
            let situations = rows
                .iter()
                .enumerate()
                .map(|(i, row)| {
                    Ok(LabelledSituation {
                        situation: Situation {
                            id: row.get("id").and_then(Value::as_str).map(str::to_string),
                            experience: bddx::bddx_real_experience(
                                row,
                                &format!("queries[{i}]"),
                                &schema,
                            )?,
                        },
                        labels: bddx::labels(row),
                    })
                })
                .collect::<Result<Vec<_>, CliError>>()?;
            let (backend, reads) = mllm.backend(&retriever)?;
            options.k = options.k.max(reads.unwrap_or(0)).min(MAX_K);
            let bar = Progress::new(rows.len() as u64, "drive");
            let r = runtime()?.block_on(safeauto_drive::eval_drive(
                &retriever,
                &collection,
                &situations,
                backend.as_ref(),
                &options,
                &mut |i| bar.set(i as u64),
            ))?;
            bar.finish();
            emit(json.json, &to_json(&r), || drive_human(&r));
        }
        EvalCmd::Control {
            pred,
            gt,
            halved_course,
            duplicates,
            json,
        } => {
            let options = ControlOptions {
                halved_course,
                duplicates: duplicates.into(),
            };
            let r = safeauto_pipeline::eval::control(&read(&pred)?, &read(&gt)?, &options)
                .map_err(|e| CliError::Input(e.to_string()))?;
            emit(json.json, &to_json(&r), || r.to_string());
        }
    }
    Ok(())
}

/// `safeauto-db drive`.
pub fn drive_cmd(a: DriveArgs) -> Result<(), CliError> {
    let options = a.drive.options()?;
    let svc = crate::data::open(&a.data.data)?;
    let retriever = retriever(&svc, &a.collection)?;
    let schema = retriever.collection.schema().clone();
    let mut bodies: Vec<DriveRequest> = match (&a.bddx_real, &a.body) {
        (Some(f), _) => jsonl(f)?
            .into_iter()
            .take(a.limit)
            .enumerate()
            .map(|(i, row)| {
                Ok(DriveRequest {
                    situation: Situation {
                        id: row.get("id").and_then(Value::as_str).map(str::to_string),
                        experience: bddx::bddx_real_experience(
                            &row,
                            &format!("{} row {}", f.display(), i + 1),
                            &schema,
                        )?,
                    },
                    options: options.clone(),
                })
            })
            .collect::<Result<_, CliError>>()?,
        (None, Some(b)) => {
            let bytes = std::fs::read(b).map_err(|e| CliError::io(b, e))?;
            let mut req = api::drive::parse_drive(&bytes, &schema)
                .map_err(|e| CliError::Input(format!("{}: {e}", b.display())))?;
            // Flags given on the command line win over the file's defaults only for k/rules.
            req.options.k = options.k;
            req.options.rules = options.rules;
            vec![req]
        }
        (None, None) => {
            return Err(CliError::Input(
                "give --bddx-real FILE or --body Q.json".into(),
            ))
        }
    };
    let (backend, reads) = a.mllm.backend(&retriever)?;
    let reads = reads.unwrap_or(0).min(MAX_K);
    let rt = runtime()?;
    let bar = Progress::new(bodies.len() as u64, "drive");
    let mut out = Vec::new();
    let mut failures = 0;
    for req in &mut bodies {
        req.options.k = req.options.k.max(reads);
    }
    for req in &bodies {
        let p = safeauto_drive::prepare_any(&retriever, req)?;
        match rt.block_on(safeauto_drive::drive_any(
            &p,
            backend.as_ref(),
            &req.options,
        ))? {
            Ok(o) => out.push(json!(o)),
            Err(e) => {
                failures += 1;
                out.push(json!({"error": {"stage": e.stage, "message": e.to_string()}, "trace": e.trace_so_far}));
            }
        }
        bar.inc(1);
    }
    bar.finish();
    let report = json!({"collection": a.collection, "mllm": backend.name(), "results": out});
    emit(a.json.json, &report, || {
        let mut s = String::new();
        for r in &out {
            if let Some(err) = r.get("error") {
                s += &format!("FAILED at {}: {}\n", err["stage"], err["message"]);
                continue;
            }
            let t = &r["trace"];
            if r.get("behavior").is_some() {
                s += &format!(
                    "safe actions: {}\nbehaviour: {} {}  removed options {}\nmotion: {}\nretrieved {}  re-prompted {}\n\n",
                    r["safe_actions"].as_str().unwrap_or(""),
                    r["behavior"], r["behavior_predicates"], r["removed_options"],
                    r["motion"].as_str().unwrap_or(""),
                    t["retrieved_ids"], t["reprompted"]
                );
                continue;
            }
            s += &format!(
                "action: {}\njustification: {}\ncontrol: speed {} course {}\nretrieved {}  predicates {} -> {}  re-prompted {}\n\n",
                r["action"].as_str().unwrap_or(""),
                r["justification"].as_str().unwrap_or(""),
                r["speed"], r["course"],
                t["retrieved_ids"], t["predicates_before"], t["predicates_after"], t["reprompted"]
            );
        }
        s
    });
    if failures > 0 {
        return Err(CliError::Other(format!(
            "{failures} of {} drives failed",
            bodies.len()
        )));
    }
    Ok(())
}

/// `safeauto-db train-policy` flags (the defaults are the policy's, chosen on folds of
/// bddx-real train).
#[derive(Args, Debug)]
pub struct TrainPolicyArgs {
    #[command(flatten)]
    data: DataDir,
    /// Collection name.
    #[arg(long)]
    collection: String,
    /// Retrieved experiences the policy reads.
    #[arg(long)]
    k: Option<usize>,
    /// Training epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Networks per head, averaged.
    #[arg(long)]
    ensemble: Option<usize>,
    /// Seed of initialisation and batching.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    json: JsonFlag,
}

/// `safeauto-db train-policy`: train the learned policy on a collection and save it in the
/// collection's models directory.
pub fn train_policy(a: TrainPolicyArgs) -> Result<(), CliError> {
    let svc = crate::data::open(&a.data.data)?;
    let retriever = retriever(&svc, &a.collection)?;
    // The REST request's ranges, so both front ends accept the same settings.
    let config = safeauto_drive::PolicyTrainRequest {
        k: a.k,
        epochs: a.epochs,
        ensemble: a.ensemble,
        hidden: None,
        seed: Some(a.seed),
    }
    .config()
    .map_err(|e| CliError::Input(format!("--{}: {}", e.field, e.message)))?;
    let t0 = std::time::Instant::now();
    let bar = Progress::new(0, "neighbours");
    let family = safeauto_drive::Family::of(retriever.collection.schema())
        .unwrap_or(safeauto_drive::Family::Bddx);
    let networks = safeauto_drive::policy_networks(family, &config);
    let mut stage = 0;
    // Nothing cancels a command-line run but the process ending.
    let never = std::sync::atomic::AtomicBool::new(false);
    let r = safeauto_drive::train_policy(
        &retriever,
        &config,
        &mut |p| match p {
            safeauto_drive::PolicyTrainProgress::Retrieve { done, total } => {
                bar.length(total as u64);
                bar.set(done as u64);
            }
            safeauto_drive::PolicyTrainProgress::Train(TrainProgress::Epoch { .. })
            | safeauto_drive::PolicyTrainProgress::CrossFit {
                progress: TrainProgress::Epoch { .. },
                ..
            } => {
                if stage == 0 {
                    stage = 1;
                    bar.message("train".into());
                    bar.length(networks as u64);
                    bar.set(0);
                }
                bar.inc(1);
            }
            _ => {}
        },
        &never,
    )
    .map_err(|e| CliError::Input(chain(&e)))?;
    bar.finish();
    let seconds = t0.elapsed().as_secs_f64();
    let mut report = to_json(&r);
    report["seconds"] = json!(seconds);
    emit(a.json.json, &report, || {
        let learned = match &r.train {
            safeauto_drive::PolicyTrainSummary::Bddx(t) => {
                let weights: Vec<String> = r
                    .mln_weights
                    .iter()
                    .map(|(rules, c)| format!("{rules} {}", c.weight))
                    .collect();
                format!(
                    "{} action sets, MLN weight {}",
                    t.classes,
                    weights.join(", ")
                )
            }
            safeauto_drive::PolicyTrainSummary::DriveLm(t) => format!(
                "{} behaviours, held-out accuracy {}",
                t.classes,
                t.cv_accuracy.map_or("-".into(), |a| format!("{a:.3}"))
            ),
        };
        format!(
            "trained {} on {} experiences of {:?} ({} skipped) in {seconds:.1}s: {learned}; saved {}",
            r.policy,
            r.rows,
            r.collection,
            r.skipped,
            r.path.display()
        )
    });
    Ok(())
}
