//! The plain structs the lead builds from stored experiences. They carry only what the prompt,
//! the policy and the verifier need, so this crate never parses the store's payload format.

use serde::{Deserialize, Serialize};

/// BDD-X control layout: speed, curvature, acceleration, course, 7 values each (course halved).
pub const BDDX_CHANNELS: [&str; 4] = ["Speed", "Curvature", "Acceleration", "Course"];
/// Past frames per BDD-X channel.
pub const BDDX_STEPS: usize = 7;

/// A view that does not fit the layout its prompt format needs.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Serialize)]
pub enum ViewError {
    #[error(
        "experience `{id}`: field `control` has {got} values, the {format} format needs {want}"
    )]
    ControlLength {
        id: String,
        format: &'static str,
        got: usize,
        want: String,
    },
    #[error("experience `{id}`: field `control` holds a non-finite value at index {index}")]
    NonFinite { id: String, index: usize },
}

/// A retrieved BDD-X experience (the lead fills it from the stored payload).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ExperienceView {
    pub id: String,
    pub video_ref: Option<String>,
    /// 28 values in schema order: speed[7], curvature[7], acceleration[7], course[7].
    pub control: Vec<f32>,
    pub action: String,
    pub justification: String,
    pub next_speed: f32,
    /// Halved, like the history.
    pub next_course: f32,
    /// The experience's stored action labels (its own ground truth, not the query's). Empty when
    /// unknown: the learned policy then maps `action` through the parser.
    #[serde(default)]
    pub action_predicates: Vec<String>,
}

/// The current BDD-X situation to drive.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct QueryView {
    pub id: Option<String>,
    pub video_ref: Option<String>,
    /// Same layout as [`ExperienceView::control`].
    pub control: Vec<f32>,
    /// Observed environment + HCS predicates (never ground-truth actions).
    pub predicates: Vec<String>,
    /// The query's video embedding, when the collection stores video.
    #[serde(default)]
    pub video: Option<Vec<f32>>,
}

/// Splits a 28-value BDD-X control vector into its 4 channels, naming the experience on error.
pub fn bddx_channels<'a>(id: &str, control: &'a [f32]) -> Result<[&'a [f32]; 4], ViewError> {
    let want = BDDX_CHANNELS.len() * BDDX_STEPS;
    if control.len() != want {
        return Err(ViewError::ControlLength {
            id: id.to_string(),
            format: "bddx",
            got: control.len(),
            want: want.to_string(),
        });
    }
    check_finite(id, control)?;
    Ok([
        &control[0..7],
        &control[7..14],
        &control[14..21],
        &control[21..28],
    ])
}

fn check_finite(id: &str, values: &[f32]) -> Result<(), ViewError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ViewError::NonFinite {
            id: id.to_string(),
            index,
        }),
        None => Ok(()),
    }
}

/// A retrieved DriveLM experience: its 6 camera images, answered questions and trajectory.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DriveLmExperienceView {
    pub id: String,
    pub images: Vec<String>,
    /// Answer to "what are safe actions to take for the ego vehicle?".
    pub safe_actions: String,
    /// The multiple-choice behaviour question with its options, and the chosen letter.
    pub behavior_question: String,
    pub behavior_answer: String,
    /// Channel-major (x, y) pairs: position[n], speed[n], orientation[n]; n is usually 7.
    pub control: Vec<f32>,
    /// The 6 future positions relative to the current frame.
    pub future_positions: Vec<(f32, f32)>,
}

impl DriveLmExperienceView {
    /// The predicates of the behaviour this experience chose, read through its own question's
    /// options (its letters need not match a query's); `None` when its answer names no option.
    pub fn chosen_predicates(&self) -> Option<Vec<String>> {
        let letter = crate::parser::drivelm_choice(&self.behavior_answer)?;
        crate::parser::drivelm_options(&self.behavior_question)
            .into_iter()
            .find(|o| o.letter == letter)
            .map(|o| o.predicates)
    }
}

/// The current DriveLM situation.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct DriveLmQueryView {
    pub id: Option<String>,
    pub images: Vec<String>,
    pub behavior_question: String,
    pub control: Vec<f32>,
    pub predicates: Vec<String>,
}

/// Splits DriveLM control (3 channels of equally many (x, y) pairs) into pair lists.
pub fn drivelm_channels(id: &str, control: &[f32]) -> Result<[Vec<(f32, f32)>; 3], ViewError> {
    if control.is_empty() || !control.len().is_multiple_of(6) {
        return Err(ViewError::ControlLength {
            id: id.to_string(),
            format: "drivelm",
            got: control.len(),
            want: "a positive multiple of 6 (3 channels of (x, y) pairs)".to_string(),
        });
    }
    check_finite(id, control)?;
    let per = control.len() / 3;
    let pairs = |c: usize| -> Vec<(f32, f32)> {
        control[c * per..(c + 1) * per]
            .chunks_exact(2)
            .map(|p| (p[0], p[1]))
            .collect()
    };
    Ok([pairs(0), pairs(1), pairs(2)])
}
