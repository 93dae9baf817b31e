//! The far field of the assemblies (`exact: false`): a receiver's histogram of K and K r
//! over distance bins is formed from its near pixels exactly and from distant tiles of
//! sources through their moments, so that a row costs about the near field plus a few
//! hundred tiles instead of every source.
//!
//! - Sources are the tiles of [`Pyramid`] (4^k x 4^k pixels, per side), receivers go in
//!   squares of [`RECEIVER_BLOCK`](crate::pairs::pyramid::RECEIVER_BLOCK) pixels, and each square gets one list of exact near
//!   chunks and one of far tile summaries from [`Pyramid::gather`] with [`OPEN_ROWS`].
//! - The near chunks are swept by the same [`MomentScatter`] as the exact path, with the
//!   same f32 weights and distances, so near pairs land in the same bins with the same sums.
//! - A far tile with centroid c at x = c - r from receiver r has squared distances of mean
//!   u + tr M and variance 4 x^T M x (M its second moments per unit weight). Its weight is
//!   spread uniformly over the box of u with that mean and variance, and the box is cut by
//!   the bin edges exactly: a tile straddling a basis cell's edge is split between the two
//!   cells the way its points straddle it, to second order, instead of going whole to one.
//!   The boxes are added as steps of density at their two ends ([`Steps`]), integrated
//!   over each bin once per receiver: a tile costs two additions whatever the number of
//!   bins its box covers (the fine projection bins are 2 % of r wide, a box up to 60 %).
//!
//! The error against the all-pairs sums is measured by the tests below.
//!
//! [`MomentScatter`]: crate::pairs::MomentScatter

use crate::pairs::pyramid::{squared_distance_spread, Opening, Pyramid, TileList};
use crate::pairs::{Binner, LitPoints, Sources, LANES};

/// When a tile may stand for its points in a row: the opening of `render`'s far field for
/// profiles with jumps (radius at most 0.4 of the distance, from 16 x 16 tiles up; 4 x 4
/// tiles are exact), since a row is the sum over a piecewise-constant indicator.
pub(crate) const OPEN_ROWS: Opening = Opening { theta: 0.4, min_level: 2 };

/// The far field of one assembly: the pyramid, its near chunks in the weight-basis channels
/// and the bins' edges in u.
pub(crate) struct FarField {
    pyramid: Pyramid,
    /// The pixels of every level-1 tile as one chunk of [`LANES`] points, in the f32 weights
    /// of the [`WeightBasis`](crate::pairs::WeightBasis) channels (`weights[p]`).
    chunks: LitPoints,
    /// The RGB channel of each weight-basis channel.
    channels: Vec<usize>,
    /// `edges[k]`: the smallest squared distance (pixel units) that the binner puts in bin
    /// k or above; one more entry closes the last bin.
    edges: Vec<Edge>,
}

impl FarField {
    pub(crate) fn new(src: &Sources, size: (usize, usize), channels: &[usize], binner: &Binner) -> FarField {
        let pyramid = Pyramid::new(src, size.0, size.1);
        let rank = channels.len();
        let n = 2 * pyramid.level1_tiles() * LANES;
        let mut chunks = LitPoints {
            len: n,
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            weights: vec![Vec::with_capacity(n); rank],
        };
        for chunk in 0..2 * pyramid.level1_tiles() {
            for (c, k) in pyramid.chunk_points(chunk) {
                chunks.x.push(c[0] as f32);
                chunks.y.push(c[1] as f32);
                chunks.z.push(c[2] as f32);
                for (w, &ch) in chunks.weights.iter_mut().zip(channels) {
                    w.push(k[ch] as f32);
                }
            }
        }
        let edges = bin_starts(binner).into_iter().map(Edge::new).collect();
        FarField { pyramid, chunks, channels: channels.to_vec(), edges }
    }

    /// Fill `near` and `far` with what the receivers inside the box [lo, hi] see: the near
    /// chunks' points (padded to whole blocks of [`BLOCK_POINTS`](crate::pairs::BLOCK_POINTS)) and the far summaries.
    pub(crate) fn gather(
        &self,
        lo: [f64; 3],
        hi: [f64; 3],
        scratch: &mut Vec<u32>,
        near: &mut LitPoints,
        far: &mut TileList,
    ) {
        scratch.clear();
        far.clear();
        let top = self.pyramid.top();
        for side in 0..2 {
            self.pyramid.gather(top, side, 0, lo, hi, OPEN_ROWS, scratch, &mut |t| far.push(t, &self.channels));
        }
        near.x.clear();
        near.y.clear();
        near.z.clear();
        near.weights.resize_with(self.channels.len(), Vec::new);
        near.weights.iter_mut().for_each(Vec::clear);
        for &chunk in scratch.iter() {
            let range = chunk as usize * LANES..(chunk as usize + 1) * LANES;
            near.x.extend_from_slice(&self.chunks.x[range.clone()]);
            near.y.extend_from_slice(&self.chunks.y[range.clone()]);
            near.z.extend_from_slice(&self.chunks.z[range.clone()]);
            for (w, all) in near.weights.iter_mut().zip(&self.chunks.weights) {
                w.extend_from_slice(&all[range.clone()]);
            }
        }
        near.len = near.x.len();
        // A chunk has LANES points, a sweep block two chunks.
        near.pad_to_blocks();
        far.pad();
    }

    /// Add the far tiles of `far`, seen from receiver `r` (pixel units), to the per-bin sums
    /// `sums` of K_p (at `bin * S + 2 p`) and K_p r (next to it), r in pixels.
    #[inline(always)]
    pub(crate) fn deposit<const R: usize, const S: usize>(
        &self,
        binner: &Binner,
        far: &TileList,
        r: [f64; 3],
        steps: &mut Steps,
        sums: &mut [f64],
    ) {
        let bins = self.edges.len() - 1;
        steps.prepare(bins, R);
        let (mut first, mut last) = (usize::MAX, 0usize);
        // Lane by lane in chunks (padded with zero-weight tiles), so that the box arithmetic
        // vectorises; the steps are then added one by one.
        let n = far.len();
        debug_assert!(n.is_multiple_of(LANES));
        for j0 in (0..n).step_by(LANES) {
            // Slices, not copies: the chunk is read in place.
            let c: [&[f64]; 3] = std::array::from_fn(|d| &far.c[d][j0..j0 + LANES]);
            let m: [&[f64]; 6] = std::array::from_fn(|e| &far.m[e][j0..j0 + LANES]);
            let trace = &far.trace[j0..j0 + LANES];
            let (mut a, mut b, mut inv) = ([0f64; LANES], [0f64; LANES], [0f64; LANES]);
            let (mut a15, mut b15) = ([0f64; LANES], [0f64; LANES]);
            let (mut ba, mut bb) = ([0usize; LANES], [0usize; LANES]);
            for l in 0..LANES {
                let x = [c[0][l] - r[0], c[1][l] - r[1], c[2][l] - r[2]];
                let (mean, q) = squared_distance_spread(x, std::array::from_fn(|e| m[e][l]), trace[l]);
                // A box of half-width sqrt(3) sigma has the variance 4 x^T M x; the floor
                // keeps its density finite and changes nothing at 1e-6 of u.
                let half = (12.0 * q.max(0.0)).sqrt().max(1e-6 * mean + 1e-30);
                a[l] = (mean - half).max(0.0);
                b[l] = mean + half;
                inv[l] = 1.0 / (b[l] - a[l]);
                let (ra, rb) = (a[l].sqrt(), b[l].sqrt());
                a15[l] = a[l] * ra;
                b15[l] = b[l] * rb;
                ba[l] = bin_at(binner, a[l], ra, bins);
                bb[l] = bin_at(binner, b[l], rb, bins);
            }
            for l in 0..LANES {
                first = first.min(ba[l]);
                last = last.max(bb[l]);
                for p in 0..R {
                    let rho = far.k[p][j0 + l] * inv[l];
                    steps.add(ba[l], p, rho, a[l], a15[l]);
                    steps.add(bb[l], p, -rho, b[l], b15[l]);
                }
            }
        }
        if first > last {
            return;
        }
        // Integrate the step density bin by bin: a bin [u0, u1) gets rho_run (u1 - u0) from the
        // density entering it and, for each step inside it at v, rho (u1 - v); and as much
        // times sqrt(u) to the sums of K r.
        let mut run = [0f64; R];
        for k in first..=last {
            let (lo, hi) = (&self.edges[k], &self.edges[k + 1]);
            for (p, run) in run.iter_mut().enumerate() {
                let [c0, c1, c3] = steps.get(k, p);
                let s0 = *run * (hi.u - lo.u) + c0 * hi.u - c1;
                let s1 = *run * (hi.u15 - lo.u15) + c0 * hi.u15 - (2.0 / 3.0) * c3;
                sums[k * S + 2 * p] += s0;
                sums[k * S + 2 * p + 1] += s1;
                *run += c0;
            }
        }
        steps.clear(first, last);
    }
}

/// A bin edge u and 2/3 u^1.5, the integral of sqrt(u) from 0.
#[derive(Clone, Copy, Debug)]
struct Edge {
    u: f64,
    u15: f64,
}

impl Edge {
    fn new(u: f64) -> Edge {
        Edge { u, u15: (2.0 / 3.0) * u * u.sqrt() }
    }
}

/// The bin of squared distance u (distance r), as the binner puts an f32 pair there.
#[inline(always)]
fn bin_at(binner: &Binner, u: f64, r: f64, bins: usize) -> usize {
    (binner.index(u as f32, r as f32) as usize).min(bins - 1)
}

/// Per bin, the smallest f32 u the binner puts in it or above (bins are intervals of u in
/// index order), found by bisection on the bit patterns of positive floats, which order
/// like the floats; then a closing entry past the last bin's start.
fn bin_starts(binner: &Binner) -> Vec<f64> {
    let bins = binner.bins();
    let index = |bits: u32| {
        let u = f32::from_bits(bits);
        binner.index(u, u.sqrt()) as usize
    };
    let top = f32::MAX.to_bits();
    let mut starts: Vec<f64> = (0..bins)
        .map(|k| {
            if k == 0 {
                return 0.0;
            }
            // Smallest bit pattern whose bin is >= k, or past the top if none.
            let (mut lo, mut hi) = (0u32, top + 1);
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if index(mid) >= k {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            if lo > top {
                f64::MAX
            } else {
                f32::from_bits(lo) as f64
            }
        })
        .collect();
    // Bins beyond every reachable u keep an empty range at the end.
    let last = *starts.last().expect("a binner has bins");
    let close = if last < f64::MAX { last * 2.0 + 1.0 } else { last };
    for s in starts.iter_mut().filter(|s| **s == f64::MAX) {
        *s = close;
    }
    starts.push(close);
    starts
}

/// Steps of the far density per bin and channel, for [`FarField::deposit`]: the sums of
/// rho, rho v and rho v^1.5 over the steps at v inside the bin (rho the change of density).
#[derive(Default)]
pub(crate) struct Steps {
    values: Vec<[f64; 3]>,
    rank: usize,
}

impl Steps {
    /// Size for `bins` bins of `rank` channels; every entry is zero between deposits.
    #[inline(always)]
    fn prepare(&mut self, bins: usize, rank: usize) {
        if self.values.len() != bins * rank {
            self.rank = rank;
            self.values.clear();
            self.values.resize(bins * rank, [0.0; 3]);
        }
    }

    /// Zero bins first..=last, the only ones a deposit touched.
    #[inline(always)]
    fn clear(&mut self, first: usize, last: usize) {
        self.values[first * self.rank..(last + 1) * self.rank].fill([0.0; 3]);
    }

    #[inline(always)]
    fn add(&mut self, bin: usize, p: usize, rho: f64, v: f64, v15: f64) {
        let e = &mut self.values[bin * self.rank + p];
        e[0] += rho;
        e[1] += rho * v;
        e[2] += rho * v15;
    }

    #[inline(always)]
    fn get(&self, bin: usize, p: usize) -> [f64; 3] {
        self.values[bin * self.rank + p]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::irradiance_maps::{compute, light_directions};
    use crate::assemble::system::assemble;
    use crate::optics::material;
    use crate::pairs::testing::{key_light, sphere};
    use crate::pairs::Receivers;
    use bssrdf_api::{Basis, BasisKind, Progress};

    /// Relative RMS of `fast` against `exact` over all entries.
    fn relative_rms(fast: &[f64], exact: &[f64]) -> f64 {
        let num: f64 = fast.iter().zip(exact).map(|(f, e)| (f - e).powi(2)).sum();
        let den: f64 = exact.iter().map(|e| e * e).sum();
        (num / den).sqrt()
    }

    /// Bounds on the far field against the all-pairs sums, per basis: (entries of A, A x for
    /// a dipole's bin values, the projection's A^T b(Rd)). Measured on this 150-pixel sphere
    /// with bins 7.5 pixels wide: a piecewise-constant row entry is off by 3.6e-2 RMS, since
    /// the exact sum counts lattice points on either side of each bin edge and a summary
    /// spreads a tile smoothly, while A x is within 5e-4 and the projection 2.4e-3; the
    /// gaussian basis, smooth, 1.5e-3 per entry.
    const BOUNDS: [(BasisKind, [f64; 3]); 3] = [
        (BasisKind::PiecewiseConstant, [5e-2, 1e-3, 4e-3]),
        (BasisKind::PiecewiseLinear, [3e-2, 1e-3, 3e-3]),
        (BasisKind::Gaussian, [3e-3, 1e-3, 1e-3]),
    ];

    #[test]
    fn far_rows_and_projection_match_the_exact_sums() {
        let n = 160;
        let s = sphere(n, 0.1, 7.5);
        let irr = compute(&s, &light_directions(&key_light(), "lights").unwrap(), 1.3);
        let receivers: Vec<u32> = (0..s.mask.len()).filter(|&p| s.mask.data[p]).map(|p| p as u32).collect();
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, receivers);
        for (kind, [rows_bound, image_bound, projection_bound]) in BOUNDS {
            let basis = Basis { kind, count: 20, radius: 15.0 };
            let run = |exact| {
                let t = std::time::Instant::now();
                let out = assemble(&s, &src, &rec, basis, true, exact, &Progress::silent());
                (out, t.elapsed())
            };
            let ((exact, te), (fast, tf)) = (run(true), run(false));
            let rows = relative_rms(&fast.rows, &exact.rows);
            let (pe, pf) = (exact.projection.unwrap(), fast.projection.unwrap());
            let weights = relative_rms(&pf[1].weight.data, &pe[1].weight.data);
            println!("{kind:?}: rows {rows:.2e}, projection weights {weights:.2e} ({te:?} exact, {tf:?} far)");
            // What the estimate and the dipole fit see: A x for a dipole's bin values, and the
            // projection's A^T b(Rd).
            for name in ["marble", "skin1", "ketchup"] {
                let d = material(name).unwrap().dipoles(1.3)[1];
                let m = basis.count;
                let x: Vec<f64> = (0..m).map(|h| d.rd((h as f64 + 0.5) * basis.radius / m as f64)).collect();
                let image = |rows: &[f64]| -> Vec<f64> {
                    rows.chunks(3 * m).map(|r| r[m..2 * m].iter().zip(&x).map(|(a, x)| a * x).sum()).collect()
                };
                let g = |p: &bssrdf_api::KernelProjection| -> Vec<f64> {
                    (0..m)
                        .map(|h| p.weight.row(h).iter().zip(p.centroid.row(h)).map(|(w, c)| w * d.rd(*c)).sum())
                        .collect()
                };
                let ax = relative_rms(&image(&fast.rows), &image(&exact.rows));
                let gp = relative_rms(&g(&pf[1]), &g(&pe[1]));
                println!("  {name}: A x {ax:.2e}, projection of Rd {gp:.2e}");
                assert!(ax < image_bound, "{kind:?}, {name}: A x {ax:.2e}");
                assert!(gp < projection_bound, "{kind:?}, {name}: projection {gp:.2e}");
            }
            assert!(rows < rows_bound, "{kind:?}: rows {rows:.2e}");
        }
    }
}
