//! What a command prints: progress bars for long work (hidden when stderr is not a terminal, so
//! logs stay clean) and the report ([`emit`]). The benches and the CLI share them.

use indicatif::{ProgressBar, ProgressStyle};

pub struct Progress(ProgressBar);

impl Progress {
    pub fn new(total: u64, what: &str) -> Progress {
        let bar = ProgressBar::new(total);
        let style =
            ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ");
        bar.set_style(style);
        bar.set_message(what.to_string());
        Progress(bar)
    }

    /// Another handle to the same bar (for concurrent workers).
    pub fn clone_handle(&self) -> Progress {
        Progress(self.0.clone())
    }

    pub fn inc(&self, n: u64) {
        self.0.inc(n);
    }

    /// A new total (for work whose size is known only once it starts).
    pub fn length(&self, total: u64) {
        self.0.set_length(total);
    }

    pub fn set(&self, pos: u64) {
        self.0.set_position(pos);
    }

    pub fn message(&self, m: String) {
        self.0.set_message(m);
    }

    pub fn finish(&self) {
        self.0.finish_and_clear();
    }
}

/// Print a report: JSON when asked, else its human rendering.
pub fn emit(json: bool, value: &serde_json::Value, human: impl FnOnce() -> String) {
    use std::io::Write;
    let text = if json {
        serde_json::to_string_pretty(value).unwrap_or_else(|_| value.to_string())
    } else {
        human()
    };
    // A closed pipe (`| head`) is the reader's choice, not an error worth a panic.
    let _ = writeln!(std::io::stdout().lock(), "{text}");
}
