//! Search-only timing on an index that `examples/recall.rs` already built (no rebuild), for quick
//! A/B runs of the search loop:
//! `cargo run --release -p safeauto-bench --example search_only -- DIR [ef,ef,..] [passes] [INDEX]`
//! DIR holds `bench.sai`, `queries.f32` and `gt.u32` (k = 10) as the recall harness writes them
//! with peers; INDEX (default `DIR/bench.sai`) may be another build over the same vectors, e.g.
//! one with an i8 copy. Prints wall and CPU-time QPS.

use safeauto_bench::ann::thread_cpu_seconds as thread_cpu;
use safeauto_index::Index;
use std::path::PathBuf;
use std::time::Instant;

fn read_f32(p: &PathBuf) -> Result<Vec<f32>, Box<dyn std::error::Error>> {
    let b = std::fs::read(p)?;
    Ok(b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut a = std::env::args().skip(1);
    let dir = PathBuf::from(a.next().ok_or("usage: search_only DIR [efs] [passes]")?);
    let efs: Vec<usize> = a
        .next()
        .unwrap_or_else(|| "64,96,128,192,256".into())
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let passes: usize = a.next().map_or(Ok(3), |s| s.parse())?;
    let index = a
        .next()
        .map_or_else(|| dir.join("bench.sai"), PathBuf::from);
    let idx = Index::open_verified(index)?;
    let q = read_f32(&dir.join("queries.f32"))?;
    let gt: Vec<u32> = std::fs::read(dir.join("gt.u32"))?
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let (dim, k) = (idx.dim(), 10);
    let nq = q.len() / dim;
    for ef in efs {
        let (mut best, mut best_cpu, mut hit) = (f64::INFINITY, f64::INFINITY, 0usize);
        for _ in 0..passes {
            hit = 0;
            let c = thread_cpu();
            let t = Instant::now();
            for (qi, qv) in q.chunks_exact(dim).enumerate() {
                let hits = idx.search(qv, k, ef, None)?;
                let truth = &gt[qi * k..(qi + 1) * k];
                hit += hits.iter().filter(|h| truth.contains(&h.row)).count();
            }
            best = best.min(t.elapsed().as_secs_f64());
            best_cpu = best_cpu.min(thread_cpu() - c);
        }
        println!(
            "ef {ef:4} recall {:.4} qps {:8.0} cpu_qps {:8.0}",
            hit as f64 / (nq * k) as f64,
            nq as f64 / best,
            nq as f64 / best_cpu
        );
    }
    Ok(())
}
