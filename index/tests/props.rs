//! Property tests: the bitset filter against a set model, the flat scan against a naive sort.

use proptest::prelude::*;
use safeauto_index::{flat, RowFilter};
use std::collections::BTreeSet;

proptest! {
    #[test]
    fn row_filter_matches_a_set(n in 1usize..300, ops in proptest::collection::vec((any::<bool>(), 0u32..320), 0..200)) {
        let mut f = RowFilter::all(n);
        let mut model: BTreeSet<u32> = (0..n as u32).collect();
        for (allow, r) in ops {
            if allow {
                f.allow(r);
                if (r as usize) < n { model.insert(r); }
            } else {
                f.deny(r);
                model.remove(&r);
            }
        }
        prop_assert_eq!(f.count(), model.len());
        prop_assert_eq!(f.iter().collect::<Vec<_>>(), model.iter().copied().collect::<Vec<_>>());
        for r in 0..320u32 {
            prop_assert_eq!(f.contains(r), model.contains(&r));
        }
    }

    #[test]
    fn flat_top_k_is_the_sorted_prefix(rows in proptest::collection::vec(proptest::collection::vec(-1.0f32..1.0, 6), 1..80), k in 0usize..12) {
        let dim = 6;
        let m: Vec<f32> = rows.concat();
        let q = [0.3f32, -0.2, 0.9, 0.1, 0.0, -0.5];
        let got = flat::top_k(&m, dim, &q, k, None).unwrap();
        let mut want: Vec<(f32, u32)> = rows.iter().enumerate()
            .map(|(r, v)| (v.iter().zip(&q).map(|(a, b)| a * b).sum(), r as u32)).collect();
        want.sort_by(|a, b| b.0.total_cmp(&a.0));
        prop_assert_eq!(got.len(), k.min(rows.len()));
        for (g, w) in got.iter().zip(&want) {
            prop_assert!((g.score - w.0).abs() < 1e-5);
        }
    }
}
