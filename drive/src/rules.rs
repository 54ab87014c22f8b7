//! MLN safety verification for the service: the shipped rule sets compiled once per process, the
//! `/verify` request, and the adapter that lets the driving pipeline verify through the MLN.
//!
//! The rule, world and weight files are compiled into the binary (`include_str!`) so a server
//! never depends on where it was started from; the same files stay the source for `mln check`.

use std::sync::{Arc, OnceLock};

use serde::{Deserialize, Serialize};

use safeauto_mln::{Engine, MllmWorldStatus, MlnError, Verdict};
use safeauto_pipeline::verify::{ActionProbabilities, Combined};
use safeauto_pipeline::VerifyError;
use safeauto_storage::{FieldError, Schema};

/// Which shipped rule set judges a BDD-X answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RuleSet {
    /// The paper's 35 formulas (`schemas/bddx.mln`) with learned weights.
    #[default]
    Paper,
    /// Same hard rules plus learned evidence-combining formulas (`schemas/bddx-improved.mln`).
    Improved,
}

impl RuleSet {
    pub fn name(self) -> &'static str {
        match self {
            RuleSet::Paper => "paper",
            RuleSet::Improved => "improved",
        }
    }
}

/// The MLN family a collection's schema verifies with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    Bddx,
    DriveLm,
}

impl Family {
    /// From the schema's prompt format (falling back to its name).
    pub fn of(schema: &Schema) -> Option<Family> {
        let key = schema
            .prompt
            .as_ref()
            .map(|p| p.format.as_str())
            .unwrap_or(schema.name.as_str());
        match key {
            "bddx" => Some(Family::Bddx),
            "drivelm" => Some(Family::DriveLm),
            _ => None,
        }
    }

    /// The dataset's name, as its built-in schema and prompt format spell it.
    pub fn name(self) -> &'static str {
        match self {
            Family::Bddx => "bddx",
            Family::DriveLm => "drivelm",
        }
    }
}

const BDDX_WORLDS: &str = include_str!("../../schemas/bddx.worlds");

/// A shipped rule file that does not compile: a build defect, not the caller's fault.
#[derive(Debug, Clone, thiserror::Error)]
#[error("the shipped MLN rules {file} do not compile")]
pub struct RulesError {
    pub file: &'static str,
    #[source]
    pub source: Arc<MlnError>,
}

type Compiled = OnceLock<Result<Engine, RulesError>>;

fn compile(
    slot: &'static Compiled,
    rules: (&str, &'static str),
    worlds: (&str, &str),
    weights: Option<(&str, &str)>,
) -> Result<&'static Engine, RulesError> {
    slot.get_or_init(|| {
        Engine::from_sources(rules.0, rules.1, Some(worlds), weights, false)
            .map(|(e, _warnings)| e)
            .map_err(|e| RulesError {
                file: rules.1,
                source: Arc::new(e),
            })
    })
    .as_ref()
    .map_err(Clone::clone)
}

/// The engine for a family and rule set (DriveLM has one rule set). Compiled on first use.
pub fn engine(family: Family, rules: RuleSet) -> Result<&'static Engine, RulesError> {
    static PAPER: Compiled = OnceLock::new();
    static IMPROVED: Compiled = OnceLock::new();
    static DRIVELM: Compiled = OnceLock::new();
    match (family, rules) {
        (Family::Bddx, RuleSet::Paper) => compile(
            &PAPER,
            (include_str!("../../schemas/bddx.mln"), "schemas/bddx.mln"),
            (BDDX_WORLDS, "schemas/bddx.worlds"),
            Some((
                include_str!("../../schemas/bddx.weights"),
                "schemas/bddx.weights",
            )),
        ),
        (Family::Bddx, RuleSet::Improved) => compile(
            &IMPROVED,
            (
                include_str!("../../schemas/bddx-improved.mln"),
                "schemas/bddx-improved.mln",
            ),
            (BDDX_WORLDS, "schemas/bddx.worlds"),
            Some((
                include_str!("../../schemas/bddx-improved.weights"),
                "schemas/bddx-improved.weights",
            )),
        ),
        (Family::DriveLm, _) => compile(
            &DRIVELM,
            (
                include_str!("../../schemas/drivelm.mln"),
                "schemas/drivelm.mln",
            ),
            (
                include_str!("../../schemas/drivelm.worlds"),
                "schemas/drivelm.worlds",
            ),
            None,
        ),
    }
}

/// Why a verification could not be answered.
#[derive(Debug, thiserror::Error)]
pub enum VerifyServiceError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error(transparent)]
    Rules(#[from] RulesError),
    #[error("the MLN engine failed")]
    Engine(#[source] MlnError),
    #[error("collection schema {0:?} has no MLN rule set (only bddx and drivelm do)")]
    NoRules(String),
    #[error("combining the answer's probabilities with the MLN")]
    Combine(#[source] VerifyError),
}

/// MLN errors caused by the request become field errors (4xx); the rest are server faults.
pub fn mln_error(e: MlnError) -> VerifyServiceError {
    if !e.is_bad_input() {
        return VerifyServiceError::Engine(e);
    }
    let msg = e.to_string();
    let field = match &e {
        MlnError::UnknownName { field, .. } | MlnError::BadInput { field, .. } => field.clone(),
        _ => "predicates".to_string(),
    };
    let code = match e {
        MlnError::UnknownName { .. } => "unknown_predicate",
        MlnError::Unsatisfiable { .. } => "unsatisfiable",
        _ => "invalid_value",
    };
    VerifyServiceError::Field(FieldError::new(code, field, msg))
}

/// A `POST /v1/collections/{c}/verify` body.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VerifyRequest {
    /// The MLLM's action predicates.
    pub mllm_actions: Vec<String>,
    /// The observed environment predicates (unnamed ones are false).
    #[serde(default)]
    pub predicates: Vec<String>,
    #[serde(default)]
    pub rules: RuleSet,
    /// The answer's probabilities over action sets (the learned policy's posterior): when
    /// given, the answer also carries their product of experts with the MLN (`combined`).
    #[serde(default)]
    pub answer_probabilities: Option<ActionProbabilities>,
    /// Exponent on the MLN's world probabilities in that product (default 1).
    #[serde(default)]
    pub mln_weight: Option<f64>,
}

/// Range of `mln_weight` (inclusive).
pub const MLN_WEIGHT_RANGE: (f64, f64) = (0.0, 100.0);

/// The `/verify` answer: the MLN verdict plus which rules judged and whether a hard rule broke.
#[derive(Debug, Clone, Serialize)]
pub struct VerifyResponse {
    pub rules: &'static str,
    pub hard_violation: bool,
    #[serde(flatten)]
    pub verdict: Verdict,
    /// The answer's probabilities times the MLN's, when the request sent probabilities.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub combined: Option<Combined>,
}

pub(crate) fn hard_violation(v: &Verdict) -> bool {
    v.mllm_world_status == MllmWorldStatus::ViolatesHardRule
        || v.violated_rules.iter().any(|r| r.hard)
}
