//! Evaluators as library functions returning serialisable reports (the CLI prints them, `--json`
//! included). Failures (unparsable answers, missing predictions) are counted, never dropped.

mod caption;
mod control;
mod drive;
mod drivelm;
mod metrics;
mod parser;

pub use caption::{bleu4, captions, cider_d, CaptionScores};
pub use control::{control, ControlReport, EvalError};
pub use drive::{drive, DriveEvalItem, DriveReport};
pub use drivelm::{drivelm, DriveLmEvalItem, DriveLmReport};
pub use metrics::{signal_metrics, SignalMetrics, DELTAS};
pub use parser::{parser, Confusion, ParserReport, ParserRow};
