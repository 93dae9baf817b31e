//! The pair kernel over all object pixels, shared by basis assembly and rendering.
//!
//! Every receiver pixel i is paired with every object pixel j twice, once with the front
//! point p_j and once with the back point b_j (Eq. 3). Basis assembly and the forward
//! renderer both sweep these pairs through [`sweep`], so the f32 squared distances they see
//! are bit-identical and a profile expanded in a basis renders to exactly `A w`.
//!
//! Layout and arithmetic, chosen so that the inner loop over sources vectorises:
//! - Positions are in *pixel units* (x, y from [`Grid::pixel_center`] with a pixel size of
//!   1, depth divided by the pixel size), so x and y differences are exact small integers
//!   in f32 and only z carries rounding.
//! - Sources are stored SoA in chunks of [`LANES`], padded with zero-weight copies of the
//!   last source. Histogram kernels get them in a fixed pseudo-random order, so that
//!   consecutive scatters rarely hit the same bin (which would serialise on store
//!   forwarding); table kernels get them row-major, so consecutive pairs share table rows.
//! - Per-source weights K_j,c = E_j,c dA_j (front) and Kb_j,c (back) are f64; the render
//!   and per-pair basis kernels accumulate in f64. The histogram kernel ([`MomentScatter`])
//!   adds f32 weights of the few channels that span all three ([`WeightBasis`]: one for a
//!   single light) into many small f32 partial sums, added in f64 per receiver: about six
//!   correct digits, and one memory update per pair instead of three. It visits only the
//!   points with a non-zero weight ([`LitPoints`]): a pair with an unlit point adds exactly
//!   zero, and under one distant light each pixel is lit on its front or its mirrored back,
//!   so this halves the pairs without changing a sum.
//! - [`Binner`] maps a squared distance to a histogram bin with integer and float ops only
//!   (no branches, no table): a log-spaced "quantum" read off the f32 exponent and mantissa
//!   bits, plus a uniform coarse bin floor(r * scale), so every bin lies inside one quantum
//!   and one coarse bin.
//! - [`dispatch`] runs a kernel compiled for AVX-512 or AVX2 when the CPU has them.
//!
//! The module never looks at a node's ports or parameters: callers validate inputs first.
//!
//! The sources, receivers, the sweep and the input checks are here; the [`Binner`], the
//! [`WeightBasis`], the moment histogram ([`LitPoints`], [`MomentScatter`]), the
//! [`ProfileTable`] and [`dispatch`] each have a file of their own.

/// The version of the pair kernel, its binning and the source weights: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
// 2: the weight basis solves its Gram matrix with the shared Cholesky (rounding-level changes).
pub const VERSION: u32 = 2;

use bssrdf_api::{Grid, Irradiance, NodeError, Surface};

mod binner;
mod moments;
pub(crate) mod pyramid;
mod simd;
mod table;
mod weight_basis;

pub use binner::{BinInfo, Binner};
pub use moments::{LitPoints, MomentScatter, BLOCK_POINTS, HIST_COPIES};
pub use simd::{describe_cpu, dispatch, instruction_set, InstructionSet, Kernel};
pub use table::{ProfileTable, TableRender, TableRow};
pub use weight_basis::{WeightBasis, WEIGHT_BASIS_TOL};

/// Sources per chunk of the inner loop.
pub const LANES: usize = 16;

/// Smallest |n.z| used for the projected pixel area dA = pixel_size^2 / |n.z|, so that
/// silhouette pixels seen edge-on keep a finite weight.
pub const MIN_COS_VIEW: f64 = 0.05;

/// Every object pixel as a source of light: positions and weights, SoA, padded.
pub struct Sources {
    /// Number of real sources; arrays are padded to a multiple of [`LANES`].
    pub len: usize,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub zf: Vec<f32>,
    pub zb: Vec<f32>,
    /// K_j per channel, lane 3 zero.
    pub kf: Vec<[f64; 4]>,
    pub kb: Vec<[f64; 4]>,
    /// The same weights per channel, for kernels that keep sources in SIMD lanes.
    pub kf_soa: [Vec<f64>; 3],
    pub kb_soa: [Vec<f64>; 3],
    /// Pixel index of each source (padding repeats the last one).
    pub pixel: Vec<u32>,
}

/// Receiver pixels: front positions in pixel units and Ft(eta, n_i.z) / pi.
pub struct Receivers {
    pub pixel: Vec<u32>,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    pub ft_over_pi: Vec<f64>,
}

/// Position of pixel `p` in pixel units: exact half-integers for x and y.
#[inline]
fn pixel_xy(grid: &Grid<bool>, p: usize) -> [f32; 2] {
    let [x, y] = grid.pixel_center(p, 1.0);
    [x as f32, y as f32]
}

/// SplitMix64: a tiny deterministic generator for the source order.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Sources {
    /// All pixels of the surface's mask O, with K from the irradiance maps, in the shuffled
    /// order that histogram kernels want.
    /// Callers check sizes and finiteness first ([`check_surface`], [`check_irradiance`]).
    pub fn new(surface: &Surface, irradiance: &Irradiance) -> Sources {
        Sources::with_order(surface, irradiance, true)
    }

    /// Sources shuffled, or in row-major order (better for kernels that only read tables).
    pub fn with_order(surface: &Surface, irradiance: &Irradiance, shuffle: bool) -> Sources {
        let ps = surface.pixel_size;
        let mut order: Vec<usize> = (0..surface.mask.len()).filter(|&p| surface.mask.data[p]).collect();
        let mut state = 0x5EED_u64 ^ order.len() as u64;
        for i in (1..order.len()).rev().filter(|_| shuffle) {
            let j = (splitmix(&mut state) % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        let len = order.len();
        let padded = len.div_ceil(LANES).max(1) * LANES;
        let mut s = Sources {
            len,
            x: Vec::with_capacity(padded),
            y: Vec::with_capacity(padded),
            zf: Vec::with_capacity(padded),
            zb: Vec::with_capacity(padded),
            kf: Vec::with_capacity(padded),
            kb: Vec::with_capacity(padded),
            kf_soa: Default::default(),
            kb_soa: Default::default(),
            pixel: Vec::with_capacity(padded),
        };
        for &p in &order {
            let [x, y] = pixel_xy(&surface.mask, p);
            s.x.push(x);
            s.y.push(y);
            s.zf.push((surface.front_depth.data[p] as f64 / ps) as f32);
            s.zb.push((surface.back_depth.data[p] as f64 / ps) as f32);
            let da_f = ps * ps / (surface.front_normals.data[p][2].abs() as f64).max(MIN_COS_VIEW);
            let da_b = ps * ps / (surface.back_normals.data[p][2].abs() as f64).max(MIN_COS_VIEW);
            let (ef, eb) = (irradiance.front.data[p], irradiance.back.data[p]);
            s.kf.push([ef[0] as f64 * da_f, ef[1] as f64 * da_f, ef[2] as f64 * da_f, 0.0]);
            s.kb.push([eb[0] as f64 * da_b, eb[1] as f64 * da_b, eb[2] as f64 * da_b, 0.0]);
            s.pixel.push(p as u32);
        }
        // Padding repeats a real position (distances stay in range) with zero weight.
        let (px, py, pzf, pzb, pp) = match len {
            0 => (0.0, 0.0, 0.0, 0.0, 0),
            _ => (s.x[len - 1], s.y[len - 1], s.zf[len - 1], s.zb[len - 1], s.pixel[len - 1]),
        };
        while s.x.len() < padded {
            s.x.push(px);
            s.y.push(py);
            s.zf.push(pzf);
            s.zb.push(pzb);
            s.kf.push([0.0; 4]);
            s.kb.push([0.0; 4]);
            s.pixel.push(pp);
        }
        for c in 0..3 {
            s.kf_soa[c] = s.kf.iter().map(|k| k[c]).collect();
            s.kb_soa[c] = s.kb.iter().map(|k| k[c]).collect();
        }
        s
    }

    /// The largest pair distance that can occur, in pixel units: the diagonal of the box
    /// around all front and back points (an upper bound, cheap to compute).
    pub fn max_distance_px(&self) -> f64 {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for j in 0..self.len {
            for (d, v) in [self.x[j], self.y[j], self.zf[j]].into_iter().enumerate() {
                lo[d] = lo[d].min(v);
                hi[d] = hi[d].max(v);
            }
            lo[2] = lo[2].min(self.zb[j]);
            hi[2] = hi[2].max(self.zb[j]);
        }
        if self.len == 0 {
            return 0.0;
        }
        (0..3).map(|d| (hi[d] as f64 - lo[d] as f64).powi(2)).sum::<f64>().sqrt()
    }
}

impl Receivers {
    /// The box around receivers `range` (pixel units).
    pub fn bounding_box(&self, range: std::ops::Range<usize>) -> ([f64; 3], [f64; 3]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for i in range {
            for (d, v) in [self.x[i], self.y[i], self.z[i]].into_iter().enumerate() {
                lo[d] = lo[d].min(v as f64);
                hi[d] = hi[d].max(v as f64);
            }
        }
        (lo, hi)
    }

    /// The receivers in another order: the k-th is receiver `order[k]` of these.
    pub fn permuted(&self, order: &[usize]) -> Receivers {
        Receivers {
            pixel: order.iter().map(|&i| self.pixel[i]).collect(),
            x: order.iter().map(|&i| self.x[i]).collect(),
            y: order.iter().map(|&i| self.y[i]).collect(),
            z: order.iter().map(|&i| self.z[i]).collect(),
            ft_over_pi: order.iter().map(|&i| self.ft_over_pi[i]).collect(),
        }
    }

    /// Receivers at `pixels` (row-major indices inside the mask), with exit transmittance
    /// from the irradiance maps.
    pub fn new(surface: &Surface, irradiance: &Irradiance, pixels: Vec<u32>) -> Receivers {
        let ps = surface.pixel_size;
        let mut r = Receivers {
            x: Vec::with_capacity(pixels.len()),
            y: Vec::with_capacity(pixels.len()),
            z: Vec::with_capacity(pixels.len()),
            ft_over_pi: Vec::with_capacity(pixels.len()),
            pixel: pixels,
        };
        for &p in &r.pixel {
            let p = p as usize;
            let [x, y] = pixel_xy(&surface.mask, p);
            r.x.push(x);
            r.y.push(y);
            r.z.push((surface.front_depth.data[p] as f64 / ps) as f32);
            r.ft_over_pi.push(irradiance.exit_transmittance.data[p] as f64 / std::f64::consts::PI);
        }
        r
    }

    pub fn len(&self) -> usize {
        self.pixel.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pixel.is_empty()
    }
}

/// One chunk of [`LANES`] sources seen from one receiver.
pub struct Chunk<'a> {
    /// Index of the chunk's first source.
    pub j0: usize,
    /// Squared distances to the front and back points, pixel units.
    pub uf: &'a [f32; LANES],
    pub ub: &'a [f32; LANES],
    pub kf: &'a [[f64; 4]; LANES],
    pub kb: &'a [[f64; 4]; LANES],
}

/// What a sweep does with each chunk of pairs.
pub trait Consumer {
    fn chunk(&mut self, chunk: &Chunk);

    /// Called once after the last chunk of a sweep.
    #[inline(always)]
    fn finish(&mut self) {}
}

/// Consumes nothing: the other half of a pair of consumers when only one is wanted.
impl Consumer for () {
    #[inline(always)]
    fn chunk(&mut self, _: &Chunk) {}
}

impl<A: Consumer, B: Consumer> Consumer for (A, B) {
    #[inline(always)]
    fn chunk(&mut self, chunk: &Chunk) {
        self.0.chunk(chunk);
        self.1.chunk(chunk);
    }

    #[inline(always)]
    fn finish(&mut self) {
        self.0.finish();
        self.1.finish();
    }
}

/// Squared distance from a receiver at (rx, ry, rz) to a point; the one formula every
/// kernel uses.
#[inline(always)]
pub fn pair_u(rx: f32, ry: f32, rz: f32, x: f32, y: f32, z: f32) -> f32 {
    let (dx, dy, dz) = (x - rx, y - ry, z - rz);
    (dx * dx + dy * dy) + dz * dz
}

/// Feed every source chunk, front and back, seen from receiver (rx, ry, rz) to `consumer`.
#[inline(always)]
pub fn sweep<C: Consumer>(src: &Sources, rx: f32, ry: f32, rz: f32, consumer: &mut C) {
    let chunks = src
        .x
        .chunks_exact(LANES)
        .zip(src.y.chunks_exact(LANES))
        .zip(src.zf.chunks_exact(LANES).zip(src.zb.chunks_exact(LANES)))
        .zip(src.kf.chunks_exact(LANES).zip(src.kb.chunks_exact(LANES)));
    for (n, (((x, y), (zf, zb)), (kf, kb))) in chunks.enumerate() {
        let mut uf = [0f32; LANES];
        let mut ub = [0f32; LANES];
        for l in 0..LANES {
            uf[l] = pair_u(rx, ry, rz, x[l], y[l], zf[l]);
            ub[l] = pair_u(rx, ry, rz, x[l], y[l], zb[l]);
        }
        let chunk = Chunk {
            j0: n * LANES,
            uf: &uf,
            ub: &ub,
            kf: kf.try_into().expect("chunks_exact yields full chunks"),
            kb: kb.try_into().expect("chunks_exact yields full chunks"),
        };
        consumer.chunk(&chunk);
    }
    consumer.finish();
}

/// Check that a surface is usable as the geometry of Eq. 3: matching grid sizes, a
/// positive pixel size, finite depths and normals on the mask, a non-empty mask.
pub fn check_surface(surface: &Surface, port: &str) -> Result<(), NodeError> {
    let (w, h) = (surface.width(), surface.height());
    if !(surface.pixel_size.is_finite() && surface.pixel_size > 0.0) {
        return Err(NodeError::input(port, format!("pixel size must be > 0, got {}", surface.pixel_size)));
    }
    let sizes = [
        ("front depth", surface.front_depth.width, surface.front_depth.height, surface.front_depth.len()),
        ("front normals", surface.front_normals.width, surface.front_normals.height, surface.front_normals.len()),
        ("back depth", surface.back_depth.width, surface.back_depth.height, surface.back_depth.len()),
        ("back normals", surface.back_normals.width, surface.back_normals.height, surface.back_normals.len()),
    ];
    if surface.mask.len() != w * h {
        return Err(NodeError::input(port, "mask data does not match its size"));
    }
    for (name, sw, sh, n) in sizes {
        if sw != w || sh != h || n != w * h {
            return Err(NodeError::input(port, format!("{name} is {sw}x{sh} but the mask is {w}x{h}")));
        }
    }
    let mut count = 0usize;
    for p in (0..w * h).filter(|&p| surface.mask.data[p]) {
        count += 1;
        let finite = surface.front_depth.data[p].is_finite()
            && surface.back_depth.data[p].is_finite()
            && surface.front_normals.data[p].iter().all(|v| v.is_finite())
            && surface.back_normals.data[p].iter().all(|v| v.is_finite());
        if !finite {
            let (row, col) = (p / w, p % w);
            return Err(NodeError::input(
                port,
                format!("depth or normal at pixel (row {row}, col {col}) is not a finite number; fix the depth map"),
            ));
        }
    }
    if count == 0 {
        return Err(NodeError::input(port, "the object mask is empty; check the matte"));
    }
    Ok(())
}

/// Check irradiance maps against the surface they are meant for.
pub fn check_irradiance(irr: &Irradiance, surface: &Surface, port: &str) -> Result<(), NodeError> {
    let (w, h) = (surface.width(), surface.height());
    let maps = [
        ("front map", irr.front.width, irr.front.height, irr.front.len()),
        ("back map", irr.back.width, irr.back.height, irr.back.len()),
        (
            "exit transmittance",
            irr.exit_transmittance.width,
            irr.exit_transmittance.height,
            irr.exit_transmittance.len(),
        ),
    ];
    for (name, iw, ih, n) in maps {
        if iw != w || ih != h || n != w * h {
            return Err(NodeError::input(
                port,
                format!("{name} is {iw}x{ih} but the surface is {w}x{h}; compute it from the same surface"),
            ));
        }
    }
    for p in (0..w * h).filter(|&p| surface.mask.data[p]) {
        let ok = irr.front.data[p].iter().chain(&irr.back.data[p]).all(|v| v.is_finite())
            && irr.exit_transmittance.data[p].is_finite();
        if !ok {
            return Err(NodeError::input(port, format!("value at pixel {p} is not a finite number")));
        }
    }
    Ok(())
}

/// The object's width: the largest side of the mask's bounding box, in pixels.
pub fn mask_width_px(mask: &Grid<bool>) -> usize {
    let (mut r0, mut r1, mut c0, mut c1) = (usize::MAX, 0, usize::MAX, 0);
    for p in (0..mask.len()).filter(|&p| mask.data[p]) {
        let (r, c) = (p / mask.width, p % mask.width);
        r0 = r0.min(r);
        r1 = r1.max(r);
        c0 = c0.min(c);
        c1 = c1.max(c);
    }
    if r0 == usize::MAX {
        0
    } else {
        (r1 - r0 + 1).max(c1 - c0 + 1)
    }
}

#[cfg(test)]
pub(crate) mod testing {
    //! Helpers for the tests of the assemble and render groups.

    pub use crate::testing::{groundtruth, int, num, params, run, string, vec3};

    use bssrdf_api::{DistanceUnit, Grid, Light, LightSet, NormalMap, Surface};

    /// A sphere of radius `radius` (mm) at the origin, `n` x `n` pixels of `ps` mm.
    pub fn sphere(n: usize, ps: f64, radius: f64) -> Surface {
        let mut mask = Grid::filled(n, n, false);
        let mut depth = Grid::filled(n, n, 0f32);
        let mut normals = Grid::filled(n, n, [0f32; 3]);
        for p in 0..n * n {
            let [x, y] = mask.pixel_center(p, ps);
            let s = radius * radius - x * x - y * y;
            if s > 0.0 {
                let z = s.sqrt();
                mask.data[p] = true;
                depth.data[p] = z as f32;
                normals.data[p] = [(x / radius) as f32, (y / radius) as f32, (z / radius) as f32];
            }
        }
        Surface::mirrored(DistanceUnit::Mm, ps, mask, depth, NormalMap(normals))
    }

    /// A bumpy, tilted patch: no two pair distances coincide on a bin edge by symmetry.
    pub fn bumpy(n: usize, ps: f64) -> Surface {
        let mut mask = Grid::filled(n, n, false);
        let mut depth = Grid::filled(n, n, 0f32);
        let mut normals = Grid::filled(n, n, [0f32; 3]);
        let f = |x: f64, y: f64| 0.3 * (1.7 * x).sin() * (1.3 * y + 0.4).cos() + 0.11 * x + 2.0;
        for p in 0..n * n {
            let [x, y] = mask.pixel_center(p, ps);
            let rr = (x * x + y * y).sqrt() / (n as f64 * ps * 0.5);
            if rr < 0.97 {
                mask.data[p] = true;
                depth.data[p] = f(x, y) as f32;
                let e = 1e-6;
                let gx = (f(x + e, y) - f(x - e, y)) / (2.0 * e);
                let gy = (f(x, y + e) - f(x, y - e)) / (2.0 * e);
                let norm = (gx * gx + gy * gy + 1.0).sqrt();
                normals.data[p] = [(-gx / norm) as f32, (-gy / norm) as f32, (1.0 / norm) as f32];
            }
        }
        Surface::mirrored(DistanceUnit::Mm, ps, mask, depth, NormalMap(normals))
    }

    pub fn key_light() -> LightSet {
        let d = [-0.45047324549222567, 0.45047324549222567, 0.7708097756200306];
        LightSet { lights: vec![Light { direction: d, intensity: [1.0, 0.8, 0.6] }] }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bssrdf_api::{Light, LightSet};

    /// A distant light: direction towards it, RGB intensity.
    pub(super) type TestLight = ([f64; 3], [f64; 3]);

    /// Sources on a bumpy patch lit by `lights`, for the tests of the weight basis and the
    /// lit points.
    pub(super) fn lit(lights: &[TestLight]) -> Sources {
        let s = testing::bumpy(20, 0.3);
        let set =
            LightSet { lights: lights.iter().map(|&(direction, intensity)| Light { direction, intensity }).collect() };
        let dirs = crate::assemble::irradiance_maps::light_directions(&set, "lights").unwrap();
        Sources::new(&s, &crate::assemble::irradiance_maps::compute(&s, &dirs, 1.3))
    }

    #[test]
    fn sources_keep_every_mask_pixel_once_and_pad_with_zero_weight() {
        let s = testing::sphere(23, 0.5, 5.0);
        let irr = Irradiance {
            eta: 1.0,
            front: Grid::filled(23, 23, [1.0; 3]),
            back: Grid::filled(23, 23, [2.0; 3]),
            exit_transmittance: Grid::filled(23, 23, 1.0),
        };
        let src = Sources::new(&s, &irr);
        let n = s.mask.data.iter().filter(|&&m| m).count();
        assert_eq!(src.len, n);
        assert_eq!(src.x.len() % LANES, 0);
        let mut seen: Vec<u32> = src.pixel[..n].to_vec();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), n);
        assert!(src.kf[n..].iter().chain(&src.kb[n..]).all(|k| *k == [0.0; 4]));
        // dA = ps^2 / |n.z| at the centre pixel, where n.z is close to 1.
        let centre = src.pixel.iter().position(|&p| p == 11 * 23 + 11).unwrap();
        assert!((src.kf[centre][0] - 0.25).abs() < 1e-6);
        assert!((src.kb[centre][0] - 0.5).abs() < 1e-6);
    }
}
