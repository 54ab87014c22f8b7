//! RMSE and tolerant accuracy A_delta as in SafeAuto's `evaluate_bddx.py`, except that a missing
//! prediction is a miss for every A_delta instead of being dropped. [`coverage_views`] gives both
//! readings over one set of rows each: the predicted rows alone (what `evaluate_bddx.py`, which
//! drops failures, reports) and every row with failures as misses.

use std::fmt;

use serde::{Deserialize, Serialize};

/// The tolerances of the paper's tables (strict `|gt - pred| < delta`).
pub const DELTAS: [f64; 5] = [0.1, 0.5, 1.0, 5.0, 10.0];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SignalMetrics {
    /// All rows, including failures.
    pub n: usize,
    /// Rows without a usable prediction.
    pub failed: usize,
    /// RMSE over the rows that have a prediction (`None` if there are none).
    pub rmse: Option<f64>,
    /// (delta, percent of ALL rows within delta); failures count as misses.
    pub a_delta: Vec<(f64, f64)>,
}

/// `pairs`: (ground truth, prediction or `None` for a failure).
pub fn signal_metrics(pairs: &[(f64, Option<f64>)]) -> SignalMetrics {
    let ok: Vec<(f64, f64)> = pairs
        .iter()
        .filter_map(|&(g, p)| p.filter(|v| v.is_finite()).map(|p| (g, p)))
        .collect();
    let rmse = (!ok.is_empty())
        .then(|| (ok.iter().map(|(g, p)| (g - p).powi(2)).sum::<f64>() / ok.len() as f64).sqrt());
    let n = pairs.len();
    let a_delta = DELTAS
        .iter()
        .map(|&d| {
            let hits = ok.iter().filter(|(g, p)| (g - p).abs() < d).count();
            (
                d,
                if n == 0 {
                    0.0
                } else {
                    100.0 * hits as f64 / n as f64
                },
            )
        })
        .collect();
    SignalMetrics {
        n,
        failed: n - ok.len(),
        rmse,
        a_delta,
    }
}

/// Both views of one signal; in each, RMSE and A_delta are over the same rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CoverageViews {
    /// The rows with a usable prediction only (`failed` is 0).
    pub predicted: SignalMetrics,
    /// Every row, a failure a miss for every A_delta; RMSE only when nothing failed (a failure
    /// has no error to square).
    pub all_rows: SignalMetrics,
}

pub fn coverage_views(pairs: &[(f64, Option<f64>)]) -> CoverageViews {
    let ok: Vec<(f64, Option<f64>)> = pairs
        .iter()
        .filter(|(_, p)| p.is_some_and(f64::is_finite))
        .copied()
        .collect();
    let mut all_rows = signal_metrics(pairs);
    if all_rows.failed > 0 {
        all_rows.rmse = None;
    }
    CoverageViews {
        predicted: signal_metrics(&ok),
        all_rows,
    }
}

/// "RMSE 0.123  A0.1=12.3% ... (failed f/n)".
impl fmt::Display for SignalMetrics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.rmse {
            Some(r) => write!(f, "RMSE {r:.3} ")?,
            None => write!(f, "RMSE n/a ")?,
        }
        for (d, p) in &self.a_delta {
            write!(f, " A{d}={p:.1}%")?;
        }
        write!(f, "  (failed {}/{})", self.failed, self.n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rmse_and_strict_tolerance() {
        let m = signal_metrics(&[(1.0, Some(1.5)), (2.0, Some(2.0)), (3.0, None)]);
        assert_eq!(m.n, 3);
        assert_eq!(m.failed, 1);
        assert!((m.rmse.unwrap() - (0.125f64).sqrt()).abs() < 1e-12);
        // |1 - 1.5| = 0.5 is not < 0.5; the failure is a miss everywhere.
        assert_eq!(m.a_delta[1], (0.5, 100.0 / 3.0));
        assert_eq!(m.a_delta[2], (1.0, 200.0 / 3.0));
        assert_eq!(signal_metrics(&[]).rmse, None);
    }

    #[test]
    fn coverage_views_use_one_set_of_rows_each() {
        let v = coverage_views(&[(1.0, Some(1.5)), (2.0, Some(2.0)), (3.0, None)]);
        assert_eq!((v.predicted.n, v.predicted.failed), (2, 0));
        assert!((v.predicted.rmse.unwrap() - (0.125f64).sqrt()).abs() < 1e-12);
        assert_eq!(v.predicted.a_delta[2], (1.0, 100.0));
        assert_eq!(
            (v.all_rows.n, v.all_rows.failed, v.all_rows.rmse),
            (3, 1, None)
        );
        assert_eq!(v.all_rows.a_delta[2], (1.0, 200.0 / 3.0));
        let full = coverage_views(&[(1.0, Some(1.5)), (2.0, Some(2.0))]);
        assert_eq!(full.predicted, full.all_rows);
        assert_eq!(
            full.all_rows.to_string(),
            "RMSE 0.354  A0.1=50.0% A0.5=50.0% A1=100.0% A5=100.0% A10=100.0%  (failed 0/2)"
        );
    }
}
