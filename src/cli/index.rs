//! `build-index`, and its flags (which `bench recall` takes too).

use clap::Args;
use safeauto_index::{IndexParams, Quantization};
use serde_json::json;

use safeauto_collection::IndexOutcome;

use super::{emit, CliError, DataDir, JsonFlag, Progress};
use crate::api::index::quantization;

#[derive(Args, Debug, Clone)]
pub struct IndexArgs {
    /// HNSW links per node (level 0 keeps 2m).
    #[arg(long, default_value_t = 16)]
    pub m: usize,
    /// HNSW candidate list size while building (higher: better graph, slower build).
    #[arg(long, default_value_t = 200)]
    pub ef_construction: usize,
    /// Build threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Compressed copy of the vectors: `i8` (construction and graph walks score it, results are
    /// re-scored with f32), `f16` (for quantised scans only) or `none`.
    #[arg(long, default_value = "i8", value_parser = ["none", "f16", "i8"])]
    pub quantization: String,
}

impl IndexArgs {
    pub fn params(&self) -> IndexParams {
        IndexParams {
            m: self.m,
            ef_construction: self.ef_construction,
            threads: self.threads,
            quantization: quantization(&self.quantization).unwrap_or(Quantization::None),
            ..IndexParams::default()
        }
    }
}

pub fn build_index(
    data: &DataDir,
    collection: &str,
    args: &IndexArgs,
    json: &JsonFlag,
) -> Result<(), CliError> {
    let svc = crate::data::open(&data.data)?;
    let coll = svc.backend(collection)?;
    let bar = Progress::new(coll.count()? as u64, "build-index");
    let outcome = coll.build_index(&args.params(), &mut |p| {
        bar.message(format!("{:?}", p.phase).to_lowercase());
        bar.set(p.done as u64);
    })?;
    bar.finish();
    let summary = match outcome {
        IndexOutcome::Embedded(s) => s,
        IndexOutcome::Milvus(m) => {
            emit(json.json, &json!(m), || {
                format!(
                    "milvus index of {collection:?} ({}): {} rows x {} dims ({}), HNSW m={} ef_construction={} in {:.1} s{}",
                    m.generation,
                    m.rows,
                    m.dim,
                    m.embedder,
                    m.m,
                    m.ef_construction,
                    m.seconds,
                    if m.reembedded { "; statistics had drifted: re-embedded into a new generation" } else { "" }
                )
            });
            return Ok(());
        }
    };
    emit(json.json, &json!(summary), || {
        format!(
            "built index generation {} of {collection:?}: {} rows x {} dims ({}), HNSW m={} ef_construction={} in {:.1} s; {} unreachable points repaired",
            summary.generation,
            summary.rows,
            summary.dim,
            summary.embedder,
            args.m,
            args.ef_construction,
            summary.report.build_seconds,
            summary.report.unreachable_repaired,
        )
    });
    Ok(())
}
