//! `cargo run --release -p safeauto-bench --example contention -- --n 100000 --rounds 3 --python PY --json`
//!
//! `bench::contention`: our build and hnswlib's, each quiet and while `--load-threads` threads
//! query a first build, in alternating (ABBA) rounds so that the drift of a shared machine's
//! load cancels out of the medians; wall and CPU seconds and context switches of every build.
//! Flags: --source lowrank|clusters --n --dim --queries --rounds --load-threads --load-ef --m
//! --ef-construction --threads --quantization none|i8|f16 --seed --work DIR --python PY --json

use safeauto_bench::ann::{self as bench, ContentionOptions};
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
    let (mut n, mut dim, mut nq, mut seed) = (100_000usize, 128usize, 1000usize, 1u64);
    let mut source = String::from("lowrank");
    let mut params = IndexParams::default();
    let mut json = false;
    let mut opts = ContentionOptions {
        rounds: 3,
        load_threads: 2,
        load_ef: 64,
        k: 10,
        work_dir: PathBuf::from("target/bench-contention"),
        python: None,
        peer_script: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../benches/peers/ann_peers.py"),
    };
    while let Some(flag) = a.next() {
        let mut val = || a.next().ok_or_else(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--source" => source = val()?,
            "--n" => n = val()?.parse()?,
            "--dim" => dim = val()?.parse()?,
            "--queries" => nq = val()?.parse()?,
            "--rounds" => opts.rounds = val()?.parse()?,
            "--load-threads" => opts.load_threads = val()?.parse()?,
            "--load-ef" => opts.load_ef = val()?.parse()?,
            "--m" => params.m = val()?.parse()?,
            "--ef-construction" => params.ef_construction = val()?.parse()?,
            "--threads" => params.threads = val()?.parse()?,
            "--quantization" => {
                params.quantization = match val()?.as_str() {
                    "none" => Quantization::None,
                    "i8" => Quantization::I8,
                    "f16" => Quantization::F16,
                    other => return Err(format!("unknown quantization {other}").into()),
                }
            }
            "--seed" => seed = val()?.parse()?,
            "--work" => opts.work_dir = PathBuf::from(val()?),
            "--python" => opts.python = Some(PathBuf::from(val()?)),
            "--json" => json = true,
            other => return Err(format!("unknown flag {other}").into()),
        }
    }
    let (vectors, queries) = match source.as_str() {
        "lowrank" => {
            let d = LowRank::new(dim, 32, 0.5, seed);
            (d.sample(n, seed + 1), d.sample(nq, seed + 2))
        }
        "clusters" => {
            let d = Clusters::new(ClustersConfig::overlapping(dim), seed);
            (d.sample(n, seed + 1), d.sample(nq, seed + 2))
        }
        other => return Err(format!("unknown source {other} (lowrank, clusters)").into()),
    };
    let report = bench::contention(&vectors, &queries, dim, &params, &opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    for s in &report.samples {
        println!(
            "round {} {:>14} {:>6}: {:7.1} s wall {:7.1} s cpu, switches {} voluntary {} involuntary, load {:.0} QPS",
            s.round,
            s.library,
            if s.loaded { "loaded" } else { "quiet" },
            s.wall_seconds,
            s.cpu_seconds,
            s.voluntary_switches,
            s.involuntary_switches,
            s.load_qps
        );
    }
    for s in &report.summary {
        println!(
            "{:>14}: median quiet {:.1} s, loaded {:.1} s, slowdown {:.2} ({:.2}..{:.2})",
            s.library,
            s.quiet_wall_seconds,
            s.loaded_wall_seconds,
            s.slowdown,
            s.slowdown_range.0,
            s.slowdown_range.1
        );
    }
    println!(
        "hnswlib / ours wall: quiet {:?}, loaded {:?}",
        report.speedup_quiet, report.speedup_loaded
    );
    Ok(())
}
