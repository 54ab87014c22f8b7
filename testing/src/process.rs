//! A built binary under test (`env!("CARGO_BIN_EXE_<name>")` of the calling test crate).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use serde_json::Value;

/// Run `bin` with `args`, assert success, and parse its stdout as JSON.
pub fn run_json(bin: &str, args: &[&str]) -> Value {
    let out = Command::new(bin).args(args).output().expect("run binary");
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{args:?}: not JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// Spawn `bin serve` on a loopback port of its choosing with `extra` flags, and return the child
/// and the base URL (`http://127.0.0.1:PORT`) from the line it prints once listening.
pub fn spawn_serve(bin: &str, data: &Path, extra: &[&str]) -> (Child, String) {
    let mut child = Command::new(bin)
        .args(["serve", "--addr", "127.0.0.1:0"])
        .args(extra)
        .arg("--data")
        .arg(data)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn server");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("read listening line");
    let base = line
        .trim()
        .strip_prefix("listening on ")
        .expect("listening line")
        .to_string();
    (child, base)
}
