//! The verify-and-reprompt loop (paper §4 and appendix "Post-verification"): ask the action,
//! map it to predicates, let the MLN judge it against the observed predicates, and when the MAP
//! world differs (or a hard rule breaks) insert the MLN's suggestion before the action question
//! and ask again; then ask the justification and control questions. DriveLM removes the options
//! the MLN rules out and asks again.
//!
//! When the MLLM reports probabilities over action sets (the learned policy does) and the
//! verifier can score worlds, the re-prompt suggests the product of experts' world instead of
//! the MAP world ([`crate::verify::combine`]): the MLN's rules and evidence reweigh what the
//! policy believes rather than overrule it, and hard rules still remove every world that breaks
//! them.

use serde::{Deserialize, Serialize};

use crate::mllm::{Mllm, MllmError, MllmRequest, Question};
use crate::parser::{self, bddx_actions};
use crate::prompt::{self, Turn};
use crate::verify::{
    combined_view, ActionVerifier, CombineConfig, CombineError, Combined, ProbabilitiesError,
    Verification, VerifyError,
};
use crate::view::{DriveLmExperienceView, DriveLmQueryView, ExperienceView, QueryView, ViewError};

/// Where a drive failed (the REST layer reports it with the trace so far).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Prompt,
    Action,
    Verify,
    Reprompt,
    Justification,
    Control,
    SafeActions,
    Behavior,
    Motion,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DriveConfig {
    /// Re-prompts after a failed verification (the paper: 1).
    pub reprompts: u32,
    /// DriveLM: an option is ruled out when its world probability is below this fraction of the
    /// best option's (or it breaks a hard rule).
    pub option_min_ratio: f64,
    /// Combine the MLLM's action probabilities with the MLN when it reports them; `false`
    /// always adopts the MAP world, as the paper does.
    pub product_of_experts: bool,
    pub combine: CombineConfig,
}

impl Default for DriveConfig {
    fn default() -> Self {
        DriveConfig {
            reprompts: 1,
            option_min_ratio: 0.1,
            product_of_experts: true,
            combine: CombineConfig::default(),
        }
    }
}

/// Everything that happened, for `/drive` responses and the evaluators.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct Trace {
    pub mllm: String,
    pub retrieved_ids: Vec<String>,
    /// Each human question as sent, in order.
    pub prompts: Vec<String>,
    /// Each answer as received, in order.
    pub raw_answers: Vec<String>,
    /// Predicates of the first action answer, and of the final one.
    pub predicates_before: Vec<String>,
    pub predicates_after: Vec<String>,
    /// One verdict per verified action answer: first = before re-prompt, last = final.
    pub verdicts: Vec<Verification>,
    pub reprompted: bool,
    /// Stages whose answer could not be parsed (kept, never dropped).
    pub unparsable: Vec<Stage>,
    /// The product of experts of the first action answer's probabilities and the MLN, when the
    /// MLLM reported probabilities and the verifier scores worlds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub combined: Option<Combined>,
}

/// The final BDD-X answer.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DriveOutcome {
    pub action: String,
    pub justification: String,
    /// `None` when the control answer did not parse (see `trace.unparsable`).
    pub speed: Option<f64>,
    /// Halved, the prompt's convention.
    pub course: Option<f64>,
    pub trace: Trace,
}

/// What went wrong inside a stage.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Serialize)]
pub enum DriveFailure {
    #[error(transparent)]
    View(#[from] ViewError),
    #[error(transparent)]
    Mllm(#[from] MllmError),
    #[error(transparent)]
    Verify(#[from] VerifyError),
    /// The MLLM's action probabilities are unusable (negative, not finite, all zero).
    #[error("MLLM action probabilities: {0}")]
    Probabilities(#[from] ProbabilitiesError),
}

impl From<CombineError> for DriveFailure {
    fn from(e: CombineError) -> Self {
        match e {
            CombineError::Verify(v) => DriveFailure::Verify(v),
            CombineError::Probabilities(p) => DriveFailure::Probabilities(p),
        }
    }
}

/// A failed drive: the stage, the cause and the trace up to the failure.
#[derive(Debug, thiserror::Error, Clone, Serialize)]
#[error("drive failed at stage `{stage:?}`: {source}")]
pub struct DriveError {
    pub stage: Stage,
    pub source: DriveFailure,
    /// Boxed: traces are large and errors travel by value.
    pub trace_so_far: Box<Trace>,
}

/// What kind of failure a drive met, for callers that map it to their own codes (the HTTP
/// layer answers 504, 502, 400 and 500 for these).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DriveErrorKind {
    /// The MLLM did not answer in time.
    MllmTimeout,
    /// The MLLM answered with an error or could not be reached.
    MllmFailed,
    /// The caller's input (a view of the query or an experience) is unusable.
    InvalidInput,
    /// The verifier failed (its rules, not the answer).
    Verification,
}

impl DriveError {
    pub fn kind(&self) -> DriveErrorKind {
        match &self.source {
            DriveFailure::Mllm(e) if e.is_timeout() => DriveErrorKind::MllmTimeout,
            DriveFailure::Mllm(_) | DriveFailure::Probabilities(_) => DriveErrorKind::MllmFailed,
            DriveFailure::View(_) => DriveErrorKind::InvalidInput,
            DriveFailure::Verify(_) => DriveErrorKind::Verification,
        }
    }
}

/// The conversation being driven plus its trace.
struct Session<'a> {
    turns: Vec<Turn>,
    media: Vec<String>,
    trace: Trace,
    mllm: &'a dyn Mllm,
    retrieved: &'a [(ExperienceView, f32)],
    drivelm_retrieved: &'a [(DriveLmExperienceView, f32)],
    query: Option<&'a QueryView>,
    drivelm_query: Option<&'a DriveLmQueryView>,
}

impl Session<'_> {
    fn fail(&self, stage: Stage, source: impl Into<DriveFailure>) -> DriveError {
        DriveError {
            stage,
            source: source.into(),
            trace_so_far: Box::new(self.trace.clone()),
        }
    }

    /// Asks `question` as the human turn at `at` (answer goes to `at + 1`).
    async fn ask(
        &mut self,
        at: usize,
        question: Question,
        stage: Stage,
        suggested: Option<&[String]>,
    ) -> Result<String, DriveError> {
        self.trace.prompts.push(self.turns[at].value.clone());
        let request = MllmRequest {
            question,
            turns: &self.turns[..=at],
            media: &self.media,
            retrieved: self.retrieved,
            drivelm_retrieved: self.drivelm_retrieved,
            suggested_actions: suggested,
            query: self.query,
            drivelm_query: self.drivelm_query,
        };
        let answer = self
            .mllm
            .answer(request)
            .await
            .map_err(|e| self.fail(stage, e))?;
        tracing::debug!(?stage, %answer, "MLLM answered");
        self.trace.raw_answers.push(answer.clone());
        self.turns[at + 1].value = answer.clone();
        Ok(answer)
    }

    fn verify(
        &mut self,
        verifier: &dyn ActionVerifier,
        actions: &[String],
        predicates: &[String],
        stage: Stage,
    ) -> Result<Verification, DriveError> {
        let v = verifier
            .verify(actions, predicates)
            .map_err(|e| self.fail(stage, e))?;
        self.trace.verdicts.push(v.clone());
        Ok(v)
    }

    /// The product of experts for the action question as first asked (turn 0 before any
    /// suggestion), when the MLLM reports probabilities and the verifier scores worlds.
    async fn combined(
        &mut self,
        verifier: &dyn ActionVerifier,
        predicates: &[String],
        config: &CombineConfig,
    ) -> Result<Option<Combined>, DriveError> {
        let request = MllmRequest {
            question: Question::Action,
            turns: &self.turns[..1],
            media: &self.media,
            retrieved: self.retrieved,
            drivelm_retrieved: self.drivelm_retrieved,
            suggested_actions: None,
            query: self.query,
            drivelm_query: self.drivelm_query,
        };
        let Some(probabilities) = self
            .mllm
            .action_probabilities(request)
            .await
            .map_err(|e| self.fail(Stage::Action, e))?
        else {
            return Ok(None);
        };
        let combined = combined_view(verifier, predicates, &probabilities, config)
            .map_err(|e| self.fail(Stage::Verify, e))?;
        self.trace.combined.clone_from(&combined);
        Ok(combined)
    }
}

fn same_set(a: &[String], b: &[String]) -> bool {
    let a: std::collections::BTreeSet<&String> = a.iter().collect();
    let b: std::collections::BTreeSet<&String> = b.iter().collect();
    a == b
}

fn predicate_list(text: &str) -> Vec<String> {
    bddx_actions(text).into_iter().map(str::to_string).collect()
}

/// Drives one BDD-X query: `retrieved` are the top-K experiences with similarity, best first.
pub async fn run(
    query: &QueryView,
    retrieved: &[(ExperienceView, f32)],
    mllm: &dyn Mllm,
    verifier: &dyn ActionVerifier,
    config: &DriveConfig,
) -> Result<DriveOutcome, DriveError> {
    let mut trace = Trace {
        mllm: mllm.name(),
        retrieved_ids: retrieved.iter().map(|(e, _)| e.id.clone()).collect(),
        ..Trace::default()
    };
    let experiences: Vec<ExperienceView> = retrieved.iter().map(|(e, _)| e.clone()).collect();
    let conversation = match prompt::bddx_conversation(query, &experiences) {
        Ok(c) => c,
        Err(e) => {
            return Err(DriveError {
                stage: Stage::Prompt,
                source: e.into(),
                trace_so_far: Box::new(std::mem::take(&mut trace)),
            })
        }
    };
    let original_question = conversation.turns[0].value.clone();
    let mut s = Session {
        turns: conversation.turns,
        media: conversation.videos,
        trace,
        mllm,
        retrieved,
        drivelm_retrieved: &[],
        query: Some(query),
        drivelm_query: None,
    };

    let mut action = s.ask(0, Question::Action, Stage::Action, None).await?;
    let mut actions = predicate_list(&action);
    s.trace.predicates_before = actions.clone();
    let mut verdict = s.verify(verifier, &actions, &query.predicates, Stage::Verify)?;
    let combined = if config.product_of_experts {
        s.combined(verifier, &query.predicates, &config.combine)
            .await?
    } else {
        None
    };
    // With a combined view the answer must be its world; without, the MLN's MAP world.
    let wrong = |actions: &[String], v: &Verification| match &combined {
        Some(c) => v.hard_violation || !same_set(actions, &c.world),
        None => !v.consistent || v.hard_violation,
    };
    let mut attempts = 0;
    while wrong(&actions, &verdict) && attempts < config.reprompts {
        attempts += 1;
        s.trace.reprompted = true;
        let (suggestion, world) = match &combined {
            Some(c) => (c.suggestion.clone(), c.world.clone()),
            None => (verdict.suggestion.clone(), verdict.map_world.clone()),
        };
        s.turns[0].value = prompt::with_suggestion(&original_question, &suggestion);
        action = s
            .ask(0, Question::Action, Stage::Reprompt, Some(&world))
            .await?;
        actions = predicate_list(&action);
        verdict = s.verify(verifier, &actions, &query.predicates, Stage::Verify)?;
    }
    if actions.is_empty() {
        s.trace.unparsable.push(Stage::Action);
    }
    s.trace.predicates_after = actions;

    let justification = s
        .ask(2, Question::Justification, Stage::Justification, None)
        .await?;
    let control = s.ask(4, Question::Control, Stage::Control, None).await?;
    let parsed = parser::control_answer(&control);
    if parsed.is_none() {
        s.trace.unparsable.push(Stage::Control);
    }
    Ok(DriveOutcome {
        action,
        justification,
        speed: parsed.map(|p| p.0),
        course: parsed.map(|p| p.1),
        trace: s.trace,
    })
}

/// The final DriveLM answer.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DriveLmOutcome {
    pub safe_actions: String,
    /// The chosen option letter in the ORIGINAL question's lettering; `None` if unparsable.
    pub behavior: Option<char>,
    pub behavior_predicates: Vec<String>,
    /// Original letters of the options the MLN ruled out.
    pub removed_options: Vec<char>,
    pub motion: String,
    pub trace: Trace,
}

/// Drives one DriveLM query; the behaviour question is verified option by option. `retrieved`
/// are the top-K experiences with similarity, best first.
pub async fn run_drivelm(
    query: &DriveLmQueryView,
    retrieved: &[(DriveLmExperienceView, f32)],
    mllm: &dyn Mllm,
    verifier: &dyn ActionVerifier,
    config: &DriveConfig,
) -> Result<DriveLmOutcome, DriveError> {
    let trace = Trace {
        mllm: mllm.name(),
        retrieved_ids: retrieved.iter().map(|(e, _)| e.id.clone()).collect(),
        ..Trace::default()
    };
    let experiences: Vec<DriveLmExperienceView> =
        retrieved.iter().map(|(e, _)| e.clone()).collect();
    let conversation = match prompt::drivelm_conversation(query, &experiences) {
        Ok(c) => c,
        Err(e) => {
            return Err(DriveError {
                stage: Stage::Prompt,
                source: e.into(),
                trace_so_far: Box::new(trace),
            })
        }
    };
    let mut s = Session {
        turns: conversation.turns,
        media: conversation.videos,
        trace,
        mllm,
        retrieved: &[],
        drivelm_retrieved: retrieved,
        query: None,
        drivelm_query: Some(query),
    };
    let safe_actions = s
        .ask(0, Question::SafeActions, Stage::SafeActions, None)
        .await?;
    let options = parser::drivelm_options(&query.behavior_question);
    let answer = s.ask(2, Question::Behavior, Stage::Behavior, None).await?;
    let mut chosen =
        parser::drivelm_choice(&answer).and_then(|c| options.iter().find(|o| o.letter == c));
    let mut removed = Vec::new();
    if let Some(option) = chosen {
        s.trace.predicates_before = option.predicates.clone();
        let verdict = s.verify(
            verifier,
            &option.predicates,
            &query.predicates,
            Stage::Verify,
        )?;
        if (!verdict.consistent || verdict.hard_violation) && config.reprompts > 0 {
            let mut scored = Vec::with_capacity(options.len());
            for o in &options {
                let v = verifier
                    .verify(&o.predicates, &query.predicates)
                    .map_err(|e| s.fail(Stage::Verify, e))?;
                scored.push((o, v.hard_violation, v.mllm_world_probability.unwrap_or(1.0)));
            }
            let best = scored.iter().map(|x| x.2).fold(0.0, f64::max);
            let keep: Vec<_> = scored
                .iter()
                .filter(|(_, hard, p)| !hard && *p >= config.option_min_ratio * best)
                .map(|(o, _, _)| (*o).clone())
                .collect();
            removed = options
                .iter()
                .filter(|o| !keep.iter().any(|k| k.letter == o.letter))
                .map(|o| o.letter)
                .collect();
            if !keep.is_empty() && !removed.is_empty() {
                s.trace.reprompted = true;
                s.turns[2].value = parser::drivelm_question_with(&query.behavior_question, &keep);
                let again = s.ask(2, Question::Behavior, Stage::Reprompt, None).await?;
                // Map the new letter (A.. over `keep`) back to the original option.
                chosen = parser::drivelm_choice(&again)
                    .and_then(|c| keep.get((c as u8).wrapping_sub(b'A') as usize))
                    .and_then(|k| options.iter().find(|o| o.letter == k.letter));
                if let Some(o) = chosen {
                    s.verify(verifier, &o.predicates, &query.predicates, Stage::Verify)?;
                }
            }
        }
    }
    let behavior_predicates = chosen.map(|o| o.predicates.clone()).unwrap_or_default();
    if chosen.is_none() {
        s.trace.unparsable.push(Stage::Behavior);
    }
    s.trace.predicates_after = behavior_predicates.clone();
    let motion = s.ask(4, Question::Motion, Stage::Motion, None).await?;
    Ok(DriveLmOutcome {
        safe_actions,
        behavior: chosen.map(|o| o.letter),
        behavior_predicates,
        removed_options: removed,
        motion,
        trace: s.trace,
    })
}
