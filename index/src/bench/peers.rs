//! Runs `benches/peers/ann_peers.py` (hnswlib and FAISS HNSW, when the given Python has them) on
//! the same vectors, queries and ground truth, and reads back its JSON.

use crate::error::IndexError;
use crate::format::bytes_of;
use crate::params::IndexParams;
use crate::topk::Hit;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One peer sweep point.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PeerPoint {
    pub library: String,
    pub ef: usize,
    pub recall: f64,
    pub qps: f64,
}

/// Peer build times and sweep points.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PeerResults {
    pub build_seconds: std::collections::BTreeMap<String, f64>,
    pub points: Vec<PeerPoint>,
    /// Libraries the script could not import.
    pub missing: Vec<String>,
}

impl PeerResults {
    pub fn libraries(&self) -> Vec<String> {
        let mut v: Vec<String> = self.points.iter().map(|p| p.library.clone()).collect();
        v.dedup();
        v
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), IndexError> {
    std::fs::write(path, bytes).map_err(|e| IndexError::io(path, e))
}

/// Writes raw little-endian inputs to `work_dir` and runs the script with `python`.
#[allow(clippy::too_many_arguments)]
pub fn run(
    python: &Path,
    script: &Path,
    work_dir: &Path,
    vectors: &[f32],
    queries: &[f32],
    dim: usize,
    truth: &[Vec<Hit>],
    k: usize,
    params: &IndexParams,
    ef_sweep: &[usize],
) -> Result<PeerResults, IndexError> {
    write(&work_dir.join("base.f32"), bytes_of(vectors))?;
    write(&work_dir.join("queries.f32"), bytes_of(queries))?;
    let gt: Vec<u32> = truth
        .iter()
        .flat_map(|t| t.iter().take(k).map(|h| h.row))
        .collect();
    if gt.len() != truth.len() * k {
        return Err(IndexError::invalid(
            "truth",
            "fewer than k ground-truth hits per query",
        ));
    }
    write(&work_dir.join("gt.u32"), bytes_of(&gt))?;
    let out_path = work_dir.join("peers.json");
    let ef: Vec<String> = ef_sweep.iter().map(|e| e.to_string()).collect();
    let status = std::process::Command::new(python)
        .arg(script)
        .arg("--dir")
        .arg(work_dir)
        .args(["--dim", &dim.to_string(), "--k", &k.to_string()])
        .args(["--m", &params.m.to_string()])
        .args(["--ef-construction", &params.ef_construction.to_string()])
        .args(["--ef", &ef.join(",")])
        .arg("--out")
        .arg(&out_path)
        .status()
        .map_err(|e| IndexError::Bench {
            detail: format!("cannot run {}: {e}", python.display()),
        })?;
    if !status.success() {
        return Err(IndexError::Bench {
            detail: format!(
                "{} {} exited with {status}",
                python.display(),
                script.display()
            ),
        });
    }
    let bytes = std::fs::read(&out_path).map_err(|e| IndexError::io(&out_path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| IndexError::Bench {
        detail: format!("{}: {e}", out_path.display()),
    })
}
