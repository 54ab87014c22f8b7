//! The ANN harness over the index crate: library functions returning serialisable reports, so
//! the CLI (`safeauto-db bench recall`) and `examples/recall.rs` print the same numbers.
//!
//! [`recall()`] builds an index in a work directory, measures recall@k against exact ground truth
//! for an `ef` sweep (QPS, p50/p99, one search thread), open/verify time, cold vs warm first-query
//! latency, exact-scan time against the measured read bandwidth, and optionally runs the Python
//! peers (hnswlib, FAISS) on the same vectors and queries in the same run. With
//! [`RecallOptions::load_threads`] it also rebuilds the index while that many threads query the
//! first build ([`load`]), and the peer script does the same with its own library, so the report
//! compares build times both quiet and under the same concurrent query load. With a quantised
//! index it times the quantised scan against the f32 scan and measures its recall.
//! [`filter()`] measures filtered search against an exact filtered scan across selectivities.

pub mod contention;
pub mod filter;
pub mod load;
pub mod peers;
pub mod plot;

pub use contention::{contention, ContentionOptions, ContentionReport};
pub use filter::{filter, FilterOptions, FilterPoint, FilterReport};

use safeauto_index::kernel::Isa;
use safeauto_index::{Hit, Index, IndexError, IndexParams, Quantization};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What the harness fails with: the index's own errors, its files, its inputs, and the helpers
/// it runs (peer script, plot).
#[derive(Debug, thiserror::Error)]
pub enum AnnError {
    #[error(transparent)]
    Index(#[from] IndexError),
    /// An operating-system I/O call failed.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Caller input to a bench function is inconsistent.
    #[error("invalid input: {field}: {detail}")]
    InvalidInput { field: &'static str, detail: String },
    /// A bench helper (peer script, plot) failed.
    #[error("bench: {detail}")]
    Bench { detail: String },
}

impl AnnError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        AnnError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn invalid(field: &'static str, detail: impl Into<String>) -> Self {
        AnnError::InvalidInput {
            field,
            detail: detail.into(),
        }
    }
}

/// One point of the ef sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepPoint {
    pub ef: usize,
    pub recall: f64,
    pub qps: f64,
    /// Queries per second of the search thread's CPU time (best pass): on a shared machine the
    /// time other processes hold the core does not count, unlike `qps`.
    pub cpu_qps: f64,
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
    /// The same from CPU-time QPS.
    pub ours_cpu_qps: Option<f64>,
    pub peer_cpu_qps: Option<f64>,
    pub cpu_ratio: Option<f64>,
}

/// The same build repeated while a query load runs on the first one.
#[derive(Debug, Clone, Serialize)]
pub struct LoadedBuild {
    pub build_seconds: f64,
    /// CPU seconds of the build's threads (the process's CPU time less the load threads').
    pub build_cpu_seconds: f64,
    /// Context switches during the build (the load threads' included: they never block, so
    /// voluntary switches are the build's own, plus one per 100 ms of its progress loop).
    pub switches: Switches,
    pub insert_seconds: f64,
    pub load: load::LoadStats,
    /// `build_seconds` over the quiet build's.
    pub slowdown: f64,
}

/// Build time of a peer against ours, quiet and under load (speedup > 1: ours is faster).
#[derive(Debug, Clone, Serialize)]
pub struct BuildRatio {
    pub peer: String,
    pub ours_seconds: f64,
    pub peer_seconds: Option<f64>,
    /// `peer_seconds / ours_seconds`.
    pub speedup: Option<f64>,
    pub ours_loaded_seconds: Option<f64>,
    pub peer_loaded_seconds: Option<f64>,
    pub loaded_speedup: Option<f64>,
    /// The same from the builds' CPU seconds.
    pub ours_cpu_seconds: f64,
    pub peer_cpu_seconds: Option<f64>,
    pub cpu_speedup: Option<f64>,
    pub ours_loaded_cpu_seconds: Option<f64>,
    pub peer_loaded_cpu_seconds: Option<f64>,
    pub loaded_cpu_speedup: Option<f64>,
}

/// The quantised scan against the f32 scan, both exact top-k over every row, timed on the same
/// queries alternately (best and median of up to 20 queries each).
#[derive(Debug, Clone, Serialize)]
pub struct QuantScan {
    pub quantization: Quantization,
    pub f32_best_ms: f64,
    pub f32_median_ms: f64,
    pub quant_best_ms: f64,
    pub quant_median_ms: f64,
    /// `f32_best_ms / quant_best_ms`.
    pub speedup: f64,
    /// recall@k of the quantised scan (after the f32 re-score) against the exact f32 top-k,
    /// over all queries.
    pub recall: f64,
}

/// Everything `bench recall` reports.
#[derive(Debug, Clone, Serialize)]
pub struct RecallReport {
    pub n: usize,
    pub dim: usize,
    pub queries: usize,
    pub k: usize,
    /// Instruction set of the distance kernels on this machine.
    pub kernel: Isa,
    pub build: safeauto_index::BuildReport,
    /// CPU seconds of the build (all its threads).
    pub build_cpu_seconds: f64,
    /// Context switches during the build (voluntary ones include one per 100 ms of the
    /// progress loop).
    pub build_switches: Switches,
    pub loaded_build: Option<LoadedBuild>,
    pub index_bytes: u64,
    pub open_ms: f64,
    pub verify_ms: f64,
    pub first_query: FirstQuery,
    pub exact: ExactScan,
    pub quantized: Option<QuantScan>,
    pub sweep: Vec<SweepPoint>,
    pub peers: Option<peers::PeerResults>,
    pub ratios: Vec<PeerRatio>,
    pub build_ratios: Vec<BuildRatio>,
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
    /// Threads querying the first build while the index is built a second time (0: no second
    /// build). The peers get the same load on their own first build.
    pub load_threads: usize,
    /// Beam width of the load's queries.
    pub load_ef: usize,
    /// Peer libraries not to run (`faiss`, `hnswlib`).
    pub skip_peers: Vec<String>,
}

impl Default for RecallOptions {
    fn default() -> Self {
        RecallOptions {
            k: 10,
            ef_sweep: vec![16, 24, 32, 48, 64, 96, 128, 192, 256],
            work_dir: PathBuf::from("target/bench-recall"),
            python: None,
            peer_script: PathBuf::from("benches/peers/ann_peers.py"),
            load_threads: 0,
            load_ef: 64,
            skip_peers: Vec::new(),
        }
    }
}

/// Passes per ef point; the fastest counts (peers do the same).
const RUNS: usize = 3;

#[cfg(target_os = "linux")]
fn clock_seconds(clock: libc::clockid_t) -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: plain syscall writing into a valid, owned timespec.
    if unsafe { libc::clock_gettime(clock, &mut ts) } != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Context switches of this process so far (all threads, finished ones included): voluntary
/// (a thread blocked: a lock, a condition variable, a sleep) and involuntary (preempted).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Switches {
    pub voluntary: u64,
    pub involuntary: u64,
}

impl Switches {
    pub fn now() -> Switches {
        #[cfg(target_os = "linux")]
        {
            // SAFETY: getrusage writes into a valid, owned, zeroed struct.
            let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
            // SAFETY: as above.
            if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } == 0 {
                return Switches {
                    voluntary: ru.ru_nvcsw as u64,
                    involuntary: ru.ru_nivcsw as u64,
                };
            }
        }
        Switches::default()
    }

    /// `self - earlier`.
    pub fn since(self, earlier: Switches) -> Switches {
        Switches {
            voluntary: self.voluntary.saturating_sub(earlier.voluntary),
            involuntary: self.involuntary.saturating_sub(earlier.involuntary),
        }
    }
}

/// CPU seconds the calling thread has run (0 where the platform has no such clock).
pub fn thread_cpu_seconds() -> f64 {
    #[cfg(target_os = "linux")]
    return clock_seconds(libc::CLOCK_THREAD_CPUTIME_ID);
    #[cfg(not(target_os = "linux"))]
    0.0
}

/// CPU seconds all threads of this process have run (0 where the platform has no such clock).
pub fn process_cpu_seconds() -> f64 {
    #[cfg(target_os = "linux")]
    return clock_seconds(libc::CLOCK_PROCESS_CPUTIME_ID);
    #[cfg(not(target_os = "linux"))]
    0.0
}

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
    progress: &mut dyn FnMut(safeauto_index::BuildProgress),
) -> Result<RecallReport, AnnError> {
    if dim == 0 || !queries.len().is_multiple_of(dim) || queries.is_empty() {
        return Err(AnnError::invalid(
            "queries",
            "empty or not a multiple of dim",
        ));
    }
    let n = vectors.len() / dim;
    let nq = queries.len() / dim;
    let k = opts.k;
    std::fs::create_dir_all(&opts.work_dir).map_err(|e| AnnError::io(&opts.work_dir, e))?;
    let path = opts.work_dir.join("bench.sai");
    let ids: Vec<String> = (0..n).map(|i| i.to_string()).collect();
    let (cpu0, sw0) = (process_cpu_seconds(), Switches::now());
    let build = safeauto_index::build(&path, vectors, dim, &ids, params, progress)?;
    let build_cpu_seconds = process_cpu_seconds() - cpu0;
    let build_switches = Switches::now().since(sw0);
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
        let mut cpu = f64::INFINITY;
        for _ in 0..RUNS {
            let mut l = Vec::with_capacity(nq);
            let mut g = Vec::with_capacity(nq);
            let c0 = thread_cpu_seconds();
            let t_all = Instant::now();
            for q in queries.chunks_exact(dim) {
                let t = Instant::now();
                let hits = idx.search(q, k, ef, None)?;
                l.push(t.elapsed().as_secs_f64() * 1e6);
                g.push(hits);
            }
            let el = t_all.elapsed().as_secs_f64();
            cpu = cpu.min(thread_cpu_seconds() - c0);
            if el < total {
                (total, lat, got) = (el, l, g);
            }
        }
        lat.sort_by(f64::total_cmp);
        sweep.push(SweepPoint {
            ef,
            recall: recall_of(&got, &truth, k),
            qps: nq as f64 / total,
            cpu_qps: nq as f64 / cpu.max(1e-9),
            p50_us: percentile(&lat, 0.5),
            p99_us: percentile(&lat, 0.99),
        });
    }
    let quantized = match params.quantization {
        Quantization::None => None,
        q => Some(quant_scan(&idx, queries, dim, k, &truth, q)?),
    };
    let index_bytes = idx.file_bytes();
    drop(idx);

    let loaded_build = if opts.load_threads > 0 {
        let again = opts.work_dir.join("bench-loaded.sai");
        let ids: Vec<String> = (0..n).map(|i| i.to_string()).collect();
        let (cpu0, sw0) = (process_cpu_seconds(), Switches::now());
        let (rebuilt, load) = load::with_query_load(
            &path,
            queries,
            dim,
            k,
            opts.load_ef,
            opts.load_threads,
            || safeauto_index::build(&again, vectors, dim, &ids, params, &mut |_| {}),
        )?;
        let rebuilt = rebuilt?;
        let build_cpu_seconds = process_cpu_seconds() - cpu0 - load.cpu_seconds;
        let switches = Switches::now().since(sw0);
        // Best effort: the second file only existed to be timed.
        let _ = std::fs::remove_file(&again);
        Some(LoadedBuild {
            build_seconds: rebuilt.build_seconds,
            build_cpu_seconds,
            switches,
            insert_seconds: rebuilt.insert_seconds,
            load,
            slowdown: rebuilt.build_seconds / build.build_seconds,
        })
    } else {
        None
    };

    let peers = match &opts.python {
        Some(py) => Some(peers::run(
            py,
            &opts.peer_script,
            &opts.work_dir,
            &peers::PeerInput {
                vectors,
                queries,
                dim,
                truth: &truth,
                k,
                params,
                ef_sweep: &opts.ef_sweep,
                load_threads: opts.load_threads,
                load_ef: opts.load_ef,
                skip: &opts.skip_peers,
            },
        )?),
        None => None,
    };
    let ratios = peers
        .as_ref()
        .map(|p| ratios(&sweep, p))
        .unwrap_or_default();
    let build_ratios = peers
        .as_ref()
        .map(|p| build_ratios(&build, build_cpu_seconds, loaded_build.as_ref(), p))
        .unwrap_or_default();
    Ok(RecallReport {
        n,
        dim,
        queries: nq,
        k,
        kernel: safeauto_index::kernel::isa(),
        build,
        build_cpu_seconds,
        build_switches,
        loaded_build,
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
        quantized,
        sweep,
        peers,
        ratios,
        build_ratios,
    })
}

/// Times the quantised and the f32 exact scan alternately on up to 20 queries and measures the
/// quantised scan's recall over all of them.
fn quant_scan(
    idx: &Index,
    queries: &[f32],
    dim: usize,
    k: usize,
    truth: &[Vec<Hit>],
    quantization: Quantization,
) -> Result<QuantScan, AnnError> {
    let (mut f, mut q) = (Vec::new(), Vec::new());
    for qv in queries.chunks_exact(dim).take(20) {
        let t = Instant::now();
        std::hint::black_box(idx.exact(qv, k, None)?);
        f.push(ms(t));
        let t = Instant::now();
        std::hint::black_box(idx.scan_quantized(qv, k, None)?);
        q.push(ms(t));
    }
    f.sort_by(f64::total_cmp);
    q.sort_by(f64::total_cmp);
    let mut got = Vec::with_capacity(truth.len());
    for qv in queries.chunks_exact(dim) {
        got.push(idx.scan_quantized(qv, k, None)?);
    }
    Ok(QuantScan {
        quantization,
        f32_best_ms: f[0],
        f32_median_ms: percentile(&f, 0.5),
        quant_best_ms: q[0],
        quant_median_ms: percentile(&q, 0.5),
        speedup: f[0] / q[0],
        recall: recall_of(&got, truth, k),
    })
}

fn build_ratios(
    ours: &safeauto_index::BuildReport,
    ours_cpu: f64,
    loaded: Option<&LoadedBuild>,
    peers: &peers::PeerResults,
) -> Vec<BuildRatio> {
    let ratio = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(p, o)| p / o);
    peers
        .build_seconds
        .iter()
        .map(|(lib, &secs)| {
            let ours_loaded = loaded.map(|l| l.build_seconds);
            let peer_loaded = peers.loaded.get(lib).map(|l| l.build_seconds);
            let ours_loaded_cpu = loaded.map(|l| l.build_cpu_seconds);
            let peer_loaded_cpu = peers.loaded.get(lib).and_then(|l| l.build_cpu_seconds);
            let peer_cpu = peers.build_cpu_seconds.get(lib).copied();
            BuildRatio {
                peer: lib.clone(),
                ours_seconds: ours.build_seconds,
                peer_seconds: Some(secs),
                speedup: Some(secs / ours.build_seconds),
                ours_loaded_seconds: ours_loaded,
                peer_loaded_seconds: peer_loaded,
                loaded_speedup: ratio(peer_loaded, ours_loaded),
                ours_cpu_seconds: ours_cpu,
                peer_cpu_seconds: peer_cpu,
                cpu_speedup: ratio(peer_cpu, Some(ours_cpu)),
                ours_loaded_cpu_seconds: ours_loaded_cpu,
                peer_loaded_cpu_seconds: peer_loaded_cpu,
                loaded_cpu_speedup: ratio(peer_loaded_cpu, ours_loaded_cpu),
            }
        })
        .collect()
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
        let theirs = || peers.points.iter().filter(|p| p.library == lib);
        for target in [0.95, 0.99] {
            let ours = best_qps_at(sweep.iter().map(|p| (p.recall, p.qps)), target);
            let peer = best_qps_at(theirs().map(|p| (p.recall, p.qps)), target);
            let ours_cpu = best_qps_at(sweep.iter().map(|p| (p.recall, p.cpu_qps)), target);
            let peer_cpu = best_qps_at(
                theirs().filter_map(|p| Some((p.recall, p.cpu_qps?))),
                target,
            );
            out.push(PeerRatio {
                peer: lib.clone(),
                target_recall: target,
                ours_qps: ours,
                peer_qps: peer,
                ratio: ours.zip(peer).map(|(a, b)| a / b),
                ours_cpu_qps: ours_cpu,
                peer_cpu_qps: peer_cpu,
                cpu_ratio: ours_cpu.zip(peer_cpu).map(|(a, b)| a / b),
            });
        }
    }
    out
}
