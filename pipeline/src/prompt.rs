//! Conversations exactly as SafeAuto's `create_conversation_{bddx,drivelm}.py` build them, so a
//! model fine-tuned on the released JSON sees the same text from us.
//!
//! A query's [`Conversation`] has the released eval-JSON layout: every human question in order,
//! each followed by a gpt turn whose value is empty until the MLLM answers it.

use serde::{Deserialize, Serialize};

use crate::format;
use crate::view::{
    bddx_channels, drivelm_channels, DriveLmExperienceView, DriveLmQueryView, ExperienceView,
    QueryView, ViewError, BDDX_CHANNELS,
};

/// BDD-X question 1 (the grammar is RAG-Driver's, kept for parity).
pub const BDDX_ACTION_QUESTION: &str = "What is the action of ego car?";
/// BDD-X question 2.
pub const BDDX_WHY_QUESTION: &str = "Why does the ego car doing this?";
/// BDD-X question 3.
pub const BDDX_CONTROL_QUESTION: &str = "Predict the control signal for next frame.";
/// Header of the retrieved-experience block (both datasets).
pub const RAG_HEADER: &str =
    "Here are some historical driving experiences and corresponding question-and-answer examples:\n";
/// DriveLM's first question.
pub const DRIVELM_SAFE_QUESTION: &str =
    "In this scenario, what are safe actions to take for the ego vehicle?";
/// DriveLM's motion question (followed by the control-signal context).
pub const DRIVELM_MOTION_QUESTION: &str = "Predict the position of the ego vehicle.";
const DRIVELM_CAMERAS: &str = "CAM_FRONT: <image>, CAM_FRONT_LEFT: <image>, CAM_FRONT_RIGHT: <image>, CAM_BACK: <image>, CAM_BACK_LEFT: <image>, CAM_BACK_RIGHT: <image>\n";

/// Who speaks a turn; serialised as the released JSON's `from` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Human,
    Gpt,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Turn {
    pub from: Role,
    pub value: String,
}

impl Turn {
    pub fn human(value: impl Into<String>) -> Self {
        Turn {
            from: Role::Human,
            value: value.into(),
        }
    }
    pub fn gpt(value: impl Into<String>) -> Self {
        Turn {
            from: Role::Gpt,
            value: value.into(),
        }
    }
}

/// Turns plus the media references in prompt order (retrieved experiences' first, then the query's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Conversation {
    pub turns: Vec<Turn>,
    /// BDD-X: video paths; DriveLM: image paths (6 per experience).
    pub videos: Vec<String>,
}

/// "Human: ...\nAssistant: ..." as the release flattens a retrieved exchange.
pub fn transcript(turns: &[Turn]) -> String {
    let lines: Vec<String> = turns
        .iter()
        .map(|t| match t.from {
            Role::Human => format!("Human: {}", t.value),
            Role::Gpt => format!("Assistant: {}", t.value),
        })
        .collect();
    lines.join("\n")
}

/// The control-signal context of turn 0.
pub fn bddx_context(id: &str, control: &[f32]) -> Result<String, ViewError> {
    let ch = bddx_channels(id, control)?;
    let mut s = String::from("The current video records driving scenario: <video>\n");
    s.push_str(" Control Signal until current Frame Sequence is: ");
    for (i, (name, values)) in BDDX_CHANNELS.iter().zip(ch.iter()).enumerate() {
        if i > 0 {
            s.push_str("\n ");
        }
        s.push_str(&format!("{name}: {}", format::bddx_list(values)));
    }
    Ok(s)
}

/// The answer to [`BDDX_CONTROL_QUESTION`], e.g. "Speed: 04.632 Course: 00.000".
pub fn bddx_control_answer(speed: f64, course: f64) -> String {
    format!(
        "Speed: {} Course: {}",
        format::bddx(speed),
        format::bddx(course)
    )
}

/// The three BDD-X question/answer pairs of a stored experience.
pub fn bddx_exchange(e: &ExperienceView) -> Result<Vec<Turn>, ViewError> {
    let context = bddx_context(&e.id, &e.control)?;
    Ok(vec![
        Turn::human(format!("{context}\n{BDDX_ACTION_QUESTION}")),
        Turn::gpt(e.action.clone()),
        Turn::human(BDDX_WHY_QUESTION),
        Turn::gpt(e.justification.clone()),
        Turn::human(BDDX_CONTROL_QUESTION),
        Turn::gpt(bddx_control_answer(
            f64::from(e.next_speed),
            f64::from(e.next_course),
        )),
    ])
}

/// The query's conversation with the retrieved experiences' full exchanges in front (K = len).
pub fn bddx_conversation(
    query: &QueryView,
    retrieved: &[ExperienceView],
) -> Result<Conversation, ViewError> {
    let id = query.id.as_deref().unwrap_or("query");
    let context = bddx_context(id, &query.control)?;
    let mut first = String::new();
    if !retrieved.is_empty() {
        // The release joins [header, "Experience i:\n<transcript>\n", ...] with "\n".
        let mut parts = vec![RAG_HEADER.to_string()];
        for (i, e) in retrieved.iter().enumerate() {
            parts.push(format!(
                "Experience {i}:\n{}\n",
                transcript(&bddx_exchange(e)?)
            ));
        }
        first.push_str(&parts.join("\n"));
        first.push('\n');
    }
    first.push_str(&format!("{context}\n{BDDX_ACTION_QUESTION}"));
    let mut videos: Vec<String> = retrieved
        .iter()
        .filter_map(|e| e.video_ref.clone())
        .collect();
    videos.extend(query.video_ref.clone());
    Ok(Conversation {
        turns: vec![
            Turn::human(first.trim().to_string()),
            Turn::gpt(""),
            Turn::human(BDDX_WHY_QUESTION),
            Turn::gpt(""),
            Turn::human(BDDX_CONTROL_QUESTION),
            Turn::gpt(""),
        ],
        videos,
    })
}

/// Inserts the MLN's suggestion right before the action question (the re-prompt).
pub fn with_suggestion(human_turn: &str, suggestion: &str) -> String {
    match human_turn.rfind(BDDX_ACTION_QUESTION) {
        Some(at) => format!("{}{suggestion}\n{}", &human_turn[..at], &human_turn[at..]),
        None => format!("{human_turn}\n{suggestion}"),
    }
}

fn drivelm_cs_context(id: &str, control: &[f32]) -> Result<String, ViewError> {
    let [pos, speed, orient] = drivelm_channels(id, control)?;
    Ok(format!(
        "The control signals until the current frame are: Position: {}\nSpeed: {}\nOrientation: {}",
        format::drivelm_pairs(&pos),
        format::drivelm_pairs(&speed),
        format::drivelm_pairs(&orient)
    ))
}

/// A stored DriveLM experience's exchange (safe actions, behaviour, motion).
pub fn drivelm_exchange(e: &DriveLmExperienceView) -> Result<Vec<Turn>, ViewError> {
    let cs = drivelm_cs_context(&e.id, &e.control)?;
    Ok(vec![
        Turn::human(format!(
            "Following multi-view images record the driving scenario: {DRIVELM_CAMERAS}{DRIVELM_SAFE_QUESTION}"
        )),
        Turn::gpt(e.safe_actions.clone()),
        Turn::human(e.behavior_question.clone()),
        Turn::gpt(e.behavior_answer.clone()),
        Turn::human(format!("{DRIVELM_MOTION_QUESTION} {cs}")),
        Turn::gpt(format!(
            "Position: {}",
            format::drivelm_pairs(&e.future_positions)
        )),
    ])
}

/// The DriveLM query conversation (2 decimals, multi-view images, K retrieved experiences).
pub fn drivelm_conversation(
    query: &DriveLmQueryView,
    retrieved: &[DriveLmExperienceView],
) -> Result<Conversation, ViewError> {
    let id = query.id.as_deref().unwrap_or("query");
    let mut first = String::new();
    let mut images = Vec::new();
    if retrieved.is_empty() {
        first.push_str("Following multi-view images record the driving scenario: ");
    } else {
        first.push_str(RAG_HEADER);
        first.push('\n');
        for (p, e) in retrieved.iter().enumerate() {
            first.push_str(&format!(
                "Experience {p}:\n{}\n",
                transcript(&drivelm_exchange(e)?)
            ));
            images.extend(e.images.iter().cloned());
        }
        first.push_str("\nNow, the current multi-view images record the driving scenario: ");
    }
    first.push_str(DRIVELM_CAMERAS);
    first.push_str(DRIVELM_SAFE_QUESTION);
    images.extend(query.images.iter().cloned());
    let cs = drivelm_cs_context(id, &query.control)?;
    Ok(Conversation {
        turns: vec![
            Turn::human(first),
            Turn::gpt(""),
            Turn::human(query.behavior_question.clone()),
            Turn::gpt(""),
            Turn::human(format!("{DRIVELM_MOTION_QUESTION} {cs}")),
            Turn::gpt(""),
        ],
        videos: images,
    })
}
