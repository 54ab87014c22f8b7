//! `cargo run --release -p safeauto-bench --example recall -- --n 100000 --dim 128 --json`
//!
//! Seeded synthetic unit vectors (`--source lowrank`: 32-d latent + noise; `clusters`: 1,000
//! overlapping anisotropic clusters), then `bench::recall`: recall@k / QPS / p50 / p99 for an ef
//! sweep, build and open times, cold vs warm first query, exact scan vs bandwidth, the quantised
//! scan (`--quantization i8|f16`), a rebuild under a concurrent query load (`--load-threads N`),
//! and (with `--python`) hnswlib + FAISS in the same run.
//! Flags: --source --n --dim --queries --k --ef 16,32,64 --m --ef-construction --threads
//! --quantization --load-threads --load-ef --skip-peers faiss --latent --noise --seed --work DIR
//! --python PY --plot FILE.svg --json

use safeauto_bench::ann::{self as bench, RecallOptions};
use safeauto_datagen::vectors::{Clusters, ClustersConfig, LowRank};
use safeauto_index::{IndexParams, Quantization};
use std::path::PathBuf;

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let mut a = std::env::args().skip(1);
    let (mut n, mut dim, mut nq, mut k) = (100_000usize, 128usize, 1000usize, 10usize);
    let (mut latent, mut noise, mut seed) = (32usize, 0.5f32, 1u64);
    let mut ef_sweep = vec![16, 24, 32, 48, 64, 96, 128, 192, 256];
    let mut params = IndexParams::default();
    let (mut work, mut python, mut plot, mut json) =
        (PathBuf::from("target/bench-recall"), None, None, false);
    let (mut source, mut load_threads, mut load_ef, mut skip) =
        (String::from("lowrank"), 0usize, 64usize, Vec::new());
    while let Some(flag) = a.next() {
        let mut val = || a.next().ok_or_else(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--n" => n = val()?.parse()?,
            "--dim" => dim = val()?.parse()?,
            "--queries" => nq = val()?.parse()?,
            "--k" => k = val()?.parse()?,
            "--ef" => {
                ef_sweep = val()?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?
            }
            "--m" => params.m = val()?.parse()?,
            "--ef-construction" => params.ef_construction = val()?.parse()?,
            "--threads" => params.threads = val()?.parse()?,
            "--source" => source = val()?,
            "--quantization" => {
                params.quantization = match val()?.as_str() {
                    "none" => Quantization::None,
                    "i8" => Quantization::I8,
                    "f16" => Quantization::F16,
                    other => return Err(format!("unknown quantization {other}").into()),
                }
            }
            "--load-threads" => load_threads = val()?.parse()?,
            "--load-ef" => load_ef = val()?.parse()?,
            "--skip-peers" => skip = val()?.split(',').map(String::from).collect(),
            "--latent" => latent = val()?.parse()?,
            "--noise" => noise = val()?.parse()?,
            "--seed" => seed = val()?.parse()?,
            "--work" => work = PathBuf::from(val()?),
            "--python" => python = Some(PathBuf::from(val()?)),
            "--plot" => plot = Some(PathBuf::from(val()?)),
            "--json" => json = true,
            other => return Err(format!("unknown flag {other}").into()),
        }
    }
    let (vectors, queries) = match source.as_str() {
        "lowrank" => {
            let dist = LowRank::new(dim, latent, noise, seed);
            (dist.sample(n, seed + 1), dist.sample(nq, seed + 2))
        }
        "clusters" => {
            let dist = Clusters::new(ClustersConfig::overlapping(dim), seed);
            (dist.sample(n, seed + 1), dist.sample(nq, seed + 2))
        }
        other => return Err(format!("unknown source {other} (lowrank, clusters)").into()),
    };
    let opts = RecallOptions {
        k,
        ef_sweep,
        work_dir: work,
        python,
        peer_script: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../benches/peers/ann_peers.py"),
        load_threads,
        load_ef,
        skip_peers: skip,
    };
    let mut last = 0;
    let report = bench::recall(&vectors, &queries, dim, &params, &opts, &mut |p| {
        if p.done >= last + n / 10 || p.done < last {
            eprintln!("build {:?}: {}/{}", p.phase, p.done, p.total);
            last = p.done;
        }
    })?;
    if let Some(path) = &plot {
        bench::plot::plot_recall_qps(&report, path)?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let b = &report.build;
        println!(
            "n {} dim {} build {:.1}s repaired {} file {} B open {:.3} ms verify {:.1} ms",
            report.n,
            report.dim,
            b.build_seconds,
            b.unreachable_repaired,
            report.index_bytes,
            report.open_ms,
            report.verify_ms
        );
        println!(
            "first query cold {:.0} us (dropped {}) warm {:.0} us",
            report.first_query.cold_us,
            report.first_query.cache_dropped,
            report.first_query.warm_us
        );
        let e = &report.exact;
        println!("exact scan {:.2} ms/query, bound {:.2} ms at {:.1} GB/s (ratio {:.2}); GEMM batch {:.3} ms/query",
            e.single_ms, e.single_ms / e.ratio_to_bound, e.bandwidth_gb_s, e.ratio_to_bound, e.batch_ms_per_query);
        println!(
            "{:>5} {:>8} {:>9} {:>8} {:>8}",
            "ef", "recall", "qps", "p50_us", "p99_us"
        );
        for p in &report.sweep {
            println!(
                "{:>5} {:>8.4} {:>9.0} {:>8.1} {:>8.1}",
                p.ef, p.recall, p.qps, p.p50_us, p.p99_us
            );
        }
        if let Some(peers) = &report.peers {
            for p in &peers.points {
                println!(
                    "{:>12} ef {:>4} recall {:.4} qps {:.0}",
                    p.library, p.ef, p.recall, p.qps
                );
            }
            println!("peer build seconds: {:?}", peers.build_seconds);
        }
        for r in &report.ratios {
            println!(
                "ours/{} at recall {}: {:?}",
                r.peer, r.target_recall, r.ratio
            );
        }
        if let Some(l) = &report.loaded_build {
            println!(
                "build under {} query threads: {:.1} s ({:.2}x the quiet build), load {:.0} QPS",
                l.load.threads, l.build_seconds, l.slowdown, l.load.qps
            );
        }
        for b in &report.build_ratios {
            println!(
                "build speed vs {}: quiet {:?}, under load {:?}",
                b.peer, b.speedup, b.loaded_speedup
            );
        }
        if let Some(q) = &report.quantized {
            println!(
                "{:?} scan {:.2} ms vs f32 {:.2} ms ({:.2}x), recall@{} {:.4}",
                q.quantization, q.quant_best_ms, q.f32_best_ms, q.speedup, report.k, q.recall
            );
        }
    }
    Ok(())
}
