//! The learned policy as an MLLM: it answers SafeAuto's three BDD-X questions in the released
//! output format (an action sentence, a justification, "Speed: 04.632 Course: 00.000" with the
//! course halved), so the prompt, verify and re-prompt loop runs unchanged.
//!
//! Words come from the retrieved experiences: the action sentence is the most similar neighbour's
//! whose text the action parser maps to the chosen set (the drive scores the parsed text), the
//! justification the most similar neighbour's whose action set is the chosen one; without such a
//! neighbour the sentence is generated and the justification is a template over the observed
//! predicates.

use std::collections::BTreeSet;

use super::{BoxFuture, Mllm, MllmError, MllmRequest, Question};
use crate::parser::{bddx_actions, bddx_phrase};
use crate::policy::{experience_actions, LearnedPolicy, Prediction};
use crate::prompt::{bddx_control_answer, Role};
use crate::verify::ActionProbabilities;
use crate::view::ExperienceView;

fn parsed(text: &str) -> BTreeSet<String> {
    bddx_actions(text).into_iter().map(str::to_string).collect()
}

/// An action sentence that the parser maps back to `set`.
pub fn action_text(set: &BTreeSet<String>, retrieved: &[(ExperienceView, f32)]) -> String {
    let by_text = retrieved.iter().find(|(e, _)| parsed(&e.action) == *set);
    match by_text {
        Some((e, _)) => e.action.clone(),
        None => bddx_phrase(&set.iter().cloned().collect::<Vec<_>>()),
    }
}

/// The justification of the most similar neighbour with this action set, else a template.
pub fn justification(
    set: &BTreeSet<String>,
    retrieved: &[(ExperienceView, f32)],
    predicates: &[String],
) -> String {
    if let Some((e, _)) = retrieved
        .iter()
        .find(|(e, _)| !set.is_empty() && experience_actions(e) == *set)
    {
        return e.justification.clone();
    }
    let has = |p: &str| predicates.iter().any(|x| x == p);
    let reason = if has("SolidRedLight") || has("RedLeftArrowLight") {
        "because the light is red."
    } else if has("StopSign") {
        "because there is a stop sign."
    } else if has("SolidYellowLight") || has("YellowLeftArrowLight") {
        "because the light is turning red."
    } else if has("RedYieldSign") || has("MergingTrafficSign") {
        "because it has to yield to other traffic."
    } else if has("HCSStop") {
        "because the traffic ahead is stopped."
    } else if has("SolidGreenLight") {
        "because the light is green."
    } else {
        "because the road ahead allows it."
    };
    reason.to_string()
}

impl LearnedPolicy {
    fn prediction(&self, request: &MllmRequest<'_>) -> Result<Prediction, MllmError> {
        let query = request.query.ok_or_else(|| {
            MllmError::Unsupported("the learned policy needs the query situation".into())
        })?;
        self.predict(query, request.retrieved)
            .map_err(|e| MllmError::Unsupported(format!("learned policy: {e}")))
    }
}

impl Mllm for LearnedPolicy {
    fn name(&self) -> String {
        format!("learned:{}", self.id())
    }

    fn answer<'a>(&'a self, request: MllmRequest<'a>) -> BoxFuture<'a, Result<String, MllmError>> {
        Box::pin(async move {
            let retrieved = request.retrieved;
            Ok(match request.question {
                Question::Action => {
                    let set: BTreeSet<String> = match request.suggested_actions {
                        // A re-prompt's world already weighs this policy's own posterior (the
                        // product of experts) or is the MLN's correction: it is followed.
                        Some(world) => world.iter().cloned().collect(),
                        None => self
                            .prediction(&request)?
                            .actions()
                            .iter()
                            .cloned()
                            .collect(),
                    };
                    action_text(&set, retrieved)
                }
                Question::Justification => {
                    // The action answered last (a re-prompt overwrites the first gpt turn).
                    let set = request
                        .turns
                        .iter()
                        .find(|t| t.from == Role::Gpt && !t.value.is_empty())
                        .map(|t| parsed(&t.value))
                        .unwrap_or_default();
                    let predicates = request.query.map_or(&[][..], |q| q.predicates.as_slice());
                    justification(&set, retrieved, predicates)
                }
                Question::Control => {
                    let p = self.prediction(&request)?;
                    bddx_control_answer(p.speed, p.course)
                }
                q => {
                    return Err(MllmError::Unsupported(format!(
                        "the learned policy answers BDD-X questions only, not {q:?}"
                    )))
                }
            })
        })
    }

    fn action_probabilities<'a>(
        &'a self,
        request: MllmRequest<'a>,
    ) -> BoxFuture<'a, Result<Option<ActionProbabilities>, MllmError>> {
        Box::pin(async move { Ok(Some(self.prediction(&request)?.probabilities())) })
    }

    fn mln_weight(&self, rules: &str) -> Option<f64> {
        LearnedPolicy::mln_weight(self, rules)
    }
}
