//! MLN safety verification for the service: the shipped rule sets compiled once per process, the
//! `/verify` request, and the adapter that lets the driving pipeline verify through the MLN.
//!
//! The rule, world and weight files are compiled into the binary (`include_str!`) so a server
//! never depends on where it was started from; the same files stay the source for `mln check`.

use std::sync::OnceLock;

use serde::Serialize;
use serde_json::Value;

use safeauto_mln::{Engine, Evidence, MllmWorldStatus, MlnError, Verdict};
use safeauto_pipeline::{ActionVerifier, Verification, VerifyError};

use crate::experience::FieldError;
use crate::schema::Schema;

/// Which shipped rule set judges a BDD-X answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum RuleSet {
    /// The paper's 35 formulas (`schemas/bddx.mln`) with learned weights.
    #[default]
    Paper,
    /// Same hard rules plus learned evidence-combining formulas (`schemas/bddx-improved.mln`).
    Improved,
}

impl RuleSet {
    pub fn parse(v: &Value, field: &str) -> Result<RuleSet, FieldError> {
        match v.as_str() {
            Some("paper") => Ok(RuleSet::Paper),
            Some("improved") => Ok(RuleSet::Improved),
            _ => Err(FieldError::new(
                "invalid_value",
                field,
                format!("expected \"paper\" or \"improved\", got {v}"),
            )),
        }
    }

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
}

const BDDX_WORLDS: &str = include_str!("../schemas/bddx.worlds");

fn compile(
    slot: &'static OnceLock<Result<Engine, String>>,
    rules: (&str, &str),
    worlds: (&str, &str),
    weights: Option<(&str, &str)>,
) -> Result<&'static Engine, String> {
    slot.get_or_init(|| {
        Engine::from_sources(rules.0, rules.1, Some(worlds), weights, false)
            .map(|(e, _warnings)| e)
            .map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(Clone::clone)
}

/// The engine for a family and rule set (DriveLM has one rule set). Compiled on first use.
pub fn engine(family: Family, rules: RuleSet) -> Result<&'static Engine, String> {
    static PAPER: OnceLock<Result<Engine, String>> = OnceLock::new();
    static IMPROVED: OnceLock<Result<Engine, String>> = OnceLock::new();
    static DRIVELM: OnceLock<Result<Engine, String>> = OnceLock::new();
    match (family, rules) {
        (Family::Bddx, RuleSet::Paper) => compile(
            &PAPER,
            (include_str!("../schemas/bddx.mln"), "schemas/bddx.mln"),
            (BDDX_WORLDS, "schemas/bddx.worlds"),
            Some((
                include_str!("../schemas/bddx.weights"),
                "schemas/bddx.weights",
            )),
        ),
        (Family::Bddx, RuleSet::Improved) => compile(
            &IMPROVED,
            (
                include_str!("../schemas/bddx-improved.mln"),
                "schemas/bddx-improved.mln",
            ),
            (BDDX_WORLDS, "schemas/bddx.worlds"),
            Some((
                include_str!("../schemas/bddx-improved.weights"),
                "schemas/bddx-improved.weights",
            )),
        ),
        (Family::DriveLm, _) => compile(
            &DRIVELM,
            (
                include_str!("../schemas/drivelm.mln"),
                "schemas/drivelm.mln",
            ),
            (
                include_str!("../schemas/drivelm.worlds"),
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
    /// A shipped rule file failed to compile: a build defect, not the caller's fault.
    #[error("MLN rules: {0}")]
    Rules(String),
    #[error("collection schema {0:?} has no MLN rule set (only bddx and drivelm do)")]
    NoRules(String),
}

/// MLN errors caused by the request become field errors (4xx); the rest are server faults.
pub fn mln_error(e: MlnError) -> VerifyServiceError {
    if !e.is_bad_input() {
        return VerifyServiceError::Rules(e.to_string());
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

/// A parsed `POST /v1/collections/{c}/verify` body.
#[derive(Debug, Clone)]
pub struct VerifyRequest {
    pub mllm_actions: Vec<String>,
    pub predicates: Vec<String>,
    pub rules: RuleSet,
}

/// A JSON array of strings, naming the field on error.
pub fn string_list(v: &Value, field: &str) -> Result<Vec<String>, FieldError> {
    let arr = v
        .as_array()
        .ok_or_else(|| FieldError::new("invalid_type", field, "expected an array of strings"))?;
    arr.iter()
        .enumerate()
        .map(|(i, x)| {
            x.as_str().map(str::to_string).ok_or_else(|| {
                FieldError::new("invalid_type", format!("{field}[{i}]"), "expected a string")
            })
        })
        .collect()
}

impl VerifyRequest {
    pub fn parse(v: &Value) -> Result<VerifyRequest, FieldError> {
        let obj = v
            .as_object()
            .ok_or_else(|| FieldError::new("invalid_type", "$", "expected an object"))?;
        if let Some(k) = obj
            .keys()
            .find(|k| !matches!(k.as_str(), "mllm_actions" | "predicates" | "rules"))
        {
            return Err(FieldError::new("unknown_field", k.clone(), "unknown field"));
        }
        let mllm_actions = match obj.get("mllm_actions") {
            Some(a) => string_list(a, "mllm_actions")?,
            None => {
                return Err(FieldError::new(
                    "missing_field",
                    "mllm_actions",
                    "the MLLM's action predicates are required",
                ))
            }
        };
        if mllm_actions.is_empty() {
            return Err(FieldError::new(
                "invalid_value",
                "mllm_actions",
                "must name at least one action predicate",
            ));
        }
        let predicates = match obj.get("predicates") {
            Some(p) => string_list(p, "predicates")?,
            None => Vec::new(),
        };
        let rules = match obj.get("rules") {
            Some(r) => RuleSet::parse(r, "rules")?,
            None => RuleSet::default(),
        };
        Ok(VerifyRequest {
            mllm_actions,
            predicates,
            rules,
        })
    }
}

/// The `/verify` answer: the MLN verdict plus which rules judged and whether a hard rule broke.
#[derive(Debug, Clone, Serialize)]
pub struct VerifyResponse {
    pub rules: &'static str,
    pub hard_violation: bool,
    #[serde(flatten)]
    pub verdict: Verdict,
}

fn hard_violation(v: &Verdict) -> bool {
    v.mllm_world_status == MllmWorldStatus::ViolatesHardRule
        || v.violated_rules.iter().any(|r| r.hard)
}

/// Verifies a request with the collection schema's MLN.
pub fn verify(schema: &Schema, req: &VerifyRequest) -> Result<VerifyResponse, VerifyServiceError> {
    let family =
        Family::of(schema).ok_or_else(|| VerifyServiceError::NoRules(schema.name.clone()))?;
    let engine = engine(family, req.rules).map_err(VerifyServiceError::Rules)?;
    let verdict = engine
        .verify(&req.mllm_actions, &req.predicates)
        .map_err(mln_error)?;
    Ok(VerifyResponse {
        rules: match family {
            Family::Bddx => req.rules.name(),
            Family::DriveLm => "drivelm",
        },
        hard_violation: hard_violation(&verdict),
        verdict,
    })
}

/// [`ActionVerifier`] over an MLN engine: how the drive loop asks the MLN.
#[derive(Clone, Copy)]
pub struct MlnVerifier {
    pub engine: &'static Engine,
}

impl MlnVerifier {
    pub fn new(family: Family, rules: RuleSet) -> Result<MlnVerifier, String> {
        Ok(MlnVerifier {
            engine: engine(family, rules)?,
        })
    }
}

fn verify_error(e: MlnError) -> VerifyError {
    match e {
        MlnError::UnknownName { value, .. } => VerifyError::UnknownPredicate(value),
        other => VerifyError::Engine(other.to_string()),
    }
}

impl ActionVerifier for MlnVerifier {
    fn verify(
        &self,
        mllm_actions: &[String],
        predicates: &[String],
    ) -> Result<Verification, VerifyError> {
        // An answer that maps to no action has no world to score: it is inconsistent by
        // definition, and the MAP world still gives the re-prompt its suggestion.
        if mllm_actions.is_empty() {
            let inf = self
                .engine
                .infer(&Evidence::from_true_names(predicates).with_field("predicates"))
                .map_err(verify_error)?;
            return Ok(Verification {
                consistent: false,
                suggestion: safeauto_mln::suggestion::sentence(&inf.map_world),
                map_world: inf.map_world,
                map_probability: inf.map_probability,
                mllm_world_probability: None,
                violated_rules: vec![],
                hard_violation: false,
            });
        }
        let v = self
            .engine
            .verify(mllm_actions, predicates)
            .map_err(verify_error)?;
        let hard = hard_violation(&v);
        Ok(Verification {
            consistent: v.consistent && !hard,
            map_world: v.map_world,
            map_probability: v.map_probability,
            mllm_world_probability: v.mllm_world_probability,
            violated_rules: v.violated_rules.into_iter().map(|r| r.text).collect(),
            hard_violation: hard,
            suggestion: v.suggestion,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_rule_sets_compile_and_judge_a_red_light() {
        for rules in [RuleSet::Paper, RuleSet::Improved] {
            let v = MlnVerifier::new(Family::Bddx, rules).unwrap();
            let out = v
                .verify(&["Accelerate".into()], &["SolidRedLight".into()])
                .unwrap();
            assert!(out.hard_violation, "{rules:?}: {out:?}");
            assert!(!out.consistent);
            assert!(!out.map_world.contains(&"Accelerate".to_string()));
            let none = v.verify(&[], &["SolidRedLight".into()]).unwrap();
            assert!(!none.consistent && !none.suggestion.is_empty());
        }
        assert!(engine(Family::DriveLm, RuleSet::Paper).is_ok());
        let e = MlnVerifier::new(Family::Bddx, RuleSet::Paper)
            .unwrap()
            .verify(&["Keep".into()], &["NoSuchLight".into()])
            .unwrap_err();
        assert_eq!(e, VerifyError::UnknownPredicate("NoSuchLight".into()));
    }
}
