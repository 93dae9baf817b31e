//! The far field of `render` ([`Accuracy::Fast`]): receivers sum their near pixels exactly
//! and distant tiles of sources through their moments. Its results are the `render` kind's,
//! so a change here that changes an image bumps [`super::render::VERSION`].
//!
//! - Sources are grouped into square tiles of 4, 16, 64, ... pixels (a pyramid of 4 x 4
//!   children, [`Pyramid`], in [`crate::pairs::pyramid`]), each summarised per side (front points, back points) by its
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
//! [`Accuracy::Fast`]: super::render::Accuracy::Fast

use bssrdf_api::Profile;
use rayon::prelude::*;

use crate::pairs::pyramid::{squared_distance_spread, Opening, Pyramid, TileList};
use crate::pairs::{dispatch, pair_u, Binner, Kernel, ProfileTable, Receivers, Sources, LANES};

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

/// The opening [`Accuracy::Fast`] uses: [`OPEN_JUMPS`] if any channel is rendered from a raw
/// piecewise-constant expansion (the representation [`ChannelProfile::eval`] picks: a
/// smoothed curve, then a dipole, then the raw weights), else [`OPEN_SMOOTH`].
///
/// [`Accuracy::Fast`]: super::render::Accuracy::Fast
/// [`ChannelProfile::eval`]: bssrdf_api::ChannelProfile::eval
pub(super) fn fast_opening(profile: &Profile) -> Opening {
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

/// The pixels of every level-1 tile of the pyramid as one chunk of [`LANES`] points
/// ([`Pyramid::chunk_points`]), so that the near field is a list of chunks, read in place.
fn near_chunks(pyramid: &Pyramid) -> Points {
    let mut points = Points::default();
    for chunk in 0..2 * pyramid.level1_tiles() {
        for (c, k) in pyramid.chunk_points(chunk) {
            points.push(c, k);
        }
    }
    points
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
///
/// [`TableRender`]: crate::pairs::TableRender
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

/// The far lists carry all three channels.
const RGB: [usize; 3] = [0, 1, 2];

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
fn far_sum(int: &Integral, far: &TileList, r: [f64; 3]) -> [f64; 3] {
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
            let (mean, q) = squared_distance_spread(x, std::array::from_fn(|e| m[e][l]), trace[l]);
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
    far: &'a TileList,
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

/// L_i of Eq. 3 with the far field summarised: receivers in blocks of [`RECEIVER_BLOCK`](crate::pairs::pyramid::RECEIVER_BLOCK)^2
/// pixels, each block with one list of exact pixels and one of tile summaries. `rec` holds
/// the receivers block by block as [`block_order`](crate::pairs::pyramid::block_order) lists them, `blocks` the start of each
/// block and the end; `size` is the image's. Every receiver's sum is made by one thread in
/// a fixed order, so the result does not depend on scheduling.
pub(super) fn forward_far(
    src: &Sources,
    rec: &Receivers,
    blocks: &[usize],
    table: &ProfileTable,
    size: (usize, usize),
    open: Opening,
    progress: &bssrdf_api::Progress,
) -> Vec<[f64; 3]> {
    // The table covers the sources' largest distance, as the integral of its tail must.
    let max_u = src.max_distance_px().powi(2);
    let pyramid = Pyramid::new(src, size.0, size.1);
    let chunks = near_chunks(&pyramid);
    let int = Integral::new(table, max_u);
    let near_table = NearTable::new(table);
    let top = pyramid.top();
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
        || (Vec::new(), TileList::default()),
        |(near, far), (first, out)| {
            let (lo, hi) = rec.bounding_box(first..first + out.len());
            near.clear();
            far.clear();
            for side in 0..2 {
                pyramid.gather(top, side, 0, lo, hi, open, near, &mut |t| far.push(t, &RGB));
            }
            far.pad();
            let points = &chunks;
            let receivers = out.len() as u64;
            dispatch(&mut FarJob { points, near, far, rec, table: &near_table, int: &int, first, out });
            progress.advance(receivers);
        },
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::irradiance_maps::{compute, light_directions};
    use crate::optics::{material, MATERIALS};
    use crate::pairs::testing::{key_light, sphere};
    use crate::render::render::{dipole_profile, forward, raw_profile, render_image};
    use crate::render::table::profile_table;
    use bssrdf_api::{
        Basis, BasisKind, ChannelProfile, DistanceUnit, HermiteCurve, Irradiance, Light, LightSet, Surface,
    };

    /// Relative RMS over the mask of the far field against the exact sum, the latter over
    /// every `stride`-th object pixel (an unbiased sample of the mask, to keep tests short).
    fn far_field_error(s: &Surface, irr: &Irradiance, profile: &Profile, stride: usize) -> f64 {
        let fast = render_image(s, irr, profile);
        let src = Sources::with_order(s, irr, false);
        let pixels: Vec<u32> =
            (0..s.mask.len()).filter(|&p| s.mask.data[p]).map(|p| p as u32).step_by(stride).collect();
        let rec = Receivers::new(s, irr, pixels);
        let table = profile_table(&profile.channels, s.pixel_size, src.max_distance_px().powi(2));
        let exact = forward(&src, &rec, &table, &bssrdf_api::Progress::silent());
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
}
