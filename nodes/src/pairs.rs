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

/// The version of the pair kernel, its binning and the source weights: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
// 2: the weight basis solves its Gram matrix with the shared Cholesky (rounding-level changes).
pub const VERSION: u32 = 2;

use bssrdf_api::{Grid, Irradiance, NodeError, Surface};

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

/// Maps a squared pair distance u (pixel units) to a bin: `q(u) + c(u)` where q is a
/// log-spaced quantum and c a uniform coarse bin, both non-decreasing in u, so each bin
/// is an interval of distance inside one quantum and one coarse bin.
///
/// Quanta: 0 holds u < u_min (a power of two); quantum k >= 1 holds the 2^-bits-wide slice
/// k-1 of the octaves of u above u_min, read straight off the f32 bit pattern; the last
/// quantum also holds everything beyond. Coarse: `min(floor(sqrt(u) * scale), cap)`, plus
/// one when u > cut.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Binner {
    q_base: i32,
    q_shift: u32,
    /// Largest value of the shifted offset, so quanta are 0..=q_top+1.
    q_top: i32,
    scale: f32,
    cap: f32,
    cut: f32,
}

/// What a [`Binner`] knows about one of its bins.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BinInfo {
    pub quantum: usize,
    /// Coarse index c(u) of every pair in the bin.
    pub coarse: usize,
    /// Distance range covered, pixel units (approximate at the edges, for sanity checks).
    pub r_lo: f64,
    pub r_hi: f64,
}

impl Binner {
    /// No quanta: bins are the coarse bins only.
    ///
    /// Panics unless `scale` is finite and >= 0, `cap` <= [`Binner::MAX_CAP`] and `cut_u`
    /// is not NaN: every index is then below [`Binner::bins`] for any input, which the
    /// histogram and table kernels rely on.
    pub fn coarse(scale: f64, cap: usize, cut_u: f64) -> Binner {
        Self::check_grid(scale, cap, cut_u);
        Binner { q_base: 0, q_shift: 23, q_top: -1, scale: scale as f32, cap: cap as f32, cut: cut_u as f32 }
    }

    /// The largest coarse cap: exact in f32, and far beyond any image's pair distances.
    pub const MAX_CAP: usize = 1 << 24;

    fn check_grid(scale: f64, cap: usize, cut_u: f64) {
        assert!(scale.is_finite() && scale >= 0.0 && (scale as f32).is_finite(), "Binner: bad scale {scale}");
        assert!(cap <= Self::MAX_CAP, "Binner: cap {cap} above {}", Self::MAX_CAP);
        assert!(!cut_u.is_nan(), "Binner: the cut is NaN");
    }

    /// Quanta of 2^-`bits` octave of u from u_min = 2^`min_exp` up to `u_max`, combined
    /// with a coarse grid. Panics on the arguments [`Binner::coarse`] rejects, on more than
    /// 10 bits and on a `min_exp` outside -120..=120.
    pub fn fine(min_exp: i32, bits: u32, u_max: f64, scale: f64, cap: usize, cut_u: f64) -> Binner {
        assert!(bits <= 10 && (-120..=120).contains(&min_exp));
        Self::check_grid(scale, cap, cut_u);
        let u_min = 2f32.powi(min_exp);
        let q_base = u_min.to_bits() as i32;
        let q_shift = 23 - bits;
        // A little headroom: f32 pair distances may round above an f64 bound.
        let top = ((u_max * 1.001).max(u_min as f64).min(f32::MAX as f64) as f32).to_bits() as i32;
        let q_top = ((top - q_base) >> q_shift).max(0);
        Binner { q_base, q_shift, q_top, scale: scale as f32, cap: cap as f32, cut: cut_u as f32 }
    }

    #[inline(always)]
    pub fn quantum(&self, u: f32) -> i32 {
        ((u.to_bits() as i32 - self.q_base) >> self.q_shift).max(-1).min(self.q_top) + 1
    }

    #[inline(always)]
    pub fn coarse_of(&self, u: f32, r: f32) -> i32 {
        self.coarse_with::<true>(u, r)
    }

    /// [`Binner::coarse_of`], with the cut test compiled out when `CUT` is false, which is
    /// exact when the binner has no cut ([`Binner::has_cut`] false: u > infinity never holds).
    #[inline(always)]
    fn coarse_with<const CUT: bool>(&self, u: f32, r: f32) -> i32 {
        let x = r * self.scale;
        // Written as comparisons (cap for NaN), which are one vector min and max each;
        // `f32::min`'s NaN rule costs two more instructions per vector.
        let x = if x < self.cap { x } else { self.cap };
        let x = if x > 0.0 { x } else { 0.0 };
        // SAFETY: x is in [0, cap] for any u and r (NaN went to cap, negatives to 0), and cap
        // <= MAX_CAP (checked by the constructors) fits i32.
        let c: i32 = unsafe { x.to_int_unchecked() };
        if CUT {
            c + (u > self.cut) as i32
        } else {
            c
        }
    }

    /// Bin of a pair with squared distance u and distance r = sqrt(u).
    #[inline(always)]
    pub fn index(&self, u: f32, r: f32) -> i32 {
        self.index_with::<true>(u, r)
    }

    #[inline(always)]
    fn index_with<const CUT: bool>(&self, u: f32, r: f32) -> i32 {
        self.quantum(u) + self.coarse_with::<CUT>(u, r)
    }

    /// Whether a coarse index can be raised by the cut (a finite cut).
    pub fn has_cut(&self) -> bool {
        self.cut.is_finite()
    }

    /// Number of bins; every index is below it.
    pub fn bins(&self) -> usize {
        let coarse_max = self.cap as usize + usize::from(self.has_cut());
        (self.q_top + 1) as usize + coarse_max + 1
    }

    /// Quantum `q`'s range of u as f32 bit patterns, inclusive.
    fn quantum_bits(&self, q: i32) -> (u32, u32) {
        let lo = if q == 0 { 0 } else { self.q_base + ((q - 1) << self.q_shift) };
        let hi = if q == self.q_top + 1 {
            f32::MAX.to_bits() as i32
        } else if q == 0 {
            self.q_base - 1
        } else {
            lo + (1 << self.q_shift) - 1
        };
        (lo as u32, hi as u32)
    }

    /// The range of u in quantum q (f64, upper end exclusive; infinity for the last).
    pub fn quantum_range(&self, q: usize) -> (f64, f64) {
        let q = q as i32;
        let (lo, _) = self.quantum_bits(q);
        let lo = if q == 0 { 0.0 } else { f32::from_bits(lo) as f64 };
        let hi = if q == self.q_top + 1 { f64::INFINITY } else { f32::from_bits(self.quantum_bits(q + 1).0) as f64 };
        (lo, hi)
    }

    /// The nominal range of u of quantum q (for the last one, the slice it would cover
    /// without the catch-all beyond), in which [`Binner::local_t`] runs from 0 to 1.
    pub fn quantum_span(&self, q: usize) -> (f64, f64) {
        let q = q as i32;
        if q == 0 {
            return (0.0, f32::from_bits(self.q_base as u32) as f64);
        }
        let lo = self.q_base + ((q - 1) << self.q_shift);
        (f32::from_bits(lo as u32) as f64, f32::from_bits((lo + (1 << self.q_shift)) as u32) as f64)
    }

    /// Quantum-local coordinate t in [0, 1) of u, linear in u: the mantissa bits below the
    /// quantum index, or u / u_min in quantum 0.
    #[inline(always)]
    pub fn local_t(&self, u: f32) -> f32 {
        let mask = (1u32 << self.q_shift) - 1;
        let low = (u.to_bits() & mask) as f32 * f32::from_bits((127 - self.q_shift) << 23);
        let u_min = f32::from_bits(self.q_base as u32);
        let first = u / u_min;
        if u.to_bits() < self.q_base as u32 {
            first
        } else {
            low
        }
    }

    /// For every bin: its quantum, coarse index and distance range. Bins that no distance
    /// maps to (gaps where quantum and coarse edges coincide) are `None`. The ranges are
    /// found by bisection over f32 bit patterns, so they are exactly the sets of f32
    /// squared distances that [`Binner::index`] sends to each bin.
    pub fn bin_info(&self) -> Vec<Option<BinInfo>> {
        let mut info = vec![None; self.bins()];
        let coarse = |bits: u32| {
            let u = f32::from_bits(bits);
            self.coarse_of(u, u.sqrt())
        };
        // First bit pattern in [lo, hi] whose coarse index is >= c (hi + 1 if none).
        let first_at_least = |c: i32, lo: u32, hi: u32| {
            let (mut a, mut b) = (lo as u64, hi as u64 + 1);
            while a < b {
                let mid = (a + b) / 2;
                if coarse(mid as u32) >= c {
                    b = mid;
                } else {
                    a = mid + 1;
                }
            }
            a
        };
        for q in 0..=(self.q_top + 1) {
            let (lo, hi) = self.quantum_bits(q);
            let (c_lo, c_hi) = (coarse(lo), coarse(hi));
            for c in c_lo..=c_hi {
                let start = first_at_least(c, lo, hi);
                let end = first_at_least(c + 1, lo, hi);
                if start >= end {
                    continue;
                }
                let r = |bits: u64| (f32::from_bits(bits as u32) as f64).sqrt();
                let r_hi = if q == self.q_top + 1 && c == c_hi { f64::INFINITY } else { r(end - 1) };
                info[(q + c) as usize] =
                    Some(BinInfo { quantum: q as usize, coarse: c as usize, r_lo: r(start), r_hi });
            }
        }
        info
    }
}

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
        // Padding repeats a real position (distances stay in range) with zero weight.
        let (px, py, pz) = match pts.len {
            0 => (src.x[0], src.y[0], src.zf[0]),
            n => (pts.x[n - 1], pts.y[n - 1], pts.z[n - 1]),
        };
        let padded = pts.len.div_ceil(BLOCK_POINTS) * BLOCK_POINTS;
        pts.x.resize(padded, px);
        pts.y.resize(padded, py);
        pts.z.resize(padded, pz);
        for w in &mut pts.weights {
            w.resize(padded, 0.0);
        }
        pts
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

/// A radial profile tabulated for rendering: per bin of a [`Binner`], one cubic in the
/// quantum-local coordinate t (linear in u = r^2) for each of three channels, coefficient
/// k of channel c at `coef[bin].0[4 k + c]`.
/// Built only by [`ProfileTable::new`], which checks that every bin has its row: the
/// table kernel reads rows unchecked.
pub struct ProfileTable {
    binner: Binner,
    coef: Vec<TableRow>,
}

#[derive(Clone, Copy, Debug, Default)]
#[repr(C, align(64))]
pub struct TableRow(pub [f32; 16]);

impl ProfileTable {
    /// Panics unless `coef` holds a row for each of the binner's bins.
    pub fn new(binner: Binner, coef: Vec<TableRow>) -> ProfileTable {
        assert!(coef.len() >= binner.bins(), "a profile table needs {} rows, not {}", binner.bins(), coef.len());
        ProfileTable { binner, coef }
    }

    pub fn binner(&self) -> &Binner {
        &self.binner
    }

    /// One row per bin of [`ProfileTable::binner`].
    pub fn rows(&self) -> &[TableRow] {
        &self.coef
    }
    /// Rd per channel at squared distance u (pixel units): the same arithmetic as the
    /// render kernel.
    #[inline(always)]
    pub fn eval(&self, u: f32) -> [f32; 4] {
        let r = u.sqrt();
        let i = self.binner.index(u, r) as usize;
        let t = self.binner.local_t(u);
        eval_row(&self.coef[i.min(self.coef.len() - 1)], t)
    }

    /// How many leading coefficients of the cubics are not zero in every row and channel:
    /// 1 for a piecewise-constant profile, whose evaluators may then skip the others.
    pub fn terms(&self) -> usize {
        let nonzero = |k: usize| self.coef.iter().any(|row| row.0[4 * k..4 * k + 3].iter().any(|&x| x != 0.0));
        (1..=4).rev().find(|&n| nonzero(n - 1)).unwrap_or(1)
    }
}

#[inline(always)]
fn eval_row(row: &TableRow, t: f32) -> [f32; 4] {
    let c = &row.0;
    let mut v = [0f32; 4];
    for e in 0..4 {
        v[e] = ((c[12 + e] * t + c[8 + e]) * t + c[4 + e]) * t + c[e];
    }
    v
}

/// Sum over pairs of K Rd(r), front and back, per channel, with Rd from a table.
pub struct TableRender<'a> {
    pub table: &'a ProfileTable,
    /// Partial sums per lane; the result is their total.
    pub acc: [[f64; 4]; LANES],
}

impl TableRender<'_> {
    pub fn new(table: &ProfileTable) -> TableRender<'_> {
        TableRender { table, acc: [[0.0; 4]; LANES] }
    }

    pub fn total(&self) -> [f64; 4] {
        let mut t = [0f64; 4];
        for a in &self.acc {
            for e in 0..4 {
                t[e] += a[e];
            }
        }
        t
    }
}

impl Consumer for TableRender<'_> {
    #[inline(always)]
    fn chunk(&mut self, c: &Chunk) {
        let binner = &self.table.binner;
        let mut idf = [0i32; LANES];
        let mut idb = [0i32; LANES];
        let mut tf = [0f32; LANES];
        let mut tb = [0f32; LANES];
        for l in 0..LANES {
            let (uf, ub) = (c.uf[l], c.ub[l]);
            idf[l] = binner.index(uf, uf.sqrt());
            idb[l] = binner.index(ub, ub.sqrt());
            tf[l] = binner.local_t(uf);
            tb[l] = binner.local_t(ub);
        }
        // One partial sum per lane: each is touched once per chunk, so consecutive pairs
        // never wait on one another's additions.
        for l in 0..LANES {
            // SAFETY: Binner::index is below bins() for any input, and ProfileTable::new
            // checked that the table has a row per bin.
            let rowf = unsafe { self.table.coef.get_unchecked(idf[l] as usize) };
            let rowb = unsafe { self.table.coef.get_unchecked(idb[l] as usize) };
            let vf = eval_row(rowf, tf[l]);
            let vb = eval_row(rowb, tb[l]);
            let (kf, kb, mut a) = (c.kf[l], c.kb[l], self.acc[l]);
            for e in 0..4 {
                a[e] += vf[e] as f64 * kf[e] + vb[e] as f64 * kb[e];
            }
            self.acc[l] = a;
        }
    }
}

/// A kernel body that [`dispatch`] compiles for several instruction sets.
pub trait Kernel {
    fn run(&mut self);
}

/// Run `kernel` with the widest vector instructions this CPU has.
pub fn dispatch<K: Kernel>(kernel: &mut K) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the features were just detected.
            unsafe { run_avx512(kernel) };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the features were just detected.
            unsafe { run_avx2(kernel) };
            return;
        }
    }
    kernel.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma,bmi1,bmi2,popcnt,lzcnt")]
unsafe fn run_avx512<K: Kernel>(kernel: &mut K) {
    kernel.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi1,bmi2,popcnt,lzcnt")]
unsafe fn run_avx2<K: Kernel>(kernel: &mut K) {
    kernel.run()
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

    /// Any f32 at all: random bit patterns, with the special values mixed in.
    fn any_f32(state: &mut u64) -> f32 {
        let bits = splitmix(state);
        match bits % 16 {
            0 => [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, f32::MAX, f32::MIN][(bits >> 8) as usize % 6],
            _ => f32::from_bits((bits >> 16) as u32),
        }
    }

    #[test]
    fn every_binner_index_is_a_bin_for_any_input_even_nan_negative_or_huge() {
        let mut state = 7u64;
        for trial in 0..200 {
            let scale = (splitmix(&mut state) % 1000) as f64 / 7.0;
            let cap = (splitmix(&mut state) % 300) as usize;
            let cut = if trial % 2 == 0 { f64::INFINITY } else { (splitmix(&mut state) % 5000) as f64 };
            let binners =
                [Binner::coarse(scale, cap, cut), Binner::fine(-(trial % 9), (trial % 6) as u32, 1e6, scale, cap, cut)];
            for b in binners {
                for _ in 0..2000 {
                    let (u, r) = (any_f32(&mut state), any_f32(&mut state));
                    let i = b.index(u, r);
                    assert!(i >= 0 && (i as usize) < b.bins(), "{b:?}: index({u}, {r}) = {i} of {}", b.bins());
                    assert!(b.coarse_of(u, r) >= 0);
                }
            }
        }
    }

    #[test]
    fn binner_constructors_reject_scales_and_caps_that_would_index_outside() {
        for (scale, cap, cut) in [
            (-1.0, 10, f64::INFINITY),
            (f64::NAN, 10, f64::INFINITY),
            (f64::INFINITY, 10, f64::INFINITY),
            (1e300, 10, f64::INFINITY),
            (1.0, Binner::MAX_CAP + 1, f64::INFINITY),
            (1.0, 10, f64::NAN),
        ] {
            for fine in [false, true] {
                let made = std::panic::catch_unwind(|| {
                    if fine {
                        Binner::fine(-4, 4, 1e4, scale, cap, cut)
                    } else {
                        Binner::coarse(scale, cap, cut)
                    }
                });
                assert!(made.is_err(), "accepted scale {scale}, cap {cap}, cut {cut} (fine: {fine})");
            }
        }
    }

    #[test]
    fn a_profile_table_without_a_row_per_bin_is_refused() {
        let b = Binner::coarse(1.0, 8, f64::INFINITY);
        assert!(std::panic::catch_unwind(|| ProfileTable::new(b, vec![TableRow::default(); 3])).is_err());
        assert_eq!(ProfileTable::new(b, vec![TableRow::default(); b.bins()]).rows().len(), b.bins());
    }

    #[test]
    fn quanta_follow_the_octaves_of_u_and_coarse_bins_split_them() {
        let b = Binner::fine(-4, 4, 1e4, 0.1, 20, f64::INFINITY);
        // Below u_min = 1/16: quantum 0; exact powers of two start a quantum.
        assert_eq!(b.quantum(0.0), 0);
        assert_eq!(b.quantum(0.0624), 0);
        assert_eq!(b.quantum(0.0625), 1);
        assert_eq!(b.quantum(0.125), 17);
        assert_eq!(b.quantum(1.0), 65);
        // Beyond u_max everything lands in the last quantum.
        assert_eq!(b.quantum(1e30), b.q_top + 1);
        let info = b.bin_info();
        assert_eq!(info.len(), b.bins());
        // Sample u densely: each pair's bin must agree with the bin's recorded quantum and
        // coarse index, and the index must be non-decreasing in u.
        let mut last = 0;
        let mut u = 1e-6f32;
        while u < 2e4 {
            let r = u.sqrt();
            let i = b.index(u, r);
            assert!(i >= last && (i as usize) < b.bins());
            last = i;
            let bi = info[i as usize].expect("a reached bin is described");
            assert_eq!(bi.quantum as i32, b.quantum(u));
            assert_eq!(bi.coarse as i32, b.coarse_of(u, r));
            assert!(r as f64 >= bi.r_lo * (1.0 - 1e-6) && r as f64 <= bi.r_hi * (1.0 + 1e-6), "u {u} {bi:?}");
            u *= 1.0007;
        }
    }

    #[test]
    fn local_t_is_linear_in_u_inside_a_quantum() {
        let b = Binner::fine(-8, 4, 1e5, 0.0, 0, f64::INFINITY);
        for &u in &[0.001f32, 0.5, 1.0, 3.7, 123.4, 9999.0] {
            let q = b.quantum(u) as usize;
            let (lo, hi) = b.quantum_range(q);
            let expect = (u as f64 - lo) / (hi - lo);
            assert!((b.local_t(u) as f64 - expect).abs() < 1e-6, "u {u}: {} vs {expect}", b.local_t(u));
        }
    }

    /// A distant light: direction towards it, RGB intensity.
    type TestLight = ([f64; 3], [f64; 3]);

    /// Sources on a bumpy patch lit by `lights`.
    fn lit(lights: &[TestLight]) -> Sources {
        let s = testing::bumpy(20, 0.3);
        let set =
            LightSet { lights: lights.iter().map(|&(direction, intensity)| Light { direction, intensity }).collect() };
        let dirs = crate::assemble::irradiance_maps::light_directions(&set, "lights").unwrap();
        Sources::new(&s, &crate::assemble::irradiance_maps::compute(&s, &dirs, 1.3))
    }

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
