//! The pass over all pairs that forms the rows of an assembly, and with a projection the
//! per-receiver fine histograms it reads.
//!
//! Row i of channel c is a_ih = Ft_i/pi * sum_j (K_j B_h(r_ij) + Kb_j B_h(rb_ij)) (Eq. 7).
//! Every basis is formed from one histogram of K and K r over distance bins
//! ([`MomentScatter`]), S0 and S1 per bin:
//! - piecewise constant and piecewise linear: bins that refine the basis cells and, with
//!   projection, fine log-spaced distance bins. Rows follow exactly: a bin lies in one cell,
//!   where an indicator is constant and a hat function linear in r, so
//!   sum K B_h = alpha S0 + beta S1;
//! - gaussian, Hermite and Legendre: always the fine log-spaced bins, refined further by
//!   [`SMOOTH_CELLS`] uniform cells over [0, R]. Each function is replaced on a bin by its
//!   tangent at the bin's middle c, B_h(c) + B_h'(c) (r - c), which the two sums give
//!   exactly: sum K B_h = (B_h(c) - c B_h'(c)) S0 + B_h'(c) S1 ([`SmoothTable`]). What is
//!   left is B_h'' (r - c)^2 / 2 per pair, under 1e-4 of a row for the bases' sizes up to
//!   30 (see the tests), at a small fraction of the cost of evaluating m functions at every
//!   pair.
//!
//! The histogram adds the weights of the channels of a [`WeightBasis`] (one for a single
//! light) in f32 and expands them to RGB per bin in f64. With `exact` it visits every lit
//! front and back point ([`LitPoints`]; the other pairs add zero); otherwise the near points
//! of the receiver's square, and the far tiles add their sums through [`super::far`].

use bssrdf_api::{Basis, BasisKind, KernelProjection, Progress, Surface};
use rayon::prelude::*;

use super::far::{FarField, Steps};
use super::projection::{finish_projection, project_block, projected_channels, scale_single_channel, ProjAcc};
use crate::pairs::pyramid::{receiver_squares, TileList};
use crate::pairs::{dispatch, BinInfo, Binner, Kernel, LitPoints, MomentScatter, Receivers, Sources, WeightBasis};

/// Fine projection bins: quantum 0 is r < pixel_size / 4 (u < 2^-4 px^2), then 2^4 slices
/// per octave of u, a distance ratio of 1.016 to 1.031 per bin (2^(1/32) = 1.022 on average).
pub const PROJECTION_MIN_EXP: i32 = -4;
pub const PROJECTION_BITS: u32 = 4;

/// Receivers per block of the parallel loop and of the projection's matrix product.
const BLOCK: usize = 16;

/// Receiver segments whose projection partial sums are added in a fixed order: enough for
/// load balance on many cores, few enough that their accumulators stay cheap.
const SEGMENTS: usize = 32;

/// Uniform cells over [0, R] that refine the fine log-spaced bins for the smooth bases: at
/// large distances a log bin (about 2 % of r wide) is too wide for the tangent of a
/// degree-30 polynomial, a cell of R / 1024 is not.
pub const SMOOTH_CELLS: usize = 4096;

/// The cells of a basis in pixel units as a [`Binner`] coarse grid (scale, cap, cut):
/// piecewise-constant bins, piecewise-linear cells with a cut at R, or one cut at R.
pub(crate) fn basis_grid(basis: &Basis, ps: f64) -> (f64, usize, f64) {
    let m = basis.count;
    let r_px = basis.radius / ps;
    match basis.kind {
        BasisKind::PiecewiseConstant => (m as f64 / r_px, m, f64::INFINITY),
        BasisKind::PiecewiseLinear if m == 1 => (0.0, 0, r_px * r_px),
        BasisKind::PiecewiseLinear => ((m - 1) as f64 / r_px, m - 1, r_px * r_px),
        _ => (0.0, 0, r_px * r_px),
    }
}

/// The binner of the moment histogram for a basis (pixel units), fine or not.
pub(crate) fn moment_binner(basis: &Basis, ps: f64, projection: bool, max_u: f64) -> Binner {
    let (scale, cap, cut) = match basis.kind {
        BasisKind::PiecewiseConstant | BasisKind::PiecewiseLinear => basis_grid(basis, ps),
        _ => {
            let r_px = basis.radius / ps;
            (SMOOTH_CELLS as f64 / r_px, SMOOTH_CELLS, r_px * r_px)
        }
    };
    if projection || is_smooth(basis) {
        Binner::fine(PROJECTION_MIN_EXP, PROJECTION_BITS, max_u, scale, cap, cut)
    } else {
        Binner::coarse(scale, cap, cut)
    }
}

/// The f32 histogram of [`MomentScatter`] and its copies summed in f64: per bin and weight
/// basis channel p, S0 = sum K_p at `sums[bin * S + 2 p]` and S1 = sum K_p r (r in pixels)
/// next to it. Everything per RGB channel is formed from these with the basis's `coef`.
struct Histogram {
    hist: Vec<f32>,
    sums: Vec<f64>,
    /// Rows in weight basis channels, `[p][h]`, before they are expanded to RGB.
    basis_rows: Vec<f64>,
}

/// Scratch of one worker, reused across blocks.
struct Worker {
    histogram: Histogram,
    /// Ft/pi S0 and Ft/pi S1 (surface unit) of the block's receivers: `[b][c][k]`.
    s0: Vec<f64>,
    s1: Vec<f64>,
    proj: Option<ProjAcc>,
    /// The far field's step densities.
    steps: Steps,
}

/// Everything the per-block kernel needs, shared by all workers.
struct Setup<'a> {
    basis: Basis,
    ps: f64,
    weights: &'a WeightBasis,

    rec: &'a Receivers,
    binner: Binner,
    info: Vec<Option<BinInfo>>,
    /// Per bin, the basis cell its pairs fall in ([`BinInfo::coarse`]), or [`NO_CELL`] for
    /// bins no pair reaches and pairs beyond the basis: the only part of `info` the rows use.
    cells: Vec<u32>,
    /// The tangent coefficients of a smooth basis.
    smooth: Option<SmoothTable>,
    projection: bool,
}

/// What the receivers of a block sweep: every lit point (`exact`), or the far field with the
/// near points and far tiles of their square.
#[derive(Clone, Copy)]
enum Sweep<'b> {
    AllPairs(&'b LitPoints),
    FarField { field: &'b FarField, near: &'b LitPoints, far: &'b TileList },
}

struct BlockJob<'a, 'b, const R: usize, const S: usize> {
    setup: &'a Setup<'a>,
    worker: &'b mut Worker,
    /// Receivers first..first + rows.len() / (3 m); rows laid out `[i][c][h]`.
    first: usize,
    rows: &'b mut [f64],
    sweep: Sweep<'b>,
}

impl Histogram {
    /// Sweep receiver (rx, ry, rz) through the moment histogram and leave the per-bin sums
    /// in `sums` (and the histogram zeroed).
    #[inline(always)]
    fn sweep<const R: usize, const S: usize>(&mut self, binner: Binner, points: &LitPoints, at: (f32, f32, f32)) {
        let mut scatter = MomentScatter::<R, S>::new(binner, &mut self.hist);
        scatter.sweep(points, at.0, at.1, at.2);
        scatter.take_sums(&mut self.sums);
    }
}

impl<const R: usize, const S: usize> Kernel for BlockJob<'_, '_, R, S> {
    #[inline(always)]
    fn run(&mut self) {
        let s = self.setup;
        let m = s.basis.count;
        let bins = s.binner.bins();
        let count = self.rows.len() / (3 * m);
        for b in 0..count {
            let i = self.first + b;
            let (rx, ry, rz) = (s.rec.x[i], s.rec.y[i], s.rec.z[i]);
            let ft = s.rec.ft_over_pi[i];
            let w = &mut *self.worker;
            let this = &mut self.rows[b * 3 * m..(b + 1) * 3 * m];
            let at = (rx, ry, rz);
            match self.sweep {
                Sweep::AllPairs(points) => w.histogram.sweep::<R, S>(s.binner, points, at),
                Sweep::FarField { field, near, far } => {
                    w.histogram.sweep::<R, S>(s.binner, near, at);
                    let r = [rx as f64, ry as f64, rz as f64];
                    field.deposit::<R, S>(&s.binner, far, r, &mut w.steps, &mut w.histogram.sums);
                }
            }
            let h = &mut w.histogram;
            hist_rows::<R, S>(&s.basis, s.ps, &s.cells, s.smooth.as_ref(), &h.sums, &mut h.basis_rows);
            for c in 0..3 {
                for (cell, out) in this[c * m..(c + 1) * m].iter_mut().enumerate() {
                    *out = (0..R).map(|p| s.weights.coef[c][p] * h.basis_rows[p * m + cell]).sum();
                }
            }
            this.iter_mut().for_each(|v| *v *= ft);
            if s.projection {
                let w = &mut *self.worker;
                let s0 = &mut w.s0[b * 3 * bins..(b + 1) * 3 * bins];
                let s1 = &mut w.s1[b * 3 * bins..(b + 1) * 3 * bins];
                let sums = &w.histogram.sums;
                // Only the channels whose projection is formed (see `projected_channels`).
                for &c in projected_channels(s.weights) {
                    let coef = s.weights.coef[c];
                    let (s0, s1) = (&mut s0[c * bins..][..bins], &mut s1[c * bins..][..bins]);
                    for (k, slot) in sums.chunks_exact(S).enumerate().take(bins) {
                        let (mut k0, mut k1) = (0.0, 0.0);
                        for p in 0..R {
                            k0 += coef[p] * slot[2 * p];
                            k1 += coef[p] * slot[2 * p + 1];
                        }
                        s0[k] = ft * k0;
                        s1[k] = ft * s.ps * k1;
                    }
                }
            }
        }
        let w = &mut *self.worker;
        if let Some(proj) = w.proj.as_mut() {
            project_block(proj, &w.s0, &w.s1, self.rows, count, m, bins);
        }
    }
}

/// The cell of a bin that no pair reaches or whose pairs lie beyond the basis.
const NO_CELL: u32 = u32::MAX;

/// Rows in weight basis channels (`out[p * m + h]`) from the per-bin sums: sum K_p B_h over
/// the pairs of each bin, exactly. Inlined into the dispatched kernel, so it is compiled for
/// its vector instructions.
#[inline(always)]
fn hist_rows<const R: usize, const S: usize>(
    basis: &Basis,
    ps: f64,
    cells: &[u32],
    smooth: Option<&SmoothTable>,
    sums: &[f64],
    out: &mut [f64],
) {
    let m = basis.count;
    out.fill(0.0);
    if let Some(table) = smooth {
        for (&bin, (value, slope)) in
            table.bins.iter().zip(table.value.chunks_exact(m).zip(table.slope.chunks_exact(m)))
        {
            let slot = &sums[bin as usize * S..][..S];
            for p in 0..R {
                let (s0, s1) = (slot[2 * p], slot[2 * p + 1]);
                for ((o, v), d) in out[p * m..(p + 1) * m].iter_mut().zip(value).zip(slope) {
                    *o += s0 * v + s1 * d;
                }
            }
        }
        return;
    }
    let bins = sums.chunks_exact(S).zip(cells).filter(|(_, &cell)| cell != NO_CELL);
    match basis.kind {
        BasisKind::PiecewiseConstant => {
            for (slot, &cell) in bins {
                for p in 0..R {
                    out[p * m + cell as usize] += slot[2 * p];
                }
            }
        }
        BasisKind::PiecewiseLinear => {
            let r_px = basis.radius / ps;
            // On cell h, t = r / step and B_h = h + 1 - t, B_{h+1} = t - h.
            let inv_step = if m > 1 { (m - 1) as f64 / r_px } else { 0.0 };
            for (slot, &cell) in bins {
                let cell = cell as usize;
                for p in 0..R {
                    let (s0, s1) = (slot[2 * p], slot[2 * p + 1]);
                    let row = &mut out[p * m..(p + 1) * m];
                    if m == 1 {
                        row[0] += s0 - s1 / r_px;
                        continue;
                    }
                    let h = cell as f64;
                    row[cell] += (h + 1.0) * s0 - s1 * inv_step;
                    if cell + 1 < m {
                        row[cell + 1] += s1 * inv_step - h * s0;
                    }
                }
            }
        }
        _ => unreachable!("smooth bases are formed from their tangent table"),
    }
}

fn is_smooth(basis: &Basis) -> bool {
    !matches!(basis.kind, BasisKind::PiecewiseConstant | BasisKind::PiecewiseLinear)
}

/// A smooth basis's tangents on the bins inside its support that some pair can reach:
/// `value[k][h]` = B_h(c) - c B_h'(c) and `slope[k][h]` = ps B_h'(c) (S1 is in pixels) for
/// bin `bins[k]` with middle c, so that sum K B_h = value S0 + slope S1 on that bin.
pub(crate) struct SmoothTable {
    bins: Vec<u32>,
    value: Vec<f64>,
    slope: Vec<f64>,
}

impl SmoothTable {
    fn new(basis: &Basis, ps: f64, info: &[Option<BinInfo>]) -> SmoothTable {
        let m = basis.count;
        let big_r = basis.radius;
        let mut table = SmoothTable { bins: vec![], value: vec![], slope: vec![] };
        let (mut lo, mut hi, mut mid) = (vec![0.0; m], vec![0.0; m], vec![0.0; m]);
        // A step far below any bin's width, far above the rounding of B near r.
        let step = big_r * 1e-7;
        for (bin, bi) in info.iter().enumerate() {
            let Some(bi) = bi.filter(|bi| bi.coarse < SMOOTH_CELLS) else { continue };
            // The first quantum holds the pixel's own pair, at r = 0 exactly.
            let c = if bi.quantum == 0 { 0.0 } else { (0.5 * (bi.r_lo + bi.r_hi) * ps).min(big_r) };
            let (a, b) = ((c - step).max(0.0), (c + step).min(big_r));
            basis.eval_all(c, &mut mid);
            basis.eval_all(a, &mut lo);
            basis.eval_all(b, &mut hi);
            table.bins.push(bin as u32);
            for h in 0..m {
                let derivative = (hi[h] - lo[h]) / (b - a);
                table.value.push(mid[h] - c * derivative);
                table.slope.push(ps * derivative);
            }
        }
        table
    }
}

/// Per bin, its basis cell or [`NO_CELL`] (see [`Setup::cells`]).
fn bin_cells(info: &[Option<BinInfo>], m: usize) -> Vec<u32> {
    info.iter().map(|bi| bi.filter(|bi| bi.coarse < m).map_or(NO_CELL, |bi| bi.coarse as u32)).collect()
}

/// The output of an assembly before it becomes a [`LinearSystem`].
///
/// [`LinearSystem`]: bssrdf_api::LinearSystem
pub(crate) struct Assembled {
    /// Rows `[i][c][h]`.
    pub rows: Vec<f64>,
    pub projection: Option<[KernelProjection; 3]>,
}

/// Assemble rows (and the projection) for `basis` over `receivers`, advancing `progress` by
/// one per receiver: every pair summed when `exact`, else with the far field of [`super::far`].
pub(crate) fn assemble(
    surface: &Surface,
    src: &Sources,
    rec: &Receivers,
    basis: Basis,
    projection: bool,
    exact: bool,
    progress: &Progress,
) -> Assembled {
    let max_u = src.max_distance_px().powi(2);
    let ps = surface.pixel_size;
    let binner = moment_binner(&basis, ps, projection, max_u);
    let info = binner.bin_info();
    let cells = bin_cells(&info, basis.count);
    let smooth = is_smooth(&basis).then(|| SmoothTable::new(&basis, ps, &info));
    let weights = WeightBasis::new(src);
    let size = (surface.width(), surface.height());
    // The far field, and the receivers square by square (the k-th is receiver order[k]).
    let far = (!exact).then(|| {
        let (order, starts) = receiver_squares(&rec.pixel, size.0);
        (FarField::new(src, size, &weights.channels, &binner), rec.permuted(&order), order, starts)
    });
    let setup = Setup {
        basis,
        ps,
        weights: &weights,
        rec: far.as_ref().map_or(rec, |(_, squared, _, _)| squared),
        binner,
        info,
        cells,
        smooth,
        projection,
    };
    let Some((field, _, order, starts)) = &far else {
        let points = LitPoints::new(src, &weights);
        return match weights.rank() {
            0 | 1 => assemble_with::<1, 2>(&setup, &points, progress),
            2 => assemble_with::<2, 4>(&setup, &points, progress),
            _ => assemble_with::<3, 8>(&setup, &points, progress),
        };
    };
    let out = match weights.rank() {
        0 | 1 => assemble_far_with::<1, 2>(&setup, field, starts, progress),
        2 => assemble_far_with::<2, 4>(&setup, field, starts, progress),
        _ => assemble_far_with::<3, 8>(&setup, field, starts, progress),
    };
    // Back to the receivers' order.
    let row_len = 3 * basis.count;
    let mut rows = vec![0.0; out.rows.len()];
    for (k, &i) in order.iter().enumerate() {
        rows[i * row_len..(i + 1) * row_len].copy_from_slice(&out.rows[k * row_len..(k + 1) * row_len]);
    }
    Assembled { rows, projection: out.projection }
}

/// A worker's scratch for an assembly of `setup` in weight-basis channels R, slots of S.
fn new_worker<const R: usize, const S: usize>(setup: &Setup) -> Worker {
    let (m, bins) = (setup.basis.count, setup.binner.bins());
    let projection = setup.projection;
    Worker {
        histogram: Histogram {
            hist: vec![0.0; MomentScatter::<R, S>::len(bins)],
            sums: vec![],
            basis_rows: vec![0.0; R * m],
        },
        s0: if projection { vec![0.0; BLOCK * 3 * bins] } else { vec![] },
        s1: if projection { vec![0.0; BLOCK * 3 * bins] } else { vec![] },
        proj: projection.then(|| ProjAcc::new(m, bins, projected_channels(setup.weights))),
        steps: Steps::default(),
    }
}

/// The projection from the workers' partial sums, added in their fixed order.
fn merge_projection(setup: &Setup, partials: Vec<Option<ProjAcc>>) -> Option<[KernelProjection; 3]> {
    let (m, bins) = (setup.basis.count, setup.binner.bins());
    let mut acc = partials.into_iter().flatten().reduce(ProjAcc::add);
    if let Some(acc) = acc.as_mut() {
        scale_single_channel(acc, setup.weights, m, bins);
    }
    acc.map(|acc| finish_projection(&acc, &setup.info, m, bins, setup.ps))
}

/// [`assemble_with`] with the far field: `setup.rec` holds the receivers square by square,
/// `starts` the start of each square (then the end), and each square gets one near list
/// and one far list. Rows come out in the order of `setup.rec`.
fn assemble_far_with<const R: usize, const S: usize>(
    setup: &Setup,
    field: &FarField,
    starts: &[usize],
    progress: &Progress,
) -> Assembled {
    let (m, n) = (setup.basis.count, setup.rec.len());
    let rec = setup.rec;
    let row_len = 3 * m;
    let mut rows = vec![0.0; n * row_len];
    // Segments of whole squares, fixed by the receivers alone: the projection's partial sums
    // are added in their order whatever the threads.
    let squares = starts.len() - 1;
    let per_segment = squares.div_ceil(SEGMENTS).max(1);
    let mut segments = Vec::new();
    let mut rest = rows.as_mut_slice();
    for first in (0..squares).step_by(per_segment) {
        let end = (first + per_segment).min(squares);
        let (mine, tail) = rest.split_at_mut((starts[end] - starts[first]) * row_len);
        segments.push((first..end, mine));
        rest = tail;
    }
    let partials: Vec<Option<ProjAcc>> = segments
        .into_par_iter()
        .map(|(range, mut out)| {
            let mut worker = new_worker::<R, S>(setup);
            let mut scratch = Vec::new();
            let mut near = LitPoints { len: 0, x: vec![], y: vec![], z: vec![], weights: vec![] };
            let mut far = TileList::default();
            for q in range {
                let (first, end) = (starts[q], starts[q + 1]);
                let (lo, hi) = rec.bounding_box(first..end);
                field.gather(lo, hi, &mut scratch, &mut near, &mut far);
                let (rows, tail) = std::mem::take(&mut out).split_at_mut((end - first) * row_len);
                out = tail;
                let mut job = BlockJob::<R, S> {
                    setup,
                    worker: &mut worker,
                    first,
                    rows,
                    sweep: Sweep::FarField { field, near: &near, far: &far },
                };
                dispatch(&mut job);
                progress.advance((end - first) as u64);
            }
            worker.proj
        })
        .collect();
    Assembled { rows, projection: merge_projection(setup, partials) }
}

/// [`assemble`] for a weight basis of R channels, histogram slots of S floats.
fn assemble_with<const R: usize, const S: usize>(setup: &Setup, points: &LitPoints, progress: &Progress) -> Assembled {
    let (m, n) = (setup.basis.count, setup.rec.len());
    let mut rows = vec![0.0; n * 3 * m];
    // The projection sums over all receivers; partial sums over a fixed partition, added in
    // order, make it bit-for-bit the same whatever the thread count or scheduling.
    let row_len = BLOCK * 3 * m;
    let blocks = n.div_ceil(BLOCK).max(1);
    let blocks_per_segment = blocks.div_ceil(SEGMENTS);
    let partials: Vec<Option<ProjAcc>> = rows
        .par_chunks_mut(blocks_per_segment * row_len)
        .enumerate()
        .map(|(segment, out)| {
            let mut worker = new_worker::<R, S>(setup);
            for (b, out) in out.chunks_mut(row_len).enumerate() {
                let first = (segment * blocks_per_segment + b) * BLOCK;
                let receivers = out.len() / (3 * m);
                let mut job =
                    BlockJob::<R, S> { setup, worker: &mut worker, first, rows: out, sweep: Sweep::AllPairs(points) };
                dispatch(&mut job);
                progress.advance(receivers as u64);
            }
            worker.proj
        })
        .collect();
    Assembled { rows, projection: merge_projection(setup, partials) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::system::tests::small_problem;

    #[test]
    fn projection_bins_refine_the_basis_cells() {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 20, radius: 7.3 };
        let b = moment_binner(&basis, 0.14, true, 400.0f64.powi(2));
        let info = b.bin_info();
        for bi in info.iter().flatten() {
            // Every fine bin lies inside one cell [h R/m, (h+1) R/m).
            let (lo, hi) = (bi.r_lo * 0.14, bi.r_hi * 0.14);
            let cell = 7.3 / 20.0;
            if bi.coarse < 20 {
                assert!(
                    lo >= bi.coarse as f64 * cell * (1.0 - 1e-6) && hi <= (bi.coarse + 1) as f64 * cell * (1.0 + 1e-6)
                );
            } else {
                assert!(lo >= 7.3 * (1.0 - 1e-6));
            }
            // Bins are narrow: at most 3.1% of their distance wide beyond r0.
            if bi.quantum > 0 && hi.is_finite() {
                assert!(hi / lo < 1.032, "{bi:?}");
            }
        }
    }

    #[test]
    fn the_projection_is_bit_for_bit_the_same_on_any_thread_count() {
        let (s, irr, receivers) = small_problem(48);
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, receivers);
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 12, radius: 30.0 * s.pixel_size };
        for exact in [true, false] {
            let on = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let out = pool.install(|| assemble(&s, &src, &rec, basis, true, exact, &Progress::silent()));
                let p = out.projection.expect("projection requested");
                (out.rows, p.map(|k| (k.weight.data, k.centroid.data)))
            };
            let one = on(1);
            for threads in [2, 3, 7] {
                assert!(one == on(threads), "{threads} threads changed the sums (exact: {exact})");
            }
        }
    }
}
