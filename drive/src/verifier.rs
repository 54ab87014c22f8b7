//! The MLN as the drive loop's [`ActionVerifier`]: it judges one answer and scores every world
//! given the evidence, so an answer that carries probabilities (the learned policy) is combined
//! with the MLN as a product of experts instead of being replaced by the MAP world.

use safeauto_mln::{Engine, Evidence, MlnError};
use safeauto_pipeline::{ActionVerifier, Verification, VerifyError, WorldProbability};

use crate::rules::{engine, hard_violation, Family, RuleSet, RulesError};

/// [`ActionVerifier`] over an MLN engine: how the drive loop asks the MLN.
#[derive(Clone, Copy)]
pub struct MlnVerifier {
    pub engine: &'static Engine,
}

impl MlnVerifier {
    pub fn new(family: Family, rules: RuleSet) -> Result<MlnVerifier, RulesError> {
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

    fn world_probabilities(
        &self,
        predicates: &[String],
    ) -> Result<Option<Vec<WorldProbability>>, VerifyError> {
        let inf = self
            .engine
            .infer(&Evidence::from_true_names(predicates).with_field("predicates"))
            .map_err(verify_error)?;
        Ok(Some(
            inf.world_probabilities
                .into_iter()
                .map(|w| WorldProbability {
                    suggestion: safeauto_mln::suggestion::sentence(&w.world),
                    world: w.world,
                    probability: w.probability,
                    admissible: w.admissible,
                })
                .collect(),
        ))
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

    #[test]
    fn world_probabilities_remove_what_a_hard_rule_forbids() {
        for rules in [RuleSet::Paper, RuleSet::Improved] {
            let v = MlnVerifier::new(Family::Bddx, rules).unwrap();
            let worlds = v
                .world_probabilities(&["SolidRedLight".into()])
                .unwrap()
                .unwrap();
            let total: f64 = worlds.iter().map(|w| w.probability).sum();
            assert!((total - 1.0).abs() < 1e-9, "{rules:?}: {total}");
            let accelerate = worlds.iter().find(|w| w.world == ["Accelerate"]).unwrap();
            assert!(!accelerate.admissible && accelerate.probability == 0.0);
            assert!(worlds
                .iter()
                .any(|w| w.admissible && w.world.contains(&"Stop".to_string())));
        }
    }
}
