//! A synthetic capture for the tests of `dipole_fit` and its objective: a linear system,
//! its kernel projection and the exact least-squares weights of known dipoles.

use bssrdf_api::{
    Basis, BasisKind, ChannelProfile, ChannelSystem, DipoleParams, DistanceUnit, KernelProjection, LinearSystem,
    Matrix, Profile,
};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

const RADIUS: f64 = 16.0;
pub(in crate::fit) const BINS: usize = 20;

/// Pairs of one receiver: (distance, kernel weight).
fn pairs(rng: &mut Xoshiro256PlusPlus) -> Vec<(f64, f64)> {
    (0..300)
        .map(|j| {
            let u: f64 = rng.random();
            // Half the pairs crowd near 0, as on a surface seen at pixel scale, half spread
            // out past the basis radius.
            let r = if j % 2 == 0 { 1.5 * RADIUS * u * u } else { 1.5 * RADIUS * u };
            (r, 0.2 + rng.random::<f64>())
        })
        .collect()
}

/// Least squares by the normal equations (the shared Cholesky), over the columns not in
/// `dropped` (their weights are exactly 0).
fn least_squares(a: &Matrix, b: &[f64], dropped: &[usize]) -> Vec<f64> {
    use crate::solve::normal::{back_substitute_transposed, cholesky, forward_substitute};
    let cols: Vec<usize> = (0..a.cols).filter(|h| !dropped.contains(h)).collect();
    let n = cols.len();
    let mut m = vec![vec![0.0; n + 1]; n];
    for (i, bi) in b.iter().enumerate() {
        for (p, &hp) in cols.iter().enumerate() {
            for (q, &hq) in cols.iter().enumerate() {
                m[p][q] += a.get(i, hp) * a.get(i, hq);
            }
            m[p][n] += a.get(i, hp) * bi;
        }
    }
    let gram: Vec<f64> = (0..n * n).map(|e| m[e / n][e % n]).collect();
    let l = cholesky(&gram, n, 0.0).expect("the kept columns are independent");
    let mut x: Vec<f64> = (0..n).map(|p| m[p][n]).collect();
    forward_substitute(&l, n, &mut x);
    back_substitute_transposed(&l, n, &mut x);
    let mut w = vec![0.0; a.cols];
    for (p, &h) in cols.iter().enumerate() {
        w[h] = x[p];
    }
    w
}

/// A synthetic capture of a material: the same pair geometry for every channel, the
/// radiances of each channel's dipole, the exact least-squares weights.
pub(in crate::fit) fn synthetic(
    dipoles: &[DipoleParams],
    dropped: &[usize],
    with_projection: bool,
) -> (LinearSystem, Profile) {
    synthetic_with(dipoles, dropped, with_projection, false)
}

/// With `tie`, the last column of A is half the one before it (a singular A^T A), and the
/// raw weights share that pair's weight between both columns, which leaves A w unchanged.
pub(in crate::fit) fn synthetic_with(
    dipoles: &[DipoleParams],
    dropped: &[usize],
    with_projection: bool,
    tie: bool,
) -> (LinearSystem, Profile) {
    let basis = Basis { kind: BasisKind::PiecewiseConstant, count: BINS, radius: RADIUS };
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(42);
    let receivers: Vec<Vec<(f64, f64)>> = (0..300).map(|_| pairs(&mut rng)).collect();
    let n = receivers.len();
    // Fine bins: [0, r_lo) then log-spaced up to the largest distance.
    let fine = 300;
    let (r_lo, r_hi) = (0.01, 1.5 * RADIUS);
    let fine_bin = |r: f64| {
        if r < r_lo {
            0
        } else {
            (1 + ((r / r_lo).ln() / (r_hi / r_lo).ln() * (fine - 1) as f64) as usize).min(fine - 1)
        }
    };
    let mut a = Matrix::zeros(n, BINS);
    for (i, ps) in receivers.iter().enumerate() {
        for &(r, k) in ps {
            let h = (r / RADIUS * BINS as f64) as usize;
            if h < BINS {
                a.row_mut(i)[h] += k;
            }
        }
        if tie {
            let row = a.row_mut(i);
            row[BINS - 1] = 0.5 * row[BINS - 2];
        }
    }
    let mut weight = Matrix::zeros(BINS, fine);
    let mut moment = Matrix::zeros(BINS, fine);
    for (i, ps) in receivers.iter().enumerate() {
        let mut sum = vec![0.0; fine];
        let mut sum_r = vec![0.0; fine];
        for &(r, k) in ps {
            sum[fine_bin(r)] += k;
            sum_r[fine_bin(r)] += k * r;
        }
        for h in 0..BINS {
            let aih = a.get(i, h);
            for f in 0..fine {
                weight.row_mut(h)[f] += aih * sum[f];
                moment.row_mut(h)[f] += aih * sum_r[f];
            }
        }
    }
    let centroid = Matrix {
        rows: BINS,
        cols: fine,
        data: weight.data.iter().zip(&moment.data).map(|(w, m)| if *w > 0.0 { m / w } else { 0.0 }).collect(),
    };
    let projection = KernelProjection { weight, centroid };
    let mut channels = Vec::new();
    let mut profile_channels = Vec::new();
    for d in dipoles {
        let b: Vec<f64> = receivers.iter().map(|ps| ps.iter().map(|&(r, k)| k * d.rd(r)).sum()).collect();
        let w = if tie {
            let mut solve_without: Vec<usize> = dropped.to_vec();
            solve_without.push(BINS - 1);
            let mut w = least_squares(&a, &b, &solve_without);
            // Moving t from column BINS - 2 to BINS - 1 as 2t keeps A w.
            let t = 0.2 * w[BINS - 2];
            w[BINS - 2] -= t;
            w[BINS - 1] = 2.0 * t;
            w
        } else {
            least_squares(&a, &b, dropped)
        };
        profile_channels.push(ChannelProfile { raw: Some((basis, w)), ..Default::default() });
        channels.push(ChannelSystem { a: a.clone(), b, projection: with_projection.then(|| projection.clone()) });
    }
    let system = LinearSystem {
        basis,
        unit: DistanceUnit::Mm,
        receivers: (0..n as u32).collect(),
        width: n,
        height: 1,
        channels,
    };
    (system, Profile { unit: DistanceUnit::Mm, channels: profile_channels })
}
