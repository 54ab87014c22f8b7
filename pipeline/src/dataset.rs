//! Reader for the bddx-real JSONL rows (`../shared/data/bddx-real`), used by the experiment and
//! the offline baseline examples. The service itself gets experiences from the store instead.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Deserialize;

use crate::view::{ExperienceView, QueryView};

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{file}: {source}")]
    Io {
        file: String,
        source: std::io::Error,
    },
    #[error("{file} line {line}: {detail}")]
    Row {
        file: String,
        line: usize,
        detail: String,
    },
}

#[derive(Debug, Clone, Deserialize)]
pub struct Control {
    pub speed: Vec<f32>,
    pub curvature: Vec<f32>,
    pub acceleration: Vec<f32>,
    pub course: Vec<f32>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Next {
    pub speed: f32,
    /// Halved.
    pub course: f32,
}

/// One bddx-real row (see DEVELOPERS.md for the format).
#[derive(Debug, Clone, Deserialize)]
pub struct BddxRow {
    pub id: String,
    #[serde(default)]
    pub clip: String,
    #[serde(default)]
    pub video_id: String,
    pub control: Control,
    pub action: String,
    pub justification: String,
    pub next: Next,
    pub action_predicates: Vec<String>,
    #[serde(default)]
    pub env_predicates: Vec<String>,
    #[serde(default)]
    pub cs_predicates: Vec<String>,
}

impl BddxRow {
    /// speed, curvature, acceleration, course (schema order).
    pub fn control_vec(&self) -> Vec<f32> {
        let c = &self.control;
        [&c.speed, &c.curvature, &c.acceleration, &c.course]
            .iter()
            .flat_map(|v| v.iter().copied())
            .collect()
    }

    pub fn experience_view(&self) -> ExperienceView {
        ExperienceView {
            id: self.id.clone(),
            video_ref: Some(format!("{}.mp4", self.clip)),
            control: self.control_vec(),
            action: self.action.clone(),
            justification: self.justification.clone(),
            next_speed: self.next.speed,
            next_course: self.next.course,
            action_predicates: self.action_predicates.clone(),
        }
    }

    /// The query side: observed env + HCS predicates only, never the action labels.
    pub fn query_view(&self) -> QueryView {
        QueryView {
            id: Some(self.id.clone()),
            video_ref: Some(format!("{}.mp4", self.clip)),
            control: self.control_vec(),
            predicates: self
                .env_predicates
                .iter()
                .chain(&self.cs_predicates)
                .cloned()
                .collect(),
            video: None,
        }
    }
}

/// Reads a JSONL file of `T`, naming file and line on any row that does not parse or that
/// `check` refuses.
pub fn load_jsonl_with<T: DeserializeOwned>(
    path: &Path,
    check: impl Fn(&T) -> Result<(), String>,
) -> Result<Vec<T>, DatasetError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        file: file.clone(),
        source,
    })?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |detail: String| DatasetError::Row {
            file: file.clone(),
            line: i + 1,
            detail,
        };
        let row: T = serde_json::from_str(line).map_err(|e| bad(e.to_string()))?;
        check(&row).map_err(bad)?;
        rows.push(row);
    }
    Ok(rows)
}

/// The labelled action texts of a bddx-real file (what the action parsers are scored on).
pub fn load_action_texts(path: &Path) -> Result<Vec<crate::parser::ParserRow>, DatasetError> {
    load_jsonl_with(path, |_| Ok(()))
}

/// Reads a bddx-real JSONL file, naming file and line on any bad row (including a channel that
/// is not 7 values long).
pub fn load_bddx(path: &Path) -> Result<Vec<BddxRow>, DatasetError> {
    load_jsonl_with(path, |row: &BddxRow| {
        let c = &row.control;
        for (name, ch) in [
            ("speed", &c.speed),
            ("curvature", &c.curvature),
            ("acceleration", &c.acceleration),
            ("course", &c.course),
        ] {
            if ch.len() != 7 {
                return Err(format!("control.{name} has {} values, want 7", ch.len()));
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_rows_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.jsonl");
        let good = r#"{"id": "a", "control": {"speed": [1,2,3,4,5,6,7], "curvature": [0,0,0,0,0,0,0], "acceleration": [0,0,0,0,0,0,0], "course": [0,0,0,0,0,0,0]}, "action": "The car stops", "justification": "red", "next": {"speed": 0.0, "course": 0.0}, "action_predicates": ["Stop"], "env_predicates": ["SolidRedLight"], "cs_predicates": ["HCSStop"]}"#;
        let short = good.replace("[1,2,3,4,5,6,7]", "[1,2]");
        std::fs::write(&p, format!("{good}\n\n{short}\n")).unwrap();
        match load_bddx(&p) {
            Err(DatasetError::Row { line, detail, .. }) => {
                assert_eq!(line, 3);
                assert!(detail.contains("control.speed"), "{detail}");
            }
            other => panic!("{other:?}"),
        }
        std::fs::write(&p, format!("{good}\n")).unwrap();
        let rows = load_bddx(&p).unwrap();
        assert_eq!(rows[0].control_vec().len(), 28);
        assert_eq!(
            rows[0].query_view().predicates,
            vec!["SolidRedLight", "HCSStop"]
        );
    }
}
