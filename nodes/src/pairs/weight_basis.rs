//! The source weights over as few of their channels as reproduce all three
//! ([`WeightBasis`]), so that a histogram kernel adds one weight per pair under a single
//! light.

use super::Sources;

/// The source weights K_j,c over a basis of their own channels: K_j,c = sum_p
/// coef\[c\]\[p\] K_j,basis\[p\], the basis holding as few channels as reproduce all three to
/// [`WEIGHT_BASIS_TOL`]. One light, or lights of one colour, give one basis channel, so a
/// histogram kernel adds one weight per pair instead of three.
pub struct WeightBasis {
    /// The channels whose weights span all three.
    pub channels: Vec<usize>,
    /// coef\[c\]\[p\]: channel c as a combination of basis channel p.
    pub coef: [[f64; 3]; 3],
    /// f32 weights of basis channel p, front and back, in the sources' order and padding.
    pub front: Vec<Vec<f32>>,
    pub back: Vec<Vec<f32>>,
}

/// Largest relative norm of the part of a channel's weights that its basis leaves out
/// (about twenty f32 roundings, far below the f32 accumulation of the histograms).
pub const WEIGHT_BASIS_TOL: f64 = 1e-6;

impl WeightBasis {
    pub fn new(src: &Sources) -> WeightBasis {
        // Gram matrix of the channels over all front and back weights.
        let mut g = [[0f64; 3]; 3];
        for k in src.kf.iter().chain(&src.kb) {
            for a in 0..3 {
                for b in 0..3 {
                    g[a][b] += k[a] * k[b];
                }
            }
        }
        // Greedy pivoting: add the channel least explained by the basis so far, while one
        // is left out by more than the tolerance (relative squared norm of the residual).
        let mut channels: Vec<usize> = vec![];
        loop {
            let worst = (0..3)
                .filter(|c| !channels.contains(c) && g[*c][*c] > 0.0)
                .map(|c| (c, residual(&g, &channels, c) / g[c][c]))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            match worst {
                Some((c, r)) if r > WEIGHT_BASIS_TOL * WEIGHT_BASIS_TOL => channels.push(c),
                _ => break,
            }
        }
        if channels.is_empty() {
            // No light reaches the object: one all-zero channel keeps the kernels uniform.
            channels.push(0);
        }
        let mut coef = [[0f64; 3]; 3];
        for c in 0..3 {
            if let Some(p) = channels.iter().position(|&b| b == c) {
                coef[c][p] = 1.0;
            } else if g[c][c] > 0.0 {
                let beta = solve_gram(&g, &channels, c);
                coef[c][..channels.len()].copy_from_slice(&beta[..channels.len()]);
            }
        }
        let soa = |k: &[[f64; 4]], c: usize| k.iter().map(|v| v[c] as f32).collect::<Vec<f32>>();
        WeightBasis {
            front: channels.iter().map(|&c| soa(&src.kf, c)).collect(),
            back: channels.iter().map(|&c| soa(&src.kb, c)).collect(),
            coef,
            channels,
        }
    }

    pub fn rank(&self) -> usize {
        self.channels.len()
    }

    /// Per-channel sums from the sums over the basis channels.
    #[inline]
    pub fn expand(&self, basis_sums: &[f64]) -> [f64; 3] {
        std::array::from_fn(|c| (0..self.rank()).map(|p| self.coef[c][p] * basis_sums[p]).sum())
    }
}

/// Coefficients of channel c's least-squares fit by `basis` (normal equations, at most 3x3,
/// by the shared Cholesky: the basis channels are independent by construction, so their
/// Gram matrix is positive definite).
fn solve_gram(g: &[[f64; 3]; 3], basis: &[usize], c: usize) -> [f64; 3] {
    use crate::solve::normal::{back_substitute_transposed, cholesky_semidefinite, forward_substitute};
    let n = basis.len();
    let gram: Vec<f64> = (0..n * n).map(|e| g[basis[e / n]][basis[e % n]]).collect();
    let l = cholesky_semidefinite(&gram, n, 1e-300);
    let mut beta: Vec<f64> = basis.iter().map(|&p| g[p][c]).collect();
    forward_substitute(&l, n, &mut beta);
    back_substitute_transposed(&l, n, &mut beta);
    std::array::from_fn(|i| beta.get(i).copied().unwrap_or(0.0))
}

/// Squared norm of channel c's weights left after the least-squares fit by `basis`.
fn residual(g: &[[f64; 3]; 3], basis: &[usize], c: usize) -> f64 {
    if basis.is_empty() {
        return g[c][c];
    }
    let beta = solve_gram(g, basis, c);
    let fitted: f64 = basis.iter().enumerate().map(|(i, &p)| beta[i] * g[p][c]).sum();
    (g[c][c] - fitted).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::tests::{lit, TestLight};

    #[test]
    fn the_weight_basis_has_one_channel_per_independent_light_colour() {
        let (front, side, back) = ([0.3, 0.2, 0.93], [0.9, 0.0, 0.44], [-0.2, 0.5, -0.84]);
        let cases: [(&[TestLight], usize); 5] = [
            (&[(front, [1.0, 0.8, 0.6])], 1),
            (&[(front, [0.5, 0.5, 0.5]), (side, [2.0, 2.0, 2.0])], 1),
            (&[(front, [1.0, 0.0, 0.0]), (side, [0.0, 1.0, 1.0])], 2),
            (&[(front, [1.0, 0.2, 0.0]), (side, [0.0, 1.0, 0.3]), (back, [0.2, 0.0, 1.0])], 3),
            (&[(front, [0.0, 0.0, 0.0])], 1),
        ];
        for (lights, rank) in cases {
            let src = lit(lights);
            let basis = WeightBasis::new(&src);
            assert_eq!(basis.rank(), rank, "{lights:?}");
            // Every channel of every weight is reproduced from the basis channels.
            for (j, (kf, kb)) in src.kf.iter().zip(&src.kb).enumerate() {
                let f: Vec<f64> = basis.front.iter().map(|w| w[j] as f64).collect();
                let b: Vec<f64> = basis.back.iter().map(|w| w[j] as f64).collect();
                let (ef, eb) = (basis.expand(&f), basis.expand(&b));
                for c in 0..3 {
                    let scale = kf.iter().chain(kb).fold(1e-30f64, |m, v| m.max(v.abs()));
                    assert!((ef[c] - kf[c]).abs() <= 1e-6 * scale, "{lights:?} source {j} channel {c}");
                    assert!((eb[c] - kb[c]).abs() <= 1e-6 * scale, "{lights:?} source {j} channel {c}");
                }
            }
        }
    }
}
