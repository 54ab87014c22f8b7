//! `cargo run --release -p safeauto-bench --example filter -- --n 100000 --json`
//!
//! Builds an index over seeded synthetic unit vectors (`--source lowrank|clusters`), then
//! `bench::filter`: for filters keeping 50%, 10%, 1% and 0.1% of the rows (seeded random
//! subsets), recall@k and p50/p99 latency of the planned filtered search, of the filtered graph
//! walk (widened and not) and of the exact scan of the allowed rows, and the plan chosen.
//! Flags: --source --n --dim --queries --k --ef --m --ef-construction --threads
//! --selectivities 0.5,0.1,0.01,0.001 --seed --work DIR --json

use safeauto_bench::ann::{self as bench, FilterOptions};
use safeauto_datagen::vectors::{Clusters, ClustersConfig, LowRank};
use safeauto_index::{build, Index, IndexParams};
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
    let mut opts = FilterOptions::default();
    let mut params = IndexParams::default();
    let (mut work, mut json) = (PathBuf::from("target/bench-filter"), false);
    while let Some(flag) = a.next() {
        let mut val = || a.next().ok_or_else(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--source" => source = val()?,
            "--n" => n = val()?.parse()?,
            "--dim" => dim = val()?.parse()?,
            "--queries" => nq = val()?.parse()?,
            "--k" => opts.k = val()?.parse()?,
            "--ef" => opts.ef = val()?.parse()?,
            "--m" => params.m = val()?.parse()?,
            "--ef-construction" => params.ef_construction = val()?.parse()?,
            "--threads" => params.threads = val()?.parse()?,
            "--selectivities" => {
                opts.selectivities = val()?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?
            }
            "--seed" => seed = val()?.parse()?,
            "--work" => work = PathBuf::from(val()?),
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
    std::fs::create_dir_all(&work)?;
    let path = work.join("filter.sai");
    let ids: Vec<String> = (0..n).map(|i| i.to_string()).collect();
    eprintln!("building {n} x {dim} ({source})");
    build(&path, &vectors, dim, &ids, &params, &mut |_| {})?;
    let idx = Index::open_verified(&path)?;
    let report = bench::filter(&idx, &queries, &opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "{} x {} ({source}), {} queries, recall@{} at ef {}",
        report.n, report.dim, report.queries, report.k, report.ef
    );
    println!(
        "{:>8} {:>7} {:>16} {:>22} {:>22} {:>22} {:>14}",
        "keep",
        "rows",
        "plan",
        "planned rec/p50/p99",
        "graph rec/p50/p99",
        "unwidened rec/p50",
        "exact p50/p99"
    );
    for p in &report.points {
        println!(
            "{:>8} {:>7} {:>16} {:>6.3} {:>7.0} {:>7.0} {:>6.3} {:>7.0} {:>7.0} {:>10.3} {:>10.0} {:>6.0} {:>7.0}",
            p.selectivity,
            p.allowed,
            format!("{:?}", p.plan),
            p.planned.recall,
            p.planned.p50_us,
            p.planned.p99_us,
            p.graph.recall,
            p.graph.p50_us,
            p.graph.p99_us,
            p.graph_unwidened.recall,
            p.graph_unwidened.p50_us,
            p.exact.p50_us,
            p.exact.p99_us
        );
    }
    Ok(())
}
