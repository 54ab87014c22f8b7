//! An opened, memory-mapped index generation and the query planner over it.
//!
//! # What `open` promises
//! [`Index::open`] is O(1) in the number of points: it maps the file, checks magic, version, the
//! section table's CRC, that every section lies inside the file, is aligned and has exactly the
//! size META implies, and the META section's CRC. A torn or truncated file is therefore rejected
//! on open. The CRCs of the big sections (vectors, ids, graph) are checked by [`Index::verify`]
//! (a sequential read at memory/disk bandwidth), which the service must run before first use;
//! [`Index::open_verified`] does both. Searching an unverified, corrupt file never panics (every
//! graph id and offset is bounds-checked) but may return poor results: that is why `verify` exists.

use crate::error::IndexError;
use crate::filter::RowFilter;
use crate::format::{self, Kind, Section, KINDS};
use crate::graph::layout::FlatGraph;
use crate::graph::search::{knn, F32Query, I8Query, Space};
use crate::params::{IndexMeta, Quantization};
use crate::quant::{self, QuantView};
use crate::topk::Hit;
use memmap2::Mmap;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// How [`Index::search`] will answer a query.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Plan {
    /// HNSW traversal with beam width `ef` (filter applied during traversal).
    Graph { ef: usize },
    /// Exact scan of the allowed rows: the filter is so selective that a scan is cheaper and a
    /// filtered graph walk would lose recall.
    ExactFiltered,
    /// Nothing can match.
    Empty,
}

/// Distances a graph walk computes per unit of beam width (measured: about 2m / 2 fresh neighbours
/// per expansion at m 16, one expansion per beam slot and a bit; see [`Index::plan`]).
const GRAPH_DISTANCES_PER_EF: f64 = 24.0;

/// Cost of one row of a dense (whole-matrix) filtered scan relative to one random-access distance:
/// the scan streams rows at memory bandwidth.
const DENSE_SCAN_COST: f64 = 0.25;

/// A read-only index generation backed by one mmap'ed file.
pub struct Index {
    path: PathBuf,
    map: Mmap,
    meta: IndexMeta,
    sections: [Option<Section>; KINDS],
    verified: AtomicBool,
}

impl std::fmt::Debug for Index {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Index")
            .field("path", &self.path)
            .field("count", &self.meta.count)
            .field("dim", &self.meta.dim)
            .finish()
    }
}

/// A plain-number element type we view mmap'ed bytes as.
trait Pod: Copy {}
impl Pod for f32 {}
impl Pod for u32 {}
impl Pod for u64 {}
impl Pod for u16 {}
impl Pod for i8 {}

impl Index {
    /// Maps and structurally checks `path` (O(1) in the number of points; see the module docs).
    pub fn open(path: impl AsRef<Path>) -> Result<Index, IndexError> {
        let path = path.as_ref().to_path_buf();
        let file = std::fs::File::open(&path).map_err(|e| IndexError::io(&path, e))?;
        // SAFETY: generations are immutable once published (written to a temp name, renamed, never
        // modified in place), so the mapped bytes do not change under us.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| IndexError::io(&path, e))?;
        let sections = format::parse_table(&path, &map)?;
        let corrupt = |kind: Kind, detail: String| IndexError::Corrupt {
            path: path.clone(),
            section: kind.name(),
            detail,
        };
        let meta_s = sections[Kind::Meta as usize]
            .ok_or_else(|| corrupt(Kind::Meta, "section missing".into()))?;
        let meta_bytes = &map[meta_s.offset as usize..(meta_s.offset + meta_s.len) as usize];
        let computed = crc32fast::hash(meta_bytes);
        if computed != meta_s.crc {
            return Err(IndexError::Checksum {
                path,
                section: Kind::Meta.name(),
                stored: meta_s.crc,
                computed,
            });
        }
        let meta: IndexMeta = serde_json::from_slice(meta_bytes)
            .map_err(|e| corrupt(Kind::Meta, format!("bad JSON: {e}")))?;
        let idx = Index {
            path: path.clone(),
            map,
            meta,
            sections,
            verified: AtomicBool::new(false),
        };
        idx.check_sizes()?;
        tracing::debug!(path = %idx.path.display(), count = idx.meta.count, "opened index");
        Ok(idx)
    }

    /// [`Index::open`] followed by [`Index::verify`].
    pub fn open_verified(path: impl AsRef<Path>) -> Result<Index, IndexError> {
        let idx = Index::open(path)?;
        idx.verify()?;
        Ok(idx)
    }

    fn check_sizes(&self) -> Result<(), IndexError> {
        let (n, dim) = (self.meta.count as u64, self.meta.dim as u64);
        let corrupt = |kind: Kind, detail: String| IndexError::Corrupt {
            path: self.path.clone(),
            section: kind.name(),
            detail,
        };
        if dim == 0 || n > u32::MAX as u64 {
            return Err(corrupt(Kind::Meta, format!("dim {dim}, count {n}")));
        }
        let exact: [(Kind, Option<u64>); 8] = [
            (Kind::Vectors, Some(n * dim * 4)),
            (Kind::IdOffsets, Some((n + 1) * 8)),
            (Kind::IdBlob, None),
            (Kind::IdSorted, Some(n * 4)),
            (Kind::L0Blocks, None),
            (Kind::UpperPtr, Some(n * 4)),
            (Kind::UpperOffsets, None),
            (Kind::UpperAdjacency, None),
        ];
        for (kind, want) in exact {
            let s = self.sections[kind as usize]
                .ok_or_else(|| corrupt(kind, "section missing".into()))?;
            if let Some(w) = want {
                if s.len != w {
                    return Err(corrupt(kind, format!("length {} != expected {w}", s.len)));
                }
            }
        }
        let l0 = self.sections[Kind::L0Blocks as usize].map_or(0, |s| s.len);
        if n > 0 && (l0 == 0 || !l0.is_multiple_of(4 * n)) {
            return Err(corrupt(
                Kind::L0Blocks,
                format!("length {l0} is not a positive multiple of 4 x {n} nodes"),
            ));
        }
        for (kind, unit) in [(Kind::UpperOffsets, 8), (Kind::UpperAdjacency, 4)] {
            let len = self.sections[kind as usize].map_or(0, |s| s.len);
            if !len.is_multiple_of(unit) {
                return Err(corrupt(
                    kind,
                    format!("length {len} not a multiple of {unit}"),
                ));
            }
        }
        let quant: &[(Kind, u64)] = match self.meta.params.quantization {
            Quantization::None => &[],
            Quantization::I8 => &[(Kind::QuantI8, n * dim), (Kind::QuantI8Scale, n * 4)],
            Quantization::F16 => &[(Kind::QuantF16, n * dim * 2)],
        };
        for &(kind, w) in quant {
            match self.sections[kind as usize] {
                Some(s) if s.len == w => {}
                Some(s) => return Err(corrupt(kind, format!("length {} != expected {w}", s.len))),
                None => return Err(corrupt(kind, "section missing".into())),
            }
        }
        if n > 0 && self.meta.entry_point as u64 >= n {
            return Err(corrupt(
                Kind::Meta,
                format!("entry point {} >= count {n}", self.meta.entry_point),
            ));
        }
        let last_id = self
            .view::<u64>(Kind::IdOffsets)
            .last()
            .copied()
            .unwrap_or(0);
        if last_id > self.sections[Kind::IdBlob as usize].map_or(0, |s| s.len) {
            return Err(corrupt(
                Kind::IdOffsets,
                format!("last offset {last_id} beyond id blob"),
            ));
        }
        Ok(())
    }

    /// CRC-32 of every section against the table; marks the index verified.
    pub fn verify(&self) -> Result<(), IndexError> {
        for kind in Kind::ALL {
            if let Some(s) = self.sections[kind as usize] {
                let computed = crc32fast::hash(self.bytes(s));
                if computed != s.crc {
                    return Err(IndexError::Checksum {
                        path: self.path.clone(),
                        section: kind.name(),
                        stored: s.crc,
                        computed,
                    });
                }
            }
        }
        self.verified.store(true, Ordering::Release);
        Ok(())
    }

    /// Whether [`Index::verify`] has succeeded on this handle.
    pub fn is_verified(&self) -> bool {
        self.verified.load(Ordering::Acquire)
    }

    /// Asks the kernel to read the whole file ahead (first queries then avoid page faults).
    pub fn prefault(&self) {
        // Advisory only: a failure just means no read-ahead.
        let _ = self.map.advise(memmap2::Advice::WillNeed);
    }

    fn bytes(&self, s: Section) -> &[u8] {
        &self.map[s.offset as usize..(s.offset + s.len) as usize]
    }

    fn view<T: Pod>(&self, kind: Kind) -> &[T] {
        let Some(s) = self.sections[kind as usize] else {
            return &[];
        };
        // SAFETY: T is a plain number type (any bit pattern valid); offsets are 64-aligned within a
        // page-aligned mapping (checked by parse_table) so the prefix is empty; lengths were checked.
        let (pre, mid, _) = unsafe { self.bytes(s).align_to::<T>() };
        if pre.is_empty() {
            mid
        } else {
            &[]
        }
    }

    /// The f32 matrix (count x dim, row-major, unit rows).
    pub fn vectors(&self) -> &[f32] {
        self.view(Kind::Vectors)
    }

    /// Vector of `row`, if it exists.
    pub fn vector(&self, row: u32) -> Option<&[f32]> {
        let d = self.meta.dim;
        self.vectors().get(row as usize * d..(row as usize + 1) * d)
    }

    fn graph(&self) -> FlatGraph<'_> {
        let l0 = self.view(Kind::L0Blocks);
        FlatGraph {
            // Checked at open: a positive multiple of the node count.
            stride: l0.len() / self.meta.count.max(1),
            l0,
            up_ptr: self.view(Kind::UpperPtr),
            up_off: self.view(Kind::UpperOffsets),
            up_adj: self.view(Kind::UpperAdjacency),
        }
    }

    fn space(&self) -> Space<'_> {
        Space {
            data: self.vectors(),
            dim: self.meta.dim,
            n: self.meta.count,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.meta.count
    }

    /// True when the index holds no points.
    pub fn is_empty(&self) -> bool {
        self.meta.count == 0
    }

    pub fn dim(&self) -> usize {
        self.meta.dim
    }

    /// File metadata: format version, dim, metric, counts, build parameters, creation time.
    pub fn meta(&self) -> &IndexMeta {
        &self.meta
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the index file in bytes.
    pub fn file_bytes(&self) -> u64 {
        self.map.len() as u64
    }

    /// External id of `row` (`None` if out of range or not valid UTF-8 in a corrupt file).
    pub fn id(&self, row: u32) -> Option<&str> {
        let off = self.view::<u64>(Kind::IdOffsets);
        let (a, b) = (*off.get(row as usize)?, *off.get(row as usize + 1)?);
        let blob = self.sections[Kind::IdBlob as usize].map(|s| self.bytes(s))?;
        std::str::from_utf8(blob.get(a as usize..b as usize)?).ok()
    }

    /// Row of an external id: binary search over the id-sorted row table, O(log n).
    pub fn row_of(&self, id: &str) -> Option<u32> {
        let sorted = self.view::<u32>(Kind::IdSorted);
        let i = sorted
            .binary_search_by(|&r| self.id(r).unwrap_or("").cmp(id))
            .ok()?;
        sorted.get(i).copied()
    }

    fn check_query(&self, q: &[f32], nq: usize) -> Result<(), IndexError> {
        if q.len() != nq * self.meta.dim {
            return Err(IndexError::invalid(
                "query",
                format!("length {} != {nq} x index dim {}", q.len(), self.meta.dim),
            ));
        }
        Ok(())
    }

    /// Beam width of a filtered graph walk asked for `ef`: the walk only keeps allowed rows, so a
    /// filter keeping a fraction `s` of the rows sees about `s * ef` allowed rows among the `ef`
    /// best it would otherwise hold; widening by `1 / sqrt(s)` (capped at `n`) keeps recall up
    /// without the `1 / s` cost of a full widening (measured by safeauto-bench's `ann::filter`).
    pub fn filtered_ef(&self, k: usize, ef: usize, filter: Option<&RowFilter>) -> usize {
        let n = self.meta.count.max(1);
        let ef = ef.max(k).max(1);
        match filter {
            None => ef,
            Some(f) => {
                let s = (f.count().min(n) as f64 / n as f64).max(1.0 / n as f64);
                ((ef as f64 / s.sqrt()).ceil() as usize).clamp(ef, n.max(ef))
            }
        }
    }

    /// The plan [`Index::search`] uses for this filter and `ef`. A filtered walk keeps only
    /// allowed rows, so it walks about `1 / s` times as far as an unfiltered walk of the same
    /// (widened) beam `ef_w` (`s` the allowed fraction); an exact scan of the allowed rows costs
    /// one sequential distance per allowed row, or the whole matrix once the filter is dense. The
    /// plan is the cheaper of the two estimates.
    pub fn plan(&self, k: usize, ef: usize, filter: Option<&RowFilter>) -> Plan {
        let n = self.meta.count;
        let allowed = filter.map_or(n, |f| f.count().min(n));
        if allowed == 0 || k == 0 {
            return Plan::Empty;
        }
        let ef_w = self.filtered_ef(k, ef, filter);
        let Some(f) = filter else {
            return Plan::Graph { ef: ef_w };
        };
        let s = allowed as f64 / n.max(1) as f64;
        let graph_cost = GRAPH_DISTANCES_PER_EF * ef_w as f64 / s;
        let exact_cost = if crate::flat::is_sparse(f, n) {
            allowed as f64
        } else {
            n as f64 * DENSE_SCAN_COST
        };
        if exact_cost <= graph_cost {
            Plan::ExactFiltered
        } else {
            Plan::Graph { ef: ef_w }
        }
    }

    /// Approximate top-`k` by cosine (best first). Returns `min(k, allowed rows)` hits: if a
    /// filtered graph walk finds fewer, it falls back to an exact scan of the allowed rows.
    pub fn search(
        &self,
        query: &[f32],
        k: usize,
        ef: usize,
        filter: Option<&RowFilter>,
    ) -> Result<Vec<Hit>, IndexError> {
        let plan = self.plan(k, ef, filter);
        let hits = self.search_planned(query, k, plan, filter)?;
        if let Plan::Graph { .. } = plan {
            let allowed = filter.map_or(self.len(), |f| f.count().min(self.len()));
            if hits.len() < k.min(allowed) {
                tracing::debug!(
                    got = hits.len(),
                    k,
                    "filtered graph walk short; exact fallback"
                );
                return Ok(self.exact_unchecked(query, k, filter));
            }
        }
        Ok(hits)
    }

    /// Top-`k` by exactly the given plan (no fallback): for benchmarks and callers that plan
    /// themselves. A graph walk may return fewer than `k` hits under a selective filter.
    pub fn search_planned(
        &self,
        query: &[f32],
        k: usize,
        plan: Plan,
        filter: Option<&RowFilter>,
    ) -> Result<Vec<Hit>, IndexError> {
        self.check_query(query, 1)?;
        Ok(match plan {
            Plan::Empty => Vec::new(),
            Plan::ExactFiltered => self.exact_unchecked(query, k, filter),
            Plan::Graph { ef } => self.walk(query, k, ef, filter),
        })
    }

    /// The graph walk: over the i8 codes (a quarter of the memory traffic) with the beam
    /// re-scored in f32 where the index has them, else over the f32 rows.
    fn walk(&self, query: &[f32], k: usize, ef: usize, filter: Option<&RowFilter>) -> Vec<Hit> {
        let (g, sp) = (self.graph(), self.space());
        let exact = F32Query { sp: &sp, q: query };
        let (entry, top) = (self.meta.entry_point, self.meta.max_level);
        match self.meta.params.quantization {
            Quantization::I8 => {
                let (q, q_scale) = quant::encode_i8_row(query);
                let iq = I8Query {
                    codes: self.view(Kind::QuantI8),
                    scales: self.view(Kind::QuantI8Scale),
                    dim: self.meta.dim,
                    n: self.meta.count,
                    q_bias: quant::i8_bias(&q),
                    q: &q,
                    q_scale,
                };
                knn(&g, &iq, Some(&exact), entry, top, k, ef, filter)
            }
            _ => knn(&g, &exact, None, entry, top, k, ef, filter),
        }
    }

    fn exact_unchecked(&self, query: &[f32], k: usize, filter: Option<&RowFilter>) -> Vec<Hit> {
        crate::flat::top_k_unchecked(
            self.vectors(),
            self.meta.dim,
            self.meta.count,
            query,
            k,
            filter,
        )
    }

    /// Exact top-`k` over the f32 vectors (ground truth; the `exact: true` query path).
    pub fn exact(
        &self,
        query: &[f32],
        k: usize,
        filter: Option<&RowFilter>,
    ) -> Result<Vec<Hit>, IndexError> {
        self.check_query(query, 1)?;
        Ok(self.exact_unchecked(query, k, filter))
    }

    /// Exact top-`k` for `nq` queries (nq x dim row-major) as blocked faer GEMMs.
    pub fn exact_batch(
        &self,
        queries: &[f32],
        nq: usize,
        k: usize,
        filter: Option<&RowFilter>,
    ) -> Result<Vec<Vec<Hit>>, IndexError> {
        self.check_query(queries, nq)?;
        Ok(crate::flat::top_k_batch_unchecked(
            self.vectors(),
            self.meta.dim,
            self.meta.count,
            queries,
            nq,
            k,
            filter,
        ))
    }

    /// Top-`k` from a scan of the quantised copy, re-scored with f32 (scores are exact, the
    /// candidate set approximate). Without a quantised copy this is [`Index::exact`].
    pub fn scan_quantized(
        &self,
        query: &[f32],
        k: usize,
        filter: Option<&RowFilter>,
    ) -> Result<Vec<Hit>, IndexError> {
        self.check_query(query, 1)?;
        let qv = match self.meta.params.quantization {
            Quantization::None => return Ok(self.exact_unchecked(query, k, filter)),
            Quantization::I8 => QuantView::I8 {
                codes: self.view(Kind::QuantI8),
                scales: self.view(Kind::QuantI8Scale),
            },
            Quantization::F16 => QuantView::F16 {
                bits: self.view(Kind::QuantF16),
            },
        };
        Ok(quant::scan(
            &qv,
            self.vectors(),
            self.meta.dim,
            query,
            k,
            filter,
        ))
    }

    /// Bytes of each section, by name (for reports).
    pub fn section_bytes(&self) -> Vec<(String, u64)> {
        Kind::ALL
            .iter()
            .filter_map(|&k| self.sections[k as usize].map(|s| (k.name().to_string(), s.len)))
            .collect()
    }
}
