//! The objective of `anneal_hermite`: Eq. 10 of one channel discretised by a quadrature, in
//! the chosen measure, and as the quadratic form the annealing's moves update.
//!
//! Measure. Eq. 10 integrates over dr, but the image sees Rd through the area measure
//! 2 pi r dr (Eq. 1): the pixel pairs at distance r are proportional to r in number. A fit in
//! dr spends its accuracy near r = 0, where few pairs are, and a profile that falls tenfold
//! within the first bin is then matched step height by step height, which puts far too much
//! light at a few bin widths. `measure: "radial"` (the default) therefore weighs every term by
//! d mu = 2t dt (a unit mass on [0, 1], like dt, so w_d, w_p and w_s keep their scale):
//! - for piecewise-constant bins the data term is sum_h c_h (A_h - w_h)^2, A_h the
//!   mu-average of the curve over bin h and c_h its mu-mass. Only what the image can tell apart
//!   is fitted: the curve carries the same light per bin as the raw estimate and is free to
//!   peak inside the first bin, where the bin says nothing about the shape. Other bases use
//!   int (curve - raw)^2 d mu.
//! - the curvature term is int (t^2 curve'')^2 d mu, the curvature on a logarithmic distance
//!   scale. t^2 curve''(t) = r^2 Rd''(r) does not depend on R, so the term does not smooth a
//!   fixed fraction of the basis radius away: with the paper's int curve''^2 dt (and w_s =
//!   1e-4) anything narrower than about R / 10 costs more than missing the data entirely,
//!   which flattens a profile whose mean free path is a small fraction of the object. At
//!   t = 1 the integrand is the paper's (times the density 2t of mu).
//! - knots are at 0, at b / 2 inside the first bin (b the bin width) so the curve can rise
//!   steeply towards r = 0, then on bin edges, so that every bin average can be matched; with
//!   `knots` = bins + 2 (the default for 20 bins) there is a knot on every edge, and further
//!   knots go to b / 4, b / 8, ...
//!
//! `measure: "uniform"` is the literal Eq. 10 with uniform knots.
//!
//! Energy. For fixed knots the curve is linear in (v, d), so the data and curvature terms of
//! Eq. 10 under a quadrature form one quadratic x^T Q x - 2 b^T x + c in the 2K coefficients,
//! and a move that changes a few coefficients changes the energy by a few dot products. The
//! positive-slope penalty of Eq. 10 is identically zero on this state space (it is still
//! evaluated, and reported by the tests, on the final curve), so minimising the quadratic over
//! the monotone states minimises the full Eq. 10 energy.

use bssrdf_api::{Basis, BasisKind};

use super::hermite::hermite_stencil;
use crate::fit::anneal_hermite::{Energy, Measure, Settings};

/// Gauss–Legendre nodes and weights on [-1, 1], exact for polynomials of degree 7, so for the
/// mass f 2t and the curvature term of a cubic segment.
const GAUSS4: [(f64, f64); 4] = [
    (-0.861_136_311_594_052_6, 0.347_854_845_137_453_9),
    (-0.339_981_043_584_856_3, 0.652_145_154_862_546_1),
    (0.339_981_043_584_856_3, 0.652_145_154_862_546_1),
    (0.861_136_311_594_052_6, 0.347_854_845_137_453_9),
];

/// One quadrature point: the Hermite stencil of the curve there and the point's weights.
struct Point {
    idx: [usize; 4],
    val: [f64; 4],
    first: [f64; 4],
    second: [f64; 4],
    /// Quadrature weight times the density of the measure: weighs the data and slope terms.
    mass: f64,
    /// Weight of curve''^2 in the curvature term.
    curvature: f64,
    /// The cell holding the point (radial measure).
    cell: usize,
}

/// The data term of Eq. 10.
enum Data {
    /// sum_q mass_q (f(t_q) - y_q)^2, the target at each point.
    Pointwise(Vec<f64>),
    /// sum_h c_h (A_h - y_h)^2, A_h the mass-weighted average of f over the points of cell h
    /// and c_h the cell's mass.
    Cells { mass: Vec<f64>, y: Vec<f64> },
}

/// The discretised Eq. 10 of one channel, in normalised units.
pub(in crate::fit) struct Problem {
    /// Normalised knot positions and the inverse lengths of the segments between them.
    pub(super) knots: Vec<f64>,
    pub(super) inv_seg: Vec<f64>,
    points: Vec<Point>,
    data: Data,
    /// The target on equal cells of [0, 1] and each cell's weight, for the initial state.
    pub(super) cells: Vec<f64>,
    pub(super) cell_weights: Vec<f64>,
    /// Largest raw value, the unit of the normalised profile.
    pub(in crate::fit) scale: f64,
    /// Upper bound on the first knot value.
    pub(super) v_max: f64,
    /// Whether the slope at r = 0 is held at 0.
    pub(super) flat_origin: bool,
}

impl Problem {
    /// `None` when the raw profile is nowhere positive.
    pub(in crate::fit) fn new(basis: &Basis, weights: &[f64], knots: Vec<f64>, s: &Settings) -> Option<Self> {
        let radius = basis.radius;
        let n = s.samples;
        let mut buf = vec![0.0; basis.count];
        let mut raw = |t: f64| {
            basis.eval_all(t * radius, &mut buf);
            buf.iter().zip(weights).map(|(b, w)| b * w).sum::<f64>()
        };
        let seg: Vec<f64> = knots.windows(2).map(|w| w[1] - w[0]).collect();
        let inv_seg: Vec<f64> = seg.iter().map(|h| 1.0 / h).collect();
        let nk = knots.len();
        let point = |t: f64, segment: usize, mass: f64, curvature: f64, cell: usize| {
            let (idx, val, first, second) = hermite_stencil(t, segment, &knots);
            Point { idx, val, first, second, mass, curvature, cell }
        };
        let midpoints: Vec<f64> = (0..n).map(|j| (j as f64 + 0.5) / n as f64).collect();
        match s.measure {
            Measure::Uniform => {
                let y: Vec<f64> = midpoints.iter().map(|&t| raw(t)).collect();
                let scale = positive_max(&y)?;
                let segs = (nk - 1) as f64;
                let points = midpoints
                    .iter()
                    .map(|&t| point(t, ((t * segs) as usize).min(nk - 2), 1.0 / n as f64, 1.0 / n as f64, 0))
                    .collect();
                let y: Vec<f64> = y.iter().map(|y| y / scale).collect();
                Some(Problem {
                    knots,
                    inv_seg,
                    points,
                    data: Data::Pointwise(y.clone()),
                    cells: y,
                    cell_weights: vec![1.0; n],
                    scale,
                    v_max: 2.0,
                    flat_origin: false,
                })
            }
            Measure::Radial => {
                // Cells are the bins of a piecewise-constant basis, and cells of the same
                // width R / count for other bases.
                let m = basis.count;
                let binned = basis.kind == BasisKind::PiecewiseConstant;
                let mut cuts: Vec<f64> = knots
                    .iter()
                    .copied()
                    .chain((0..=n).map(|j| j as f64 / n as f64))
                    .chain((0..=m).map(|h| h as f64 / m as f64))
                    .collect();
                cuts.sort_by(f64::total_cmp);
                cuts.dedup_by(|a, b| (*a - *b).abs() < 1e-12);
                let (mut points, mut targets) = (Vec::new(), Vec::new());
                for w in cuts.windows(2) {
                    let (a, c) = (w[0], w[1]);
                    let mid = 0.5 * (a + c);
                    let segment = knots.partition_point(|&k| k <= mid).saturating_sub(1).min(nk - 2);
                    let cell = ((mid * m as f64) as usize).min(m - 1);
                    for (x, gw) in GAUSS4 {
                        let t = mid + 0.5 * (c - a) * x;
                        let mass = 0.5 * (c - a) * gw * 2.0 * t;
                        // (h t f'')^2: see the module doc.
                        let curvature = mass * (seg[segment] * t).powi(2);
                        points.push(point(t, segment, mass, curvature, cell));
                        targets.push(if binned { weights[cell] } else { raw(t) });
                    }
                }
                let scale = positive_max(&targets)?;
                let (mut mass, mut raw_mass) = (vec![0.0; m], vec![0.0; m]);
                for (p, y) in points.iter().zip(&targets) {
                    mass[p.cell] += p.mass;
                    raw_mass[p.cell] += p.mass * y / scale;
                }
                let raw_avg: Vec<f64> = raw_mass.iter().zip(&mass).map(|(e, c)| e / c).collect();
                let y = feasible_cells(&raw_avg, &mass);
                // The first value may need to be far above the largest cell when the first
                // cell's light sits mostly in its innermost segment.
                let v_max = 2.0 * (1.0 / (m as f64 * knots[1])).powi(2).max(1.0);
                Some(Problem {
                    knots,
                    inv_seg,
                    points,
                    cells: y.clone(),
                    cell_weights: mass.clone(),
                    data: Data::Cells { mass, y },
                    scale,
                    v_max,
                    flat_origin: true,
                })
            }
        }
    }

    /// The Eq. 10 terms of the normalised curve (v, d), by the same quadrature.
    pub(in crate::fit) fn energy_terms(&self, v: &[f64], d: &[f64], s: &Settings) -> Energy {
        let k = v.len();
        let coef = |i: usize| if i < k { v[i] } else { d[i - k] };
        let (mut data, mut pos, mut curv) = (0.0, 0.0, 0.0);
        let mut cell_mass = match &self.data {
            Data::Cells { mass, .. } => vec![0.0; mass.len()],
            Data::Pointwise(_) => Vec::new(),
        };
        for (q, p) in self.points.iter().enumerate() {
            let dot = |w: &[f64; 4]| p.idx.iter().zip(w).map(|(&i, w)| coef(i) * w).sum::<f64>();
            let (f, f1, f2) = (dot(&p.val), dot(&p.first), dot(&p.second));
            match &self.data {
                Data::Pointwise(y) => data += p.mass * (f - y[q]) * (f - y[q]),
                Data::Cells { .. } => cell_mass[p.cell] += p.mass * f,
            }
            if f1 > 0.0 {
                pos += p.mass * f1 * f1;
            }
            curv += p.curvature * f2 * f2;
        }
        if let Data::Cells { mass, y } = &self.data {
            data = cell_mass.iter().zip(mass).zip(y).map(|((e, c), y)| c * (e / c - y).powi(2)).sum();
        }
        Energy { data, positive_slope: pos, curvature: curv, total: s.w_d * data + s.w_p * pos + s.w_s * curv }
    }
}

/// The largest value if it is a positive finite number.
fn positive_max(y: &[f64]) -> Option<f64> {
    let max = y.iter().copied().fold(0.0f64, f64::max);
    (max > 0.0 && max.is_finite()).then_some(max)
}

/// The non-increasing, non-negative cell values closest to the raw cell averages `y` (cell
/// masses `mass`) in cumulative light: minimises sum_h (E_h - E^_h)^2, E_h = sum_{j <= h}
/// mass_j y_j the light within the end of cell h.
///
/// A raw estimate is monotone only up to noise, and the noise is large where the light is
/// small: in the tail, cells swing positive and negative. The image sees those cells through
/// the slowly varying irradiance around each pixel, so swings that cancel over neighbouring
/// cells barely show, while their sum does. A per-cell fit of a non-negative curve keeps the
/// positive swings and clips the negative ones, which adds light the estimate does not have;
/// this projection keeps the light within every distance instead. For a feasible estimate it
/// is the identity.
fn feasible_cells(y: &[f64], mass: &[f64]) -> Vec<f64> {
    let m = y.len();
    // x_h = p_h - p_h+1 >= 0 (p_m = 0), so p_h = sum_{i >= h} x_i and E_h = sum_i x_i S_min(h,i)
    // with S_k the mass up to the end of cell k.
    let mut s = vec![0.0; m];
    let mut target = vec![0.0; m];
    let (mut acc, mut light) = (0.0, 0.0);
    for h in 0..m {
        acc += mass[h];
        light += mass[h] * y[h];
        s[h] = acc;
        target[h] = light;
    }
    // Normal equations G x = g of min |M x - E^|^2, M_hi = S_min(h,i).
    let mut g = vec![0.0; m * m];
    let mut rhs = vec![0.0; m];
    for i in 0..m {
        for j in i..m {
            // sum_h S_min(h,i) S_min(h,j), i <= j
            let mut v = 0.0;
            for h in 0..m {
                v += s[h.min(i)] * s[h.min(j)];
            }
            g[i * m + j] = v;
            g[j * m + i] = v;
        }
        rhs[i] = (0..m).map(|h| s[h.min(i)] * target[h]).sum();
    }
    let x = crate::solve::normal::nnls_gram(&g, &rhs, m);
    let mut p = vec![0.0; m];
    let mut run = 0.0;
    for h in (0..m).rev() {
        run += x[h];
        p[h] = run;
    }
    p
}

/// E(x) = x^T Q x - 2 b^T x + c over the 2K coefficients x = (v, d).
pub(in crate::fit) struct Quadratic {
    pub(super) dim: usize,
    pub(super) q: Vec<f64>,
    b: Vec<f64>,
    c: f64,
}

impl Quadratic {
    pub(in crate::fit) fn new(problem: &Problem, s: &Settings) -> Self {
        let dim = 2 * problem.knots.len();
        let (mut q, mut b, mut c) = (vec![0.0; dim * dim], vec![0.0; dim], 0.0);
        for p in &problem.points {
            for a in 0..4 {
                for e in 0..4 {
                    q[p.idx[a] * dim + p.idx[e]] += s.w_s * p.curvature * p.second[a] * p.second[e];
                }
            }
        }
        match &problem.data {
            Data::Pointwise(y) => {
                for (p, y) in problem.points.iter().zip(y) {
                    for a in 0..4 {
                        b[p.idx[a]] += s.w_d * p.mass * y * p.val[a];
                        for e in 0..4 {
                            q[p.idx[a] * dim + p.idx[e]] += s.w_d * p.mass * p.val[a] * p.val[e];
                        }
                    }
                    c += s.w_d * p.mass * y * y;
                }
            }
            Data::Cells { mass, y } => {
                // A_h = a_h . x; a cell's points are one contiguous run.
                let mut a_h = vec![0.0; dim];
                let mut touched: Vec<usize> = Vec::new();
                let mut start = 0;
                let points = &problem.points;
                while start < points.len() {
                    let h = points[start].cell;
                    let end = start + points[start..].iter().take_while(|p| p.cell == h).count();
                    for p in &points[start..end] {
                        for a in 0..4 {
                            touched.push(p.idx[a]);
                            a_h[p.idx[a]] += p.mass * p.val[a] / mass[h];
                        }
                    }
                    touched.sort_unstable();
                    touched.dedup();
                    let w = s.w_d * mass[h];
                    for &i in &touched {
                        b[i] += w * y[h] * a_h[i];
                        for &j in &touched {
                            q[i * dim + j] += w * a_h[i] * a_h[j];
                        }
                    }
                    c += w * y[h] * y[h];
                    for &i in &touched {
                        a_h[i] = 0.0;
                    }
                    touched.clear();
                    start = end;
                }
            }
        }
        Quadratic { dim, q, b, c }
    }

    pub(super) fn energy(&self, x: &[f64]) -> f64 {
        let mut e = self.c;
        for i in 0..self.dim {
            let row = &self.q[i * self.dim..(i + 1) * self.dim];
            e += x[i] * (row.iter().zip(x).map(|(q, x)| q * x).sum::<f64>() - 2.0 * self.b[i]);
        }
        e
    }

    /// Qx - b, half the gradient.
    pub(super) fn half_gradient(&self, x: &[f64]) -> Vec<f64> {
        (0..self.dim)
            .map(|i| {
                self.q[i * self.dim..(i + 1) * self.dim].iter().zip(x).map(|(q, x)| q * x).sum::<f64>() - self.b[i]
            })
            .collect()
    }
}
