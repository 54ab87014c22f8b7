//! Evaluators as library functions returning serialisable reports (the CLI prints them, `--json`
//! included). Failures (unparsable answers, missing predictions) are counted, never dropped.

mod caption;
mod control;
mod drive;
mod drivelm;
mod metrics;
mod parser;

pub use caption::{bleu4, captions, cider_d, CaptionScores};
pub use control::{
    control, AllRows, ControlOptions, ControlReport, Duplicates, DuplicatesReport, EvalError,
};
pub use drive::{drive, DriveEvalItem, DriveReport};
pub use drivelm::{drivelm, DriveLmEvalItem, DriveLmReport};
pub use metrics::{coverage_views, signal_metrics, CoverageViews, SignalMetrics, DELTAS};
pub use parser::{
    compare_parsers, parser, parser_with, ClassifierSummary, Confusion, ParserComparison,
    ParserFileReport, ParserReport, ParserRow, HONEST_NUMBERS,
};
