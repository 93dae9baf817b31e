//! `render`: the forward model of Eq. 3 for any diffusion profile, the "dipole renderer"
//! that makes exact test inputs and re-renders estimates.
//!
//! Rd is tabulated per channel as a [`ProfileTable`]: one cubic in u = r^2 per bin of a
//! [`Binner`] with 32 bins per octave of u. A dipole is an analytic function of u
//! (r enters through sqrt(r^2 + z^2)), so the cubics reproduce it to about 1e-7 relative;
//! the test below proves 1e-6 for every measured material. Profiles with breaks (basis
//! cells, a curve's knots on a uniform grid, the end of the support) get the break
//! positions as bin edges, so each cubic only sees a smooth piece; a raw piecewise-constant
//! profile renders to exactly A w of its assembly, as both use the same bins.
//!
//! The sum over all pairs is O(n^2) (2 x 23,000^2 pairs on a 200-pixel sphere). By default
//! the far field is summarised instead ([`Accuracy::Fast`]):
//! - Sources are grouped into square tiles of 4, 16, 64, ... pixels (a pyramid of 4 x 4
//!   children, [`Pyramid`]), each summarised per side (front points, back points) by its
//!   total weight K per channel, its weight-centred position c, the second moments M of
//!   its points about c and its radius (largest distance of a weighted point from c).
//! - Receivers go in blocks of 4 x 4 pixels. For a block, the pyramid is walked from the
//!   top: a tile whose radius is at most theta times the distance from c to the block's
//!   bounding box is far and enters the block's list as one summary; other tiles open into
//!   their children, down to 4 x 4 tiles, whose sixteen pixels are one chunk of SIMD lanes
//!   summed exactly with the same table and f32 distances as the all-pairs path.
//! - A summary is not evaluated at its centroid alone (that misses the curvature of Rd, an
//!   error of order (radius / distance)^2, 5e-3 of the image at theta 0.3): the squared
//!   distances of its points from a receiver have mean u + tr M and variance 4 x^T M x, so
//!   the tabulated g(u) = Rd(sqrt u) is averaged over a box of u with that mean and
//!   variance, through G, its integral (an exact quartic per table bin). That is right to
//!   second order where Rd is smooth and splits a tile across a jump of a
//!   piecewise-constant profile instead of putting it on one side.
//! - The opening angle is 0.4; when a channel is a raw piecewise-constant expansion, 4 x 4
//!   tiles are always exact, since the box model is only first-order right across a jump
//!   for so few points. The tests measure the image against the exact sum (every Jensen
//!   material at two scales, raw and Hermite profiles): at most 1e-3 relative RMS over the
//!   mask. `exact: true` keeps the all-pairs sum.
//! - Near chunks and far summaries are evaluated 16 lanes at a time with gathers from
//!   coefficient-major tables ([`NearTable`], [`Integral`]).
//!
//! Every receiver's sum is made by one thread, in a fixed order, so both paths are
//! deterministic.

/// This kind's version, with that of the shared code it runs; other kinds that call its
/// functions compose it into theirs.
pub const VERSION: u32 = bssrdf_api::compose_version(
    3,
    &[
        crate::pairs::VERSION,
        crate::assemble::system::VERSION,
        crate::optics::VERSION,
        crate::assemble::irradiance_maps::VERSION,
    ],
);

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    ChannelProfile, DistanceUnit, Grid, Image, Irradiance, Node, NodeError, ParamSpec, Params, PortSpec, Profile,
    RunContext, Surface, Value, ValueType,
};
use rayon::prelude::*;
use serde::Deserialize;

use crate::assemble::irradiance_maps::{check_eta, compute, light_directions, resolve_eta};
use crate::assemble::system::basis_grid;
use crate::pairs::{
    check_surface, dispatch, mask_width_px, pair_u, sweep, Binner, Kernel, ProfileTable, Receivers, Sources,
    TableRender, TableRow, LANES,
};

/// Quantum 0 of the table is u < 2^-12 px^2 (r < 1/64 pixel, where only a pixel's own pair
/// and back points at the silhouette fall); then 2^5 bins per octave of u.
pub const TABLE_MIN_EXP: i32 = -12;
pub const TABLE_BITS: u32 = 5;

pub struct Render;

#[derive(Deserialize)]
struct P {
    eta: f64,
    specular: f64,
    shininess: f64,
    exact: bool,
}

/// Checked parameters.
struct Settings {
    eta: f64,
    highlight: Option<Phong>,
    accuracy: Accuracy,
}

fn decode(params: &Params) -> Result<Settings, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    let eta = check_eta(p.eta, "eta", false)?;
    if !(p.specular.is_finite() && p.specular >= 0.0) {
        return Err(NodeError::param("specular", format!("must be a finite number >= 0, got {}", p.specular)));
    }
    if !(p.shininess.is_finite() && p.shininess >= 1.0) {
        return Err(NodeError::param("shininess", format!("must be a finite number >= 1, got {}", p.shininess)));
    }
    let highlight = (p.specular > 0.0).then_some(Phong { strength: p.specular, exponent: p.shininess });
    let accuracy = if p.exact { Accuracy::Exact } else { Accuracy::Fast };
    Ok(Settings { eta, highlight, accuracy })
}

/// A Phong highlight, the surface reflection the paper's figures add to the subsurface light.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Phong {
    /// Radiance per unit irradiance at the mirror direction, 1/sr.
    pub strength: f64,
    pub exponent: f64,
}

impl Phong {
    /// Add the highlight of every light to the object pixels of `image`. The view is
    /// orthographic down -z, so the viewer is at (0, 0, 1) from every point.
    pub(crate) fn add_to(&self, image: &mut Image, surface: &Surface, lights: &[([f64; 3], [f64; 3])]) {
        let normals = &surface.front_normals.0.data;
        image.data.par_iter_mut().enumerate().filter(|(p, _)| surface.mask.data[*p]).for_each(|(p, px)| {
            let n = normals[p].map(|v| v as f64);
            for (l, intensity) in lights {
                let cos = n[0] * l[0] + n[1] * l[1] + n[2] * l[2];
                if cos <= 0.0 {
                    continue;
                }
                // z of the mirror direction 2 (n.l) n - l, its cosine with the viewer.
                let mirror_z = 2.0 * cos * n[2] - l[2];
                if mirror_z <= 0.0 {
                    continue;
                }
                let s = self.strength * mirror_z.powf(self.exponent) * cos;
                for c in 0..3 {
                    px[c] += (s * intensity[c]) as f32;
                }
            }
        });
    }
}

/// Breaks of a channel's profile as a coarse grid (scale per pixel, cap, cut in px^2), if
/// they lie on one.
fn channel_grid(ch: &ChannelProfile, ps: f64) -> Option<(f64, usize, f64)> {
    if let Some(curve) = &ch.smooth {
        let k = &curve.knots;
        let n = k.len();
        if n < 2 {
            return (n == 1 && k[0] > 0.0).then(|| (ps / k[0], 1, f64::INFINITY));
        }
        let d = (k[n - 1] - k[0]) / (n - 1) as f64;
        let tol = 1e-9 * k[n - 1].abs().max(d);
        let uniform = d > 0.0 && k.iter().enumerate().all(|(i, &x)| (x - (k[0] + i as f64 * d)).abs() <= tol);
        let first = k[0] / d;
        let cells = (k[n - 1] / d).round();
        if uniform && first >= -1e-9 && (first - first.round()).abs() <= 1e-6 && cells <= MAX_GRID_CELLS as f64 {
            return Some((ps / d, cells as usize, f64::INFINITY));
        }
        return None;
    }
    if ch.dipole.is_some() {
        return None;
    }
    // A grid too fine to tabulate is left to the cubics, which then straddle its breaks.
    ch.raw.as_ref().map(|(basis, _)| basis_grid(basis, ps)).filter(|g| g.1 <= MAX_GRID_CELLS)
}

/// Upper bound on the cells of a profile's break grid, to bound the table.
const MAX_GRID_CELLS: usize = 4096;

/// Chebyshev nodes on [a, b].
fn nodes(a: f64, b: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| 0.5 * (a + b) + 0.5 * (b - a) * ((2 * k + 1) as f64 * std::f64::consts::PI / (2 * n) as f64).cos())
        .collect()
}

/// Coefficients in t of the polynomial of degree n-1 through (t_k, f_k): Newton's divided
/// differences, then expansion into monomials.
fn interpolate(t: &[f64], f: &[f64]) -> [f64; 4] {
    let n = t.len();
    let mut dd = f.to_vec();
    for j in 1..n {
        for i in (j..n).rev() {
            dd[i] = (dd[i] - dd[i - 1]) / (t[i] - t[i - j]);
        }
    }
    // Horner on the Newton form, in monomial coefficients.
    let mut c = [0f64; 4];
    c[0] = dd[n - 1];
    for i in (0..n - 1).rev() {
        // c <- c * (x - t_i) + dd_i
        let mut next = [0f64; 4];
        for k in 0..4 {
            if k + 1 < 4 {
                next[k + 1] += c[k];
            }
            next[k] -= c[k] * t[i];
        }
        next[0] += dd[i];
        c = next;
    }
    c
}

/// A uniform grid in r for channels rendered as dipoles, so that no bin spans more than
/// 0.08 / sigma_tr: the exponential tail then varies little across one cubic.
fn dipole_grid(channels: &[ChannelProfile], ps: f64, max_u: f64) -> Option<(f64, usize, f64)> {
    let sigma_tr = channels
        .iter()
        .filter(|c| c.smooth.is_none())
        .filter_map(|c| c.dipole.map(|d| d.sigma_tr()))
        .fold(0.0, f64::max);
    if sigma_tr * ps <= 0.0 {
        return None;
    }
    let r_max = max_u.sqrt().max(1.0);
    let step = (0.08 / (sigma_tr * ps)).max(r_max / MAX_GRID_CELLS as f64);
    Some((1.0 / step, (r_max / step).ceil() as usize, f64::INFINITY))
}

/// The range of r (pixel units) of coarse cell `c` of a grid, as f64 sees it: nodes placed
/// strictly inside evaluate a broken profile on the same side of each break as the f32
/// binning puts the pairs.
fn cell_range(scale: f32, cap: usize, cut: f32, c: usize) -> (f64, f64) {
    let scale = scale as f64;
    let cut_r = (cut as f64).sqrt();
    let floor_part = c.min(cap);
    let (mut lo, mut hi) = if scale > 0.0 {
        let lo = floor_part as f64 / scale;
        let hi = if floor_part < cap { (floor_part + 1) as f64 / scale } else { f64::INFINITY };
        (lo, hi)
    } else {
        (0.0, f64::INFINITY)
    };
    if c > cap {
        lo = lo.max(cut_r);
    } else {
        hi = hi.min(cut_r);
    }
    (lo, hi)
}

/// Tabulate three channel profiles (distances in the surface's unit) for a surface of pixel
/// size `ps` whose pair distances stay below sqrt(max_u) pixels.
pub(crate) fn profile_table(channels: &[ChannelProfile], ps: f64, max_u: f64) -> ProfileTable {
    let (scale, cap, cut) = channels
        .iter()
        .find_map(|c| channel_grid(c, ps))
        .or_else(|| dipole_grid(channels, ps, max_u))
        .unwrap_or((0.0, 0, f64::INFINITY));
    let binner = Binner::fine(TABLE_MIN_EXP, TABLE_BITS, max_u, scale, cap, cut);
    let info = binner.bin_info();
    let mut coef = vec![TableRow::default(); binner.bins()];
    for (row, bi) in coef.iter_mut().zip(&info) {
        let Some(bi) = bi else { continue };
        let (u0, u1) = binner.quantum_span(bi.quantum);
        let to_t = |u: f64| ((u - u0) / (u1 - u0)).clamp(0.0, 1.0);
        let ta = to_t(bi.r_lo * bi.r_lo);
        let tb = if bi.r_hi.is_finite() { to_t(bi.r_hi * bi.r_hi) } else { 1.0 };
        // Narrow slices of a quantum get a line: a cubic's coefficients in t would amplify
        // rounding by (1 / width)^3.
        let degree = if tb - ta >= 0.01 { 4 } else { 2 };
        let mut t = nodes(ta, tb.max(ta), degree);
        if bi.quantum == 0 {
            // A pixel's pair with itself sits at u = 0 exactly: make it a node, since a
            // profile with a slope at r = 0 is not smooth in u there.
            t[degree - 1] = 0.0;
        }
        let (lo, hi) = cell_range(scale as f32, cap, cut as f32, bi.coarse);
        let (lo, hi) = (lo * (1.0 + 1e-6), hi * (1.0 - 1e-6));
        for (c, ch) in channels.iter().enumerate().take(3) {
            let f: Vec<f64> = t.iter().map(|&t| ch.eval((u0 + t * (u1 - u0)).sqrt().max(lo).min(hi) * ps)).collect();
            let p = if tb > ta { interpolate(&t, &f) } else { [f[0], 0.0, 0.0, 0.0] };
            for (k, v) in p.iter().enumerate() {
                row.0[4 * k + c] = *v as f32;
            }
        }
    }
    ProfileTable::new(binner, coef)
}

/// Receivers per task of the parallel loop.
const BLOCK: usize = 32;

struct RenderJob<'a> {
    src: &'a Sources,
    rec: &'a Receivers,
    table: &'a ProfileTable,
    first: usize,
    out: &'a mut [[f64; 3]],
}

impl Kernel for RenderJob<'_> {
    #[inline(always)]
    fn run(&mut self) {
        for (b, out) in self.out.iter_mut().enumerate() {
            let i = self.first + b;
            let mut tr = TableRender::new(self.table);
            sweep(self.src, self.rec.x[i], self.rec.y[i], self.rec.z[i], &mut tr);
            let (ft, total) = (self.rec.ft_over_pi[i], tr.total());
            for c in 0..3 {
                out[c] = ft * total[c];
            }
        }
    }
}

/// L_i of Eq. 3 for every receiver, Rd from `table`.
pub(crate) fn forward(src: &Sources, rec: &Receivers, table: &ProfileTable) -> Vec<[f64; 3]> {
    let mut out = vec![[0.0; 3]; rec.len()];
    out.par_chunks_mut(BLOCK).enumerate().for_each(|(blk, out)| {
        dispatch(&mut RenderJob { src, rec, table, first: blk * BLOCK, out });
    });
    out
}

/// When a tile may stand for its points, for smooth profiles and for profiles with jumps.
/// A tile is summarised for a block of receivers when its radius (largest distance of one
/// of its weighted points from its centroid) is at most theta times the distance from its
/// centroid to the receivers' bounding box. Measured by the accuracy tests below on a
/// 200-pixel sphere: with the second-order summaries, smooth profiles (every Jensen dipole
/// at two scales, a Hermite curve) stay below 7e-4 relative RMS at theta 0.4 from 4 x 4
/// tiles up. A piecewise-constant profile's jumps make a first-order error on 4 x 4 tiles
/// (four points along a direction, not the box of distances the summary assumes): 1.5e-3
/// at 0.4, 8e-4 at 0.2. From 16 x 16 tiles up the points fill the box and the same 0.4
/// gives 4e-4, so for jumps 4 x 4 tiles stay exact (and cost no more as 16 near points
/// than as one far summary).
pub(crate) const OPEN_SMOOTH: Opening = Opening { theta: 0.4, min_level: 1 };
pub(crate) const OPEN_JUMPS: Opening = Opening { theta: 0.4, min_level: 2 };

/// When a tile may stand for its points: from level `min_level` up (level l tiles are 4^l
/// pixels wide), when its radius is at most `theta` times its distance from the receivers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Opening {
    pub theta: f64,
    pub min_level: usize,
}

/// Children per side of a tile: level l tiles are 4^l pixels wide.
const FANOUT: usize = 4;

/// Receivers share one interaction list per square of `RECEIVER_BLOCK` pixels.
const RECEIVER_BLOCK: usize = 4;

/// How [`render_image_with`] evaluates the sum over sources.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Accuracy {
    /// Every pair, as assembly sees them: a raw profile renders to exactly `A w`.
    Exact,
    /// The far field with the opening the profile needs for 1e-3 relative RMS
    /// ([`OPEN_SMOOTH`] or [`OPEN_JUMPS`]).
    Fast,
}

/// The opening [`Accuracy::Fast`] uses: [`OPEN_JUMPS`] if any channel is rendered from a raw
/// piecewise-constant expansion (the representation [`ChannelProfile::eval`] picks: a
/// smoothed curve, then a dipole, then the raw weights), else [`OPEN_SMOOTH`].
fn fast_opening(profile: &Profile) -> Opening {
    let jumps = profile.channels.iter().any(|c| {
        c.smooth.is_none()
            && c.dipole.is_none()
            && c.raw.as_ref().is_some_and(|(b, _)| b.kind == bssrdf_api::BasisKind::PiecewiseConstant)
    });
    if jumps {
        OPEN_JUMPS
    } else {
        OPEN_SMOOTH
    }
}

/// One side (front or back points) of one tile: its weight, where it sits and how it
/// spreads.
#[derive(Clone, Copy, Debug, Default)]
struct TileSide {
    /// Weight-centred position, pixel units.
    c: [f64; 3],
    /// Largest distance from `c` of a point of the tile that carries weight (an upper bound
    /// above level 1).
    rad: f64,
    /// Sum of K_j per channel.
    k: [f64; 4],
    /// Sum over channels of |K_j|: the weight of the centroid and of the moments; zero means
    /// there is nothing to add.
    w: f64,
    /// Second moments about `c` per unit weight: xx, yy, zz, xy, xz, yz.
    m: [f64; 6],
}

/// Tiles of 4 x 4 children, level by level up to one tile, per side; level 0 holds the
/// pixels themselves. The pixels of each level-1 tile are also laid out as one chunk of
/// [`LANES`] points (zero weight where the tile has no object pixel), so that the near field
/// is a list of chunks, read in place.
struct Pyramid {
    /// Per level: grid columns, then the front and back tiles row-major.
    levels: Vec<(usize, [Vec<TileSide>; 2])>,
    /// Grid sizes per level (columns, rows).
    sizes: Vec<(usize, usize)>,
    /// Chunk `side * n1 + t` holds the points of level-1 tile t of `side` (n1 tiles a side).
    chunks: Points,
}

const _: () = assert!(FANOUT * FANOUT == LANES, "a level-1 tile must fill one chunk");

impl Pyramid {
    fn new(src: &Sources, width: usize, height: usize) -> Pyramid {
        let mut base = [vec![TileSide::default(); width * height], vec![TileSide::default(); width * height]];
        for j in 0..src.len {
            let p = src.pixel[j] as usize;
            let (x, y) = (src.x[j] as f64, src.y[j] as f64);
            for (side, z, k) in [(0, src.zf[j], src.kf[j]), (1, src.zb[j], src.kb[j])] {
                let w = k[0].abs() + k[1].abs() + k[2].abs();
                base[side][p] = TileSide { c: [x, y, z as f64], rad: 0.0, k, w, m: [0.0; 6] };
            }
        }
        let mut levels = vec![(width, base)];
        let mut sizes = vec![(width, height)];
        while levels.len() < 2 || sizes.last().is_some_and(|&(w, h)| w > 1 || h > 1) {
            let (cw, ch) = *sizes.last().expect("sizes are never empty");
            let children = &levels.last().expect("levels are never empty").1;
            let (w, h) = (cw.div_ceil(FANOUT), ch.div_ceil(FANOUT));
            let tiles = std::array::from_fn(|side| {
                (0..w * h)
                    .map(|t| {
                        let kids = || child_indices(t % w, t / w, cw, ch).map(|i| &children[side][i]);
                        merge(kids)
                    })
                    .collect()
            });
            levels.push((w, tiles));
            sizes.push((w, h));
        }
        let (w1, h1) = sizes[1];
        let mut chunks = Points::default();
        for side in 0..2 {
            for t in 0..w1 * h1 {
                let pixels = &levels[0].1[side];
                let kids = || child_indices(t % w1, t / w1, width, height).map(|i| &pixels[i]);
                // Empty slots repeat a real position (distances stay inside the table) with
                // zero weight.
                let filler = kids().find(|px| px.w > 0.0).map_or([0.0; 3], |px| px.c);
                let mut filled = 0;
                for px in kids() {
                    if px.w > 0.0 {
                        chunks.push(px.c, px.k);
                    } else {
                        chunks.push(filler, [0.0; 4]);
                    }
                    filled += 1;
                }
                for _ in filled..LANES {
                    chunks.push(filler, [0.0; 4]);
                }
            }
        }
        Pyramid { levels, sizes, chunks }
    }

    /// Append to `near` and `far` what a receiver inside the box [lo, hi] sees of tile `t`
    /// of `level` >= 1: the tile's summary if it is far enough, else its children's, down to
    /// level-1 tiles, whose points are exact (a chunk index in `near`).
    #[allow(clippy::too_many_arguments)]
    fn gather(
        &self,
        level: usize,
        side: usize,
        t: usize,
        lo: [f64; 3],
        hi: [f64; 3],
        open: Opening,
        near: &mut Vec<u32>,
        far: &mut FarPoints,
    ) {
        let (w, tiles) = &self.levels[level];
        let tile = &tiles[side][t];
        if tile.w == 0.0 {
            return;
        }
        if tile.rad > 0.0 && level >= open.min_level && tile.rad <= open.theta * box_distance(tile.c, lo, hi) {
            far.push(tile);
            return;
        }
        if level == 1 {
            let (w1, h1) = self.sizes[1];
            near.push((side * w1 * h1 + t) as u32);
            return;
        }
        let (cw, ch) = self.sizes[level - 1];
        for i in child_indices(t % w, t / w, cw, ch) {
            self.gather(level - 1, side, i, lo, hi, open, near, far);
        }
    }
}

/// The summary of a tile from its children's (parallel-axis rule for the moments).
fn merge<'a, I: Iterator<Item = &'a TileSide>>(kids: impl Fn() -> I) -> TileSide {
    let mut s = TileSide::default();
    let mut first = [0f64; 3];
    for kid in kids() {
        s.w += kid.w;
        for e in 0..4 {
            s.k[e] += kid.k[e];
        }
        for (f, c) in first.iter_mut().zip(kid.c) {
            *f += kid.w * c;
        }
    }
    if s.w == 0.0 {
        return s;
    }
    s.c = first.map(|v| v / s.w);
    for kid in kids().filter(|k| k.w > 0.0) {
        let d = [kid.c[0] - s.c[0], kid.c[1] - s.c[1], kid.c[2] - s.c[2]];
        s.rad = s.rad.max((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() + kid.rad);
        let outer = [d[0] * d[0], d[1] * d[1], d[2] * d[2], d[0] * d[1], d[0] * d[2], d[1] * d[2]];
        for ((m, km), o) in s.m.iter_mut().zip(kid.m).zip(outer) {
            *m += kid.w * (km + o);
        }
    }
    s.m = s.m.map(|v| v / s.w);
    s
}

/// Row-major indices of the children of tile (col, row) in a child grid of cw x ch.
fn child_indices(col: usize, row: usize, cw: usize, ch: usize) -> impl Iterator<Item = usize> {
    let rows = (row * FANOUT)..((row + 1) * FANOUT).min(ch);
    rows.flat_map(move |r| ((col * FANOUT)..((col + 1) * FANOUT).min(cw)).map(move |c| r * cw + c))
}

/// Distance from `p` to the box [lo, hi] (zero inside).
fn box_distance(p: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> f64 {
    (0..3).map(|d| (lo[d] - p[d]).max(p[d] - hi[d]).max(0.0).powi(2)).sum::<f64>().sqrt()
}

/// Exact point sources of the near field (front and back alike), SoA, in chunks of
/// [`LANES`].
#[derive(Default)]
struct Points {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    k: [Vec<f64>; 3],
}

impl Points {
    fn push(&mut self, c: [f64; 3], k: [f64; 4]) {
        // Level-0 positions came from f32, so this is exact: near pairs see the very
        // distances of the exact path.
        self.x.push(c[0] as f32);
        self.y.push(c[1] as f32);
        self.z.push(c[2] as f32);
        for (v, k) in self.k.iter_mut().zip(k) {
            v.push(k);
        }
    }
}

/// The LANES values of `v` from `j0`: lists are padded to whole chunks.
#[inline(always)]
fn chunk<T: Copy>(v: &[T], j0: usize) -> [T; LANES] {
    v[j0..j0 + LANES].try_into().expect("padded to whole chunks")
}

/// The [`ProfileTable`] stored coefficient by coefficient, for [`near_sum`]'s gathers.
struct NearTable {
    binner: Binner,
    /// `coef[k][c][bin]`: coefficient k of channel c's cubic in t.
    coef: [[Vec<f32>; 3]; 4],
    /// Leading coefficients that are not all zero (1 for a piecewise-constant profile).
    terms: usize,
}

impl NearTable {
    fn new(table: &ProfileTable) -> NearTable {
        let coef: [[Vec<f32>; 3]; 4] =
            std::array::from_fn(|k| std::array::from_fn(|c| table.rows().iter().map(|row| row.0[4 * k + c]).collect()));
        NearTable { binner: *table.binner(), coef, terms: table.terms() }
    }
}

/// Sum over the near chunks of `pts` of K Rd, seen from receiver (rx, ry, rz): the arithmetic
/// of [`TableRender`] (the same f32 distances, bins and cubics), lane by lane.
#[inline(always)]
fn near_sum(table: &NearTable, pts: &Points, chunks: &[u32], rx: f32, ry: f32, rz: f32) -> [f64; 3] {
    match table.terms {
        1 => near_terms::<1>(table, pts, chunks, rx, ry, rz),
        _ => near_terms::<4>(table, pts, chunks, rx, ry, rz),
    }
}

#[inline(always)]
fn near_terms<const N: usize>(table: &NearTable, pts: &Points, chunks: &[u32], rx: f32, ry: f32, rz: f32) -> [f64; 3] {
    let binner = &table.binner;
    let last = table.coef[0][0].len() - 1;
    let mut acc = [[0f64; LANES]; 3];
    for &index in chunks {
        let j0 = index as usize * LANES;
        let (x, y, z) = (chunk(&pts.x, j0), chunk(&pts.y, j0), chunk(&pts.z, j0));
        let mut idx = [0usize; LANES];
        let mut t = [0f32; LANES];
        for l in 0..LANES {
            let u = pair_u(rx, ry, rz, x[l], y[l], z[l]);
            idx[l] = (binner.index(u, u.sqrt()) as usize).min(last);
            t[l] = binner.local_t(u);
        }
        // SAFETY: every index is clamped to the table's rows.
        let at = |v: &Vec<f32>, l: usize| unsafe { *v.get_unchecked(idx[l]) };
        for (c, acc) in acc.iter_mut().enumerate() {
            let k = chunk(&pts.k[c], j0);
            for l in 0..LANES {
                let mut v = at(&table.coef[N - 1][c], l);
                for q in (0..N - 1).rev() {
                    v = v * t[l] + at(&table.coef[q][c], l);
                }
                acc[l] += v as f64 * k[l];
            }
        }
    }
    std::array::from_fn(|c| acc[c].iter().sum())
}

/// Tile summaries for the far field, SoA in f64.
#[derive(Default)]
struct FarPoints {
    c: [Vec<f64>; 3],
    k: [Vec<f64>; 3],
    /// Second moments per unit weight (xx, yy, zz, xy, xz, yz), and their trace.
    m: [Vec<f64>; 6],
    trace: Vec<f64>,
}

impl FarPoints {
    fn push(&mut self, t: &TileSide) {
        for d in 0..3 {
            self.c[d].push(t.c[d]);
            self.k[d].push(t.k[d]);
        }
        for e in 0..6 {
            self.m[e].push(t.m[e]);
        }
        self.trace.push(t.m[0] + t.m[1] + t.m[2]);
    }

    fn len(&self) -> usize {
        self.trace.len()
    }

    fn clear(&mut self) {
        self.c.iter_mut().chain(&mut self.k).chain(&mut self.m).for_each(Vec::clear);
        self.trace.clear();
    }

    /// Pad to whole chunks with zero-weight copies of the last tile (far from every
    /// receiver of the block, as the tile is).
    fn pad(&mut self) {
        let Some(last) = self.trace.len().checked_sub(1) else { return };
        while !self.trace.len().is_multiple_of(LANES) {
            for d in 0..3 {
                self.c[d].push(self.c[d][last]);
                self.k[d].push(0.0);
            }
            for e in 0..6 {
                self.m[e].push(self.m[e][last]);
            }
            self.trace.push(self.trace[last]);
        }
    }
}

/// G(u) = the integral of the tabulated g(u') = Rd(sqrt(u')) du' from 0 to u, per channel, in
/// f64: a quartic per bin of the [`ProfileTable`] on top of the integral up to the bin. The
/// far field averages g over an interval of u through differences of G, which is
/// continuous where the profile jumps.
///
/// Rows are stored field by field (one array per coefficient) so that [`far_sum`] reads
/// them for a chunk of lanes with vector gathers.
struct Integral {
    binner: Binner,
    /// Per bin: the start of its quantum and the inverse of the quantum's width in u.
    u0: Vec<f64>,
    inv_width: Vec<f64>,
    /// G(u) = base + (u - u0) (p0 + t (p1 + t (p2 + t p3))), t = (u - u0) / width.
    base: [Vec<f64>; 3],
    p: [[Vec<f64>; 3]; 4],
    /// Number of leading p_k that are not all zero: 1 for a piecewise-constant profile,
    /// whose G is linear in each bin, so that its far field reads a third of the rows.
    terms: usize,
    /// Beyond `u_top` (the table's range), G grows linearly with the last value of g.
    u_top: f64,
    g_top: [f64; 3],
    int_top: [f64; 3],
}

impl Integral {
    fn new(table: &ProfileTable, max_u: f64) -> Integral {
        let binner = *table.binner();
        let info = binner.bin_info();
        let bins = info.len();
        let zeros = || vec![0.0; bins];
        let mut me = Integral {
            binner,
            u0: zeros(),
            inv_width: vec![1.0; bins],
            base: std::array::from_fn(|_| zeros()),
            p: std::array::from_fn(|_| std::array::from_fn(|_| zeros())),
            terms: 4,
            u_top: max_u,
            g_top: [0.0; 3],
            int_top: [0.0; 3],
        };
        let mut acc = [0f64; 3];
        let live: Vec<usize> = (0..bins).filter(|&b| info[b].is_some()).collect();
        for (n, &b) in live.iter().enumerate() {
            let bi = info[b].expect("live bins have info");
            let (u0, u1) = binner.quantum_span(bi.quantum);
            let width = u1 - u0;
            let coef = &table.rows()[b].0;
            me.u0[b] = u0;
            me.inv_width[b] = 1.0 / width;
            for c in 0..3 {
                for k in 0..4 {
                    me.p[k][c][b] = coef[4 * k + c] as f64 / (k + 1) as f64;
                }
            }
            let lo = bi.r_lo * bi.r_lo;
            let hi = match live.get(n + 1) {
                Some(&next) => info[next].expect("live").r_lo.powi(2),
                None => max_u.max(lo),
            };
            for (c, acc) in acc.iter_mut().enumerate() {
                let (at_lo, at_hi) = (me.quartic(b, c, lo), me.quartic(b, c, hi));
                me.base[c][b] = *acc - at_lo;
                *acc += at_hi - at_lo;
            }
        }
        me.terms = table.terms();
        let g = table.eval(max_u as f32);
        me.g_top = std::array::from_fn(|c| g[c] as f64);
        let top = me.bin(max_u);
        me.int_top = std::array::from_fn(|c| me.base[c][top] + me.quartic(top, c, max_u));
        me
    }

    /// The bin of u (clamped to the rows).
    #[inline(always)]
    fn bin(&self, u: f64) -> usize {
        let uf = u as f32;
        (self.binner.index(uf, uf.sqrt()) as usize).min(self.u0.len() - 1)
    }

    /// G(u) - base of bin b, channel c.
    #[inline(always)]
    fn quartic(&self, b: usize, c: usize, u: f64) -> f64 {
        let d = u - self.u0[b];
        let t = d * self.inv_width[b];
        let p = |k: usize| self.p[k][c][b];
        d * (p(0) + t * (p(1) + t * (p(2) + t * p(3))))
    }

    /// G per channel at LANES values of u >= 0: `out[c][l]`.
    #[inline(always)]
    fn eval_lanes(&self, u: &[f64; LANES], out: &mut [[f64; LANES]; 3]) {
        match self.terms {
            1 => self.eval_terms::<1>(u, out),
            _ => self.eval_terms::<4>(u, out),
        }
    }

    /// [`Integral::eval_lanes`] with the first `N` terms of the polynomial (the others
    /// being zero): the same sum, fewer gathers.
    #[inline(always)]
    fn eval_terms<const N: usize>(&self, u: &[f64; LANES], out: &mut [[f64; LANES]; 3]) {
        let last = self.u0.len() - 1;
        let mut idx = [0usize; LANES];
        for l in 0..LANES {
            let uf = u[l] as f32;
            idx[l] = (self.binner.index(uf, uf.sqrt()) as usize).min(last);
        }
        // SAFETY: every index is clamped to the rows, and all arrays have one entry per row.
        let at = |v: &Vec<f64>, l: usize| unsafe { *v.get_unchecked(idx[l]) };
        let mut d = [0f64; LANES];
        let mut t = [0f64; LANES];
        for l in 0..LANES {
            d[l] = u[l] - at(&self.u0, l);
            if N > 1 {
                t[l] = d[l] * at(&self.inv_width, l);
            }
        }
        for (c, out) in out.iter_mut().enumerate() {
            for l in 0..LANES {
                let mut poly = at(&self.p[N - 1][c], l);
                for k in (0..N - 1).rev() {
                    poly = at(&self.p[k][c], l) + t[l] * poly;
                }
                let inside = at(&self.base[c], l) + d[l] * poly;
                let beyond = self.int_top[c] + self.g_top[c] * (u[l] - self.u_top);
                out[l] = if u[l] > self.u_top { beyond } else { inside };
            }
        }
    }
}

/// Sum over the far tiles of K Rd, seen from receiver r.
///
/// For a tile with centroid c at x = c - r (u = |x|^2) and points c + d_j, the squared
/// distances are u + 2 x.d_j + |d_j|^2: their weighted mean is u + tr M and their
/// variance about 4 x^T M x (M the second moments per unit weight). Averaging g over the
/// interval of u with that mean and variance (a box of half-width sqrt(3) sigma, through
/// G) matches the exact sum to second order in tile size / distance where Rd is smooth,
/// and spreads a jump of a piecewise-constant profile the way the tile's points straddle
/// it, instead of putting the whole tile on one side.
#[inline(always)]
fn far_sum(int: &Integral, far: &FarPoints, r: [f64; 3]) -> [f64; 3] {
    // Chunks of LANES points, every step lane-wise in vector registers (the table reads
    // are gathers), and each lane keeps its own partial sums (a fixed order).
    let mut acc = [[0f64; LANES]; 3];
    let n = far.len();
    debug_assert!(n.is_multiple_of(LANES) && far.c.iter().chain(&far.k).chain(&far.m).all(|v| v.len() == n));
    let (mut glo, mut ghi) = ([[0f64; LANES]; 3], [[0f64; LANES]; 3]);
    for j0 in (0..n).step_by(LANES) {
        let c: [[f64; LANES]; 3] = std::array::from_fn(|d| chunk(&far.c[d], j0));
        let m: [[f64; LANES]; 6] = std::array::from_fn(|e| chunk(&far.m[e], j0));
        let trace = chunk(&far.trace, j0);
        let mut lo = [0f64; LANES];
        let mut hi = [0f64; LANES];
        for l in 0..LANES {
            let x = [c[0][l] - r[0], c[1][l] - r[1], c[2][l] - r[2]];
            let u = x[0] * x[0] + x[1] * x[1] + x[2] * x[2];
            let q = x[0] * x[0] * m[0][l]
                + x[1] * x[1] * m[1][l]
                + x[2] * x[2] * m[2][l]
                + 2.0 * (x[0] * x[1] * m[3][l] + x[0] * x[2] * m[4][l] + x[1] * x[2] * m[5][l]);
            let mean = u + trace[l];
            // A floor on the width keeps the quotient finite; at 1e-6 u it changes nothing.
            // The width is taken in f32: its rounding moves the box by 1e-7 of its size,
            // and f64 square roots cost several times more.
            let half = (((12.0 * q.max(0.0)) as f32).sqrt() as f64).max(1e-6 * mean + 1e-30);
            lo[l] = (mean - half).max(0.0);
            hi[l] = mean + half;
        }
        int.eval_lanes(&lo, &mut glo);
        int.eval_lanes(&hi, &mut ghi);
        let k: [[f64; LANES]; 3] = std::array::from_fn(|ch| chunk(&far.k[ch], j0));
        for l in 0..LANES {
            let inv = (1.0 / (hi[l] - lo[l]) as f32) as f64;
            for ch in 0..3 {
                acc[ch][l] += k[ch][l] * (ghi[ch][l] - glo[ch][l]) * inv;
            }
        }
    }
    std::array::from_fn(|c| acc[c].iter().sum())
}

/// The far-field sum for the receivers `rec[first..first + out.len()]`, which share the
/// lists `near` and `far`.
struct FarJob<'a> {
    points: &'a Points,
    near: &'a [u32],
    far: &'a FarPoints,
    rec: &'a Receivers,
    table: &'a NearTable,
    int: &'a Integral,
    first: usize,
    out: &'a mut [[f64; 3]],
}

impl Kernel for FarJob<'_> {
    #[inline(always)]
    fn run(&mut self) {
        for (b, out) in self.out.iter_mut().enumerate() {
            let i = self.first + b;
            let (rx, ry, rz) = (self.rec.x[i], self.rec.y[i], self.rec.z[i]);
            let total = near_sum(self.table, self.points, self.near, rx, ry, rz);
            let far = far_sum(self.int, self.far, [rx as f64, ry as f64, rz as f64]);
            let ft = self.rec.ft_over_pi[i];
            for c in 0..3 {
                out[c] = ft * (total[c] + far[c]);
            }
        }
    }
}

/// L_i of Eq. 3 with the far field summarised: receivers in blocks of [`RECEIVER_BLOCK`]^2
/// pixels, each block with one list of exact pixels and one of tile summaries. `rec` holds
/// the receivers block by block as [`block_order`] lists them, `blocks` the start of each
/// block and the end. Every receiver's sum is made by one thread in a fixed order, so the
/// result does not depend on scheduling.
fn forward_far(
    src: &Sources,
    rec: &Receivers,
    blocks: &[usize],
    table: &ProfileTable,
    size: (usize, usize),
    max_u: f64,
    open: Opening,
) -> Vec<[f64; 3]> {
    let pyramid = Pyramid::new(src, size.0, size.1);
    let int = Integral::new(table, max_u);
    let near_table = NearTable::new(table);
    let top = pyramid.levels.len() - 1;
    let mut out = vec![[0.0; 3]; rec.len()];
    let mut jobs = Vec::with_capacity(blocks.len().saturating_sub(1));
    let mut rest = out.as_mut_slice();
    for b in blocks.windows(2) {
        let (mine, tail) = rest.split_at_mut(b[1] - b[0]);
        jobs.push((b[0], mine));
        rest = tail;
    }
    // Each worker reuses its two lists from block to block.
    jobs.into_par_iter().for_each_init(
        || (Vec::new(), FarPoints::default()),
        |(near, far), (first, out)| {
            let mut lo = [f64::INFINITY; 3];
            let mut hi = [f64::NEG_INFINITY; 3];
            for i in first..first + out.len() {
                for (d, v) in [rec.x[i], rec.y[i], rec.z[i]].into_iter().enumerate() {
                    lo[d] = lo[d].min(v as f64);
                    hi[d] = hi[d].max(v as f64);
                }
            }
            near.clear();
            far.clear();
            for side in 0..2 {
                pyramid.gather(top, side, 0, lo, hi, open, near, far);
            }
            far.pad();
            let points = &pyramid.chunks;
            dispatch(&mut FarJob { points, near, far, rec, table: &near_table, int: &int, first, out });
        },
    );
    out
}

/// Object pixels grouped by square blocks of [`RECEIVER_BLOCK`] pixels (blocks row-major,
/// pixels row-major inside), and the start of each block (plus the end).
fn block_order(mask: &Grid<bool>) -> (Vec<u32>, Vec<usize>) {
    let (w, h) = (mask.width, mask.height);
    let mut pixels = Vec::new();
    let mut starts = vec![0];
    for br in 0..h.div_ceil(RECEIVER_BLOCK) {
        for bc in 0..w.div_ceil(RECEIVER_BLOCK) {
            for r in br * RECEIVER_BLOCK..((br + 1) * RECEIVER_BLOCK).min(h) {
                for c in bc * RECEIVER_BLOCK..((bc + 1) * RECEIVER_BLOCK).min(w) {
                    if mask.data[r * w + c] {
                        pixels.push((r * w + c) as u32);
                    }
                }
            }
            if pixels.len() > *starts.last().expect("starts begins with 0") {
                starts.push(pixels.len());
            }
        }
    }
    (pixels, starts)
}

/// Check a profile's numbers and shapes so that evaluating it cannot fail.
pub(crate) fn check_profile(profile: &Profile, port: &str) -> Result<(), NodeError> {
    if profile.channels.len() != 3 {
        return Err(NodeError::input(port, format!("has {} channels, expected 3 (R, G, B)", profile.channels.len())));
    }
    for (c, ch) in profile.channels.iter().enumerate() {
        let bad = |what: &str| Err(NodeError::input(port, format!("channel {c}: {what}")));
        if let Some((basis, w)) = &ch.raw {
            if !(basis.radius.is_finite() && basis.radius > 0.0) || basis.count == 0 {
                return bad("the raw basis needs a radius > 0 and at least one function");
            }
            if w.len() != basis.count || !w.iter().all(|v| v.is_finite()) {
                return bad("the raw weights must be finite, one per basis function");
            }
        }
        if let Some(curve) = &ch.smooth {
            let n = curve.knots.len();
            if n == 0 || curve.values.len() != n || curve.slopes.len() != n {
                return bad("the smooth curve needs as many values and slopes as knots, at least one");
            }
            if !curve.knots.iter().chain(&curve.values).chain(&curve.slopes).all(|v| v.is_finite()) {
                return bad("the smooth curve holds a non-finite number");
            }
            if curve.knots.windows(2).any(|k| k[1] <= k[0]) || curve.knots[0] < 0.0 {
                return bad("the smooth curve's knots must be >= 0 and increasing");
            }
        }
        if let Some(d) = &ch.dipole {
            let ok = d.sigma_s_prime.is_finite()
                && d.sigma_s_prime > 0.0
                && d.sigma_a.is_finite()
                && d.sigma_a >= 0.0
                && d.eta.is_finite()
                && d.eta > 0.0;
            if !ok {
                return bad("the dipole needs sigma_s' > 0, sigma_a >= 0 and eta > 0");
            }
        }
    }
    Ok(())
}

/// The profile in the surface's unit: an object-width profile is scaled by the object's
/// width (Eq. 11); a millimetre profile cannot be placed on an object-width surface.
pub(crate) fn profile_in_surface_unit(profile: &Profile, surface: &Surface, port: &str) -> Result<Profile, NodeError> {
    match (profile.unit, surface.unit) {
        (a, b) if a == b => Ok(profile.clone()),
        (DistanceUnit::ObjectWidth, DistanceUnit::Mm) => {
            let width = mask_width_px(&surface.mask) as f64 * surface.pixel_size;
            let mut p = profile.scaled(width);
            p.unit = DistanceUnit::Mm;
            Ok(p)
        }
        (a, b) => Err(NodeError::input(
            port,
            format!(
                "is in {} but the surface is in {}; its size in mm is unknown, so scale the profile first",
                a.as_str(),
                b.as_str()
            ),
        )),
    }
}

/// The image of the forward model: L on every mask pixel, zero elsewhere, with the far
/// field summarised ([`Accuracy::Fast`], within 1e-3 relative RMS of the exact sum).
#[cfg(test)]
pub(crate) fn render_image(surface: &Surface, irradiance: &Irradiance, profile: &Profile) -> Image {
    render_image_with(surface, irradiance, profile, Accuracy::Fast)
}

/// The image of the forward model with a choice between the exact all-pairs sum and the far field.
pub(crate) fn render_image_with(
    surface: &Surface,
    irradiance: &Irradiance,
    profile: &Profile,
    accuracy: Accuracy,
) -> Image {
    // Row-major sources: neighbours in the sweep have close distances and share table rows.
    let src = Sources::with_order(surface, irradiance, false);
    let max_u = src.max_distance_px().powi(2);
    let table = profile_table(&profile.channels, surface.pixel_size, max_u);
    let (rec, l) = match accuracy {
        Accuracy::Exact => {
            let pixels: Vec<u32> =
                (0..surface.mask.len()).filter(|&p| surface.mask.data[p]).map(|p| p as u32).collect();
            let rec = Receivers::new(surface, irradiance, pixels);
            let l = forward(&src, &rec, &table);
            (rec, l)
        }
        Accuracy::Fast => {
            let open = fast_opening(profile);
            let (pixels, blocks) = block_order(&surface.mask);
            let rec = Receivers::new(surface, irradiance, pixels);
            let size = (surface.width(), surface.height());
            let l = forward_far(&src, &rec, &blocks, &table, size, max_u, open);
            (rec, l)
        }
    };
    let mut image = Grid::filled(surface.width(), surface.height(), [0f32; 3]);
    for (&p, v) in rec.pixel.iter().zip(&l) {
        image.data[p as usize] = [v[0] as f32, v[1] as f32, v[2] as f32];
    }
    image
}

impl Node for Render {
    fn kind(&self) -> &'static str {
        "render"
    }

    fn doc(&self) -> &'static str {
        "Renders the forward model of Eq. 3 for a diffusion profile: for every object pixel i, L_i = \
         Ft(eta, n_i.z)/pi * sum over all object pixels j of [Rd(|p_i - p_j|) E_j dA_j + Rd(|p_i - b_j|) Eb_j dA_j], \
         per RGB channel, with Rd the profile's best representation (smoothed curve, then dipole, then raw \
         basis), E and Eb the irradiance maps with entry Fresnel for the given lights and \
         dA_j = pixel_size^2 / max(|n_j.z|, 0.05). Assumes an orthographic view down -z, distant unshadowed \
         lights and the surface's back (by default the front mirrored through z = 0). Rd is tabulated in \
         r^2 with cubic pieces, accurate to about 1e-6 for a dipole. By default near pairs are summed \
         exactly and far tiles of 4^k x 4^k source pixels through their weight, centroid and second \
         moments (an opening-angle criterion), which keeps the image within 1e-3 relative RMS over the mask \
         of the exact sum for dipoles and raw piecewise-constant profiles at about a tenth of the time; \
         `exact: true` sums all pairs. A profile in object widths is scaled \
         to a millimetre surface by the object's width. Zero off the mask. `specular` > 0 adds a Phong \
         highlight, as the paper's figures do; it is off by default so that renders are subsurface light only."
    }

    fn version(&self) -> u32 {
        VERSION
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("profile", ValueType::Profile, "the diffusion profile Rd to render"),
            PortSpec::input("surface", ValueType::Surface, "the object's front and back geometry"),
            PortSpec::input("lights", ValueType::LightSet, "distant lights"),
            PortSpec::optional("eta", ValueType::Scalar, "relative index of refraction; overrides the parameter"),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("image", ValueType::Image, "the rendered radiance, zero off the mask")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::float("eta", 1.3, "relative index of refraction for the Fresnel terms"),
            ParamSpec::float(
                "specular",
                0.0,
                "strength of an added Phong highlight, radiance per unit irradiance at the mirror direction \
                 (1/sr); 0 (the default) renders subsurface light only",
            ),
            ParamSpec::float("shininess", 50.0, "Phong exponent of the highlight, >= 1"),
            ParamSpec::bool(
                "exact",
                false,
                "sum every pair of pixels (slow, O(n^2); a raw profile then renders to exactly A w of its \
                 assembly) instead of summarising far tiles (within 1e-3 relative RMS, about 10x faster)",
            ),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let settings = decode(ctx.params)?;
        let eta = resolve_eta(ctx, settings.eta)?;
        let surface: &Surface = ctx.input("surface")?;
        check_surface(surface, "surface")?;
        let lights = light_directions(ctx.input("lights")?, "lights")?;
        let profile: &Profile = ctx.input("profile")?;
        check_profile(profile, "profile")?;
        let profile = profile_in_surface_unit(profile, surface, "profile")?;
        let irradiance = compute(surface, &lights, eta);
        let mut image = render_image_with(surface, &irradiance, &profile, settings.accuracy);
        if let Some(phong) = settings.highlight {
            phong.add_to(&mut image, surface, &lights);
        }
        Ok(Outputs::from([("image".to_string(), Value::from(image))]))
    }
}

/// A raw piecewise-constant profile, for tests of assembly against rendering.
#[cfg(test)]
pub(crate) fn raw_profile(basis: bssrdf_api::Basis, weights: [Vec<f64>; 3]) -> Profile {
    Profile {
        unit: DistanceUnit::Mm,
        channels: weights.into_iter().map(|w| ChannelProfile { raw: Some((basis, w)), ..Default::default() }).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::{material, MATERIALS};
    use crate::pairs::testing::{groundtruth, key_light, run, sphere};
    use bssrdf_api::{Basis, BasisKind, DipoleParams, HermiteCurve, Light, LightSet, NormalMap};

    fn dipole_profile(d: [DipoleParams; 3]) -> Profile {
        Profile {
            unit: DistanceUnit::Mm,
            channels: d.iter().map(|d| ChannelProfile { dipole: Some(*d), ..Default::default() }).collect(),
        }
    }

    /// Relative error of the table against the profile over u in [0, max_u].
    fn table_error(channels: &[ChannelProfile], ps: f64, max_u: f64) -> f64 {
        let table = profile_table(channels, ps, max_u);
        let mut worst = 0f64;
        // u = 0 (a pixel with itself), then from r = 1/64 pixel on: in between only back points
        // at the silhouette fall, and a profile with a slope at 0 is not smooth in u there.
        let mut u = 0f32;
        let mut step = 2f32.powi(TABLE_MIN_EXP);
        while (u as f64) <= max_u {
            let got = table.eval(u);
            for (c, ch) in channels.iter().enumerate() {
                let want = ch.eval((u as f64).sqrt() * ps);
                if want.abs() > 1e-30 {
                    worst = worst.max((got[c] as f64 - want).abs() / want.abs());
                }
            }
            u += step;
            step *= 1.013;
        }
        worst
    }

    #[test]
    fn dipole_table_is_accurate_to_1e6_for_every_material_and_scale() {
        for m in MATERIALS {
            for (ps, scale) in [(0.14, 1.0), (0.02, 1.0), (1.0 / 200.0, 1.0 / 28.0), (0.5, 3.0)] {
                let profile = dipole_profile(m.dipoles(1.3)).scaled(scale);
                let max_u = (40.0 * scale / ps).powi(2);
                let err = table_error(&profile.channels, ps, max_u);
                assert!(err < 1e-6, "{} at ps {ps}, scale {scale}: {err}", m.name);
            }
        }
    }

    #[test]
    fn profiles_with_breaks_are_tabulated_piece_by_piece() {
        let ps = 0.14;
        // A piecewise-constant expansion: the table holds each bin's value exactly.
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 20, radius: 9.0 };
        let w: Vec<f64> = (0..20).map(|h| 1.0 / (1.0 + h as f64)).collect();
        let raw = raw_profile(basis, [w.clone(), w.clone(), w]);
        let table = profile_table(&raw.channels, ps, (30.0f64 / ps).powi(2));
        for k in 0..5000 {
            let r = k as f64 * 0.002 + 1e-4;
            let u = (r / ps).powi(2) as f32;
            let want = raw.channels[0].eval((u as f64).sqrt() * ps);
            let got = table.eval(u)[0] as f64;
            assert!((got - want).abs() <= 1e-6 * want.abs().max(1e-3), "r {r}: {got} vs {want}");
        }
        // A monotone Hermite curve on uniform knots.
        let knots: Vec<f64> = (0..12).map(|k| k as f64 * 0.8).collect();
        let values: Vec<f64> = knots.iter().map(|r| (-r * 0.7f64).exp()).collect();
        let slopes: Vec<f64> = knots.iter().map(|r| -0.7 * (-r * 0.7f64).exp()).collect();
        let ch = ChannelProfile { smooth: Some(HermiteCurve { knots, values, slopes }), ..Default::default() };
        let err = table_error(&[ch.clone(), ch.clone(), ch], ps, (12.0f64 / ps).powi(2));
        assert!(err < 1e-5, "hermite curve: {err}");
    }

    /// Read a capture's geometry and image the way the shared README describes them.
    fn load_capture(dir: &std::path::Path) -> (Surface, Image, serde_json::Value) {
        let case: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
        let ps = case["mm_per_pixel"].as_f64().unwrap();
        let read_rgb = |name: &str| {
            let img = exr::prelude::read_first_rgba_layer_from_file(
                dir.join(name),
                |res, _| (res.width(), res.height(), vec![[0f32; 3]; res.width() * res.height()]),
                |(w, _, px): &mut (usize, usize, Vec<[f32; 3]>), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
                    px[pos.y() * *w + pos.x()] = [r, g, b];
                },
            )
            .unwrap();
            let (w, h, px) = img.layer_data.channel_data.pixels;
            Grid::from_vec(w, h, px)
        };
        let normals = read_rgb("normal.exr");
        let image = read_rgb("image.exr");
        let depth_img = exr::prelude::read_first_flat_layer_from_file(dir.join("depth.exr")).unwrap();
        let layer = &depth_img.layer_data;
        let (w, h) = (layer.size.width(), layer.size.height());
        let depth: Vec<f32> = layer.channel_data.list[0].sample_data.values_as_f32().collect();
        let matte = image::open(dir.join("matte.png")).unwrap().to_luma8();
        let mask: Vec<bool> = matte.pixels().map(|p| p.0[0] > 127).collect();
        let mask = Grid::from_vec(w, h, mask);
        let depth = Grid::from_vec(w, h, depth);
        (Surface::mirrored(DistanceUnit::Mm, ps, mask, depth, NormalMap(normals)), image, case)
    }

    #[test]
    fn renders_the_shared_dipole_captures_to_1e4() {
        let Some(geometry) = groundtruth("apple-sphere-key") else { return };
        let (surface, _, _) = load_capture(&geometry);
        for case in ["dipole-potato-sphere-key", "dipole-marble-sphere-key"] {
            let Some(dir) = groundtruth(case) else { return };
            let (_, want, info) = load_capture(&dir);
            let mat = material(info["material"].as_str().unwrap()).unwrap();
            let eta = info["eta"].as_f64().unwrap();
            let d: Vec<f64> =
                info["light_direction_towards_light"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            let lights = LightSet { lights: vec![Light { direction: [d[0], d[1], d[2]], intensity: [1.0; 3] }] };
            let out = run(
                &Render,
                &[("eta", crate::pairs::testing::num(eta)), ("exact", ron::Value::Bool(true))],
                vec![
                    ("profile", Value::Profile(dipole_profile(mat.dipoles(eta)))),
                    ("surface", surface.clone().into()),
                    ("lights", lights.into()),
                ],
            )
            .unwrap();
            let Value::Image(got) = &out["image"] else { panic!("not an image") };
            let (mut num, mut den) = (0f64, 0f64);
            for p in (0..surface.mask.len()).filter(|&p| surface.mask.data[p]) {
                for c in 0..3 {
                    let (g, w) = (got.data[p][c] as f64, want.data[p][c] as f64);
                    num += (g - w).powi(2);
                    den += w * w;
                }
            }
            let rel = (num / den).sqrt();
            println!("{case}: relative RMS {rel:.2e}");
            // The captures store f32: the renderer agrees with them to f32 precision.
            assert!(rel < 1e-5, "{case}: relative RMS {rel}");
            assert!(got.data.iter().zip(&surface.mask.data).all(|(v, m)| *m || *v == [0.0; 3]));
        }
    }

    /// Relative RMS over the mask of the far field against the exact sum, the latter over
    /// every `stride`-th object pixel (an unbiased sample of the mask, to keep tests short).
    fn far_field_error(s: &Surface, irr: &Irradiance, profile: &Profile, stride: usize) -> f64 {
        let fast = render_image(s, irr, profile);
        let src = Sources::with_order(s, irr, false);
        let pixels: Vec<u32> =
            (0..s.mask.len()).filter(|&p| s.mask.data[p]).map(|p| p as u32).step_by(stride).collect();
        let rec = Receivers::new(s, irr, pixels);
        let exact = forward(&src, &rec, &profile_table(&profile.channels, s.pixel_size, src.max_distance_px().powi(2)));
        let (mut num, mut den) = (0f64, 0f64);
        for (&p, e) in rec.pixel.iter().zip(&exact) {
            for (f, e) in fast.data[p as usize].iter().zip(e) {
                num += (*f as f64 - e).powi(2);
                den += e * e;
            }
        }
        (num / den).sqrt()
    }

    #[test]
    fn the_far_field_is_within_1e3_of_the_exact_sum() {
        // A 200-pixel sphere of radius 12 mm with 0.14 mm pixels, as the controlled captures.
        let s = sphere(200, 0.14, 12.0);
        let key = light_directions(&key_light(), "lights").unwrap();
        let irr = compute(&s, &key, 1.3);
        // Two lights of different colours: the channels' weights are not proportional, so one
        // centroid per tile is not every channel's centroid.
        let two = LightSet {
            lights: vec![
                Light { direction: [-0.45, 0.45, 0.77], intensity: [1.0, 0.3, 0.1] },
                Light { direction: [0.6, -0.1, 0.79], intensity: [0.1, 0.4, 1.0] },
            ],
        };
        let irr_two = compute(&s, &light_directions(&two, "lights").unwrap(), 1.3);
        let mut cases: Vec<(String, Profile, &Irradiance)> = Vec::new();
        for m in MATERIALS {
            let d = m.dipoles(1.3);
            cases.push((m.name.to_string(), dipole_profile(d), &irr));
            // Scaled (Eq. 11) so that the longest mean free path 1/sigma_tr is a few pixels.
            let st = d.iter().map(|d| d.sigma_tr()).fold(f64::INFINITY, f64::min);
            for mfp in [3.0, 10.0] {
                cases.push((format!("{} at {mfp} px", m.name), dipole_profile(d).scaled(mfp * 0.14 * st), &irr));
            }
        }
        cases.push((
            "marble, two coloured lights".into(),
            dipole_profile(material("marble").unwrap().dipoles(1.3)),
            &irr_two,
        ));
        for (count, radius) in [(20, 9.0), (20, 3.0), (30, 12.0)] {
            let basis = Basis { kind: BasisKind::PiecewiseConstant, count, radius };
            let w: [Vec<f64>; 3] =
                std::array::from_fn(|c| (0..count).map(|h| (-(h as f64) * 0.3 * (c + 1) as f64).exp()).collect());
            cases.push((format!("raw {count} bins to {radius} mm"), raw_profile(basis, w), &irr));
        }
        let knots: Vec<f64> = (0..12).map(|k| k as f64 * 0.8).collect();
        let values: Vec<f64> = knots.iter().map(|r| (-r * 0.7f64).exp()).collect();
        let slopes: Vec<f64> = knots.iter().map(|r| -0.7 * (-r * 0.7f64).exp()).collect();
        let ch = ChannelProfile { smooth: Some(HermiteCurve { knots, values, slopes }), ..Default::default() };
        let hermite = Profile { unit: DistanceUnit::Mm, channels: vec![ch.clone(), ch.clone(), ch] };
        cases.push(("hermite curve".into(), hermite, &irr));
        let mut worst = (0f64, String::new());
        for (name, profile, irr) in &cases {
            let err = far_field_error(&s, irr, profile, 13);
            println!("{name:32} relative RMS {err:.2e} ({:?})", fast_opening(profile));
            if err > worst.0 {
                worst = (err, name.clone());
            }
            assert!(err <= 1e-3, "{name}: relative RMS {err:.2e} > 1e-3");
        }
        println!("worst: {} at {:.2e}", worst.1, worst.0);
    }

    #[test]
    fn exact_is_the_all_pairs_sum_and_the_far_field_is_deterministic() {
        let s = crate::pairs::testing::bumpy(48, 0.2);
        let profile = dipole_profile(material("skin1").unwrap().dipoles(1.3));
        let render_with = |exact: bool| {
            let out = run(
                &Render,
                &[("exact", ron::Value::Bool(exact))],
                vec![
                    ("profile", Value::Profile(profile.clone())),
                    ("surface", s.clone().into()),
                    ("lights", key_light().into()),
                ],
            )
            .unwrap();
            let Value::Image(i) = &out["image"] else { panic!("not an image") };
            i.0.clone()
        };
        // The all-pairs sum as the node computed it before the far field existed.
        let irr = compute(&s, &light_directions(&key_light(), "lights").unwrap(), 1.3);
        let src = Sources::with_order(&s, &irr, false);
        let pixels: Vec<u32> = (0..s.mask.len()).filter(|&p| s.mask.data[p]).map(|p| p as u32).collect();
        let rec = Receivers::new(&s, &irr, pixels);
        let l = forward(&src, &rec, &profile_table(&profile.channels, s.pixel_size, src.max_distance_px().powi(2)));
        let exact = render_with(true);
        for (&p, v) in rec.pixel.iter().zip(&l) {
            assert_eq!(exact.data[p as usize], [v[0] as f32, v[1] as f32, v[2] as f32]);
        }
        let (a, b) = (render_with(false), render_with(false));
        assert_eq!(a.data, b.data, "the far field does not depend on scheduling");
        assert_ne!(a.data, exact.data, "the default is the far field");
    }

    #[test]
    fn raw_profile_renders_to_a_times_w() {
        use crate::assemble::system::{assemble, NoLanes};
        let s = sphere(33, 0.3, 4.5);
        let lights = light_directions(&key_light(), "lights").unwrap();
        let irr = compute(&s, &lights, 1.3);
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 12, radius: 6.0 };
        let w: [Vec<f64>; 3] = std::array::from_fn(|c| (0..12).map(|h| (-(h as f64) * 0.4 - c as f64).exp()).collect());
        let image = render_image_with(&s, &irr, &raw_profile(basis, w.clone()), Accuracy::Exact);
        let pixels: Vec<u32> = (0..s.mask.len()).filter(|&p| s.mask.data[p]).map(|p| p as u32).collect();
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, pixels.clone());
        for projection in [false, true] {
            let rows = assemble(&s, &src, &rec, basis, projection, &NoLanes).rows;
            for (i, &p) in pixels.iter().enumerate() {
                for c in 0..3 {
                    let aw: f64 = (0..12).map(|h| rows[(i * 3 + c) * 12 + h] * w[c][h]).sum();
                    let got = image.data[p as usize][c] as f64;
                    assert!((got - aw).abs() <= 2e-7 * aw.abs(), "pixel {p} channel {c}: {got} vs {aw}");
                }
            }
        }
    }

    #[test]
    fn object_width_profiles_are_scaled_and_bad_inputs_are_named() {
        let s = sphere(25, 0.4, 4.0);
        let mat = material("marble").unwrap().dipoles(1.3);
        let width = mask_width_px(&s.mask) as f64 * 0.4;
        let mm = dipole_profile(mat);
        let mut ow = mm.scaled(1.0 / width);
        ow.unit = DistanceUnit::ObjectWidth;
        let render_with = |p: Profile| {
            run(
                &Render,
                &[],
                vec![("profile", Value::Profile(p)), ("surface", s.clone().into()), ("lights", key_light().into())],
            )
        };
        let (a, b) = (render_with(mm.clone()).unwrap(), render_with(ow).unwrap());
        let (Value::Image(a), Value::Image(b)) = (&a["image"], &b["image"]) else { panic!() };
        for (x, y) in a.data.iter().zip(&b.data) {
            for c in 0..3 {
                assert!((x[c] - y[c]).abs() <= 1e-5 * x[c].abs().max(1e-12));
            }
        }
        let mut two = mm.clone();
        two.channels.pop();
        assert!(render_with(two).unwrap_err().message.contains("channels"));
        let mut bad = mm.clone();
        bad.channels[1].dipole.as_mut().unwrap().sigma_s_prime = -1.0;
        let e = render_with(bad).unwrap_err();
        assert!(e.message.contains("input `profile`") && e.message.contains("channel 1"), "{e}");
        let mut nan = s.clone();
        let centre = 12 * 25 + 12;
        nan.front_depth.data[centre] = f32::NAN;
        let e = run(
            &Render,
            &[],
            vec![("profile", Value::Profile(mm)), ("surface", nan.into()), ("lights", key_light().into())],
        )
        .unwrap_err();
        assert!(e.message.contains("input `surface`"), "{e}");
    }

    #[test]
    fn the_phong_highlight_peaks_at_the_mirror_direction_and_is_off_by_default() {
        let s = sphere(41, 0.25, 5.0);
        let front = LightSet { lights: vec![Light { direction: [0.0, 0.0, 1.0], intensity: [1.0; 3] }] };
        let profile = dipole_profile(material("skimmilk").unwrap().dipoles(1.3));
        let render_with = |overrides: &[(&str, ron::Value)]| {
            let out = run(
                &Render,
                overrides,
                vec![
                    ("profile", Value::Profile(profile.clone())),
                    ("surface", s.clone().into()),
                    ("lights", front.clone().into()),
                ],
            )
            .unwrap();
            let Value::Image(i) = &out["image"] else { panic!() };
            i.0.clone()
        };
        let plain = render_with(&[]);
        let shiny = render_with(&[("specular", ron::Value::Number(2.0.into()))]);
        let added: Vec<f32> = plain.data.iter().zip(&shiny.data).map(|(a, b)| b[1] - a[1]).collect();
        assert!(added.iter().all(|d| *d >= 0.0));
        let peak = (0..added.len()).max_by(|&a, &b| added[a].total_cmp(&added[b])).unwrap();
        // A light behind the viewer is mirrored where the normal faces the viewer: the centre.
        assert_eq!((peak % 41, peak / 41), (20, 20));
        let nz = s.front_normals.0.data[peak][2] as f64;
        assert!((added[peak] as f64 - 2.0 * (2.0 * nz * nz - 1.0).powf(50.0) * nz).abs() < 1e-4);
        let e = Render
            .check_params(&crate::pairs::testing::params(&Render, &[("shininess", ron::Value::Number(0.5.into()))]));
        assert!(e.unwrap_err().message.contains("shininess"));
    }
}
