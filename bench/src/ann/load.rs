//! A controlled concurrent query load: `threads` threads search an already built index, one query
//! after another, for as long as some other work (a rebuild) runs. This is how a server rebuilds
//! an index generation while it keeps answering queries on the current one, and it lets the
//! bench compare how much a build slows down under the same load for us and for the peers.

use super::AnnError;
use safeauto_index::Index;
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

/// What the load did while the work ran.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LoadStats {
    pub threads: usize,
    pub ef: usize,
    pub k: usize,
    /// Queries answered while the work ran, all threads together.
    pub queries: u64,
    /// `queries` per second of the work's wall time.
    pub qps: f64,
    /// CPU seconds the load threads ran, together.
    pub cpu_seconds: f64,
}

/// Runs `work` while `threads` threads search the index at `index_path` with `queries`
/// (n x `dim`, cycled; each thread starts at its own offset) at beam width `ef`. Returns the
/// work's result and the load's throughput. With `threads == 0` it just runs `work`.
pub fn with_query_load<T>(
    index_path: &Path,
    queries: &[f32],
    dim: usize,
    k: usize,
    ef: usize,
    threads: usize,
    work: impl FnOnce() -> T,
) -> Result<(T, LoadStats), AnnError> {
    let nq = queries.len() / dim.max(1);
    if threads == 0 || nq == 0 {
        let out = work();
        return Ok((
            out,
            LoadStats {
                threads: 0,
                ef,
                k,
                queries: 0,
                qps: 0.0,
                cpu_seconds: 0.0,
            },
        ));
    }
    let idx = Index::open(index_path)?;
    let stop = AtomicBool::new(false);
    let served = AtomicU64::new(0);
    // CPU nanoseconds of the load threads, summed.
    let cpu_ns = AtomicU64::new(0);
    let (out, secs, failed) = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|t| {
                let (idx, stop, served, cpu_ns) = (&idx, &stop, &served, &cpu_ns);
                s.spawn(move || -> Result<(), AnnError> {
                    let c0 = super::thread_cpu_seconds();
                    let mut i = t * nq / threads;
                    let mut local = 0u64;
                    while !stop.load(Ordering::Relaxed) {
                        let q = &queries[(i % nq) * dim..(i % nq + 1) * dim];
                        std::hint::black_box(idx.search(q, k, ef, None)?);
                        i += 1;
                        local += 1;
                    }
                    served.fetch_add(local, Ordering::Relaxed);
                    let cpu = super::thread_cpu_seconds() - c0;
                    cpu_ns.fetch_add((cpu * 1e9) as u64, Ordering::Relaxed);
                    Ok(())
                })
            })
            .collect();
        let t = Instant::now();
        let out = work();
        let secs = t.elapsed().as_secs_f64();
        stop.store(true, Ordering::Relaxed);
        let failed = workers.into_iter().map(|w| w.join()).find_map(|r| match r {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(e),
            Err(_) => Some(AnnError::Bench {
                detail: "a load thread panicked".into(),
            }),
        });
        (out, secs, failed)
    });
    if let Some(e) = failed {
        return Err(e);
    }
    let queries = served.load(Ordering::Relaxed);
    Ok((
        out,
        LoadStats {
            threads,
            ef,
            k,
            queries,
            qps: queries as f64 / secs.max(1e-9),
            cpu_seconds: cpu_ns.load(Ordering::Relaxed) as f64 * 1e-9,
        },
    ))
}
