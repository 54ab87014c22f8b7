//! The learned DriveLM policy as an MLLM: it answers the behaviour question with the letter of
//! the option its posterior favours among those the question lists (a re-ask lists only the ones
//! the MLN left, lettered anew); the safe actions and the trajectory are the best neighbour's, as
//! the retrieval policy answers them.

use super::{drivelm, BoxFuture, Mllm, MllmError, MllmRequest, Question};
use crate::policy::{DriveLmPolicy, TrainedPolicy};
use crate::verify::ActionProbabilities;

impl Mllm for DriveLmPolicy {
    fn name(&self) -> String {
        format!("learned:{}", self.id())
    }

    fn answer<'a>(&'a self, request: MllmRequest<'a>) -> BoxFuture<'a, Result<String, MllmError>> {
        Box::pin(async move {
            if request.question != Question::Behavior {
                return drivelm::answer(request.question, request.turns, request.drivelm_retrieved);
            }
            let query = request.drivelm_query.ok_or_else(|| {
                MllmError::Unsupported("the learned policy needs the DriveLM query".into())
            })?;
            let posterior = self
                .posterior(query, request.drivelm_retrieved)
                .map_err(|e| MllmError::Unsupported(format!("learned policy: {e}")))?;
            let options = drivelm::asked_options(request.turns);
            DriveLmPolicy::choose(&options, &posterior)
                .map(|o| o.letter.to_string())
                .ok_or_else(|| {
                    MllmError::Unsupported("the behaviour question lists no options".into())
                })
        })
    }
}

impl Mllm for TrainedPolicy {
    fn name(&self) -> String {
        match self {
            TrainedPolicy::Bddx(p) => p.name(),
            TrainedPolicy::DriveLm(p) => p.name(),
        }
    }

    fn answer<'a>(&'a self, request: MllmRequest<'a>) -> BoxFuture<'a, Result<String, MllmError>> {
        match self {
            TrainedPolicy::Bddx(p) => p.answer(request),
            TrainedPolicy::DriveLm(p) => p.answer(request),
        }
    }

    fn action_probabilities<'a>(
        &'a self,
        request: MllmRequest<'a>,
    ) -> BoxFuture<'a, Result<Option<ActionProbabilities>, MllmError>> {
        match self {
            TrainedPolicy::Bddx(p) => p.action_probabilities(request),
            TrainedPolicy::DriveLm(p) => p.action_probabilities(request),
        }
    }

    fn mln_weight(&self, rules: &str) -> Option<f64> {
        match self {
            TrainedPolicy::Bddx(p) => Mllm::mln_weight(p, rules),
            TrainedPolicy::DriveLm(p) => Mllm::mln_weight(p, rules),
        }
    }
}
