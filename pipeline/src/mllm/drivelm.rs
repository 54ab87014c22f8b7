//! The offline answers to DriveLM's three questions, from the retrieved DriveLM experiences
//! alone (the retrieval policy's DriveLM half): the best neighbour's safe actions, the option
//! the neighbours' chosen behaviours agree with most, and the best neighbour's trajectory.

use super::MllmError;
use crate::format::drivelm_pairs;
use crate::parser::{drivelm_options, predicate_overlap, DriveLmOption};
use crate::prompt::{Role, Turn};
use crate::view::DriveLmExperienceView;

use super::Question;

fn weight(sim: f32) -> f64 {
    f64::from(sim.max(0.0))
}

/// The option of `options` whose predicates best agree with the neighbours' chosen behaviours,
/// weighted by similarity (uniformly when no similarity is positive); ties go to the earlier
/// letter. `None` when there is no option.
fn choose<'o>(
    options: &'o [DriveLmOption],
    retrieved: &[(DriveLmExperienceView, f32)],
) -> Option<&'o DriveLmOption> {
    let chosen: Vec<(Vec<String>, f32)> = retrieved
        .iter()
        .filter_map(|(e, s)| e.chosen_predicates().map(|p| (p, *s)))
        .collect();
    let uniform = chosen.iter().all(|(_, s)| weight(*s) <= 0.0);
    let score = |o: &DriveLmOption| -> f64 {
        chosen
            .iter()
            .map(|(p, s)| {
                let w = if uniform { 1.0 } else { weight(*s) };
                w * predicate_overlap(&o.predicates, p)
            })
            .sum()
    };
    let mut best: Option<(&DriveLmOption, f64)> = None;
    for o in options {
        let s = score(o);
        if best.is_none_or(|(_, b)| s > b) {
            best = Some((o, s));
        }
    }
    best.map(|(o, _)| o)
}

/// The options of the behaviour question being asked: the last human turn (a re-ask lists only
/// the options left, lettered anew).
pub(crate) fn asked_options(turns: &[Turn]) -> Vec<DriveLmOption> {
    let asked = turns
        .iter()
        .rev()
        .find(|t| t.from == Role::Human)
        .map_or("", |t| t.value.as_str());
    drivelm_options(asked)
}

/// Answers a DriveLM question; `turns` ends with the human question being asked (the re-ask's
/// text lists only the options left, lettered anew, and the answer uses those letters).
pub fn answer(
    question: Question,
    turns: &[Turn],
    retrieved: &[(DriveLmExperienceView, f32)],
) -> Result<String, MllmError> {
    let Some((best, _)) = retrieved.first() else {
        return Err(MllmError::Unsupported(
            "the retrieval policy needs at least one retrieved DriveLM experience".into(),
        ));
    };
    match question {
        Question::SafeActions => Ok(best.safe_actions.clone()),
        Question::Behavior => {
            let options = asked_options(turns);
            choose(&options, retrieved)
                .map(|o| o.letter.to_string())
                .ok_or_else(|| {
                    MllmError::Unsupported("the behaviour question lists no options".into())
                })
        }
        Question::Motion => Ok(format!(
            "Position: {}",
            drivelm_pairs(&best.future_positions)
        )),
        q => Err(MllmError::Unsupported(format!(
            "{q:?} is not a DriveLM question"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const Q: &str = "Predict the behavior of the ego vehicle. Please select the correct answer from the following options: A. The ego vehicle is going straight. The ego vehicle is driving fast. B. The ego vehicle is steering to the left. The ego vehicle is driving slowly. C. The ego vehicle is going straight. The ego vehicle is not moving.";

    fn exp(id: &str, question: &str, answer: &str) -> DriveLmExperienceView {
        DriveLmExperienceView {
            id: id.into(),
            images: vec![],
            safe_actions: format!("safe actions of {id}"),
            behavior_question: question.into(),
            behavior_answer: answer.into(),
            control: vec![0.0; 42],
            future_positions: vec![(0.5, 1.0), (1.0, 2.25)],
        }
    }

    fn ask(text: &str) -> Vec<Turn> {
        vec![Turn::human("first"), Turn::gpt("x"), Turn::human(text)]
    }

    #[test]
    fn behaviour_follows_the_similarity_weighted_neighbours_through_their_own_letters() {
        // n1 chose "straight, not moving" under its own lettering (B), n2 "straight, fast".
        let own = "options: A. The ego vehicle is driving fast. B. The ego vehicle is going straight. The ego vehicle is not moving.";
        let n1 = exp("n1", own, "B");
        let n2 = exp("n2", Q, "A");
        let heavy_n1 = [(n1.clone(), 0.9), (n2.clone(), 0.2)];
        assert_eq!(answer(Question::Behavior, &ask(Q), &heavy_n1).unwrap(), "C");
        let heavy_n2 = [(n1, 0.1), (n2, 0.9)];
        assert_eq!(answer(Question::Behavior, &ask(Q), &heavy_n2).unwrap(), "A");
    }

    #[test]
    fn the_reask_chooses_among_the_options_it_lists() {
        let n = [(exp("n", Q, "A"), 1.0)];
        // Option A (straight, fast) removed: the re-ask letters B and C as A and B.
        let options = drivelm_options(Q);
        let reask = crate::parser::drivelm_question_with(Q, &options[1..]);
        // "straight, not moving" shares Straight with the neighbour's choice; "left, slow" nothing.
        assert_eq!(answer(Question::Behavior, &ask(&reask), &n).unwrap(), "B");
    }

    #[test]
    fn safe_actions_and_motion_are_the_best_neighbours() {
        let n = [(exp("best", Q, "A"), 0.8), (exp("other", Q, "B"), 0.5)];
        assert_eq!(
            answer(Question::SafeActions, &ask("q"), &n).unwrap(),
            "safe actions of best"
        );
        assert_eq!(
            answer(Question::Motion, &ask("q"), &n).unwrap(),
            "Position: [(00.50, 01.00), (01.00, 02.25)]"
        );
    }

    #[test]
    fn no_neighbours_or_no_options_is_an_error_not_a_guess() {
        assert!(answer(Question::SafeActions, &ask("q"), &[]).is_err());
        let n = [(exp("n", Q, "A"), 1.0)];
        assert!(answer(Question::Behavior, &ask("no options here"), &n).is_err());
        assert!(answer(Question::Action, &ask("q"), &n).is_err());
    }
}
