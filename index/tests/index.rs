//! Behaviour of built indexes: recall, self-retrieval, filters, corruption, reopen.

mod common;
use common::*;
use safeauto_index::{build, flat, Index, IndexError, IndexParams, Plan, Quantization, RowFilter};

fn recall(idx: &Index, queries: &[f32], k: usize, ef: usize) -> f64 {
    let mut hit = 0;
    for q in queries.chunks_exact(DIM) {
        let truth: Vec<u32> = idx
            .exact(q, k, None)
            .unwrap()
            .iter()
            .map(|h| h.row)
            .collect();
        let got = idx.search(q, k, ef, None).unwrap();
        hit += got.iter().filter(|h| truth.contains(&h.row)).count();
    }
    hit as f64 / (k * queries.len() / DIM) as f64
}

#[test]
fn recall_at_10_above_095_and_every_point_finds_itself() {
    let dir = tempfile::tempdir().unwrap();
    let v = data(4000, 1);
    let q = data(200, 99);
    // Both construction and walk paths: i8 codes (the default) and f32 rows only.
    for quantization in [Quantization::I8, Quantization::None] {
        // Single-threaded: the build is deterministic, so "every point" is a property of this
        // graph, not of a thread interleaving (see the multi-threaded test below).
        let p = dir.path().join(format!("a-{quantization:?}.sai"));
        let params = IndexParams {
            threads: 1,
            quantization,
            ..Default::default()
        };
        let rep = build_small(&p, &v, &params);
        assert_eq!(rep.count, 4000);
        let idx = Index::open_verified(&p).unwrap();
        let r = recall(&idx, &q, 10, 64);
        assert!(r >= 0.95, "{quantization:?}: recall@10 at ef 64 = {r}");
        // Self-query: every point is reachable and comes back first.
        assert_eq!(self_misses(&idx, 32), Vec::<u32>::new(), "{quantization:?}");
        // Walks re-score with f32: returned scores are exact dot products.
        for h in idx.search(&q[..DIM], 10, 64, None).unwrap() {
            let exact: f32 = idx
                .vector(h.row)
                .unwrap()
                .iter()
                .zip(&q[..DIM])
                .map(|(a, b)| a * b)
                .sum();
            assert!(
                (h.score - exact).abs() < 1e-5,
                "{quantization:?}: {} vs {exact}",
                h.score
            );
        }
        assert_eq!(idx.id(17), Some("exp-17"));
        assert_eq!(idx.row_of("exp-3999"), Some(3999));
        assert_eq!(idx.row_of("nope"), None);
        assert_eq!(idx.meta().count, 4000);
    }
}

#[test]
fn filters_and_tombstones_are_honoured_and_k_returned_when_available() {
    let dir = tempfile::tempdir().unwrap();
    let v = data(3000, 2);
    let p = dir.path().join("f.sai");
    build_small(
        &p,
        &v,
        &IndexParams {
            threads: 1,
            ..Default::default()
        },
    );
    let idx = Index::open(&p).unwrap();
    let q = &data(1, 5)[..];

    // Tombstone the unfiltered top 5: none of them may come back.
    let top: Vec<u32> = idx
        .search(q, 5, 64, None)
        .unwrap()
        .iter()
        .map(|h| h.row)
        .collect();
    let mut tomb = RowFilter::all(idx.len());
    top.iter().for_each(|&r| tomb.deny(r));
    let hits = idx.search(q, 10, 64, Some(&tomb)).unwrap();
    assert_eq!(hits.len(), 10);
    assert!(hits.iter().all(|h| !top.contains(&h.row)));

    // Half the rows (a graph plan): every hit allowed, matches exact mostly.
    let mut odd = RowFilter::none(idx.len());
    (1..idx.len() as u32).step_by(2).for_each(|r| odd.allow(r));
    assert!(matches!(idx.plan(10, 10, Some(&odd)), Plan::Graph { .. }));
    let hits = idx.search(q, 10, 10, Some(&odd)).unwrap();
    assert_eq!(hits.len(), 10);
    assert!(hits.iter().all(|h| h.row % 2 == 1));

    // Very selective: 7 allowed rows, k = 10 -> exactly those 7, via the exact plan.
    let mut few = RowFilter::none(idx.len());
    for r in [3u32, 500, 900, 1200, 2000, 2500, 2999] {
        few.allow(r);
    }
    assert_eq!(idx.plan(10, 64, Some(&few)), Plan::ExactFiltered);
    let hits = idx.search(q, 10, 64, Some(&few)).unwrap();
    assert_eq!(hits.len(), 7);
    assert_eq!(hits, idx.exact(q, 10, Some(&few)).unwrap());

    // Nothing allowed.
    assert!(idx
        .search(q, 10, 64, Some(&RowFilter::none(idx.len())))
        .unwrap()
        .is_empty());
}

#[test]
fn filtered_graph_walk_that_comes_up_short_still_returns_k() {
    let dir = tempfile::tempdir().unwrap();
    let n = 20_000;
    let v = data(n, 3);
    let p = dir.path().join("s.sai");
    build_small(
        &p,
        &v,
        &IndexParams {
            m: 4,
            ef_construction: 16,
            threads: 1,
            ..Default::default()
        },
    );
    let idx = Index::open(&p).unwrap();
    // Allow the half of the rows *farthest* from the query: dense enough that the planner walks
    // the graph, and every row near the query is denied, so the walk has to get through them.
    let q = &data(1, 8)[..];
    let far: Vec<u32> = {
        let mut all = idx.exact(q, idx.len(), None).unwrap();
        all.reverse();
        all.iter().take(n / 2).map(|h| h.row).collect()
    };
    let mut f = RowFilter::none(idx.len());
    far.iter().for_each(|&r| f.allow(r));
    assert!(matches!(idx.plan(50, 1, Some(&f)), Plan::Graph { .. }));
    let hits = idx.search(q, 50, 1, Some(&f)).unwrap();
    assert_eq!(hits.len(), 50);
    assert!(hits.iter().all(|h| f.contains(h.row)));
    // Fewer allowed rows than k: exactly those come back.
    let mut three = RowFilter::none(idx.len());
    far.iter().take(3).for_each(|&r| three.allow(r));
    assert_eq!(idx.search(q, 50, 1, Some(&three)).unwrap().len(), 3);
}

#[test]
fn exact_batch_matches_single_exact_and_flat() {
    let dir = tempfile::tempdir().unwrap();
    let v = data(2000, 4);
    let p = dir.path().join("b.sai");
    build_small(&p, &v, &IndexParams::default());
    let idx = Index::open(&p).unwrap();
    let qs = data(8, 6);
    let batch = idx.exact_batch(&qs, 8, 10, None).unwrap();
    for (j, q) in qs.chunks_exact(DIM).enumerate() {
        let one = idx.exact(q, 10, None).unwrap();
        let rows: Vec<u32> = one.iter().map(|h| h.row).collect();
        let brows: Vec<u32> = batch[j].iter().map(|h| h.row).collect();
        assert_eq!(rows, brows);
        assert_eq!(one, flat::top_k(&v, DIM, q, 10, None).unwrap());
    }
    assert!(matches!(
        idx.search(&qs[..DIM - 1], 10, 64, None),
        Err(IndexError::InvalidInput { field: "query", .. })
    ));
}

#[test]
fn quantized_scans_rescore_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let v = data(2000, 9);
    let qs = data(20, 10);
    for quant in [Quantization::I8, Quantization::F16] {
        let p = dir.path().join(format!("{quant:?}.sai"));
        build_small(
            &p,
            &v,
            &IndexParams {
                quantization: quant,
                ..Default::default()
            },
        );
        let idx = Index::open_verified(&p).unwrap();
        let mut agree = 0;
        for q in qs.chunks_exact(DIM) {
            let ex = idx.exact(q, 10, None).unwrap();
            let qh = idx.scan_quantized(q, 10, None).unwrap();
            for h in &qh {
                let true_score: f32 = idx
                    .vector(h.row)
                    .unwrap()
                    .iter()
                    .zip(q)
                    .map(|(a, b)| a * b)
                    .sum();
                assert!(
                    (h.score - true_score).abs() < 1e-5,
                    "{quant:?} score not re-scored"
                );
            }
            agree += qh
                .iter()
                .filter(|h| ex.iter().any(|e| e.row == h.row))
                .count();
        }
        assert!(
            agree as f64 / 200.0 >= 0.98,
            "{quant:?} candidate recall {agree}/200"
        );
    }
}

#[test]
fn reopen_serves_identical_results() {
    let dir = tempfile::tempdir().unwrap();
    let v = data(2000, 11);
    let p = dir.path().join("r.sai");
    build_small(&p, &v, &IndexParams::default());
    let qs = data(20, 12);
    let first: Vec<_> = {
        let idx = Index::open(&p).unwrap();
        qs.chunks_exact(DIM)
            .map(|q| idx.search(q, 10, 50, None).unwrap())
            .collect()
    };
    let idx = Index::open(&p).unwrap();
    let again: Vec<_> = qs
        .chunks_exact(DIM)
        .map(|q| idx.search(q, 10, 50, None).unwrap())
        .collect();
    assert_eq!(first, again);
}

#[test]
fn single_thread_builds_are_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let v = data(1500, 13);
    let p1 = dir.path().join("1.sai");
    let p2 = dir.path().join("2.sai");
    let params = IndexParams {
        threads: 1,
        ..Default::default()
    };
    build_small(&p1, &v, &params);
    build_small(&p2, &v, &params);
    let a = Index::open(&p1).unwrap();
    let b = Index::open(&p2).unwrap();
    assert_eq!(a.meta().level0_edges, b.meta().level0_edges);
    assert_eq!(a.meta().entry_point, b.meta().entry_point);
}

#[test]
fn bad_build_input_is_a_typed_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.sai");
    let v = data(10, 1);
    let err = |v: &[f32], ids: &[String], params: &IndexParams| {
        build(&p, v, DIM, ids, params, &mut |_| {}).unwrap_err()
    };
    assert!(matches!(
        err(&v[..DIM * 9 + 1], &ids(10), &IndexParams::default()),
        IndexError::InvalidInput {
            field: "vectors",
            ..
        }
    ));
    assert!(matches!(
        err(&v, &ids(9), &IndexParams::default()),
        IndexError::InvalidInput { field: "ids", .. }
    ));
    let mut dup = ids(10);
    dup[4] = "exp-2".into();
    assert!(matches!(
        err(&v, &dup, &IndexParams::default()),
        IndexError::InvalidInput { field: "ids", .. }
    ));
    let mut unnorm = v.clone();
    unnorm[DIM * 3] += 1.0;
    match err(&unnorm, &ids(10), &IndexParams::default()) {
        IndexError::InvalidInput {
            field: "vectors",
            detail,
        } => assert!(detail.contains("row 3"), "{detail}"),
        e => panic!("unexpected {e}"),
    }
    assert!(matches!(
        err(
            &v,
            &ids(10),
            &IndexParams {
                m: 1,
                ..Default::default()
            }
        ),
        IndexError::InvalidInput { field: "m", .. }
    ));
}

/// Rows whose own vector does not bring them back first at `ef`.
fn self_misses(idx: &Index, ef: usize) -> Vec<u32> {
    (0..idx.len() as u32)
        .filter(|&row| {
            let top = idx.search(idx.vector(row).unwrap(), 1, ef, None).unwrap()[0];
            !(top.row == row || (top.score - 1.0).abs() < 1e-5)
        })
        .collect()
}

/// A parallel build's graph depends on the interleaving; in rare runs a small group of points
/// hangs on by one or two edges and a narrow self-query misses it. Reachability repair makes
/// every point reachable; this bounds how many a narrow beam may miss.
#[test]
fn parallel_build_self_queries_nearly_all_succeed() {
    let dir = tempfile::tempdir().unwrap();
    let v = data(4000, 1);
    let p = dir.path().join("b.sai");
    let params = IndexParams {
        threads: 2,
        ..Default::default()
    };
    build_small(&p, &v, &params);
    let idx = Index::open_verified(&p).unwrap();
    let miss = self_misses(&idx, 32);
    eprintln!("self-query misses at ef 32: {}", miss.len());
    // 16 runs here: 0 misses in 12, 1 in 3, 2 in 1.
    assert!(
        miss.len() <= 8,
        "{} of 4000 rows missed: {miss:?}",
        miss.len()
    );
}

/// A seeded random filter keeping `keep` of `n` rows.
fn random_allow(n: usize, keep: usize, seed: u64) -> RowFilter {
    let mut f = RowFilter::none(n);
    let mut rng = safeauto_datagen::vectors::rng(seed);
    for r in rand::seq::index::sample(&mut rng, n, keep) {
        f.allow(r as u32);
    }
    f
}

/// Filtered search at 50%, 10%, 1% and 0.1% of the rows: only allowed rows come back, as many as
/// exist up to k, and recall@10 against the exact filtered scan is at least 0.95 for the planned
/// search and for the widened graph walk forced at every selectivity the planner walks.
#[test]
fn filtered_search_keeps_recall_and_only_allowed_rows_at_every_selectivity() {
    let dir = tempfile::tempdir().unwrap();
    let n = 20_000;
    let v = data(n, 21);
    let p = dir.path().join("sel.sai");
    build_small(
        &p,
        &v,
        &IndexParams {
            threads: 1,
            ..Default::default()
        },
    );
    let idx = Index::open_verified(&p).unwrap();
    let qs = data(100, 22);
    let (k, ef) = (10, 64);
    for (i, s) in [0.5, 0.1, 0.01, 0.001].into_iter().enumerate() {
        let keep = ((s * n as f64) as usize).max(1);
        let f = random_allow(n, keep, 30 + i as u64);
        let graph = Plan::Graph {
            ef: idx.filtered_ef(k, ef, Some(&f)),
        };
        assert!(idx.filtered_ef(k, ef, Some(&f)) >= ef);
        let (mut hit_p, mut hit_g, mut want) = (0, 0, 0);
        for q in qs.chunks_exact(DIM) {
            let truth: Vec<u32> = idx
                .exact(q, k, Some(&f))
                .unwrap()
                .iter()
                .map(|h| h.row)
                .collect();
            assert_eq!(truth.len(), k.min(keep));
            want += truth.len();
            let planned = idx.search(q, k, ef, Some(&f)).unwrap();
            assert_eq!(planned.len(), k.min(keep), "keep {s}");
            let walked = idx.search_planned(q, k, graph, Some(&f)).unwrap();
            for h in planned.iter().chain(&walked) {
                assert!(f.contains(h.row), "keep {s}: row {} is not allowed", h.row);
            }
            hit_p += planned.iter().filter(|h| truth.contains(&h.row)).count();
            hit_g += walked.iter().filter(|h| truth.contains(&h.row)).count();
        }
        let (rp, rg) = (hit_p as f64 / want as f64, hit_g as f64 / want as f64);
        assert!(rp >= 0.95, "keep {s}: planned recall {rp}");
        if matches!(idx.plan(k, ef, Some(&f)), Plan::Graph { .. }) {
            assert!(rg >= 0.95, "keep {s}: graph recall {rg}");
        }
    }
    // The planner walks the graph for a mild filter and scans the rows of a very selective one.
    let mild = random_allow(n, n / 2, 1);
    assert!(matches!(idx.plan(k, ef, Some(&mild)), Plan::Graph { .. }));
    let tight = random_allow(n, n / 1000, 2);
    assert_eq!(idx.plan(k, ef, Some(&tight)), Plan::ExactFiltered);
}
