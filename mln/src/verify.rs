//! Post-safety verification: check an MLLM's action set against the rules and the MAP world.

use serde::Serialize;

use crate::compile::bit;
use crate::engine::{Engine, NamedValues};
use crate::error::MlnError;
use crate::evidence::Evidence;
use crate::suggestion::sentence;

/// A rule the MLLM's action set breaks.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ViolatedRule {
    pub text: String,
    pub hard: bool,
    /// `None` for hard rules.
    pub weight: Option<f64>,
}

/// Why the MLLM's world has (or lacks) a probability.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MllmWorldStatus {
    Admissible,
    NotAnAllowedWorld,
    ViolatesHardRule,
}

/// The verdict on one MLLM answer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    pub map_world: Vec<String>,
    pub map_probability: f64,
    pub mllm_world: Vec<String>,
    /// `None` when the MLLM's set is not an allowed world or breaks a hard rule (see `mllm_world_status`).
    pub mllm_world_probability: Option<f64>,
    pub mllm_world_status: MllmWorldStatus,
    /// The MLLM's world equals the MAP world.
    pub consistent: bool,
    /// Hard rules, and soft rules with weight >= the engine's threshold, false in the MLLM's world.
    pub violated_rules: Vec<ViolatedRule>,
    pub suggestion: String,
    pub marginals: NamedValues,
}

impl Engine {
    /// Verifies the MLLM's actions given the observed (environment + HCS) predicates. The MLLM's
    /// actions also become the observed `MLLM<Action>` predicates, where the rule file declares them.
    pub fn verify(
        &self,
        mllm_actions: &[String],
        predicates: &[String],
    ) -> Result<Verdict, MlnError> {
        if mllm_actions.is_empty() {
            return Err(MlnError::BadInput {
                field: "mllm_actions".into(),
                message: "must name at least one action".into(),
            });
        }
        let mut acts = mllm_actions
            .iter()
            .map(|a| self.action_index(a, "mllm_actions"))
            .collect::<Result<Vec<_>, _>>()?;
        acts.sort_unstable();
        acts.dedup();
        let mut obs =
            self.resolve(&Evidence::from_true_names(predicates).with_field("predicates"))?;
        for a in mllm_actions {
            if let Ok(i) = self.observed_index(&format!("MLLM{a}"), "mllm_actions") {
                obs[i] = true;
            }
        }
        let (feats, post) = self.posterior_for(&obs)?;
        let (prob, status) = match self.world_index(&acts) {
            None => (None, MllmWorldStatus::NotAnAllowedWorld),
            Some(k) if !bit(&feats.admissible, k) => (None, MllmWorldStatus::ViolatesHardRule),
            Some(k) => (Some(post.probs[k]), MllmWorldStatus::Admissible),
        };
        let violated_rules = self
            .violated(&acts, &obs)
            .into_iter()
            .filter(|&(i, hard)| hard || self.weights[i] >= self.violation_threshold())
            .map(|(i, hard)| ViolatedRule {
                text: self.program.formulas[i].text.clone(),
                hard,
                weight: (!hard).then_some(self.weights[i]),
            })
            .collect();
        let map_world = self.world_name(post.map);
        let names = self.action_names();
        Ok(Verdict {
            suggestion: sentence(&map_world),
            consistent: self.world_index(&acts) == Some(post.map),
            mllm_world: acts.iter().map(|&a| names[a].clone()).collect(),
            map_probability: post.probs[post.map],
            map_world,
            mllm_world_probability: prob,
            mllm_world_status: status,
            violated_rules,
            marginals: self.marginals(&post),
        })
    }
}
