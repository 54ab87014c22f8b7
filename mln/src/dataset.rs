//! Training / evaluation examples from the bddx-real files.
//!
//! - `train_predicates.csv`: a header of predicate names, then 0/1 rows; columns named like an
//!   action are the label, every other column is evidence.
//! - `*.jsonl` (bddx-real rows): label = `action_predicates`, evidence = `env_predicates` +
//!   `cs_predicates`, plus `MLLM<A>` for each entry of an optional `mllm_actions` field.

use std::path::Path;

use serde::Serialize;

use crate::error::{io_err, MlnError};

/// One labelled scenario: the true actions and the true observed predicates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Example {
    /// `file:line`, so errors and skip reports point at the row.
    pub source: String,
    pub label: Vec<String>,
    pub evidence: Vec<String>,
}

/// Reads a predicate CSV; `actions` decides which columns are labels.
pub fn load_predicate_csv(path: &Path, actions: &[String]) -> Result<Vec<Example>, MlnError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    parse_predicate_csv(&text, &path.display().to_string(), actions)
}

pub fn parse_predicate_csv(
    text: &str,
    file: &str,
    actions: &[String],
) -> Result<Vec<Example>, MlnError> {
    let mut lines = text.lines().enumerate();
    let Some((_, header)) = lines.next() else {
        return Err(MlnError::Data {
            file: file.into(),
            message: "empty file (expected a header of predicate names)".into(),
        });
    };
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let is_label: Vec<bool> = names
        .iter()
        .map(|n| actions.iter().any(|a| a == n))
        .collect();
    let mut out = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != names.len() {
            return Err(MlnError::Data {
                file: file.into(),
                message: format!(
                    "line {}: {} cells, header has {}",
                    i + 1,
                    cells.len(),
                    names.len()
                ),
            });
        }
        let mut ex = Example {
            source: format!("{file}:{}", i + 1),
            label: Vec::new(),
            evidence: Vec::new(),
        };
        for (c, cell) in cells.iter().enumerate() {
            let on = match *cell {
                "1" => true,
                "0" => false,
                other => {
                    return Err(MlnError::Data {
                        file: file.into(),
                        message: format!(
                            "line {}, column `{}`: expected 0 or 1, got `{other}`",
                            i + 1,
                            names[c]
                        ),
                    })
                }
            };
            if on {
                let target = if is_label[c] {
                    &mut ex.label
                } else {
                    &mut ex.evidence
                };
                target.push(names[c].to_string());
            }
        }
        out.push(ex);
    }
    Ok(out)
}

/// Reads bddx-real JSONL rows.
pub fn load_bddx_jsonl(path: &Path) -> Result<Vec<Example>, MlnError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    parse_bddx_jsonl(&text, &path.display().to_string())
}

pub fn parse_bddx_jsonl(text: &str, file: &str) -> Result<Vec<Example>, MlnError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let err = |message: String| MlnError::Data {
            file: file.into(),
            message: format!("line {}: {message}", i + 1),
        };
        let v: serde_json::Value =
            serde_json::from_str(line).map_err(|e| err(format!("invalid JSON: {e}")))?;
        let names = |field: &str, required: bool| -> Result<Vec<String>, MlnError> {
            match v.get(field) {
                None if !required => Ok(Vec::new()),
                None => Err(err(format!("missing field `{field}`"))),
                Some(serde_json::Value::Array(a)) => a
                    .iter()
                    .map(|x| {
                        x.as_str()
                            .map(str::to_string)
                            .ok_or_else(|| err(format!("field `{field}`: entries must be strings")))
                    })
                    .collect(),
                Some(_) => Err(err(format!("field `{field}` must be an array of names"))),
            }
        };
        let mut evidence = names("env_predicates", true)?;
        evidence.extend(names("cs_predicates", true)?);
        evidence.extend(
            names("mllm_actions", false)?
                .into_iter()
                .map(|a| format!("MLLM{a}")),
        );
        out.push(Example {
            source: format!("{file}:{}", i + 1),
            label: names("action_predicates", true)?,
            evidence,
        });
    }
    Ok(out)
}

/// Loads by extension: `.jsonl` as bddx-real rows, anything else as a predicate CSV.
pub fn load_examples(path: &Path, actions: &[String]) -> Result<Vec<Example>, MlnError> {
    if path.extension().is_some_and(|e| e == "jsonl") {
        load_bddx_jsonl(path)
    } else {
        load_predicate_csv(path, actions)
    }
}
