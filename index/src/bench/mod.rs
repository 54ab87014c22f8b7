//! Benchmark harness: library functions returning serialisable reports, so the CLI
//! (`safeauto-db bench recall`) and `examples/recall.rs` print the same numbers.
//!
//! [`recall()`] builds an index in a work directory, measures recall@k against exact ground truth
//! for an `ef` sweep (QPS, p50/p99, one search thread), open/verify time, cold vs warm first-query
//! latency, exact-scan time against the measured read bandwidth, and optionally runs the Python
//! peers (hnswlib, FAISS) on the same vectors and queries in the same run.

pub mod peers;
pub mod plot;
/// The data generators, here too so bench callers find everything under one path.
pub use crate::synth;

use crate::error::IndexError;
use crate::index::Index;
use crate::params::IndexParams;
use crate::topk::Hit;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// One point of the ef sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepPoint {
    pub ef: usize,
    pub recall: f64,
    pub qps: f64,
    pub p50_us: f64,
    pub p99_us: f64,
}

/// Exact-scan cost against the physical bound.
#[derive(Debug, Clone, Serialize)]
pub struct ExactScan {
    pub bytes_per_query: u64,
    /// Single-thread sequential read bandwidth measured over the same mapped matrix.
    pub bandwidth_gb_s: f64,
    /// Best single-query exact top-k time (ms).
    pub single_ms: f64,
    /// `single_ms / (bytes / bandwidth)`: 1.0 = at the bandwidth bound.
    pub ratio_to_bound: f64,
    /// Per-query cost of `exact_batch` (faer GEMM) over all the queries.
    pub batch_ms_per_query: f64,
}

/// First-query latency right after open.
#[derive(Debug, Clone, Serialize)]
pub struct FirstQuery {
    /// After `posix_fadvise(DONTNEED)` on the file (page cache dropped where the kernel allows).
    pub cold_us: f64,
    /// Same, with the file in the page cache.
    pub warm_us: f64,
    /// Whether the cold number is real (fadvise succeeded).
    pub cache_dropped: bool,
}

/// Our QPS at a recall target as a ratio to a peer's.
#[derive(Debug, Clone, Serialize)]
pub struct PeerRatio {
    pub peer: String,
    pub target_recall: f64,
    /// Best QPS among our sweep points reaching the target (None: not reached).
    pub ours_qps: Option<f64>,
    pub peer_qps: Option<f64>,
    pub ratio: Option<f64>,
}

/// Everything `bench recall` reports.
#[derive(Debug, Clone, Serialize)]
pub struct RecallReport {
    pub n: usize,
    pub dim: usize,
    pub queries: usize,
    pub k: usize,
    pub build: crate::BuildReport,
    pub index_bytes: u64,
    pub open_ms: f64,
    pub verify_ms: f64,
    pub first_query: FirstQuery,
    pub exact: ExactScan,
    pub sweep: Vec<SweepPoint>,
    pub peers: Option<peers::PeerResults>,
    pub ratios: Vec<PeerRatio>,
}

/// Options of [`recall()`].
#[derive(Debug, Clone)]
pub struct RecallOptions {
    pub k: usize,
    pub ef_sweep: Vec<usize>,
    /// Where the index (and peer input files) are written.
    pub work_dir: PathBuf,
    /// Run the peer script with this Python (None: skip peers).
    pub python: Option<PathBuf>,
    pub peer_script: PathBuf,
}

/// Passes per ef point; the fastest counts (peers do the same).
const RUNS: usize = 3;

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Recall of `got` against `truth` (both per query), |got ∩ truth| / (k * nq).
pub fn recall_of(got: &[Vec<Hit>], truth: &[Vec<Hit>], k: usize) -> f64 {
    let mut hit = 0usize;
    for (g, t) in got.iter().zip(truth) {
        hit += g
            .iter()
            .filter(|h| t.iter().take(k).any(|x| x.row == h.row))
            .count();
    }
    hit as f64 / (k * truth.len()).max(1) as f64
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Single-thread read bandwidth over `data` (best of 20 summing passes, as many tries as the
/// exact scan gets, so both are best-case numbers), GB/s.
pub fn read_bandwidth(data: &[f32]) -> f64 {
    let mut best = f64::INFINITY;
    let mut sink = 0f32;
    for _ in 0..20 {
        let t = Instant::now();
        let mut acc = [0f32; 16];
        for c in data.chunks_exact(16) {
            for i in 0..16 {
                acc[i] += c[i];
            }
        }
        sink += acc.iter().sum::<f32>();
        best = best.min(t.elapsed().as_secs_f64());
    }
    std::hint::black_box(sink);
    (data.len() * 4) as f64 / best / 1e9
}

/// Drops `path` from the page cache (best effort); true on success.
pub fn drop_page_cache(path: &Path) -> bool {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        if let Ok(f) = std::fs::File::open(path) {
            // SAFETY: plain syscall on a valid, owned fd.
            let rc = unsafe { libc::posix_fadvise(f.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
            return rc == 0;
        }
        false
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = path;
        false
    }
}

/// Builds an index over `vectors` and measures it (see the module docs). `progress` receives
/// the build's progress.
pub fn recall(
    vectors: &[f32],
    queries: &[f32],
    dim: usize,
    params: &IndexParams,
    opts: &RecallOptions,
    progress: &mut dyn FnMut(crate::BuildProgress),
) -> Result<RecallReport, IndexError> {
    if dim == 0 || !queries.len().is_multiple_of(dim) || queries.is_empty() {
        return Err(IndexError::invalid(
            "queries",
            "empty or not a multiple of dim",
        ));
    }
    let n = vectors.len() / dim;
    let nq = queries.len() / dim;
    let k = opts.k;
    std::fs::create_dir_all(&opts.work_dir).map_err(|e| IndexError::io(&opts.work_dir, e))?;
    let path = opts.work_dir.join("bench.sai");
    let ids: Vec<String> = (0..n).map(|i| i.to_string()).collect();
    let build = crate::build(&path, vectors, dim, &ids, params, progress)?;
    drop(ids);

    // Cold first query: nothing of ours maps the file now, so DONTNEED can evict it.
    let cache_dropped = drop_page_cache(&path);
    let t = Instant::now();
    let cold = Index::open(&path)?;
    cold.search(
        &queries[..dim],
        k,
        opts.ef_sweep.first().copied().unwrap_or(64),
        None,
    )?;
    let cold_us = t.elapsed().as_secs_f64() * 1e6;
    drop(cold);
    let t = Instant::now();
    let idx = Index::open(&path)?;
    idx.search(
        &queries[..dim],
        k,
        opts.ef_sweep.first().copied().unwrap_or(64),
        None,
    )?;
    let warm_us = t.elapsed().as_secs_f64() * 1e6;
    let mut open_ms = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        let i = Index::open(&path)?;
        open_ms = open_ms.min(ms(t));
        drop(i);
    }
    let t = Instant::now();
    idx.verify()?;
    let verify_ms = ms(t);

    // Ground truth and exact-scan cost.
    let t = Instant::now();
    let truth = idx.exact_batch(queries, nq, k, None)?;
    let batch_ms_per_query = ms(t) / nq as f64;
    let bandwidth = read_bandwidth(idx.vectors());
    // Best single-query time over up to 20 queries, matching the best-of-20 bandwidth pass.
    let mut single_ms = f64::INFINITY;
    for q in queries.chunks_exact(dim).take(20) {
        let t = Instant::now();
        std::hint::black_box(idx.exact(q, k, None)?);
        single_ms = single_ms.min(ms(t));
    }
    let bytes = (n * dim * 4) as u64;
    let bound_ms = bytes as f64 / (bandwidth * 1e9) * 1e3;

    let mut sweep = Vec::new();
    for &ef in &opts.ef_sweep {
        // Best of RUNS passes (as ann-benchmarks does): on a shared machine a single pass mostly
        // measures the neighbours' compile jobs. Latency percentiles come from the best pass too.
        let (mut total, mut lat, mut got) = (f64::INFINITY, Vec::new(), Vec::new());
        for _ in 0..RUNS {
            let mut l = Vec::with_capacity(nq);
            let mut g = Vec::with_capacity(nq);
            let t_all = Instant::now();
            for q in queries.chunks_exact(dim) {
                let t = Instant::now();
                let hits = idx.search(q, k, ef, None)?;
                l.push(t.elapsed().as_secs_f64() * 1e6);
                g.push(hits);
            }
            let el = t_all.elapsed().as_secs_f64();
            if el < total {
                (total, lat, got) = (el, l, g);
            }
        }
        lat.sort_by(f64::total_cmp);
        sweep.push(SweepPoint {
            ef,
            recall: recall_of(&got, &truth, k),
            qps: nq as f64 / total,
            p50_us: percentile(&lat, 0.5),
            p99_us: percentile(&lat, 0.99),
        });
    }
    let index_bytes = idx.file_bytes();
    drop(idx);

    let peers = match &opts.python {
        Some(py) => Some(peers::run(
            py,
            &opts.peer_script,
            &opts.work_dir,
            vectors,
            queries,
            dim,
            &truth,
            k,
            params,
            &opts.ef_sweep,
        )?),
        None => None,
    };
    let ratios = peers
        .as_ref()
        .map(|p| ratios(&sweep, p))
        .unwrap_or_default();
    Ok(RecallReport {
        n,
        dim,
        queries: nq,
        k,
        build,
        index_bytes,
        open_ms,
        verify_ms,
        first_query: FirstQuery {
            cold_us,
            warm_us,
            cache_dropped,
        },
        exact: ExactScan {
            bytes_per_query: bytes,
            bandwidth_gb_s: bandwidth,
            single_ms,
            ratio_to_bound: single_ms / bound_ms,
            batch_ms_per_query,
        },
        sweep,
        peers,
        ratios,
    })
}

/// Best QPS among points reaching `target` recall.
fn best_qps_at<'a>(pts: impl Iterator<Item = (f64, f64)> + 'a, target: f64) -> Option<f64> {
    pts.filter(|&(r, _)| r >= target)
        .map(|(_, q)| q)
        .fold(None, |m, q| Some(m.map_or(q, |m: f64| m.max(q))))
}

fn ratios(sweep: &[SweepPoint], peers: &peers::PeerResults) -> Vec<PeerRatio> {
    let mut out = Vec::new();
    for lib in peers.libraries() {
        for target in [0.95, 0.99] {
            let ours = best_qps_at(sweep.iter().map(|p| (p.recall, p.qps)), target);
            let theirs = best_qps_at(
                peers
                    .points
                    .iter()
                    .filter(|p| p.library == lib)
                    .map(|p| (p.recall, p.qps)),
                target,
            );
            out.push(PeerRatio {
                peer: lib.clone(),
                target_recall: target,
                ours_qps: ours,
                peer_qps: theirs,
                ratio: ours.zip(theirs).map(|(a, b)| a / b),
            });
        }
    }
    out
}
