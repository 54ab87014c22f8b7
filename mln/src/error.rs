//! Typed errors and non-fatal warnings of the engine.
//!
//! Every variant carries enough context (file, line, column, field, value) for the CLI to print a
//! useful message and for the REST layer to map it to a 4xx without string matching.

use serde::Serialize;
use thiserror::Error;

/// Where in a source text something happened (1-based line and column, in characters).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Location {
    pub file: String,
    pub line: usize,
    pub column: usize,
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}:{}", self.file, self.line, self.column)
    }
}

/// Everything that can go wrong, from parsing a rule file to learning weights.
#[derive(Debug, Error)]
pub enum MlnError {
    #[error("{location}: parse error: expected {expected}, found {found}")]
    Parse {
        location: Location,
        expected: String,
        found: String,
    },
    #[error("{location}: {message}")]
    Strict { location: Location, message: String },
    #[error("{location}: predicate `{name}` is not declared")]
    UndeclaredPredicate { location: Location, name: String },
    #[error("{location}: predicate `{name}` is declared twice")]
    DuplicatePredicate { location: Location, name: String },
    #[error("{location}: `{name}` is an action (unobserved) predicate; a world may only name those, and `{name}` is {what}")]
    BadWorldAtom {
        location: Location,
        name: String,
        what: String,
    },
    #[error("{location}: world `{world}` is listed twice")]
    DuplicateWorld { location: Location, world: String },
    #[error("{file}: {message}")]
    Invalid { file: String, message: String },
    #[error("weights file {location}: {message}")]
    Weights { location: Location, message: String },
    #[error("field `{field}`: unknown {kind} `{value}`")]
    UnknownName {
        field: String,
        kind: &'static str,
        value: String,
    },
    #[error("field `{field}`: {message}")]
    BadInput { field: String, message: String },
    #[error("no allowed world satisfies every hard formula under this evidence (true observed predicates: {evidence:?})")]
    Unsatisfiable { evidence: Vec<String> },
    #[error("{file}: {message}")]
    Data { file: String, message: String },
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("learning: {0}")]
    Learn(String),
}

impl MlnError {
    /// True when the error is the caller's fault (bad request), so the REST layer answers 4xx.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            MlnError::UnknownName { .. }
                | MlnError::BadInput { .. }
                | MlnError::Unsatisfiable { .. }
        )
    }
}

/// A non-fatal finding while loading a rule file (an error under `strict`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Warning {
    pub location: Location,
    pub message: String,
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: warning: {}", self.location, self.message)
    }
}

pub(crate) fn io_err(path: &std::path::Path, source: std::io::Error) -> MlnError {
    MlnError::Io {
        path: path.display().to_string(),
        source,
    }
}
