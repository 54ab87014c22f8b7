//! The seam to the MLN engine: the root crate implements [`ActionVerifier`] with `safeauto-mln`,
//! tests use a rule-based double. Keeping it a trait keeps this crate free of the engine.

use serde::{Deserialize, Serialize};

/// The MLN's verdict on the MLLM's action world given the observed predicates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verification {
    /// The MAP world equals the MLLM's world and it breaks no hard rule.
    pub consistent: bool,
    /// Action predicates of the most probable world.
    pub map_world: Vec<String>,
    pub map_probability: f64,
    /// Probability of the MLLM's own world, when the engine can score it.
    pub mllm_world_probability: Option<f64>,
    /// Names of the rules the MLLM's world violates.
    pub violated_rules: Vec<String>,
    /// Whether one of the violated rules is a hard traffic rule.
    pub hard_violation: bool,
    /// Text to insert before the action question, e.g. "The ego vehicle should decelerate and stop."
    pub suggestion: String,
}

/// Why the verifier could not judge.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Serialize)]
pub enum VerifyError {
    #[error("predicate `{0}` is not in the MLN's vocabulary")]
    UnknownPredicate(String),
    #[error("MLN engine failed: {0}")]
    Engine(String),
}

/// Verifies an MLLM action world against the MLN.
pub trait ActionVerifier: Send + Sync {
    /// `mllm_actions`: predicates parsed from the MLLM's answer; `predicates`: the query's
    /// observed environment/HCS predicates.
    fn verify(
        &self,
        mllm_actions: &[String],
        predicates: &[String],
    ) -> Result<Verification, VerifyError>;
}
