//! `safeauto-db eval`: retrieval, parser, drive and control evaluations.

use std::path::PathBuf;

use clap::{Subcommand, ValueEnum};
use serde_json::Value;

use safeauto_drive::drive::MAX_K;
use safeauto_drive::{CollectionRetriever, DriveOptions, LabelledSituation, Situation};
use safeauto_pipeline::eval::{ControlOptions, Duplicates, ParserRow, SignalMetrics};
use safeauto_pipeline::mllm::VoteMode;
use safeauto_pipeline::parser::{ActionClassifier, ActionParser};
use safeauto_pipeline::Mllm;

use super::drive::{jsonl, read, retriever, runtime, DriveFlags, MllmArgs, MllmKind};
use super::{emit, to_json, CliError, DataDir, JsonFlag, Progress};
use crate::data::bddx;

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
