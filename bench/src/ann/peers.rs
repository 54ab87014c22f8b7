//! Runs `benches/peers/ann_peers.py` (hnswlib and FAISS HNSW, when the given Python has them) on
//! the same vectors, queries and ground truth, and reads back its JSON.

use super::AnnError;
use safeauto_index::Hit;
use safeauto_index::IndexParams;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One peer sweep point.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PeerPoint {
    pub library: String,
    pub ef: usize,
    pub recall: f64,
    pub qps: f64,
    /// Queries per CPU second of the searching thread (Python's `time.thread_time`).
    #[serde(default)]
    pub cpu_qps: Option<f64>,
}

/// A peer's second build, run while its own first build served the query load.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PeerLoaded {
    pub build_seconds: f64,
    /// The build's CPU seconds (the process's less the load threads').
    #[serde(default)]
    pub build_cpu_seconds: Option<f64>,
    /// Context switches during the build (voluntary, involuntary), the load threads' included.
    #[serde(default)]
    pub switches: Option<(u64, u64)>,
    pub threads: usize,
    pub ef: usize,
    /// Queries the load answered during the build.
    pub queries: u64,
    pub qps: f64,
}

/// Peer build times and sweep points.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PeerResults {
    pub build_seconds: std::collections::BTreeMap<String, f64>,
    /// CPU seconds of each build (all its threads).
    #[serde(default)]
    pub build_cpu_seconds: std::collections::BTreeMap<String, f64>,
    /// Context switches of each build (voluntary, involuntary).
    #[serde(default)]
    pub build_switches: std::collections::BTreeMap<String, (u64, u64)>,
    /// Builds under the concurrent query load, by library (only with a load).
    #[serde(default)]
    pub loaded: std::collections::BTreeMap<String, PeerLoaded>,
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

fn write(path: &Path, bytes: &[u8]) -> Result<(), AnnError> {
    std::fs::write(path, bytes).map_err(|e| AnnError::io(path, e))
}

/// What the peers run on, and how.
pub struct PeerInput<'a> {
    pub vectors: &'a [f32],
    pub queries: &'a [f32],
    pub dim: usize,
    /// Exact top-k per query (at least `k` hits each).
    pub truth: &'a [Vec<Hit>],
    pub k: usize,
    /// M and ef_construction are passed on.
    pub params: &'a IndexParams,
    pub ef_sweep: &'a [usize],
    /// Threads querying a peer's first build during its second (0: no second build).
    pub load_threads: usize,
    pub load_ef: usize,
    /// Libraries the script should not run.
    pub skip: &'a [String],
}

/// Writes raw little-endian inputs to `work_dir` and runs the script with `python`.
pub fn run(
    python: &Path,
    script: &Path,
    work_dir: &Path,
    input: &PeerInput,
) -> Result<PeerResults, AnnError> {
    let PeerInput {
        vectors,
        queries,
        dim,
        truth,
        k,
        params,
        ef_sweep,
        load_threads,
        load_ef,
        skip,
    } = *input;
    write(&work_dir.join("base.f32"), bytemuck::cast_slice(vectors))?;
    write(&work_dir.join("queries.f32"), bytemuck::cast_slice(queries))?;
    let gt: Vec<u32> = truth
        .iter()
        .flat_map(|t| t.iter().take(k).map(|h| h.row))
        .collect();
    if gt.len() != truth.len() * k {
        return Err(AnnError::invalid(
            "truth",
            "fewer than k ground-truth hits per query",
        ));
    }
    write(&work_dir.join("gt.u32"), bytemuck::cast_slice(&gt))?;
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
        .args(["--load-threads", &load_threads.to_string()])
        .args(["--load-ef", &load_ef.to_string()])
        .args(["--skip", &skip.join(",")])
        .arg("--out")
        .arg(&out_path)
        .status()
        .map_err(|e| AnnError::Bench {
            detail: format!("cannot run {}: {e}", python.display()),
        })?;
    if !status.success() {
        return Err(AnnError::Bench {
            detail: format!(
                "{} {} exited with {status}",
                python.display(),
                script.display()
            ),
        });
    }
    let bytes = std::fs::read(&out_path).map_err(|e| AnnError::io(&out_path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| AnnError::Bench {
        detail: format!("{}: {e}", out_path.display()),
    })
}
