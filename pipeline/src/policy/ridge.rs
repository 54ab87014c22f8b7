//! Ridge regression in closed form (faer's Cholesky): the policy's course head, and the ridge
//! baseline of the evaluation. Inputs are standardised inside, so one penalty means the same for
//! every column; the intercept (the target's mean) is not penalised.

use faer::prelude::Solve;
use faer::{Mat, Side};

/// A fitted linear model `y = b + sum_j w_j (x_j - mean_j) / std_j`.
#[derive(Debug, Clone, PartialEq)]
pub struct Ridge {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub w: Vec<f32>,
    pub b: f32,
}

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum RidgeError {
    #[error(
        "ridge: {rows} rows of {dim} values do not match {values} inputs and {targets} targets"
    )]
    Shape {
        rows: usize,
        dim: usize,
        values: usize,
        targets: usize,
    },
    #[error("ridge: the normal equations are singular (penalty {lambda}); give a penalty > 0")]
    Singular { lambda: f64 },
    #[error("ridge: cross-validation needs at least 2 folds, got {0}")]
    TooFewGroups(usize),
}

impl Ridge {
    pub fn predict(&self, x: &[f32]) -> f32 {
        self.b
            + x.iter()
                .zip(&self.mean)
                .zip(&self.std)
                .zip(&self.w)
                .map(|(((v, m), s), w)| w * (v - m) / s)
                .sum::<f32>()
    }
}

/// Fits `y` on the rows of `x` (`n x dim`, row-major) with penalty `lambda`.
pub fn ridge_fit(x: &[f32], dim: usize, y: &[f32], lambda: f64) -> Result<Ridge, RidgeError> {
    let n = y.len();
    if dim == 0 || n == 0 || x.len() != n * dim {
        return Err(RidgeError::Shape {
            rows: n,
            dim,
            values: x.len(),
            targets: y.len(),
        });
    }
    let nf = n as f64;
    let col = |j: usize| x.iter().skip(j).step_by(dim).map(|&v| f64::from(v));
    let mean: Vec<f64> = (0..dim).map(|j| col(j).sum::<f64>() / nf).collect();
    let std: Vec<f64> = (0..dim)
        .map(|j| {
            let s = (col(j).map(|v| (v - mean[j]).powi(2)).sum::<f64>() / nf).sqrt();
            // A constant column carries nothing; scale 1 keeps it at 0.
            if s > 1e-9 {
                s
            } else {
                1.0
            }
        })
        .collect();
    let z = Mat::<f64>::from_fn(n, dim, |i, j| {
        (f64::from(x[i * dim + j]) - mean[j]) / std[j]
    });
    let y_mean = y.iter().map(|&v| f64::from(v)).sum::<f64>() / nf;
    let yc = Mat::<f64>::from_fn(n, 1, |i, _| f64::from(y[i]) - y_mean);
    let mut gram = z.transpose() * &z;
    for j in 0..dim {
        gram[(j, j)] += lambda;
    }
    let rhs = z.transpose() * &yc;
    let llt = gram
        .llt(Side::Lower)
        .map_err(|_| RidgeError::Singular { lambda })?;
    let w = llt.solve(&rhs);
    Ok(Ridge {
        mean: mean.iter().map(|&v| v as f32).collect(),
        std: std.iter().map(|&v| v as f32).collect(),
        w: (0..dim).map(|j| w[(j, 0)] as f32).collect(),
        b: y_mean as f32,
    })
}

/// Penalties tried by [`choose_lambda`].
pub const LAMBDA_GRID: [f64; 9] = [
    1.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0, 10000.0, 30000.0,
];

/// The penalty of [`LAMBDA_GRID`] with the lowest cross-validated RMSE against `truth` (the
/// unclipped targets) over the folds `fold` (one per row; see `policy::group_folds`), and that
/// RMSE. Penalties scale with the fold's size, so the chosen one carries over to the whole set.
pub(crate) fn choose_lambda(
    x: &[f32],
    dim: usize,
    y: &[f32],
    truth: &[f32],
    fold: &[usize],
) -> Result<(f64, f64), RidgeError> {
    let folds = fold.iter().copied().max().map_or(0, |m| m + 1);
    if folds < 2 {
        return Err(RidgeError::TooFewGroups(folds));
    }
    let mut best = (LAMBDA_GRID[0], f64::INFINITY);
    for &lambda in &LAMBDA_GRID {
        let mut se = 0.0;
        for f in 0..folds {
            let (mut xa, mut ya) = (Vec::new(), Vec::new());
            for (i, &fi) in fold.iter().enumerate() {
                if fi != f {
                    xa.extend_from_slice(&x[i * dim..(i + 1) * dim]);
                    ya.push(y[i]);
                }
            }
            let scale = ya.len() as f64 / y.len() as f64;
            let model = ridge_fit(&xa, dim, &ya, lambda * scale)?;
            for (i, &fi) in fold.iter().enumerate() {
                if fi == f {
                    let e = f64::from(model.predict(&x[i * dim..(i + 1) * dim]) - truth[i]);
                    se += e * e;
                }
            }
        }
        let rmse = (se / y.len() as f64).sqrt();
        if rmse < best.1 {
            best = (lambda, rmse);
        }
    }
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_linear_law_and_shrinks_with_the_penalty() {
        // y = 3 + 2 x0 - x1 exactly.
        let x: Vec<f32> = (0..40)
            .flat_map(|i| [i as f32, ((i * 7) % 11) as f32])
            .collect();
        let y: Vec<f32> = x.chunks(2).map(|r| 3.0 + 2.0 * r[0] - r[1]).collect();
        let m = ridge_fit(&x, 2, &y, 1e-9).unwrap();
        assert!((m.predict(&[10.0, 4.0]) - 19.0).abs() < 1e-3);
        let heavy = ridge_fit(&x, 2, &y, 1e9).unwrap();
        let mean = y.iter().sum::<f32>() / y.len() as f32;
        assert!((heavy.predict(&[10.0, 4.0]) - mean).abs() < 1e-2);
        assert!(matches!(
            ridge_fit(&x, 3, &y, 1.0),
            Err(RidgeError::Shape { .. })
        ));
        let folds: Vec<usize> = (0..40).map(|i| i % 5).collect();
        let (l, rmse) = choose_lambda(&x, 2, &y, &y, &folds).unwrap();
        assert_eq!(l, LAMBDA_GRID[0], "an exact law wants the least shrinkage");
        // The least penalty still shrinks a little; next to the spread of y (std ~23) it is small.
        let std = (y.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / y.len() as f32).sqrt();
        assert!(rmse < 0.05 * f64::from(std), "{rmse} vs std {std}");
    }
}
