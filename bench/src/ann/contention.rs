//! Build time quiet and under a concurrent query load, ours against a peer, in alternating rounds.
//!
//! On a shared machine other processes' load drifts over minutes, so one quiet and one loaded
//! build per library, minutes apart, compare the drift as much as the libraries. Each round here
//! builds ours quiet, ours under load, then the peer quiet and under load (the peer script's
//! `--build-only`), and every other round runs the peer first (ABBA), so a linear drift cancels
//! out of the medians. Each build also records its CPU seconds and context switches: a build
//! that blocks under contention (lock-holder preemption, idle workers that park) shows it in
//! voluntary switches and in wall time growing faster than CPU time.

use super::load;
use super::AnnError;
use super::{process_cpu_seconds, Switches};
use safeauto_index::IndexParams;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Options of [`contention()`].
#[derive(Debug, Clone)]
pub struct ContentionOptions {
    pub rounds: usize,
    pub load_threads: usize,
    pub load_ef: usize,
    pub k: usize,
    pub work_dir: PathBuf,
    /// Python with the peer library (None: ours only).
    pub python: Option<PathBuf>,
    pub peer_script: PathBuf,
}

/// One build.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BuildSample {
    pub library: String,
    pub round: usize,
    pub loaded: bool,
    pub wall_seconds: f64,
    /// CPU seconds of the build's threads (load threads' excluded).
    pub cpu_seconds: f64,
    /// Context switches of the process during the build (load threads' included).
    pub voluntary_switches: u64,
    pub involuntary_switches: u64,
    /// Queries per second the load answered during a loaded build.
    pub load_qps: f64,
}

/// Medians of one library's builds.
#[derive(Debug, Clone, Serialize)]
pub struct LibrarySummary {
    pub library: String,
    pub quiet_wall_seconds: f64,
    pub loaded_wall_seconds: f64,
    pub quiet_cpu_seconds: f64,
    pub loaded_cpu_seconds: f64,
    /// Median over rounds of loaded / quiet wall time of the same round.
    pub slowdown: f64,
    /// Spread of the per-round slowdowns (min, max).
    pub slowdown_range: (f64, f64),
}

/// What [`contention()`] reports.
#[derive(Debug, Clone, Serialize)]
pub struct ContentionReport {
    pub n: usize,
    pub dim: usize,
    pub params: IndexParams,
    pub load_threads: usize,
    pub load_ef: usize,
    pub samples: Vec<BuildSample>,
    pub summary: Vec<LibrarySummary>,
    /// Peer median wall time over ours, quiet and loaded (> 1: ours is faster).
    pub speedup_quiet: Option<f64>,
    pub speedup_loaded: Option<f64>,
}

/// Peer script output in `--build-only` mode.
#[derive(Deserialize)]
struct PeerBuilds {
    builds: Vec<BuildSample>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        (v[m - 1] + v[m]) / 2.0
    }
}

/// The data every build of a run shares.
struct Input<'a> {
    vectors: &'a [f32],
    queries: &'a [f32],
    dim: usize,
    params: &'a IndexParams,
    /// Where our builds go, and the index the load queries.
    rebuilt: &'a Path,
    served: &'a Path,
}

fn ours(
    inp: &Input,
    opts: &ContentionOptions,
    round: usize,
    loaded: bool,
) -> Result<BuildSample, AnnError> {
    let Input {
        vectors,
        queries,
        dim,
        params,
        rebuilt: path,
        served: load_from,
    } = *inp;
    let n = vectors.len() / dim;
    let ids: Vec<String> = (0..n).map(|i| i.to_string()).collect();
    let threads = if loaded { opts.load_threads } else { 0 };
    let (cpu0, sw0) = (process_cpu_seconds(), Switches::now());
    let (built, stats) = load::with_query_load(
        load_from,
        queries,
        dim,
        opts.k,
        opts.load_ef,
        threads,
        || safeauto_index::build(path, vectors, dim, &ids, params, &mut |_| {}),
    )?;
    let built = built?;
    let sw = Switches::now().since(sw0);
    Ok(BuildSample {
        library: "safeauto-index".into(),
        round,
        loaded,
        wall_seconds: built.build_seconds,
        cpu_seconds: process_cpu_seconds() - cpu0 - stats.cpu_seconds,
        voluntary_switches: sw.voluntary,
        involuntary_switches: sw.involuntary,
        load_qps: stats.qps,
    })
}

fn peer(
    python: &Path,
    opts: &ContentionOptions,
    dim: usize,
    params: &IndexParams,
    round: usize,
) -> Result<Vec<BuildSample>, AnnError> {
    let out = opts.work_dir.join(format!("peer-builds-{round}.json"));
    let status = std::process::Command::new(python)
        .arg(&opts.peer_script)
        .arg("--dir")
        .arg(&opts.work_dir)
        .args(["--dim", &dim.to_string(), "--k", &opts.k.to_string()])
        .args(["--m", &params.m.to_string()])
        .args(["--ef-construction", &params.ef_construction.to_string()])
        .args(["--load-threads", &opts.load_threads.to_string()])
        .args(["--load-ef", &opts.load_ef.to_string()])
        .args(["--build-only", "--skip", "faiss"])
        .arg("--out")
        .arg(&out)
        .status()
        .map_err(|e| AnnError::Bench {
            detail: format!("cannot run {}: {e}", python.display()),
        })?;
    if !status.success() {
        return Err(AnnError::Bench {
            detail: format!("peer script (--build-only) exited with {status}"),
        });
    }
    let bytes = std::fs::read(&out).map_err(|e| AnnError::io(&out, e))?;
    let mut b: PeerBuilds = serde_json::from_slice(&bytes).map_err(|e| AnnError::Bench {
        detail: format!("{}: {e}", out.display()),
    })?;
    for s in &mut b.builds {
        s.round = round;
    }
    Ok(b.builds)
}

fn summarise(samples: &[BuildSample], library: &str) -> Option<LibrarySummary> {
    let pick = |loaded: bool, f: fn(&BuildSample) -> f64| -> Vec<f64> {
        samples
            .iter()
            .filter(|s| s.library == library && s.loaded == loaded)
            .map(f)
            .collect()
    };
    let quiet = pick(false, |s| s.wall_seconds);
    if quiet.is_empty() {
        return None;
    }
    let rounds: Vec<f64> = samples
        .iter()
        .filter(|s| s.library == library && s.loaded)
        .filter_map(|l| {
            samples
                .iter()
                .find(|q| q.library == library && !q.loaded && q.round == l.round)
                .map(|q| l.wall_seconds / q.wall_seconds)
        })
        .collect();
    let lo = rounds.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = rounds.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some(LibrarySummary {
        library: library.to_string(),
        quiet_wall_seconds: median(quiet),
        loaded_wall_seconds: median(pick(true, |s| s.wall_seconds)),
        quiet_cpu_seconds: median(pick(false, |s| s.cpu_seconds)),
        loaded_cpu_seconds: median(pick(true, |s| s.cpu_seconds)),
        slowdown: median(rounds),
        slowdown_range: (lo, hi),
    })
}

/// Runs `opts.rounds` ABBA rounds of quiet and loaded builds of ours and of hnswlib (see the
/// module docs) over `vectors`; the load queries a first build with `queries`.
pub fn contention(
    vectors: &[f32],
    queries: &[f32],
    dim: usize,
    params: &IndexParams,
    opts: &ContentionOptions,
) -> Result<ContentionReport, AnnError> {
    if dim == 0 || vectors.is_empty() || queries.is_empty() || !queries.len().is_multiple_of(dim) {
        return Err(AnnError::invalid(
            "queries",
            "empty or not a multiple of dim",
        ));
    }
    std::fs::create_dir_all(&opts.work_dir).map_err(|e| AnnError::io(&opts.work_dir, e))?;
    let n = vectors.len() / dim;
    // The load's index, and the peer script's inputs.
    let served = opts.work_dir.join("contention-served.sai");
    let ids: Vec<String> = (0..n).map(|i| i.to_string()).collect();
    safeauto_index::build(&served, vectors, dim, &ids, params, &mut |_| {})?;
    drop(ids);
    for (name, bytes) in [
        ("base.f32", bytemuck::cast_slice(vectors)),
        ("queries.f32", bytemuck::cast_slice(queries)),
    ] {
        let p = opts.work_dir.join(name);
        std::fs::write(&p, bytes).map_err(|e| AnnError::io(&p, e))?;
    }
    let rebuilt = opts.work_dir.join("contention-rebuilt.sai");
    let inp = Input {
        vectors,
        queries,
        dim,
        params,
        rebuilt: &rebuilt,
        served: &served,
    };
    let mut samples = Vec::new();
    for round in 0..opts.rounds {
        let peer_first = round % 2 == 1;
        if peer_first {
            if let Some(py) = &opts.python {
                samples.extend(peer(py, opts, dim, params, round)?);
            }
        }
        for loaded in [false, true] {
            samples.push(ours(&inp, opts, round, loaded)?);
        }
        if !peer_first {
            if let Some(py) = &opts.python {
                samples.extend(peer(py, opts, dim, params, round)?);
            }
        }
    }
    // Best effort: the files only existed to be timed and served.
    let _ = std::fs::remove_file(&rebuilt);
    let _ = std::fs::remove_file(&served);
    let summary: Vec<LibrarySummary> = ["safeauto-index", "hnswlib"]
        .iter()
        .filter_map(|l| summarise(&samples, l))
        .collect();
    let ratio = |f: fn(&LibrarySummary) -> f64| {
        let o = summary.iter().find(|s| s.library == "safeauto-index")?;
        let p = summary.iter().find(|s| s.library == "hnswlib")?;
        Some(f(p) / f(o))
    };
    Ok(ContentionReport {
        n,
        dim,
        params: params.clone(),
        load_threads: opts.load_threads,
        load_ef: opts.load_ef,
        speedup_quiet: ratio(|s| s.quiet_wall_seconds),
        speedup_loaded: ratio(|s| s.loaded_wall_seconds),
        samples,
        summary,
    })
}
