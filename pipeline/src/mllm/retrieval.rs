//! The built-in, offline policy: answers from the retrieved experiences alone (DriveLM's
//! questions from the DriveLM neighbours, see `drivelm`). It is a real
//! baseline (evaluated as one), the embedded default, and what `demo` runs without a model.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};

use super::{BoxFuture, Mllm, MllmError, MllmRequest, Question};
use crate::parser::{bddx_actions, bddx_phrase};
use crate::prompt::{bddx_control_answer, Role};
use crate::view::ExperienceView;

/// How the action answer is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum VoteMode {
    /// The most similar experience's action text.
    BestNeighbour,
    /// Predicates held by more than half of the similarity mass; answered with the text of the
    /// best neighbour that has exactly that set, else a generated sentence.
    #[default]
    WeightedVote,
}

/// Answers action, justification and control questions from the neighbours.
#[derive(Debug, Clone, Default)]
pub struct RetrievalPolicy {
    pub mode: VoteMode,
}

fn weight(sim: f32) -> f64 {
    f64::from(sim.max(0.0))
}

impl RetrievalPolicy {
    pub fn new(mode: VoteMode) -> Self {
        RetrievalPolicy { mode }
    }

    fn action(&self, retrieved: &[(ExperienceView, f32)], suggested: Option<&[String]>) -> String {
        let target: BTreeSet<String> = match suggested {
            // A re-prompt: honour the MLN's world, with a neighbour's words when one matches.
            Some(world) => world.iter().cloned().collect(),
            None if self.mode == VoteMode::BestNeighbour => return retrieved[0].0.action.clone(),
            None => vote(retrieved),
        };
        match retrieved.iter().find(|(e, _)| same_set(&e.action, &target)) {
            Some((e, _)) => e.action.clone(),
            None => bddx_phrase(&target.into_iter().collect::<Vec<_>>()),
        }
    }

    /// Neighbours whose action agrees with the answer given, or all when none does.
    fn agreeing<'r>(
        retrieved: &'r [(ExperienceView, f32)],
        action: Option<&str>,
    ) -> Vec<&'r (ExperienceView, f32)> {
        let target: BTreeSet<String> = action
            .map(|a| bddx_actions(a).into_iter().map(str::to_string).collect())
            .unwrap_or_default();
        let agree: Vec<_> = retrieved
            .iter()
            .filter(|(e, _)| !target.is_empty() && same_set(&e.action, &target))
            .collect();
        if agree.is_empty() {
            retrieved.iter().collect()
        } else {
            agree
        }
    }
}

fn same_set(text: &str, target: &BTreeSet<String>) -> bool {
    let got = bddx_actions(text);
    got.len() == target.len() && got.iter().all(|p| target.contains(*p))
}

fn vote(retrieved: &[(ExperienceView, f32)]) -> BTreeSet<String> {
    let total: f64 = retrieved.iter().map(|(_, s)| weight(*s)).sum();
    let uniform = total <= 0.0;
    let mass = if uniform {
        retrieved.len() as f64
    } else {
        total
    };
    let mut score = std::collections::BTreeMap::<&'static str, f64>::new();
    for (e, s) in retrieved {
        for p in bddx_actions(&e.action) {
            *score.entry(p).or_default() += if uniform { 1.0 } else { weight(*s) };
        }
    }
    let voted: BTreeSet<String> = score
        .into_iter()
        .filter(|(_, v)| *v > mass / 2.0)
        .map(|(p, _)| p.to_string())
        .collect();
    if voted.is_empty() {
        bddx_actions(&retrieved[0].0.action)
            .into_iter()
            .map(str::to_string)
            .collect()
    } else {
        voted
    }
}

/// Similarity-weighted mean of the neighbours' next speed and (halved) course.
pub fn weighted_control(neighbours: &[&(ExperienceView, f32)]) -> (f64, f64) {
    let total: f64 = neighbours.iter().map(|(_, s)| weight(*s)).sum();
    let w = |s: f32| {
        if total > 0.0 {
            weight(s) / total
        } else {
            1.0 / neighbours.len() as f64
        }
    };
    neighbours.iter().fold((0.0, 0.0), |(sp, co), (e, s)| {
        (
            sp + w(*s) * f64::from(e.next_speed),
            co + w(*s) * f64::from(e.next_course),
        )
    })
}

impl Mllm for RetrievalPolicy {
    fn name(&self) -> String {
        "retrieval".into()
    }

    fn answer<'a>(&'a self, request: MllmRequest<'a>) -> BoxFuture<'a, Result<String, MllmError>> {
        Box::pin(async move {
            if matches!(
                request.question,
                Question::SafeActions | Question::Behavior | Question::Motion
            ) {
                return super::drivelm::answer(
                    request.question,
                    request.turns,
                    request.drivelm_retrieved,
                );
            }
            let retrieved = request.retrieved;
            if retrieved.is_empty() {
                return Err(MllmError::Unsupported(
                    "the retrieval policy needs at least one retrieved experience".into(),
                ));
            }
            // The query's first answer is its action; it steers justification and control.
            let last_action = request
                .turns
                .iter()
                .find(|t| t.from == Role::Gpt && !t.value.is_empty())
                .map(|t| t.value.as_str());
            Ok(match request.question {
                Question::Action => self.action(retrieved, request.suggested_actions),
                Question::Justification => Self::agreeing(retrieved, last_action)[0]
                    .0
                    .justification
                    .clone(),
                Question::Control => {
                    let (speed, course) = weighted_control(&Self::agreeing(retrieved, last_action));
                    bddx_control_answer(speed, course)
                }
                // DriveLM's questions returned above.
                q => {
                    return Err(MllmError::Unsupported(format!(
                        "the retrieval policy cannot answer {q:?} here"
                    )))
                }
            })
        })
    }
}
