//! The driver shared by the five basis-assembly kinds: input checks, the pass over all
//! pairs, and the kernel projection. Not a node itself.
//!
//! Row i of channel c is a_ih = Ft_i/pi * sum_j (K_j B_h(r_ij) + Kb_j B_h(rb_ij)) (Eq. 7).
//! How the pair sum is formed depends on the basis:
//! - piecewise constant and piecewise linear: a histogram of K and K r over bins that
//!   refine the basis cells and, with projection, fine log-spaced distance bins
//!   ([`MomentScatter`]). Rows follow exactly: a bin lies in one cell, where an indicator is
//!   constant and a hat function linear in r, so sum K B_h = alpha S0 + beta S1;
//! - gaussian, Hermite and Legendre: every function evaluated at every pair, sources in
//!   SIMD lanes ([`LaneBasis`]), plus the histogram when a projection is wanted.
//!
//! The histogram adds the weights of the channels of a [`WeightBasis`] (one for a single
//! light) in f32 and expands them to RGB per bin in f64. It visits the lit front and back
//! points only ([`LitPoints`]); the other pairs add zero.
//!
//! The projection uses the per-receiver fine histogram (S0 = sum K, S1 = sum K r per bin)
//! in the same pass: weight\[h\]\[k\] += a_ih Ft_i/pi S0_ik and the centroid numerator with
//! S1, accumulated per worker as a small matrix product over blocks of receivers.

/// The version of basis assembly: rows, projection and the least-squares system: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
pub const VERSION: u32 = 1;

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Basis, BasisKind, ChannelSystem, ImageValue, Irradiance, KernelProjection, LinearSystem, MaskValue, Matrix,
    NodeError, ParamSpec, Params, PortSpec, RunContext, Surface, Value, ValueType,
};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use serde::Deserialize;

use crate::pairs::{
    check_irradiance, check_surface, dispatch, mask_width_px, sweep, BinInfo, Binner, Chunk, Consumer, Kernel,
    LitPoints, MomentScatter, Receivers, Sources, WeightBasis, LANES,
};
use crate::vector_state;

/// Largest number of basis functions accepted.
pub const MAX_COUNT: i64 = 200;

/// Fine projection bins: quantum 0 is r < pixel_size / 4 (u < 2^-4 px^2), then 2^4 slices
/// per octave of u, a distance ratio of 1.016 to 1.031 per bin (2^(1/32) = 1.022 on average).
pub const PROJECTION_MIN_EXP: i32 = -4;
pub const PROJECTION_BITS: u32 = 4;

/// Receivers per block of the parallel loop and of the projection's matrix product.
const BLOCK: usize = 16;

/// Receiver segments whose projection partial sums are added in a fixed order: enough for
/// load balance on many cores, few enough that their accumulators stay cheap.
const SEGMENTS: usize = 32;

#[derive(Deserialize)]
struct P {
    count: i64,
    radius: f64,
    projection: bool,
}

/// Decoded and checked parameters.
#[derive(Clone, Copy, Debug)]
pub(crate) struct AssemblyParams {
    pub count: usize,
    /// 0 = the object's width.
    pub radius: f64,
    pub projection: bool,
}

pub(crate) fn decode(params: &Params) -> Result<AssemblyParams, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    if !(1..=MAX_COUNT).contains(&p.count) {
        return Err(NodeError::param("count", format!("must be between 1 and {MAX_COUNT}, got {}", p.count)));
    }
    if !(p.radius.is_finite() && p.radius >= 0.0) {
        return Err(NodeError::param("radius", format!("must be > 0 (or 0 for the object's width), got {}", p.radius)));
    }
    Ok(AssemblyParams { count: p.count as usize, radius: p.radius, projection: p.projection })
}

pub(crate) fn params() -> Vec<ParamSpec> {
    vec![
        ParamSpec::int("count", 20, "number m of basis functions (the paper uses 20 to 30)"),
        ParamSpec::float(
            "radius",
            0.0,
            "radius R of the basis support, in the surface's unit; 0 = the object's width (largest side of \
             the mask's bounding box)",
        ),
        ParamSpec::bool(
            "projection",
            true,
            "also project the exact pair kernel onto the basis (fine distance bins), for fitting analytic \
             profiles consistently",
        ),
    ]
}

pub(crate) fn inputs() -> Vec<PortSpec> {
    vec![
        PortSpec::input("image", ValueType::Image, "radiance L, after highlight and indirect-light removal"),
        PortSpec::input("usable", ValueType::Mask, "the usable pixels I (a subset of the object mask O)"),
        PortSpec::input("surface", ValueType::Surface, "the object's front and back geometry"),
        PortSpec::input("irradiance", ValueType::Irradiance, "irradiance maps E, E_b and the exit Ft"),
    ]
}

pub(crate) fn outputs() -> Vec<PortSpec> {
    vec![PortSpec::output("system", ValueType::System, "A (n x m) and b (n) per channel, with the projection")]
}

/// The [`Node`](bssrdf_api::Node) methods every basis kind shares: its ports and
/// parameters are the driver's, and it runs the driver with its kind and per-pair
/// evaluator (a closure from the [`Basis`] to a [`LaneBasis`]). Used inside `impl Node`.
macro_rules! assembly_node_methods {
    ($kind:expr, $lanes:expr) => {
        fn inputs(&self) -> Vec<bssrdf_api::PortSpec> {
            $crate::assemble::system::inputs()
        }

        fn outputs(&self) -> Vec<bssrdf_api::PortSpec> {
            $crate::assemble::system::outputs()
        }

        fn params(&self) -> Vec<bssrdf_api::ParamSpec> {
            $crate::assemble::system::params()
        }

        fn check_params(&self, params: &bssrdf_api::Params) -> Result<(), bssrdf_api::NodeError> {
            $crate::assemble::system::decode(params).map(|_| ())
        }

        fn run(&self, ctx: &bssrdf_api::RunContext) -> Result<bssrdf_api::node::Outputs, bssrdf_api::NodeError> {
            $crate::assemble::system::run(ctx, $kind, $lanes)
        }
    };
}
pub(crate) use assembly_node_methods;

/// Values of all m basis functions for LANES pair distances, sources in SIMD lanes.
pub(crate) trait LaneBasis: Sync {
    /// `r` in the surface's unit, already clamped to [0, R]; `out[h][l]` = B_h(r\[l\]).
    fn eval(&self, r: &[f64; LANES], out: &mut [[f64; LANES]]);
}

/// Placeholder for the plans that do not evaluate functions per pair.
pub(crate) struct NoLanes;

impl LaneBasis for NoLanes {
    fn eval(&self, _: &[f64; LANES], _: &mut [[f64; LANES]]) {}
}

/// How the pairs of one receiver are reduced.
#[derive(Clone, Copy)]
enum Plan {
    /// Rows from the moment histogram: piecewise constant and piecewise linear.
    Moments,
    /// Per-pair evaluation, with the moment histogram if projecting.
    Lanes,
}

/// The checked inputs of an assembly.
pub(crate) struct Problem<'a> {
    pub surface: &'a Surface,
    pub irradiance: &'a Irradiance,
    pub image: &'a ImageValue,
    pub receivers: Vec<u32>,
}

/// Fetch and check the inputs.
pub(crate) fn problem<'a>(ctx: &'a RunContext) -> Result<Problem<'a>, NodeError> {
    let surface: &Surface = ctx.input("surface")?;
    let irradiance: &Irradiance = ctx.input("irradiance")?;
    let image: &ImageValue = ctx.input("image")?;
    let usable: &MaskValue = ctx.input("usable")?;
    check_surface(surface, "surface")?;
    check_irradiance(irradiance, surface, "irradiance")?;
    let (w, h) = (surface.width(), surface.height());
    if !image.same_size(&surface.mask) || image.len() != w * h {
        return Err(NodeError::input(
            "image",
            format!("is {}x{} but the surface is {w}x{h}; use the same capture", image.width, image.height),
        ));
    }
    if !usable.same_size(&surface.mask) || usable.len() != w * h {
        return Err(NodeError::input(
            "usable",
            format!("is {}x{} but the surface is {w}x{h}; use the same capture", usable.width, usable.height),
        ));
    }
    let receivers: Vec<u32> = (0..w * h).filter(|&p| usable.data[p]).map(|p| p as u32).collect();
    if receivers.is_empty() {
        return Err(NodeError::input("usable", "no usable pixel; check the highlight threshold and the matte"));
    }
    let outside = receivers.iter().filter(|&&p| !surface.mask.data[p as usize]).count();
    if outside > 0 {
        return Err(NodeError::input(
            "usable",
            format!("{outside} usable pixels lie outside the surface's object mask; I must be a subset of O"),
        ));
    }
    if let Some(&p) = receivers.iter().find(|&&p| !image.data[p as usize].iter().all(|v| v.is_finite())) {
        let p = p as usize;
        return Err(NodeError::input("image", format!("pixel (row {}, col {}) is not a finite number", p / w, p % w)));
    }
    Ok(Problem { surface, irradiance, image, receivers })
}

/// The basis radius in the surface's unit: the parameter, or the object's width.
pub(crate) fn basis_radius(surface: &Surface, radius: f64) -> Result<f64, NodeError> {
    if radius > 0.0 {
        return Ok(radius);
    }
    let r = mask_width_px(&surface.mask) as f64 * surface.pixel_size;
    if r > 0.0 {
        Ok(r)
    } else {
        Err(NodeError::param("radius", "is 0 (the object's width) but the object mask is empty"))
    }
}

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
pub(crate) fn moment_binner(basis: &Basis, ps: f64, fine: bool, max_u: f64) -> Binner {
    let (scale, cap, cut) = match basis.kind {
        BasisKind::PiecewiseConstant | BasisKind::PiecewiseLinear => basis_grid(basis, ps),
        // Smooth bases do not need their support edge in the histogram: rows are evaluated
        // per pair.
        _ => (0.0, 0, f64::INFINITY),
    };
    if fine {
        Binner::fine(PROJECTION_MIN_EXP, PROJECTION_BITS, max_u, scale, cap, cut)
    } else {
        Binner::coarse(scale, cap, cut)
    }
}

/// Per-worker accumulators of the projection, channel-major: `w[(c * m + h) * bins + k]`.
struct ProjAcc {
    w: Vec<f64>,
    c: Vec<f64>,
    /// Sum over receivers of Ft/pi S0 and S1 per channel and bin, for a fallback centroid.
    t0: Vec<f64>,
    t1: Vec<f64>,
    /// The channels whose products are formed ([`projected_channels`]).
    chans: &'static [usize],
}

impl ProjAcc {
    fn new(m: usize, bins: usize, chans: &'static [usize]) -> ProjAcc {
        ProjAcc {
            chans,
            w: vec![0.0; 3 * m * bins],
            c: vec![0.0; 3 * m * bins],
            t0: vec![0.0; 3 * bins],
            t1: vec![0.0; 3 * bins],
        }
    }

    fn add(mut self, other: ProjAcc) -> ProjAcc {
        for (a, b) in
            [(&mut self.w, &other.w), (&mut self.c, &other.c), (&mut self.t0, &other.t0), (&mut self.t1, &other.t1)]
        {
            a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
        }
        self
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
    vals: Vec<[f64; LANES]>,
    acc: Vec<[[f64; LANES]; 3]>,
    /// Ft/pi S0 and Ft/pi S1 (surface unit) of the block's receivers: `[b][c][k]`.
    s0: Vec<f64>,
    s1: Vec<f64>,
    proj: Option<ProjAcc>,
}

/// Everything the per-block kernel needs, shared by all workers.
struct Setup<'a, E: LaneBasis> {
    plan: Plan,
    basis: Basis,
    ps: f64,
    src: &'a Sources,
    weights: &'a WeightBasis,
    /// The lit points of `src`: the pairs the histogram visits.
    points: &'a LitPoints,
    rec: &'a Receivers,
    binner: Binner,
    info: Vec<Option<BinInfo>>,
    /// Per bin, the basis cell its pairs fall in ([`BinInfo::coarse`]), or [`NO_CELL`] for
    /// bins no pair reaches and pairs beyond the basis: the only part of `info` the rows use.
    cells: Vec<u32>,
    projection: bool,
    lanes: &'a E,
}

/// Sum over pairs of K B_h for all h, per channel, evaluated per pair.
struct LaneRows<'a, E: LaneBasis> {
    lanes: &'a E,
    src: &'a Sources,
    ps: f64,
    radius: f64,
    vals: &'a mut [[f64; LANES]],
    acc: &'a mut [[[f64; LANES]; 3]],
}

impl<E: LaneBasis> Consumer for LaneRows<'_, E> {
    #[inline(always)]
    fn chunk(&mut self, c: &Chunk) {
        for (u, k_soa) in [(c.uf, &self.src.kf_soa), (c.ub, &self.src.kb_soa)] {
            let mut r = [0f64; LANES];
            let mut inside = [0f64; LANES];
            for l in 0..LANES {
                let d = u[l].sqrt() as f64 * self.ps;
                inside[l] = if d <= self.radius { 1.0 } else { 0.0 };
                r[l] = d.min(self.radius);
            }
            let mut k = [[0f64; LANES]; 3];
            for ch in 0..3 {
                let src: &[f64; LANES] = k_soa[ch][c.j0..c.j0 + LANES].try_into().expect("full chunk");
                for l in 0..LANES {
                    k[ch][l] = src[l] * inside[l];
                }
            }
            self.lanes.eval(&r, self.vals);
            for (v, a) in self.vals.iter().zip(self.acc.iter_mut()) {
                // Keeps the compiler from vectorising across basis functions (with gathers)
                // instead of across the sixteen lanes.
                let v: [f64; LANES] = *std::hint::black_box(v);
                for ch in 0..3 {
                    for l in 0..LANES {
                        a[ch][l] += k[ch][l] * v[l];
                    }
                }
            }
        }
    }
}

struct BlockJob<'a, 'b, E: LaneBasis, const R: usize, const S: usize> {
    setup: &'a Setup<'a, E>,
    worker: &'b mut Worker,
    /// Receivers first..first + rows.len() / (3 m); rows laid out `[i][c][h]`.
    first: usize,
    rows: &'b mut [f64],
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

impl<E: LaneBasis, const R: usize, const S: usize> Kernel for BlockJob<'_, '_, E, R, S> {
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
            match s.plan {
                Plan::Moments => {
                    w.histogram.sweep::<R, S>(s.binner, s.points, at);
                    let h = &mut w.histogram;
                    hist_rows::<R, S>(&s.basis, s.ps, &s.cells, &h.sums, &mut h.basis_rows);
                    for c in 0..3 {
                        for (cell, out) in this[c * m..(c + 1) * m].iter_mut().enumerate() {
                            *out = (0..R).map(|p| s.weights.coef[c][p] * h.basis_rows[p * m + cell]).sum();
                        }
                    }
                }
                Plan::Lanes => {
                    w.acc.iter_mut().for_each(|a| *a = [[0.0; LANES]; 3]);
                    let mut lr = LaneRows {
                        lanes: s.lanes,
                        src: s.src,
                        ps: s.ps,
                        radius: s.basis.radius,
                        vals: &mut w.vals,
                        acc: &mut w.acc,
                    };
                    sweep(s.src, rx, ry, rz, &mut lr);
                    // The histogram's own pass over the lit points repeats the distances, a
                    // small cost beside evaluating m functions per pair above.
                    if s.projection {
                        w.histogram.sweep::<R, S>(s.binner, s.points, at);
                    }
                    for (h, a) in w.acc.iter().enumerate() {
                        for c in 0..3 {
                            this[c * m + h] = a[c].iter().sum();
                        }
                    }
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
fn hist_rows<const R: usize, const S: usize>(basis: &Basis, ps: f64, cells: &[u32], sums: &[f64], out: &mut [f64]) {
    let m = basis.count;
    out.fill(0.0);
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
        _ => unreachable!("smooth bases are evaluated per pair"),
    }
}

/// Per bin, its basis cell or [`NO_CELL`] (see [`Setup::cells`]).
fn bin_cells(info: &[Option<BinInfo>], m: usize) -> Vec<u32> {
    info.iter().map(|bi| bi.filter(|bi| bi.coarse < m).map_or(NO_CELL, |bi| bi.coarse as u32)).collect()
}

/// The channels whose projection is formed by products: with one weight channel, every
/// channel's rows and moments are that channel's times coef, so its projection is coef^2
/// times that channel's ([`scale_single_channel`]).
fn projected_channels(weights: &WeightBasis) -> &'static [usize] {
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
fn scale_single_channel(acc: &mut ProjAcc, weights: &WeightBasis, m: usize, bins: usize) {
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
fn project_block(proj: &mut ProjAcc, s0: &[f64], s1: &[f64], rows: &[f64], count: usize, m: usize, bins: usize) {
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

/// The output of an assembly before it becomes a [`LinearSystem`].
pub(crate) struct Assembled {
    /// Rows `[i][c][h]`.
    pub rows: Vec<f64>,
    pub projection: Option<[KernelProjection; 3]>,
}

/// Assemble rows (and the projection) for `basis` over `receivers`.
pub(crate) fn assemble<E: LaneBasis>(
    surface: &Surface,
    src: &Sources,
    rec: &Receivers,
    basis: Basis,
    projection: bool,
    lanes: &E,
) -> Assembled {
    let plan = match basis.kind {
        BasisKind::PiecewiseConstant | BasisKind::PiecewiseLinear => Plan::Moments,
        _ => Plan::Lanes,
    };
    let max_u = src.max_distance_px().powi(2);
    let ps = surface.pixel_size;
    let binner = moment_binner(&basis, ps, projection, max_u);
    let info = binner.bin_info();
    let cells = bin_cells(&info, basis.count);
    let weights = WeightBasis::new(src);
    let points = LitPoints::new(src, &weights);
    let setup =
        Setup { plan, basis, ps, src, weights: &weights, points: &points, rec, binner, info, cells, projection, lanes };
    match weights.rank() {
        0 | 1 => assemble_with::<E, 1, 2>(&setup),
        2 => assemble_with::<E, 2, 4>(&setup),
        _ => assemble_with::<E, 3, 8>(&setup),
    }
}

/// [`assemble`] for a weight basis of R channels, histogram slots of S floats.
fn assemble_with<E: LaneBasis, const R: usize, const S: usize>(setup: &Setup<E>) -> Assembled {
    let (m, bins, n) = (setup.basis.count, setup.binner.bins(), setup.rec.len());
    let (plan, projection) = (setup.plan, setup.projection);
    let histogram = matches!(plan, Plan::Moments) || projection;
    let mut rows = vec![0.0; n * 3 * m];
    let new_worker = || Worker {
        histogram: Histogram {
            hist: if histogram { vec![0.0; MomentScatter::<R, S>::len(bins)] } else { vec![] },
            sums: vec![],
            basis_rows: vec![0.0; R * m],
        },
        vals: if matches!(plan, Plan::Lanes) { vec![[0.0; LANES]; m] } else { vec![] },
        acc: if matches!(plan, Plan::Lanes) { vec![[[0.0; LANES]; 3]; m] } else { vec![] },
        s0: if projection { vec![0.0; BLOCK * 3 * bins] } else { vec![] },
        s1: if projection { vec![0.0; BLOCK * 3 * bins] } else { vec![] },
        proj: projection.then(|| ProjAcc::new(m, bins, projected_channels(setup.weights))),
    };
    // The projection sums over all receivers; partial sums over a fixed partition, added in
    // order, make it bit-for-bit the same whatever the thread count or scheduling.
    let row_len = BLOCK * 3 * m;
    let blocks = n.div_ceil(BLOCK).max(1);
    let blocks_per_segment = blocks.div_ceil(SEGMENTS);
    let partials: Vec<Option<ProjAcc>> = rows
        .par_chunks_mut(blocks_per_segment * row_len)
        .enumerate()
        .map(|(segment, out)| {
            let mut worker = new_worker();
            for (b, out) in out.chunks_mut(row_len).enumerate() {
                let first = (segment * blocks_per_segment + b) * BLOCK;
                let mut job = BlockJob::<E, R, S> { setup, worker: &mut worker, first, rows: out };
                dispatch(&mut job);
            }
            worker.proj
        })
        .collect();
    let mut acc = partials.into_iter().flatten().reduce(ProjAcc::add);
    if let Some(acc) = acc.as_mut() {
        scale_single_channel(acc, setup.weights, m, bins);
    }
    let projection = acc.map(|acc| finish_projection(&acc, &setup.info, m, bins, setup.ps));
    Assembled { rows, projection }
}

/// Weights and centroids per channel, keeping only bins that any pair reached.
fn finish_projection(acc: &ProjAcc, info: &[Option<BinInfo>], m: usize, bins: usize, ps: f64) -> [KernelProjection; 3] {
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

/// Run an assembly node of basis `kind`, `lanes` the per-pair evaluator for smooth bases.
pub(crate) fn run<E: LaneBasis>(
    ctx: &RunContext,
    kind: BasisKind,
    lanes: impl FnOnce(&Basis) -> E,
) -> Result<Outputs, NodeError> {
    let p = decode(ctx.params)?;
    let prob = problem(ctx)?;
    let radius = basis_radius(prob.surface, p.radius)?;
    let basis = Basis { kind, count: p.count, radius };
    let rec = Receivers::new(prob.surface, prob.irradiance, prob.receivers.clone());
    let src = Sources::new(prob.surface, prob.irradiance);
    let evaluator = lanes(&basis);
    let out = assemble(prob.surface, &src, &rec, basis, p.projection, &evaluator);
    Ok(Outputs::from([("system".to_string(), Value::System(system(&prob, basis, out)))]))
}

/// Package rows, right-hand sides and projections.
pub(crate) fn system(prob: &Problem, basis: Basis, out: Assembled) -> LinearSystem {
    let n = prob.receivers.len();
    let m = basis.count;
    let projections: [Option<KernelProjection>; 3] = match out.projection {
        Some(p) => p.map(Some),
        None => [None, None, None],
    };
    let channels = projections
        .into_par_iter()
        .enumerate()
        .map(|(c, projection)| {
            let mut a = Matrix::zeros(n, m);
            for i in 0..n {
                a.row_mut(i).copy_from_slice(&out.rows[(i * 3 + c) * m..][..m]);
            }
            let b = prob.receivers.iter().map(|&p| prob.image.data[p as usize][c] as f64).collect();
            ChannelSystem { a, b, projection }
        })
        .collect();
    LinearSystem {
        basis,
        unit: prob.surface.unit,
        receivers: prob.receivers.clone(),
        width: prob.surface.width(),
        height: prob.surface.height(),
        channels,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::assemble::irradiance_maps;
    use crate::pairs::testing::key_light;

    /// Relative agreement of histogram sums (added in f32) with f64 references.
    pub const F32_SUMS: f64 = 2e-6;

    /// Rows by brute force in f64 with `Basis::eval_all`, for a small surface.
    pub fn brute_rows(
        surface: &Surface,
        irr: &Irradiance,
        receivers: &[u32],
        basis: &Basis,
        f32_distances: bool,
    ) -> Vec<f64> {
        let src = Sources::new(surface, irr);
        let rec = Receivers::new(surface, irr, receivers.to_vec());
        let m = basis.count;
        let ps = surface.pixel_size;
        let mut out = vec![0.0; receivers.len() * 3 * m];
        let mut vals = vec![0.0; m];
        for (i, &p) in receivers.iter().enumerate() {
            let p = p as usize;
            let [xi, yi] = surface.mask.pixel_center(p, ps);
            let zi = surface.front_depth.data[p] as f64;
            for j in 0..src.len {
                let q = src.pixel[j] as usize;
                let [xj, yj] = surface.mask.pixel_center(q, ps);
                let sides = [
                    (surface.front_depth.data[q] as f64, src.zf[j], src.kf[j]),
                    (surface.back_depth.data[q] as f64, src.zb[j], src.kb[j]),
                ];
                for (zj, zj_px, k) in sides {
                    let r = if f32_distances {
                        (crate::pairs::pair_u(rec.x[i], rec.y[i], rec.z[i], src.x[j], src.y[j], zj_px).sqrt() as f64)
                            * ps
                    } else {
                        ((xi - xj).powi(2) + (yi - yj).powi(2) + (zi - zj).powi(2)).sqrt()
                    };
                    basis.eval_all(r, &mut vals);
                    for c in 0..3 {
                        for h in 0..m {
                            out[(i * 3 + c) * m + h] += k[c] * vals[h];
                        }
                    }
                }
            }
            for v in &mut out[i * 3 * m..(i + 1) * 3 * m] {
                *v *= rec.ft_over_pi[i];
            }
        }
        out
    }

    pub fn small_problem(n: usize) -> (Surface, Irradiance, Vec<u32>) {
        let s = crate::pairs::testing::bumpy(n, 0.31);
        let lights = irradiance_maps::light_directions(&key_light(), "lights").unwrap();
        let irr = irradiance_maps::compute(&s, &lights, 1.3);
        let receivers: Vec<u32> =
            (0..s.mask.len()).filter(|&p| s.mask.data[p] && p % 3 != 1).map(|p| p as u32).collect();
        (s, irr, receivers)
    }

    /// Compare fast rows with the brute-force reference, relative to the row's size.
    pub fn assert_rows_match(fast: &[f64], brute: &[f64], m: usize, tol: f64) {
        assert_eq!(fast.len(), brute.len());
        for (i, (f, b)) in fast.chunks(m).zip(brute.chunks(m)).enumerate() {
            let scale = b.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-300);
            for h in 0..m {
                assert!(
                    (f[h] - b[h]).abs() <= tol * scale,
                    "row {} channel {} h {h}: {} vs {}",
                    i / 3,
                    i % 3,
                    f[h],
                    b[h]
                );
            }
        }
    }

    /// Per-lane values of `new(basis)` equal `Basis::eval_all` bit for bit, for several m.
    pub fn assert_lanes_equal_eval_all<E: LaneBasis>(kind: BasisKind, new: impl Fn(&Basis) -> E) {
        for m in [1, 2, 3, 20] {
            let basis = Basis { kind, count: m, radius: 3.7 };
            let r: [f64; LANES] = std::array::from_fn(|l| l as f64 * 3.7 / 15.0);
            let mut out = vec![[0.0; LANES]; m];
            new(&basis).eval(&r, &mut out);
            let mut want = vec![0.0; m];
            for l in 0..LANES {
                basis.eval_all(r[l], &mut want);
                for h in 0..m {
                    assert_eq!(out[h][l], want[h], "m {m} h {h} r {}", r[l]);
                }
            }
        }
    }

    /// Rows assembled with and without the projection match the brute-force rows on an
    /// `n`-pixel bumpy patch, for each (m, R) of `cases`: to `tol_same` with the kernel's f32
    /// distances, and, where R > 20 (no pair near the support's edge), to `tol_f64` with f64
    /// distances.
    pub fn assert_rows_match_brute<E: LaneBasis>(
        kind: BasisKind,
        n: usize,
        cases: &[(usize, f64)],
        new: impl Fn(&Basis) -> E,
        tol_same: f64,
        tol_f64: f64,
    ) {
        let (s, irr, receivers) = small_problem(n);
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, receivers.clone());
        for &(m, radius) in cases {
            let basis = Basis { kind, count: m, radius };
            let lanes = new(&basis);
            let same = brute_rows(&s, &irr, &receivers, &basis, true);
            let exact = (radius > 20.0).then(|| brute_rows(&s, &irr, &receivers, &basis, false));
            for projection in [false, true] {
                let out = assemble(&s, &src, &rec, basis, projection, &lanes);
                assert_eq!(out.projection.is_some(), projection);
                assert_rows_match(&out.rows, &same, m, tol_same);
                if let Some(exact) = &exact {
                    assert_rows_match(&out.rows, exact, m, tol_f64);
                }
            }
        }
    }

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
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let out = pool.install(|| assemble(&s, &src, &rec, basis, true, &NoLanes));
            let p = out.projection.expect("projection requested");
            (out.rows, p.map(|k| (k.weight.data, k.centroid.data)))
        };
        let one = on(1);
        for threads in [2, 3, 7] {
            assert!(one == on(threads), "{threads} threads changed the sums");
        }
    }
}
