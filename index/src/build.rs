//! `build`: validate input, construct the HNSW graph, repair orphans, write one index file.

use crate::error::IndexError;
use crate::format::{self, bytes_of, Kind};
use crate::graph::build::{self as gbuild, BuildCfg};
use crate::graph::layout;
use crate::params::{IndexMeta, IndexParams, Quantization};
use crate::quant;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Build phase, for progress bars.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Insert,
    Repair,
    Write,
}

/// Progress callback payload: `done` of `total` units of `phase`.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct BuildProgress {
    pub phase: Phase,
    pub done: usize,
    pub total: usize,
}

/// Bytes of one file section.
#[derive(Debug, Clone, Serialize)]
pub struct SectionSize {
    pub name: String,
    pub bytes: u64,
}

/// What a build did.
#[derive(Debug, Clone, Serialize)]
pub struct BuildReport {
    pub path: PathBuf,
    pub count: usize,
    pub dim: usize,
    pub params: IndexParams,
    pub build_seconds: f64,
    pub insert_seconds: f64,
    pub repair_seconds: f64,
    pub write_seconds: f64,
    /// Points unreachable from the entry point after construction, linked by the repair pass.
    pub unreachable_repaired: usize,
    pub level0_edges: u64,
    pub max_level: usize,
    pub file_bytes: u64,
    pub sections: Vec<SectionSize>,
}

/// Rows must be L2-normalised: cosine is computed as a plain dot product.
const NORM_TOLERANCE: f32 = 1e-3;

fn validate(
    vectors: &[f32],
    dim: usize,
    ids: &[String],
    p: &IndexParams,
) -> Result<usize, IndexError> {
    if dim == 0 {
        return Err(IndexError::invalid("dim", "must be > 0"));
    }
    if !vectors.len().is_multiple_of(dim) {
        return Err(IndexError::invalid(
            "vectors",
            format!("length {} is not a multiple of dim {dim}", vectors.len()),
        ));
    }
    let n = vectors.len() / dim;
    if n == 0 || n >= u32::MAX as usize {
        return Err(IndexError::invalid(
            "vectors",
            format!("{n} rows (need 1..2^32-1)"),
        ));
    }
    if ids.len() != n {
        return Err(IndexError::invalid(
            "ids",
            format!("{} ids for {n} rows", ids.len()),
        ));
    }
    if !(2..=64).contains(&p.m) {
        return Err(IndexError::invalid("m", format!("{} not in 2..=64", p.m)));
    }
    if p.ef_construction == 0 {
        return Err(IndexError::invalid("ef_construction", "must be > 0"));
    }
    for (r, row) in vectors.chunks_exact(dim).enumerate() {
        let norm2: f32 = row.iter().map(|x| x * x).sum();
        if !norm2.is_finite() || (norm2.sqrt() - 1.0).abs() > NORM_TOLERANCE {
            return Err(IndexError::invalid(
                "vectors",
                format!(
                    "row {r} has norm {} (rows must be L2-normalised)",
                    norm2.sqrt()
                ),
            ));
        }
    }
    Ok(n)
}

/// Sorted id table; rejects duplicates (row_of must be a function).
/// (offsets, UTF-8 blob, rows sorted by id).
type IdTables = (Vec<u64>, Vec<u8>, Vec<u32>);

fn id_sections(ids: &[String]) -> Result<IdTables, IndexError> {
    let mut off = Vec::with_capacity(ids.len() + 1);
    let mut blob = Vec::new();
    off.push(0u64);
    for id in ids {
        blob.extend_from_slice(id.as_bytes());
        off.push(blob.len() as u64);
    }
    let mut sorted: Vec<u32> = (0..ids.len() as u32).collect();
    sorted.sort_unstable_by(|&a, &b| ids[a as usize].cmp(&ids[b as usize]));
    if let Some(w) = sorted
        .windows(2)
        .find(|w| ids[w[0] as usize] == ids[w[1] as usize])
    {
        return Err(IndexError::invalid(
            "ids",
            format!(
                "duplicate id {:?} (rows {} and {})",
                ids[w[0] as usize], w[0], w[1]
            ),
        ));
    }
    Ok((off, blob, sorted))
}

/// Builds an index over `vectors` (n x `dim`, row-major, unit rows) with external `ids` and
/// writes it atomically to the file `out` (temp file + fsync + rename). `progress` is called
/// from the calling thread about every 100 ms during insertion and at each phase change.
pub fn build(
    out: &Path,
    vectors: &[f32],
    dim: usize,
    ids: &[String],
    params: &IndexParams,
    progress: &mut dyn FnMut(BuildProgress),
) -> Result<BuildReport, IndexError> {
    let t0 = Instant::now();
    let n = validate(vectors, dim, ids, params)?;
    let (id_off, id_blob, id_sorted) = id_sections(ids)?;
    let cfg = BuildCfg {
        m: params.m,
        ef_construction: params.ef_construction,
        seed: params.seed,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(params.threads)
        .build()
        .map_err(|e| IndexError::invalid("threads", e.to_string()))?;
    // The i8 codes exist before the graph: construction scores with them.
    let (i8_codes, i8_scales, f16_bits) = match params.quantization {
        Quantization::None => (Vec::new(), Vec::new(), Vec::new()),
        Quantization::I8 => {
            let (c, s) = quant::encode_i8(vectors, dim);
            (c, s, Vec::new())
        }
        Quantization::F16 => (Vec::new(), Vec::new(), quant::encode_f16(vectors)),
    };
    let codes =
        (params.quantization == Quantization::I8).then_some((&i8_codes[..], &i8_scales[..]));
    let done = AtomicUsize::new(0);
    let finished = AtomicBool::new(false);
    let threads = pool.current_num_threads();
    let mut graph = std::thread::scope(|s| {
        let worker = s.spawn(|| {
            let g = pool.install(|| gbuild::build(vectors, dim, codes, &cfg, threads, &done));
            finished.store(true, Ordering::Release);
            g
        });
        while !finished.load(Ordering::Acquire) {
            progress(BuildProgress {
                phase: Phase::Insert,
                done: done.load(Ordering::Relaxed),
                total: n,
            });
            std::thread::sleep(Duration::from_millis(100));
        }
        worker.join()
    })
    .map_err(|_| IndexError::invalid("vectors", "graph construction thread panicked"))?;
    let insert_seconds = t0.elapsed().as_secs_f64();
    progress(BuildProgress {
        phase: Phase::Repair,
        done: 0,
        total: n,
    });
    let t1 = Instant::now();
    let repaired = gbuild::repair(
        &mut graph,
        vectors,
        dim,
        params.ef_construction,
        2 * params.m,
    );
    if repaired > 0 {
        tracing::info!(repaired, "linked unreachable points");
    }
    let repair_seconds = t1.elapsed().as_secs_f64();
    progress(BuildProgress {
        phase: Phase::Write,
        done: 0,
        total: 1,
    });
    let t2 = Instant::now();
    let flat = layout::flatten(&graph.links);
    drop(graph.links);
    let mut meta = IndexMeta {
        format_version: format::VERSION,
        dim,
        metric: "cosine".into(),
        count: n,
        params: params.clone(),
        entry_point: graph.entry,
        max_level: graph.max_level,
        level0_edges: flat.l0_edges,
        unreachable_repaired: repaired,
        build_seconds: 0.0,
        created_unix_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    };
    meta.build_seconds = t0.elapsed().as_secs_f64();
    let meta_json =
        serde_json::to_vec(&meta).map_err(|e| IndexError::invalid("meta", e.to_string()))?;
    let mut sections: Vec<(Kind, &[u8])> = vec![
        (Kind::Meta, &meta_json),
        (Kind::Vectors, bytes_of(vectors)),
        (Kind::IdOffsets, bytes_of(&id_off)),
        (Kind::IdBlob, &id_blob),
        (Kind::IdSorted, bytes_of(&id_sorted)),
        (Kind::L0Blocks, bytes_of(&flat.l0)),
        (Kind::UpperPtr, bytes_of(&flat.up_ptr)),
        (Kind::UpperOffsets, bytes_of(&flat.up_off)),
        (Kind::UpperAdjacency, bytes_of(&flat.up_adj)),
    ];
    match params.quantization {
        Quantization::None => {}
        Quantization::I8 => {
            sections.push((Kind::QuantI8, bytes_of(&i8_codes)));
            sections.push((Kind::QuantI8Scale, bytes_of(&i8_scales)));
        }
        Quantization::F16 => sections.push((Kind::QuantF16, bytes_of(&f16_bits))),
    }
    let file_bytes = format::write_file(out, &sections)?;
    let write_seconds = t2.elapsed().as_secs_f64();
    tracing::info!(
        path = %out.display(),
        count = n,
        insert_seconds,
        repair_seconds,
        write_seconds,
        repaired,
        file_bytes,
        "index built"
    );
    progress(BuildProgress {
        phase: Phase::Write,
        done: 1,
        total: 1,
    });
    Ok(BuildReport {
        path: out.to_path_buf(),
        count: n,
        dim,
        params: params.clone(),
        build_seconds: t0.elapsed().as_secs_f64(),
        insert_seconds,
        repair_seconds,
        write_seconds,
        unreachable_repaired: repaired,
        level0_edges: meta.level0_edges,
        max_level: meta.max_level,
        file_bytes,
        sections: sections
            .iter()
            .map(|(k, b)| SectionSize {
                name: k.name().to_string(),
                bytes: b.len() as u64,
            })
            .collect(),
    })
}
