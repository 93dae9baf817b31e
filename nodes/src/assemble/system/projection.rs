//! The kernel projection's accumulators: per worker, a block's rows times its receivers'
//! fine histograms, added over workers in a fixed order and finished into weights and
//! centroids per channel.
//!
//! The projection uses the per-receiver fine histogram (S0 = sum K, S1 = sum K r per bin)
//! in the same pass: weight\[h\]\[k\] += a_ih Ft_i/pi S0_ik and the centroid numerator with
//! S1, accumulated per worker as a small matrix product over blocks of receivers.

use bssrdf_api::{KernelProjection, Matrix};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::pairs::{BinInfo, WeightBasis};
use crate::vector_state;

/// Per-worker accumulators of the projection, channel-major: `w[(c * m + h) * bins + k]`.
pub(super) struct ProjAcc {
    w: Vec<f64>,
    c: Vec<f64>,
    /// Sum over receivers of Ft/pi S0 and S1 per channel and bin, for a fallback centroid.
    t0: Vec<f64>,
    t1: Vec<f64>,
    /// The channels whose products are formed ([`projected_channels`]).
    chans: &'static [usize],
}

impl ProjAcc {
    pub(super) fn new(m: usize, bins: usize, chans: &'static [usize]) -> ProjAcc {
        ProjAcc {
            chans,
            w: vec![0.0; 3 * m * bins],
            c: vec![0.0; 3 * m * bins],
            t0: vec![0.0; 3 * bins],
            t1: vec![0.0; 3 * bins],
        }
    }

    pub(super) fn add(mut self, other: ProjAcc) -> ProjAcc {
        for (a, b) in
            [(&mut self.w, &other.w), (&mut self.c, &other.c), (&mut self.t0, &other.t0), (&mut self.t1, &other.t1)]
        {
            a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
        }
        self
    }
}

/// The channels whose projection is formed by products: with one weight channel, every
/// channel's rows and moments are that channel's times coef, so its projection is coef^2
/// times that channel's ([`scale_single_channel`]).
pub(super) fn projected_channels(weights: &WeightBasis) -> &'static [usize] {
    match weights.channels.as_slice() {
        [0] => &[0],
        [1] => &[1],
        [2] => &[2],
        _ => &[0, 1, 2],
    }
}

/// Fill the channels [`projected_channels`] left out from the one that was formed: the
/// products scale by coef^2 (rows and moments each carry coef), the sums over receivers by
/// coef.
pub(super) fn scale_single_channel(acc: &mut ProjAcc, weights: &WeightBasis, m: usize, bins: usize) {
    let [basis] = weights.channels.as_slice() else { return };
    for c in (0..3).filter(|c| c != basis) {
        let f = weights.coef[c][0];
        for (v, n, f) in [
            (&mut acc.w, m * bins, f * f),
            (&mut acc.c, m * bins, f * f),
            (&mut acc.t0, bins, f),
            (&mut acc.t1, bins, f),
        ] {
            let (from, to) = (basis * n, c * n);
            for k in 0..n {
                v[to + k] = f * v[from + k];
            }
        }
    }
}

/// Add a block's outer products to the projection: W\[c\]\[h\]\[k\] += a_ich S0'_ick for the
/// accumulator's channels (the sums over receivers for every channel).
pub(super) fn project_block(
    proj: &mut ProjAcc,
    s0: &[f64],
    s1: &[f64],
    rows: &[f64],
    count: usize,
    m: usize,
    bins: usize,
) {
    for b in 0..count {
        for &c in proj.chans {
            let (src0, src1) = (&s0[(b * 3 + c) * bins..][..bins], &s1[(b * 3 + c) * bins..][..bins]);
            for (t, v) in proj.t0[c * bins..][..bins].iter_mut().zip(src0) {
                *t += v;
            }
            for (t, v) in proj.t1[c * bins..][..bins].iter_mut().zip(src1) {
                *t += v;
            }
        }
    }
    // W_c += A_c^T S0_c and C_c += A_c^T S1_c over the block: (m x count) times
    // (count x bins), as strided views of the row and moment blocks.
    for &c in proj.chans {
        let a_t = MatRef::from_row_major_slice_with_stride(&rows[c * m..], count, m, 3 * m).transpose();
        for (acc, moments) in [(&mut proj.w, s0), (&mut proj.c, s1)] {
            let dst = MatMut::from_row_major_slice_mut(&mut acc[c * m * bins..][..m * bins], m, bins);
            let rhs = MatRef::from_row_major_slice_with_stride(&moments[c * bins..], count, bins, 3 * bins);
            vector_state::faer(|| matmul(dst, Accum::Add, a_t, rhs, 1.0, Par::Seq));
        }
    }
}

/// Weights and centroids per channel, keeping only bins that any pair reached.
pub(super) fn finish_projection(
    acc: &ProjAcc,
    info: &[Option<BinInfo>],
    m: usize,
    bins: usize,
    ps: f64,
) -> [KernelProjection; 3] {
    std::array::from_fn(|c| {
        let keep: Vec<usize> = (0..bins).filter(|&k| acc.t0[c * bins + k] != 0.0).collect();
        let cols = keep.len();
        let mut weight = Matrix::zeros(m, cols);
        let mut centroid = Matrix::zeros(m, cols);
        for h in 0..m {
            for (col, &k) in keep.iter().enumerate() {
                let wv = acc.w[(c * m + h) * bins + k];
                let cv = acc.c[(c * m + h) * bins + k];
                weight.data[h * cols + col] = wv;
                let mean = acc.t1[c * bins + k] / acc.t0[c * bins + k];
                let mut r = if wv != 0.0 { cv / wv } else { 0.0 };
                // With signed basis functions the weighted mean can leave its bin; the bin's
                // plain mean distance is then the better point.
                if wv != 0.0 {
                    if let Some(bi) = info[k] {
                        let (lo, hi) = (bi.r_lo * ps, bi.r_hi * ps);
                        if !(r >= lo * (1.0 - 1e-6) && r <= hi * (1.0 + 1e-6)) {
                            r = mean;
                        }
                    }
                }
                centroid.data[h * cols + col] = r;
            }
        }
        KernelProjection { weight, centroid }
    })
}
