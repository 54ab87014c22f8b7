//! Exact (brute-force) search over any in-memory row-major matrix: ground truth for the benches,
//! the planner's fallback for selective filters, and the service's scan of the unindexed tail.

use crate::error::IndexError;
use crate::filter::RowFilter;
use crate::kernel;
use crate::topk::{Hit, TopK};
use faer::{Accum, MatMut, MatRef, Par};

/// Rows scored per kernel call: big enough to amortise dispatch, small enough to stay in L1/L2.
const BLOCK: usize = 1024;
/// Rows per GEMM block in batch mode (the score buffer is `GEMM_BLOCK x nq` f32).
const GEMM_BLOCK: usize = 8192;

fn check_shape(matrix: &[f32], dim: usize, q: &[f32], nq: usize) -> Result<usize, IndexError> {
    if dim == 0 || !matrix.len().is_multiple_of(dim) {
        return Err(IndexError::invalid(
            "matrix",
            format!("length {} is not a multiple of dim {dim}", matrix.len()),
        ));
    }
    if q.len() != nq * dim {
        return Err(IndexError::invalid(
            "query",
            format!("length {} != {nq} queries x dim {dim}", q.len()),
        ));
    }
    Ok(matrix.len() / dim)
}

/// Exact top-`k` rows of `matrix` (n x `dim`) by dot product with `query`, optionally restricted
/// to the rows `filter` allows. Returns `min(k, allowed rows)` hits, best first.
pub fn top_k(
    matrix: &[f32],
    dim: usize,
    query: &[f32],
    k: usize,
    filter: Option<&RowFilter>,
) -> Result<Vec<Hit>, IndexError> {
    let n = check_shape(matrix, dim, query, 1)?;
    Ok(top_k_unchecked(matrix, dim, n, query, k, filter))
}

/// Whether the exact scan under `f` visits only the allowed rows (instead of scoring the whole
/// matrix and dropping denied rows).
pub(crate) fn is_sparse(f: &RowFilter, n: usize) -> bool {
    f.count() < n / 8
}

pub(crate) fn top_k_unchecked(
    matrix: &[f32],
    dim: usize,
    n: usize,
    query: &[f32],
    k: usize,
    filter: Option<&RowFilter>,
) -> Vec<Hit> {
    let mut top = TopK::new(k);
    match filter {
        // Sparse filter: touch only the allowed rows.
        Some(f) if is_sparse(f, n) => {
            let dot = kernel::dot_fn();
            for r in f.iter().take_while(|&r| (r as usize) < n) {
                let s = dot(&matrix[r as usize * dim..(r as usize + 1) * dim], query);
                top.push(r, s);
            }
        }
        _ => {
            let mut buf = vec![0f32; BLOCK];
            for (b, block) in matrix[..n * dim].chunks(BLOCK * dim).enumerate() {
                let rows = block.len() / dim;
                // The dispatched AVX-512 scan measured at least as fast as faer's matrix-vector
                // product (benches/index_kernels.rs: scores_100k_x*/dispatched vs faer_gemv).
                kernel::scores_into(block, dim, query, &mut buf[..rows]);
                let base = (b * BLOCK) as u32;
                let th = top.threshold();
                for (i, &s) in buf[..rows].iter().enumerate() {
                    let row = base + i as u32;
                    if s >= th && filter.is_none_or(|f| f.contains(row)) {
                        top.push(row, s);
                    }
                }
            }
        }
    }
    top.into_sorted()
}

/// Exact top-`k` for `nq` queries at once (`queries` is nq x `dim`, row-major), scored as one
/// matrix product per block of rows with faer instead of one scan per query.
pub fn top_k_batch(
    matrix: &[f32],
    dim: usize,
    queries: &[f32],
    nq: usize,
    k: usize,
    filter: Option<&RowFilter>,
) -> Result<Vec<Vec<Hit>>, IndexError> {
    let n = check_shape(matrix, dim, queries, nq)?;
    Ok(top_k_batch_unchecked(
        matrix, dim, n, queries, nq, k, filter,
    ))
}

pub(crate) fn top_k_batch_unchecked(
    matrix: &[f32],
    dim: usize,
    n: usize,
    queries: &[f32],
    nq: usize,
    k: usize,
    filter: Option<&RowFilter>,
) -> Vec<Vec<Hit>> {
    if nq <= 1 || filter.is_some_and(|f| is_sparse(f, n)) {
        // GEMM does not pay for one query or for a sparse filter.
        return queries
            .chunks_exact(dim)
            .map(|q| top_k_unchecked(matrix, dim, n, q, k, filter))
            .collect();
    }
    let mut tops: Vec<TopK> = (0..nq).map(|_| TopK::new(k)).collect();
    let q_t = MatRef::from_column_major_slice(queries, dim, nq);
    let mut buf = vec![0f32; GEMM_BLOCK.min(n) * nq];
    for (b, block) in matrix.chunks(GEMM_BLOCK * dim).enumerate() {
        let rows = block.len() / dim;
        let v = MatRef::from_row_major_slice(block, rows, dim);
        let out = MatMut::from_column_major_slice_mut(&mut buf[..rows * nq], rows, nq);
        faer::linalg::matmul::matmul(out, Accum::Replace, v, q_t, 1.0f32, Par::rayon(0));
        let base = (b * GEMM_BLOCK) as u32;
        for (j, top) in tops.iter_mut().enumerate() {
            let col = &buf[j * rows..(j + 1) * rows];
            let th = top.threshold();
            for (i, &s) in col.iter().enumerate() {
                let row = base + i as u32;
                if s >= th && filter.is_none_or(|f| f.contains(row)) {
                    top.push(row, s);
                }
            }
        }
    }
    tops.into_iter().map(TopK::into_sorted).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: &[f32], dim: usize, q: &[f32], k: usize, f: Option<&RowFilter>) -> Vec<u32> {
        let mut s: Vec<(f32, u32)> = m
            .chunks_exact(dim)
            .enumerate()
            .filter(|(r, _)| f.is_none_or(|f| f.contains(*r as u32)))
            .map(|(r, v)| (v.iter().zip(q).map(|(a, b)| a * b).sum(), r as u32))
            .collect();
        s.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        s.into_iter().take(k).map(|x| x.1).collect()
    }

    #[test]
    fn scan_and_batch_match_naive_with_and_without_filter() {
        let dim = 24;
        let n = 3000;
        use rand::Rng;
        let mut rng = safeauto_datagen::vectors::rng(42);
        let mut normal = || rng.sample::<f32, _>(rand_distr::StandardNormal);
        let m: Vec<f32> = (0..n * dim).map(|_| normal()).collect();
        let qs: Vec<f32> = (0..3 * dim).map(|_| normal()).collect();
        let mut sparse = RowFilter::none(n);
        for r in (0..n as u32).step_by(97) {
            sparse.allow(r);
        }
        let mut dense = RowFilter::all(n);
        for r in (0..n as u32).step_by(3) {
            dense.deny(r);
        }
        for f in [None, Some(&sparse), Some(&dense)] {
            let batch = top_k_batch(&m, dim, &qs, 3, 10, f).unwrap();
            for (j, q) in qs.chunks_exact(dim).enumerate() {
                let want = naive(&m, dim, q, 10, f);
                let got: Vec<u32> = top_k(&m, dim, q, 10, f)
                    .unwrap()
                    .iter()
                    .map(|h| h.row)
                    .collect();
                assert_eq!(got, want);
                let gotb: Vec<u32> = batch[j].iter().map(|h| h.row).collect();
                assert_eq!(gotb, want);
            }
        }
        assert!(matches!(
            top_k(&m, dim, &qs[..5], 10, None),
            Err(IndexError::InvalidInput { field: "query", .. })
        ));
    }
}
