//! The moment histogram of basis assembly: [`LitPoints`], the points a histogram must
//! visit, and [`MomentScatter`], which scatters K and K r of every pair into the bins of a
//! [`Binner`].

use super::{pair_u, Binner, Sources, WeightBasis, LANES};

/// Points per block of the histogram sweep: two chunks, so that a block's additions wait
/// on vector stores a whole block old.
pub const BLOCK_POINTS: usize = 2 * LANES;

/// The front and back points of the [`Sources`] that have a non-zero weight in some channel
/// of a [`WeightBasis`], with those weights, SoA: the only points a histogram must visit.
/// Under one distant light a pixel is lit on its front or on its mirrored back, rarely on
/// both, so this halves the pairs.
///
/// Points keep the sources' shuffled order (each source's front, then its back), and the
/// arrays are padded to whole blocks of [`BLOCK_POINTS`] with zero-weight copies of the last
/// point.
pub struct LitPoints {
    pub len: usize,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    /// `weights[p][i]`: weight of basis channel p at point i.
    pub weights: Vec<Vec<f32>>,
}

impl LitPoints {
    pub fn new(src: &Sources, basis: &WeightBasis) -> LitPoints {
        let rank = basis.rank();
        let mut pts = LitPoints { len: 0, x: vec![], y: vec![], z: vec![], weights: vec![vec![]; rank] };
        for j in 0..src.len {
            for (z, w) in [(src.zf[j], &basis.front), (src.zb[j], &basis.back)] {
                if w.iter().any(|channel| channel[j] != 0.0) {
                    pts.x.push(src.x[j]);
                    pts.y.push(src.y[j]);
                    pts.z.push(z);
                    for (out, channel) in pts.weights.iter_mut().zip(w) {
                        out.push(channel[j]);
                    }
                }
            }
        }
        pts.len = pts.x.len();
        pts.pad_to_blocks();
        pts
    }

    /// Pad to whole blocks of [`BLOCK_POINTS`] with zero-weight copies of the last point (a
    /// real position, so distances stay in range); `len` keeps the real count.
    pub fn pad_to_blocks(&mut self) {
        let Some(last) = self.x.len().checked_sub(1) else { return };
        let padded = self.x.len().div_ceil(BLOCK_POINTS) * BLOCK_POINTS;
        let (px, py, pz) = (self.x[last], self.y[last], self.z[last]);
        self.x.resize(padded, px);
        self.y.resize(padded, py);
        self.z.resize(padded, pz);
        for w in &mut self.weights {
            w.resize(padded, 0.0);
        }
    }
}

/// Interleaved copies of the histogram of [`MomentScatter`]: lane l of every chunk adds to
/// copy l % HIST_COPIES, so neighbouring additions rarely wait on each other. Eight copies
/// measured faster than sixteen (whose histogram no longer fits the L1 cache) and four.
pub const HIST_COPIES: usize = 8;

/// Scatter K and K r (r in pixel units) of every pair, front and back, into a histogram
/// over the bins of a [`Binner`], in f32, for the R channels of a [`WeightBasis`], visiting
/// only the [`LitPoints`].
///
/// The histogram is `HIST_COPIES * bins` slots of S floats (S = 2 R rounded up to a
/// power of two, so one slot is one vector load and store): slot (copy, bin) holds
/// K_p, K_p r for p < R. Each copy of a bin sums positive terms only, a few hundred with
/// the fine projection bins, so f32 keeps about six digits; [`MomentScatter::take_sums`]
/// adds the copies in f64.
pub struct MomentScatter<'a, const R: usize, const S: usize> {
    binner: Binner,
    hist: &'a mut [f32],
    bins: usize,
}

/// Slot offsets and addends of one chunk of points, from their squared distances and weights.
#[inline(always)]
fn stage_chunk<const R: usize, const S: usize, const CUT: bool>(
    binner: &Binner,
    copy: &[u32; LANES],
    u: &[f32; LANES],
    k: &[[f32; LANES]; R],
    off: &mut [u32; LANES],
    add: &mut [[f32; S]; LANES],
) {
    for l in 0..LANES {
        let r = u[l].sqrt();
        off[l] = (binner.index_with::<CUT>(u[l], r) as u32 + copy[l]) * S as u32;
        let mut a = [0f32; S];
        for p in 0..R {
            a[2 * p] = k[p][l];
            a[2 * p + 1] = k[p][l] * r;
        }
        add[l] = a;
    }
}

/// Slot offsets and addends of one block of points, in two chunks: an addend is a whole
/// slot, so the scalar loop adds it with one vector load, add and store.
#[derive(Clone, Copy)]
struct Staged<const S: usize> {
    off: [[u32; LANES]; 2],
    add: [[[f32; S]; LANES]; 2],
}

impl<'a, const R: usize, const S: usize> MomentScatter<'a, R, S> {
    /// A scatter into `hist` (of [`MomentScatter::len`]`(binner.bins())` floats, all zero)
    /// of the weights of an R-channel [`WeightBasis`], carried by the [`LitPoints`] swept.
    pub fn new(binner: Binner, hist: &'a mut [f32]) -> Self {
        let bins = binner.bins();
        assert!(S >= 2 * R && hist.len() >= Self::len(bins));
        MomentScatter { binner, hist, bins }
    }

    /// Length of the histogram for `bins` bins.
    pub fn len(bins: usize) -> usize {
        HIST_COPIES * bins * S
    }

    /// Add every pair of receiver (rx, ry, rz) with a lit point: the pairs with the other
    /// points add zero, so the sums are those over all front and back points.
    ///
    /// A block's slot offsets and addends are computed in vector registers and staged in
    /// memory; the scalar additions read them one block later, when the vector stores have
    /// long reached the cache instead of waiting on store forwarding. The loop keeps the
    /// binner and pointers in locals: the histogram is written through a raw pointer, after
    /// which the compiler would otherwise reload every field per block.
    #[inline(always)]
    pub fn sweep(&mut self, points: &LitPoints, rx: f32, ry: f32, rz: f32) {
        if self.binner.has_cut() {
            self.sweep_with::<true>(points, rx, ry, rz)
        } else {
            self.sweep_with::<false>(points, rx, ry, rz)
        }
    }

    #[inline(always)]
    fn sweep_with<const CUT: bool>(&mut self, points: &LitPoints, rx: f32, ry: f32, rz: f32) {
        let binner = self.binner;
        let base = self.hist.as_mut_ptr();
        let copy: [u32; LANES] = std::array::from_fn(|l| (l % HIST_COPIES * self.bins) as u32);
        assert!(points.weights.len() == R, "the points carry the weights of an R-channel basis");
        let weights: [&[f32]; R] = std::array::from_fn(|p| &points.weights[p][..]);
        let mut staged = [Staged::<S> { off: [[0; LANES]; 2], add: [[[0.0; S]; LANES]; 2] }; 2];
        let blocks = points.x.len() / BLOCK_POINTS;
        let whole = blocks * BLOCK_POINTS;
        // Every array holds `whole` entries or more, so the chunk reads below need no bounds
        // checks (they cost a compare and branch per array per chunk).
        let lengths = [points.x.len(), points.y.len(), points.z.len()];
        assert!(lengths.into_iter().chain(weights.iter().map(|w| w.len())).all(|n| n >= whole));
        #[inline(always)]
        fn chunk_of(v: &[f32], j0: usize) -> [f32; LANES] {
            debug_assert!(j0 + LANES <= v.len());
            // SAFETY: j0 + LANES <= whole <= v.len(), asserted above for every array read.
            unsafe { *v.as_ptr().add(j0).cast::<[f32; LANES]>() }
        }
        for n in 0..=blocks {
            let (cur, prev) = staged.split_at_mut(1);
            let (cur, prev) = if n % 2 == 0 { (&mut cur[0], &prev[0]) } else { (&mut prev[0], &cur[0]) };
            if n < blocks {
                for half in 0..2 {
                    let j0 = n * BLOCK_POINTS + half * LANES;
                    let (x, y, z) = (chunk_of(&points.x, j0), chunk_of(&points.y, j0), chunk_of(&points.z, j0));
                    let mut u = [0f32; LANES];
                    for l in 0..LANES {
                        u[l] = pair_u(rx, ry, rz, x[l], y[l], z[l]);
                    }
                    let k: [[f32; LANES]; R] = std::array::from_fn(|p| chunk_of(weights[p], j0));
                    stage_chunk::<R, S, CUT>(&binner, &copy, &u, &k, &mut cur.off[half], &mut cur.add[half]);
                }
            }
            if n > 0 {
                // The barrier keeps the compiler from extracting lanes from registers with
                // shuffles, which cost more than loads.
                let st = std::hint::black_box(prev);
                for half in 0..2 {
                    for l in 0..LANES {
                        // SAFETY: Binner::index < bins, and the copy offset keeps the slot
                        // below HIST_COPIES * bins, the histogram's length in slots (checked
                        // in `new`).
                        let slot = unsafe { &mut *base.add(st.off[half][l] as usize).cast::<[f32; S]>() };
                        let add = st.add[half][l];
                        let mut v = *slot;
                        for e in 0..S {
                            v[e] += add[e];
                        }
                        *slot = v;
                    }
                }
            }
        }
    }

    /// Per bin, the sums over copies of K_p and K_p r per basis channel p, in f64:
    /// `out[bin * S + 2 p]` and `out[bin * S + 2 p + 1]`. Leaves the histogram zeroed for
    /// the next sweep.
    #[inline(always)]
    pub fn take_sums(&mut self, out: &mut Vec<f64>) {
        let n = self.bins * S;
        out.clear();
        out.resize(n, 0.0);
        let hist = &mut self.hist[..HIST_COPIES * n];
        // Eight floats of every copy at a time, so the conversions and additions vectorise.
        const W: usize = 8;
        let whole = n / W * W;
        for (e0, o) in (0..whole).step_by(W).zip(out.chunks_exact_mut(W)) {
            let mut acc = [0f64; W];
            for copy in 0..HIST_COPIES {
                let src: &[f32; W] = hist[copy * n + e0..][..W].try_into().expect("W floats");
                for l in 0..W {
                    acc[l] += src[l] as f64;
                }
            }
            o.copy_from_slice(&acc);
        }
        for (e, o) in out.iter_mut().enumerate().skip(whole) {
            *o = (0..HIST_COPIES).map(|copy| hist[copy * n + e] as f64).sum();
        }
        hist.fill(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::tests::lit;

    #[test]
    fn lit_points_are_every_point_with_a_weight_once_and_nothing_else() {
        let (front, side) = ([0.3, 0.2, 0.93], [0.9, 0.0, 0.44]);
        for lights in [&[(front, [1.0, 0.8, 0.6])][..], &[(front, [1.0, 0.0, 0.0]), (side, [0.0, 1.0, 1.0])]] {
            let src = lit(lights);
            let basis = WeightBasis::new(&src);
            let points = LitPoints::new(&src, &basis);
            let mut expected = vec![];
            for j in 0..src.len {
                for (z, w) in [(src.zf[j], &basis.front), (src.zb[j], &basis.back)] {
                    let weights: Vec<f32> = w.iter().map(|c| c[j]).collect();
                    if weights.iter().any(|&v| v != 0.0) {
                        expected.push((src.x[j], src.y[j], z, weights));
                    }
                }
            }
            assert_eq!(points.len, expected.len(), "{lights:?}");
            assert!(points.len < 2 * src.len, "some point is unlit under {lights:?}");
            for (i, (x, y, z, w)) in expected.iter().enumerate() {
                assert_eq!((points.x[i], points.y[i], points.z[i]), (*x, *y, *z));
                assert_eq!(&(0..basis.rank()).map(|p| points.weights[p][i]).collect::<Vec<_>>(), w);
            }
            assert_eq!(points.x.len() % BLOCK_POINTS, 0);
            assert!(points.weights.iter().all(|w| w[points.len..].iter().all(|&v| v == 0.0)));
        }
    }
}
