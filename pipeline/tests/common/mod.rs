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

/// A stand-in MLN that scores every world of `schemas/bddx.worlds`: two hard rules (a red light
/// forbids Accelerate, LeftPass and Yield; a stop sign demands Stop or Decelerate and forbids
/// PullOver) remove worlds, and HCSStop weighs worlds with Stop or Decelerate up by
/// e^`stop_bonus` (0: the admissible worlds are equally likely). Any name is accepted as an
/// observed predicate.
#[allow(dead_code)]
pub struct WorldsVerifier {
    pub worlds: Vec<Vec<String>>,
    pub stop_bonus: f64,
}

#[allow(dead_code)]
impl WorldsVerifier {
    pub fn bddx() -> WorldsVerifier {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../schemas/bddx.worlds");
        let text = std::fs::read_to_string(path).unwrap();
        let worlds = text
            .lines()
            .map(|l| l.split("//").next().unwrap().trim())
            .filter(|l| !l.is_empty())
            .map(|l| {
                let mut w: Vec<String> = l.split(',').map(|a| a.trim().to_string()).collect();
                w.sort();
                w
            })
            .collect();
        WorldsVerifier {
            worlds,
            stop_bonus: 1.0,
        }
    }

    pub fn breaks(&self, world: &[String], predicates: &[String]) -> bool {
        let has = |p: &str| predicates.iter().any(|x| x == p);
        let does = |a: &str| world.iter().any(|x| x == a);
        (has("SolidRedLight") && (does("Accelerate") || does("LeftPass") || does("Yield")))
            || (has("StopSign") && (!(does("Stop") || does("Decelerate")) || does("PullOver")))
    }

    fn scores(&self, predicates: &[String]) -> Vec<f64> {
        let stop = predicates.iter().any(|p| p == "HCSStop");
        self.worlds
            .iter()
            .map(|w| {
                if self.breaks(w, predicates) {
                    0.0
                } else if stop && w.iter().any(|a| a == "Stop" || a == "Decelerate") {
                    self.stop_bonus.exp()
                } else {
                    1.0
                }
            })
            .collect()
    }
}

impl ActionVerifier for WorldsVerifier {
    fn verify(
        &self,
        actions: &[String],
        predicates: &[String],
    ) -> Result<Verification, VerifyError> {
        let scores = self.scores(predicates);
        let total: f64 = scores.iter().sum();
        let (best, _) =
            scores
                .iter()
                .enumerate()
                .fold((0, f64::MIN), |b, (i, &s)| if s > b.1 { (i, s) } else { b });
        let mut mine = actions.to_vec();
        mine.sort();
        mine.dedup();
        let hard = self.breaks(&mine, predicates);
        let k = self.worlds.iter().position(|w| *w == mine);
        Ok(Verification {
            consistent: !hard && k == Some(best),
            map_world: self.worlds[best].clone(),
            map_probability: scores[best] / total,
            mllm_world_probability: k.map(|k| scores[k] / total),
            violated_rules: if hard { vec!["hard".into()] } else { vec![] },
            hard_violation: hard,
            suggestion: format!(
                "The ego vehicle should {}.",
                self.worlds[best].join(" and ")
            ),
        })
    }

    fn world_probabilities(
        &self,
        predicates: &[String],
    ) -> Result<Option<Vec<safeauto_pipeline::WorldProbability>>, VerifyError> {
        let scores = self.scores(predicates);
        let total: f64 = scores.iter().sum();
        Ok(Some(
            self.worlds
                .iter()
                .zip(&scores)
                .map(|(w, s)| safeauto_pipeline::WorldProbability {
                    world: w.clone(),
                    probability: s / total,
                    admissible: *s > 0.0,
                    suggestion: format!("The ego vehicle should {}.", w.join(" and ")),
                })
                .collect(),
        ))
    }
}
