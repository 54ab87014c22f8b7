// Shared test double, included by the integration tests with `mod common;`.
use safeauto_pipeline::{ActionVerifier, Verification, VerifyError};

/// A tiny rule-based stand-in for the MLN: a red light or stop sign forbids every action except
/// Decelerate/Stop (hard rule); HCSStop suggests stopping. Unknown predicates are an error.
pub struct RuleVerifier;

pub const KNOWN: [&str; 5] = [
    "SolidRedLight",
    "StopSign",
    "HCSStop",
    "HCSKeep",
    "HCSStraight",
];

impl ActionVerifier for RuleVerifier {
    fn verify(
        &self,
        actions: &[String],
        predicates: &[String],
    ) -> Result<Verification, VerifyError> {
        if let Some(p) = predicates.iter().find(|p| !KNOWN.contains(&p.as_str())) {
            return Err(VerifyError::UnknownPredicate(p.clone()));
        }
        let red = predicates
            .iter()
            .any(|p| p == "SolidRedLight" || p == "StopSign");
        let allowed = |a: &String| a == "Decelerate" || a == "Stop";
        let violated: Vec<String> = if red && (actions.is_empty() || !actions.iter().all(allowed)) {
            vec!["SolidRedLight => Decelerate v Stop".to_string()]
        } else {
            Vec::new()
        };
        let map_world: Vec<String> = if red {
            vec!["Decelerate".into(), "Stop".into()]
        } else if actions.is_empty() {
            vec!["Keep".into()]
        } else {
            actions.to_vec()
        };
        let consistent = violated.is_empty() && {
            let mut a = actions.to_vec();
            a.sort();
            a == map_world
        };
        Ok(Verification {
            consistent,
            map_probability: 0.8,
            mllm_world_probability: Some(if violated.is_empty() { 0.8 } else { 0.01 }),
            hard_violation: !violated.is_empty(),
            violated_rules: violated,
            suggestion: if red {
                "The ego vehicle should decelerate and stop.".into()
            } else {
                format!(
                    "The ego vehicle should {}.",
                    map_world.join(" and ").to_lowercase()
                )
            },
            map_world,
        })
    }
}
