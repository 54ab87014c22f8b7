//! `bench recall`: ANN recall@k against exact answers, QPS and latency over a beam sweep, build
//! time, index size and open time; the peers (hnswlib, FAISS) on the same vectors in the same run.

use std::path::{Path, PathBuf};

use clap::Args;
use serde_json::json;

use safeauto_collection::embedder::{Baseline, EmbedInput, Embedder};
use safeauto_datagen::experiences::{Rng, Synth, SynthConfig, SynthRow};
use safeauto_datagen::vectors::{Clusters, ClustersConfig, LowRank};
use safeauto_index::IndexParams;
use safeauto_storage::experience::predicate_bits;
use safeauto_storage::Schema;

use crate::ann;
use crate::common::MilvusArgs;
use crate::error::BenchError;
use crate::output::{emit, Progress};

/// The index-build flags (`--m`, `--ef-construction`, ...) `bench recall` builds with: the
/// binary's `build-index` ones, so the two commands take the same flags.
pub trait IndexFlags: clap::Args + clap::FromArgMatches + std::fmt::Debug {
    fn params(&self) -> IndexParams;
}

#[derive(Args, Debug)]
pub struct RecallArgs<I: IndexFlags> {
    /// Where the vectors come from: `synth` (BDD-X-shaped experiences with video, baseline
    /// unified embedding, random projection to --dim), `lowrank` (a seeded low-rank Gaussian),
    /// `clusters` (1,000 overlapping anisotropic Gaussian clusters, a hard set) or `file`
    /// (--vectors).
    #[arg(long, default_value = "synth", value_parser = ["synth", "lowrank", "clusters", "file"])]
    source: String,
    /// Vectors indexed.
    #[arg(long, default_value_t = 100_000)]
    n: usize,
    /// Vector dimension (for `synth` and `lowrank`; a file's is given here too).
    #[arg(long, default_value_t = 128)]
    dim: usize,
    /// Raw little-endian f32 vectors (n x dim) for --source file.
    #[arg(long)]
    vectors: Option<PathBuf>,
    /// Queries measured (held out of the index).
    #[arg(long, default_value_t = 1000)]
    queries: usize,
    /// Neighbours per query (recall@k).
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Search list sizes to measure at, comma-separated (one recall/QPS point each).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "16,24,32,48,64,96,128,192,256"
    )]
    ef: Vec<usize>,
    #[command(flatten)]
    index: I,
    /// Rebuild the index while this many threads query the first build (a server rebuilding
    /// while it serves); the peers get the same load. 0: no rebuild.
    #[arg(long, default_value_t = 0)]
    load_threads: usize,
    /// Beam width of the load's queries.
    #[arg(long, default_value_t = 64)]
    load_ef: usize,
    /// Peer libraries to leave out (`faiss`, `hnswlib`), comma-separated.
    #[arg(long, value_delimiter = ',')]
    skip_peers: Vec<String>,
    /// A Python with hnswlib and faiss-cpu: runs the peers on the same data in the same run
    /// (see benches/peers/README.md).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Work directory for the index and the peers' input files.
    #[arg(long, default_value = "target/bench-recall")]
    work: PathBuf,
    /// Write the recall-vs-QPS plot (SVG) here.
    #[arg(long, default_value = "target/bench-recall/recall-qps.svg")]
    plot: PathBuf,
    /// Write the JSON report here too.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Seed of the data and the queries.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// With --backend milvus: BDD-X-shaped experiences without the 1024-d video.
    #[arg(long)]
    no_video: bool,
    #[command(flatten)]
    milvus: MilvusArgs,
    /// Print the machine-readable report (JSON) instead of the human one.
    #[arg(long)]
    json: bool,
}

fn normalize(v: &mut [f32], dim: usize) {
    for row in v.chunks_exact_mut(dim) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|x| *x /= n);
    }
}

/// Synthetic experiences -> baseline unified embeddings -> a seeded Gaussian projection to `dim`
/// (the trained projector's output size), unit rows.
fn synth_vectors(n: usize, dim: usize, seed: u64) -> Result<Vec<f32>, BenchError> {
    let schema = Schema::builtin("bddx")?;
    let gen = |n: usize, s: u64| {
        Synth::new(SynthConfig {
            n,
            seed: s,
            video: true,
            id_prefix: "r".into(),
        })
    };
    let to_inputs = |rows: &[SynthRow]| -> Vec<(Vec<f32>, Vec<f32>, Vec<u64>)> {
        rows.iter()
            .map(|r| {
                let names: Vec<String> = r.predicates.iter().map(|p| p.to_string()).collect();
                let bits = predicate_bits(&names, "predicates", &schema).unwrap_or_default();
                (r.control.clone(), r.video.clone().unwrap_or_default(), bits)
            })
            .collect()
    };
    // Schema modality order is BTreeMap order: control, video.
    let embed = |b: &Baseline, rows: &[(Vec<f32>, Vec<f32>, Vec<u64>)], out: &mut Vec<f32>| {
        let vecs: Vec<[Option<&[f32]>; 2]> = rows
            .iter()
            .map(|r| [Some(&r.0[..]), Some(&r.1[..])])
            .collect();
        let inputs: Vec<EmbedInput> = vecs
            .iter()
            .zip(rows)
            .map(|(v, r)| EmbedInput {
                vectors: v,
                predicates: Some(&r.2),
            })
            .collect();
        b.embed_into(&inputs, out)
    };
    let fit_rows: Vec<_> = gen(n.min(20_000), seed).collect();
    let fit_in = to_inputs(&fit_rows);
    let vecs: Vec<[Option<&[f32]>; 2]> = fit_in
        .iter()
        .map(|r| [Some(&r.0[..]), Some(&r.1[..])])
        .collect();
    let inputs: Vec<EmbedInput> = vecs
        .iter()
        .zip(&fit_in)
        .map(|(v, r)| EmbedInput {
            vectors: v,
            predicates: Some(&r.2),
        })
        .collect();
    let baseline = Baseline::fit(&schema, &inputs);
    let d0 = baseline.dim();
    let mut rng = Rng::new(seed ^ 0xA11CE);
    let proj: Vec<f32> = (0..d0 * dim).map(|_| rng.normal() as f32).collect();
    let bar = Progress::new(n as u64, "synth vectors");
    let mut out = Vec::with_capacity(n * dim);
    let mut it = gen(n, seed).peekable();
    let mut chunk = Vec::new();
    let mut unified = Vec::new();
    while it.peek().is_some() {
        chunk.clear();
        chunk.extend(it.by_ref().take(10_000));
        unified.clear();
        embed(&baseline, &to_inputs(&chunk), &mut unified)
            .map_err(|e| BenchError::Other(e.to_string()))?;
        for u in unified.chunks_exact(d0) {
            let start = out.len();
            out.resize(start + dim, 0.0);
            for (j, &x) in u.iter().enumerate() {
                if x != 0.0 {
                    let p = &proj[j * dim..(j + 1) * dim];
                    for (o, w) in out[start..].iter_mut().zip(p) {
                        *o += x * w;
                    }
                }
            }
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish();
    normalize(&mut out, dim);
    Ok(out)
}

fn read_f32(path: &Path) -> Result<Vec<f32>, BenchError> {
    let bytes = std::fs::read(path).map_err(|e| BenchError::io(path, e))?;
    if bytes.len() % 4 != 0 {
        return Err(BenchError::Input(format!(
            "{}: length is not a multiple of 4",
            path.display()
        )));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

pub fn run<I: IndexFlags>(
    h: &dyn crate::harness::Harness,
    a: RecallArgs<I>,
) -> Result<(), BenchError> {
    if a.milvus.wanted() {
        return crate::milvus::recall(
            h,
            &a.milvus,
            crate::milvus::RecallPlan {
                n: a.n,
                queries: a.queries,
                k: a.k,
                ef: &a.ef,
                index: a.index.params(),
                seed: a.seed,
                video: !a.no_video,
                json: a.json,
                report: a.report.as_deref(),
            },
        );
    }
    let total = a.n + a.queries;
    let mut all = match a.source.as_str() {
        "synth" => synth_vectors(total, a.dim, a.seed)?,
        "lowrank" => LowRank::new(a.dim, 32, 0.5, a.seed).sample(total, a.seed + 1),
        "clusters" => {
            Clusters::new(ClustersConfig::overlapping(a.dim), a.seed).sample(total, a.seed + 1)
        }
        _ => {
            let p = a
                .vectors
                .as_ref()
                .ok_or_else(|| BenchError::Input("--source file needs --vectors FILE".into()))?;
            let mut v = read_f32(p)?;
            normalize(&mut v, a.dim);
            v
        }
    };
    if all.len() < a.dim * (a.queries + 1) || all.len() % a.dim != 0 {
        return Err(BenchError::Input(format!(
            "{} floats do not hold {} queries of dim {}",
            all.len(),
            a.queries,
            a.dim
        )));
    }
    // The last rows are the queries (held out of the index).
    let queries = all.split_off(all.len() - a.queries * a.dim);
    std::fs::create_dir_all(&a.work).map_err(|e| BenchError::io(&a.work, e))?;
    let opts = ann::RecallOptions {
        k: a.k,
        ef_sweep: a.ef.clone(),
        work_dir: a.work.clone(),
        python: a.python.clone(),
        peer_script: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../benches/peers/ann_peers.py"),
        load_threads: a.load_threads,
        load_ef: a.load_ef,
        skip_peers: a.skip_peers.clone(),
    };
    let n = all.len() / a.dim;
    let bar = Progress::new(n as u64, "build");
    let report = ann::recall(&all, &queries, a.dim, &a.index.params(), &opts, &mut |p| {
        bar.set(p.done as u64)
    })
    .map_err(|e| BenchError::Other(e.to_string()))?;
    bar.finish();
    if let Some(dir) = a.plot.parent() {
        std::fs::create_dir_all(dir).map_err(|e| BenchError::io(dir, e))?;
    }
    ann::plot::plot_recall_qps(&report, &a.plot).map_err(|e| BenchError::Other(e.to_string()))?;
    let v = json!({"source": a.source, "plot": a.plot, "report": report});
    if let Some(p) = &a.report {
        std::fs::write(p, serde_json::to_vec_pretty(&v).unwrap_or_default())
            .map_err(|e| BenchError::io(p, e))?;
    }
    emit(a.json, &v, || {
        let mut s = format!(
            "{} vectors x {} ({}), {} queries, recall@{}; build {:.1} s, index {:.1} MB, open {:.2} ms\n  ef   recall     QPS   p50 us   p99 us\n",
            report.n, report.dim, a.source, report.queries, report.k, report.build.build_seconds, report.index_bytes as f64 / 1e6, report.open_ms
        );
        for p in &report.sweep {
            s.push_str(&format!(
                "{:>4} {:>8.4} {:>7.0} {:>8.1} {:>8.1}\n",
                p.ef, p.recall, p.qps, p.p50_us, p.p99_us
            ));
        }
        s.push_str(&format!(
            "exact scan: {:.2} ms/query = {:.2}x the bandwidth bound ({:.1} GB/s); GEMM batch {:.3} ms/query\n",
            report.exact.single_ms, report.exact.ratio_to_bound, report.exact.bandwidth_gb_s, report.exact.batch_ms_per_query
        ));
        for r in &report.ratios {
            s.push_str(&format!(
                "vs {} at recall {:.2}: ours {:?} QPS, peer {:?} QPS, ratio {:?}\n",
                r.peer,
                r.target_recall,
                r.ours_qps.map(|x| x.round()),
                r.peer_qps.map(|x| x.round()),
                r.ratio.map(|x| (x * 100.0).round() / 100.0)
            ));
        }
        if let Some(l) = &report.loaded_build {
            s.push_str(&format!(
                "build under {} query threads: {:.1} s ({:.2}x the quiet build), load {:.0} QPS\n",
                l.load.threads, l.build_seconds, l.slowdown, l.load.qps
            ));
        }
        for b in &report.build_ratios {
            s.push_str(&format!(
                "build speed vs {}: quiet {:?}, under load {:?}\n",
                b.peer,
                b.speedup.map(|x| (x * 100.0).round() / 100.0),
                b.loaded_speedup.map(|x| (x * 100.0).round() / 100.0)
            ));
        }
        if let Some(q) = &report.quantized {
            s.push_str(&format!(
                "{:?} scan {:.2} ms vs f32 {:.2} ms ({:.2}x), recall@{} after re-scoring {:.4}\n",
                q.quantization, q.quant_best_ms, q.f32_best_ms, q.speedup, report.k, q.recall
            ));
        }
        s.push_str(&format!("plot: {}", a.plot.display()));
        s
    });
    Ok(())
}
