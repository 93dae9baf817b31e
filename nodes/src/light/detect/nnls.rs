//! The non-negative least squares that both fits of light detection solve: the contour's
//! lobes and the interior's shading, each a linear model in its amplitudes once the
//! directions are fixed.

/// Weighted least squares of `y ~ X x`, x >= 0, from features computed per sample;
/// returns the coefficients and the weighted residual sum of squares.
pub(super) fn solve_nonneg(
    n: usize,
    samples: usize,
    mut row: impl FnMut(usize, &mut [f64]) -> (f64, f64),
) -> (Vec<f64>, f64) {
    let mut gram = vec![0.0; n * n];
    let mut rhs = vec![0.0; n];
    let mut yy = 0.0;
    let mut f = vec![0.0; n];
    for s in 0..samples {
        let (y, w) = row(s, &mut f);
        if w == 0.0 {
            continue;
        }
        for i in 0..n {
            rhs[i] += w * f[i] * y;
            for j in 0..=i {
                gram[i * n + j] += w * f[i] * f[j];
            }
        }
        yy += w * y * y;
    }
    for i in 0..n {
        for j in 0..i {
            gram[j * n + i] = gram[i * n + j];
        }
    }
    let x = crate::solve::normal::nnls_gram(&gram, &rhs, n);
    let mut rss = yy;
    for i in 0..n {
        rss -= 2.0 * rhs[i] * x[i];
        for j in 0..n {
            rss += x[i] * gram[i * n + j] * x[j];
        }
    }
    (x, rss.max(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nnls_drops_a_harmful_column_and_solves_the_rest_exactly() {
        // Rows of a small least-squares problem with correlated columns.
        let rows: Vec<([f64; 3], f64)> = (0..20)
            .map(|i| {
                let t = i as f64 * 0.3;
                (
                    [1.0, t.cos().max(0.0), (t - 2.0).cos().max(0.0)],
                    0.2 + 0.7 * t.cos().max(0.0) - 0.3 * (t - 2.0).cos().max(0.0) + 0.01 * (i as f64).sin(),
                )
            })
            .collect();
        let (x, rss) = solve_nonneg(3, rows.len(), |s, f| {
            f.copy_from_slice(&rows[s].0);
            (rows[s].1, 1.0)
        });
        assert!(x.iter().all(|v| *v >= 0.0), "{x:?}");
        assert_eq!(x[2], 0.0, "{x:?}");
        // The best over the supports {0, 1}: ordinary least squares on two columns.
        let (x2, rss2) = solve_nonneg(2, rows.len(), |s, f| {
            f.copy_from_slice(&rows[s].0[..2]);
            (rows[s].1, 1.0)
        });
        assert!((rss - rss2).abs() < 1e-12 && (x[0] - x2[0]).abs() < 1e-10 && (x[1] - x2[1]).abs() < 1e-10);
    }
}
