//! Logs on stderr through `tracing`: text (colours only on a terminal) or one JSON object per
//! line. The level is `--log` / `SAFEAUTO_LOG`, else `RUST_LOG`, else the command's default
//! (`info` for `serve`, `warn` for the rest). The server and every command log the same way.

use std::io::IsTerminal;

use clap::ValueEnum;
use tracing_subscriber::EnvFilter;

#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// Human-readable lines (coloured on a terminal).
    #[default]
    Text,
    /// One JSON object per line (`timestamp`, `level`, `target`, `message` and the event's
    /// fields), for log collectors.
    Json,
}

/// A `--log` filter that tracing cannot parse.
#[derive(Debug, thiserror::Error)]
#[error("--log {filter:?}: {source}")]
pub struct BadFilter {
    filter: String,
    #[source]
    source: tracing_subscriber::filter::ParseError,
}

/// The filter in force: the flag (or `SAFEAUTO_LOG`), else `RUST_LOG`, else `default`.
pub fn filter_text(flag: Option<&str>, default: &str) -> String {
    flag.map(str::to_string)
        .or_else(|| {
            std::env::var("RUST_LOG")
                .ok()
                .filter(|s| !s.trim().is_empty())
        })
        .unwrap_or_else(|| default.to_string())
}

/// Install the process's subscriber (once; a second call changes nothing).
pub fn init(filter: &str, format: LogFormat) -> Result<(), BadFilter> {
    let filter = EnvFilter::try_new(filter).map_err(|source| BadFilter {
        filter: filter.to_string(),
        source,
    })?;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Text => builder
            .with_ansi(std::io::stderr().is_terminal())
            .try_init(),
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_current_span(false)
            .with_span_list(false)
            .try_init(),
    };
    Ok(())
}
