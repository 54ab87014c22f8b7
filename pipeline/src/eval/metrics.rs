//! RMSE and tolerant accuracy A_delta as in SafeAuto's `evaluate_bddx.py`, except that a missing
//! prediction is a miss for every A_delta instead of being dropped.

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
}
