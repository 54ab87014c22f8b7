//! `safeauto-db drive`, and the MLLM and drive flags it shares with `serve` and `eval drive`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use clap::{Args, ValueEnum};
use serde_json::{json, Value};

use safeauto_drive::drive::{MAX_K, MAX_REPROMPTS};
use safeauto_drive::{CollectionRetriever, DriveOptions, DriveRequest, MllmChoice, Situation};
use safeauto_pipeline::mllm::VoteMode;
use safeauto_pipeline::Mllm;

use super::{emit, CliError, DataDir, JsonFlag, Progress};
use crate::api;
use crate::data::bddx;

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
pub(super) fn retriever(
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
    pub(super) fn backend(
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

/// An error and its causes, one after the other.
pub(super) fn chain(e: &dyn std::error::Error) -> String {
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
    pub(super) fn options(&self) -> Result<DriveOptions, CliError> {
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

pub(super) fn read(path: &Path) -> Result<String, CliError> {
    std::fs::read_to_string(path).map_err(|e| CliError::io(path, e))
}

/// JSON lines of a file, naming file and line on a bad one.
pub(super) fn jsonl(path: &Path) -> Result<Vec<Value>, CliError> {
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

pub(super) fn runtime() -> Result<tokio::runtime::Runtime, CliError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Other(format!("tokio runtime: {e}")))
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
        let p = safeauto_drive::prepare(&retriever, req)?;
        match rt.block_on(p.drive(backend.as_ref(), &req.options))? {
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
