//! `anneal_hermite`: the smoothing step of Section 3.1 (Eq. 10). The raw basis expansion
//! of each channel becomes a piecewise cubic Hermite curve found by simulated annealing,
//! non-negative and monotonically non-increasing by construction.
//!
//! Parametrisation. With r normalised to t = r / R and the profile divided by its largest raw
//! value, the state is a non-increasing, non-negative sequence of knot values v_k and one
//! number tau_k in [0, 1] per knot; the slope is d_k = -3 tau_k min(|Delta_{k-1}|, |Delta_k|),
//! Delta the secant slopes of the adjacent segments. Every segment then has d_k / Delta_k and
//! d_{k+1} / Delta_k in [0, 3], the square inside the Fritsch–Carlson monotonicity region
//! (which holds for any knot spacing), so every state is a monotone curve and the annealing
//! never has to reject or repair one.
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

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Basis, BasisKind, HermiteCurve, Node, NodeError, ParamSpec, Params, PortSpec, Profile, RunContext, Value, ValueType,
};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::Deserialize;

use super::channel_name;

pub struct AnnealHermite;

#[derive(Deserialize)]
struct P {
    measure: String,
    knots: i64,
    w_d: f64,
    w_p: f64,
    w_s: f64,
    seed: i64,
    iterations: i64,
    samples: i64,
}

/// The measure Eq. 10's integrals are taken in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Measure {
    /// 2t dt, the weight the image gives each distance.
    Radial,
    /// dt, the paper's Eq. 10 as written.
    Uniform,
}

/// Validated parameters.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Settings {
    pub measure: Measure,
    pub knots: usize,
    pub w_d: f64,
    pub w_p: f64,
    pub w_s: f64,
    pub seed: u64,
    pub iterations: u64,
    pub samples: usize,
}

const DEFAULT_KNOTS: i64 = 22;
const DEFAULT_ITERATIONS: i64 = 40_000;

fn decode(params: &Params) -> Result<Settings, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    let measure = match p.measure.as_str() {
        "radial" => Measure::Radial,
        "uniform" => Measure::Uniform,
        other => return Err(NodeError::param("measure", format!("must be \"radial\" or \"uniform\", got {other:?}"))),
    };
    if !(2..=256).contains(&p.knots) {
        return Err(NodeError::param("knots", format!("must be between 2 and 256, got {}", p.knots)));
    }
    if !(p.w_d.is_finite() && p.w_d > 0.0) {
        return Err(NodeError::param("w_d", format!("must be a finite number > 0, got {}", p.w_d)));
    }
    for (name, w) in [("w_p", p.w_p), ("w_s", p.w_s)] {
        if !(w.is_finite() && w >= 0.0) {
            return Err(NodeError::param(name, format!("must be a finite number >= 0, got {w}")));
        }
    }
    if !(0..=1_000_000_000).contains(&p.iterations) {
        return Err(NodeError::param("iterations", format!("must be between 0 and 1e9, got {}", p.iterations)));
    }
    if !(8..=1_000_000).contains(&p.samples) {
        return Err(NodeError::param("samples", format!("must be between 8 and 1000000, got {}", p.samples)));
    }
    if p.samples < 2 * p.knots {
        return Err(NodeError::param(
            "samples",
            format!("needs at least two quadrature points per knot ({}), got {}", 2 * p.knots, p.samples),
        ));
    }
    Ok(Settings {
        measure,
        knots: p.knots as usize,
        w_d: p.w_d,
        w_p: p.w_p,
        w_s: p.w_s,
        // Any integer is a seed; negative ones map to distinct u64s.
        seed: p.seed as u64,
        iterations: p.iterations as u64,
        samples: p.samples as usize,
    })
}

/// A far tail that carries light without falling off.
pub(crate) struct FlatTail {
    /// Share of the integral of 2 pi r Rd beyond half the support.
    pub far_fraction: f64,
    /// Rd(0.9 R) / Rd(0.5 R).
    pub ratio: f64,
}

/// The channel's tail when it is flat and carries light: Rd(0.9 R) above half of
/// Rd(0.5 R) while more than a tenth of the integral of 2 pi r Rd lies beyond 0.5 R, R the
/// profile's support.
pub(crate) fn flat_tail(ch: &bssrdf_api::ChannelProfile) -> Option<FlatTail> {
    let support = ch.support();
    if !(support.is_finite() && support > 0.0) {
        return None;
    }
    const STEPS: usize = 1000;
    let (mut near, mut far) = (0.0, 0.0);
    for i in 0..STEPS {
        let r = (i as f64 + 0.5) / STEPS as f64 * support;
        let ring = r * ch.eval(r).max(0.0);
        if r > 0.5 * support {
            far += ring;
        } else {
            near += ring;
        }
    }
    let at_half = ch.eval(0.5 * support);
    let ratio = if at_half > 0.0 { ch.eval(0.9 * support) / at_half } else { 0.0 };
    let far_fraction = if near + far > 0.0 { far / (near + far) } else { 0.0 };
    (ratio > 0.5 && far_fraction > 0.1).then_some(FlatTail { far_fraction, ratio })
}

impl Node for AnnealHermite {
    fn kind(&self) -> &'static str {
        "anneal_hermite"
    }

    fn doc(&self) -> &'static str {
        "Smooths each channel's raw basis expansion (the solver's weights) into a continuous, differentiable, \
         monotonically non-increasing and non-negative piecewise cubic Hermite curve, the second step of the \
         paper (Eq. 10). Knot values and slopes are found by simulated annealing of w_d * fit + \
         w_p * int (curve')^2 [curve' > 0] + w_s * curvature, with r normalised to [0, 1] by R, the basis \
         radius, and the profile divided by its largest raw value so that the weights mean the same for any \
         unit and brightness. With measure \"radial\" (the default) every term is weighed by 2r dr / R^2, as \
         the image weighs distances (pixel pairs at distance r are proportional to r in number): for \
         piecewise-constant bins the fit compares each bin's r-weighted average of the curve with the raw \
         weight, weighted by the bin's share of that measure, so the curve puts the same light in every bin \
         as the raw estimate and may peak inside the first bin; for other bases it is int (curve - raw)^2 \
         r dr. The curvature is int (r^2 curve'')^2 r dr, curvature on a logarithmic distance scale, which \
         does not flatten a falloff far narrower than R. Knots are at 0, at b/2 inside the first bin (width \
         b), then on bin edges (every edge when knots = bins + 2; more go to b/4, b/8, ...). With measure \
         \"uniform\" it is the literal Eq. 10: w_d * int (curve - raw)^2 dr + ... + w_s * int (curve'')^2 \
         dr with uniform knots over [0, R]. Monotonicity is built into the parametrisation (slopes inside \
         the Fritsch-Carlson region), so the positive-slope term is always 0. The run starts from an \
         isotonic fit of the raw expansion and is deterministic for a given seed. Channels whose raw \
         expansion is nowhere positive get the zero curve."
    }

    fn version(&self) -> u32 {
        3
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("profile", ValueType::Profile, "a profile whose channels have raw basis weights")]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("profile", ValueType::Profile, "the input profile with `smooth` set per channel")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::choice(
                "measure",
                &["radial", "uniform"],
                "radial",
                "\"radial\": Eq. 10 weighed by r dr, the measure the image sees, with a bin-average fit for \
                 piecewise-constant bins and log-scale curvature; \"uniform\": Eq. 10 as written, in dr",
            ),
            ParamSpec::int(
                "knots",
                DEFAULT_KNOTS,
                "number of Hermite knots, 2..256: uniform over [0, R] (uniform); 0, b/2 inside the first bin, \
                 then on bin edges (radial, where bins + 2 puts one on every edge)",
            ),
            ParamSpec::float("w_d", 1.0, "weight of the data term of Eq. 10"),
            ParamSpec::float("w_p", 10.0, "weight of the positive-derivative penalty of Eq. 10"),
            ParamSpec::float("w_s", 1e-4, "weight of the curvature (smoothness) term of Eq. 10"),
            ParamSpec::int("seed", 1, "seed of the annealing's random numbers"),
            ParamSpec::int(
                "iterations",
                DEFAULT_ITERATIONS,
                "annealing moves per channel; the default converges for about two dozen knots, raise it with more",
            ),
            ParamSpec::int(
                "samples",
                256,
                "quadrature cells on [0, 1] for the integrals of Eq. 10: one midpoint each (uniform); 4-point \
                 Gauss on each cell, cut at knots and bin edges (radial)",
            ),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let settings = decode(ctx.params)?;
        let profile: &Profile = ctx.input("profile")?;
        let mut out = profile.clone();
        let curves: Vec<HermiteCurve> = profile
            .channels
            .par_iter()
            .enumerate()
            .map(|(c, ch)| {
                let (basis, weights) = ch.raw.as_ref().ok_or_else(|| {
                    NodeError::input(
                        "profile",
                        format!(
                            "channel {} has no raw basis weights to smooth; connect the profile output of a solver",
                            channel_name(c)
                        ),
                    )
                })?;
                let fit = smooth_channel(basis, weights, &settings, c)
                    .map_err(|e| NodeError::input("profile", format!("channel {}: {e}", channel_name(c))))?;
                tracing::debug!(
                    channel = c,
                    initial = fit.initial.total,
                    result = fit.result.total,
                    data = fit.result.data,
                    curvature = fit.result.curvature,
                    "anneal_hermite: Eq. 10 energy (normalised units)"
                );
                Ok(fit.curve)
            })
            .collect::<Result<_, _>>()?;
        if curves.is_empty() {
            return Err(NodeError::input("profile", "has no channels"));
        }
        for (c, (ch, curve)) in out.channels.iter_mut().zip(curves).enumerate() {
            ch.smooth = Some(curve);
            if let Some(tail) = flat_tail(ch) {
                ctx.warn(format!(
                    "channel {} keeps {:.0} % of its light (the integral of 2 pi r Rd) beyond half the basis radius \
                     and is nearly flat there (Rd at 0.9 R is {:.0} % of Rd at 0.5 R): a diffusion profile falls \
                     off, so light the model does not explain (ambient light, or errors of shape or light) has \
                     likely gone into the far bins",
                    channel_name(c),
                    100.0 * tail.far_fraction,
                    100.0 * tail.ratio
                ));
            }
        }
        Ok(Outputs::from([("profile".to_string(), Value::Profile(out))]))
    }
}

/// A smoothed channel and the terms of its Eq. 10 energy (normalised units).
#[derive(Clone, Debug)]
pub(crate) struct ChannelFit {
    pub curve: HermiteCurve,
    pub initial: Energy,
    pub result: Energy,
}

/// The three terms of Eq. 10, unweighted, and their weighted sum.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Energy {
    pub data: f64,
    pub positive_slope: f64,
    pub curvature: f64,
    pub total: f64,
}

/// Smooth one channel. Errors are messages about the channel's data.
pub(crate) fn smooth_channel(
    basis: &Basis,
    weights: &[f64],
    s: &Settings,
    channel: usize,
) -> Result<ChannelFit, String> {
    if weights.len() != basis.count || basis.count == 0 {
        return Err(format!("has {} raw weights for a basis of {} functions", weights.len(), basis.count));
    }
    if let Some(h) = weights.iter().position(|w| !w.is_finite()) {
        return Err(format!("raw weight {h} is {}; the solve did not converge, fix it upstream", weights[h]));
    }
    if !(basis.radius.is_finite() && basis.radius > 0.0) {
        return Err(format!("basis radius {} is not a positive distance", basis.radius));
    }
    let radius = basis.radius;
    let knots_t = knot_positions(s.measure, s.knots, basis.count);
    let knots: Vec<f64> = knots_t.iter().map(|t| t * radius).collect();
    let Some(problem) = Problem::new(basis, weights, knots_t, s) else {
        let zero = Energy { data: 0.0, positive_slope: 0.0, curvature: 0.0, total: 0.0 };
        let curve = HermiteCurve { values: vec![0.0; s.knots], slopes: vec![0.0; s.knots], knots };
        return Ok(ChannelFit { curve, initial: zero, result: zero });
    };
    let quad = Quadratic::new(&problem, s);
    let init = State::initial(&problem);
    let initial = problem.energy_terms(&init.v, &init.d, s);

    // Independent streams per channel, so channels can run in any order or in parallel.
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(s.seed);
    for _ in 0..channel {
        rng.jump();
    }
    let best = anneal(init, &quad, &problem, s.iterations, &mut rng);
    let result = problem.energy_terms(&best.v, &best.d, s);
    let scale = problem.scale;
    let curve = HermiteCurve {
        knots,
        values: best.v.iter().map(|v| v * scale).collect(),
        slopes: best.d.iter().map(|d| d * scale / radius).collect(),
    };
    Ok(ChannelFit { curve, initial, result })
}

/// Knots inside the first cell when there are no more knots than cell edges.
const INNER_KNOTS: usize = 1;

/// Knot positions on [0, 1] for `knots` knots over a basis of `count` functions, whose cells
/// (bins) are b = 1 / count wide.
///
/// Radial: knots sit on cell edges, so that no segment ties a cell's average to its
/// neighbour's. The first cell's average is all the data says about distances below b, and a
/// profile whose mean free path is shorter than b rises steeply towards 0 inside it; a knot at
/// b/2 lets the curve do that, and knots beyond one per edge go to b/4, b/8, ... (one per
/// octave). More than one is not the default because the data would not constrain the
/// sub-cell peak they allow, and the image sees its tip through the pixel at distance 0. With
/// fewer knots than edges, the outer knots are spread evenly over the edges.
pub(crate) fn knot_positions(measure: Measure, knots: usize, count: usize) -> Vec<f64> {
    if measure == Measure::Uniform || knots < 3 {
        return (0..knots).map(|k| k as f64 / (knots - 1) as f64).collect();
    }
    let m = count.max(1);
    let b = 1.0 / m as f64;
    let inner = if knots - 1 > m { knots - 1 - m } else { INNER_KNOTS.min(knots - 3) };
    let outer = knots - 1 - inner;
    let mut t = Vec::with_capacity(knots);
    t.push(0.0);
    t.extend((1..=inner).rev().map(|j| b * 0.5f64.powi(j as i32)));
    if outer == 1 {
        t.push(1.0);
    } else {
        // Spacing >= one cell, so rounding to edges keeps them distinct.
        let step = (m - 1) as f64 / (outer - 1) as f64;
        t.extend((0..outer).map(|j| (1.0 + (j as f64 * step).round()) / m as f64));
    }
    debug_assert!(t.windows(2).all(|w| w[0] < w[1]) && t.len() == knots, "{t:?}");
    t
}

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
struct Problem {
    /// Normalised knot positions and the inverse lengths of the segments between them.
    knots: Vec<f64>,
    inv_seg: Vec<f64>,
    points: Vec<Point>,
    data: Data,
    /// The target on equal cells of [0, 1] and each cell's weight, for the initial state.
    cells: Vec<f64>,
    cell_weights: Vec<f64>,
    /// Largest raw value, the unit of the normalised profile.
    scale: f64,
    /// Upper bound on the first knot value.
    v_max: f64,
    /// Whether the slope at r = 0 is held at 0.
    flat_origin: bool,
}

impl Problem {
    /// `None` when the raw profile is nowhere positive.
    fn new(basis: &Basis, weights: &[f64], knots: Vec<f64>, s: &Settings) -> Option<Self> {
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
    fn energy_terms(&self, v: &[f64], d: &[f64], s: &Settings) -> Energy {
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

/// The Hermite basis at t in segment `seg` of `knots`: the 4 coefficient indices (v_k, v_k+1,
/// d_k, d_k+1 in a 2K vector) and the weights of the value and its first and second derivatives.
fn hermite_stencil(t: f64, seg: usize, knots: &[f64]) -> ([usize; 4], [f64; 4], [f64; 4], [f64; 4]) {
    let k = knots.len();
    let h = knots[seg + 1] - knots[seg];
    let u = (t - knots[seg]) / h;
    let (u2, u3) = (u * u, u * u * u);
    let idx = [seg, seg + 1, k + seg, k + seg + 1];
    let value = [2.0 * u3 - 3.0 * u2 + 1.0, -2.0 * u3 + 3.0 * u2, h * (u3 - 2.0 * u2 + u), h * (u3 - u2)];
    let first = [(6.0 * u2 - 6.0 * u) / h, (-6.0 * u2 + 6.0 * u) / h, 3.0 * u2 - 4.0 * u + 1.0, 3.0 * u2 - 2.0 * u];
    let second = [(12.0 * u - 6.0) / (h * h), (6.0 - 12.0 * u) / (h * h), (6.0 * u - 4.0) / h, (6.0 * u - 2.0) / h];
    (idx, value, first, second)
}

/// E(x) = x^T Q x - 2 b^T x + c over the 2K coefficients x = (v, d).
struct Quadratic {
    dim: usize,
    q: Vec<f64>,
    b: Vec<f64>,
    c: f64,
}

impl Quadratic {
    fn new(problem: &Problem, s: &Settings) -> Self {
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

    fn energy(&self, x: &[f64]) -> f64 {
        let mut e = self.c;
        for i in 0..self.dim {
            let row = &self.q[i * self.dim..(i + 1) * self.dim];
            e += x[i] * (row.iter().zip(x).map(|(q, x)| q * x).sum::<f64>() - 2.0 * self.b[i]);
        }
        e
    }

    /// Qx - b, half the gradient.
    fn half_gradient(&self, x: &[f64]) -> Vec<f64> {
        (0..self.dim)
            .map(|i| {
                self.q[i * self.dim..(i + 1) * self.dim].iter().zip(x).map(|(q, x)| q * x).sum::<f64>() - self.b[i]
            })
            .collect()
    }
}

/// The nonzeros of Q by row: coefficients interact only through shared segments (and shared
/// cells), so a row has a handful of entries and a move costs a few multiplications.
struct Sparse {
    start: Vec<usize>,
    entries: Vec<(usize, f64)>,
}

impl Sparse {
    fn new(quad: &Quadratic) -> Self {
        let (mut start, mut entries) = (vec![0], Vec::new());
        for a in 0..quad.dim {
            for b in 0..quad.dim {
                let q = quad.q[a * quad.dim + b];
                if q != 0.0 {
                    entries.push((b, q));
                }
            }
            start.push(entries.len());
        }
        Sparse { start, entries }
    }

    fn row(&self, a: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        self.entries[self.start[a]..self.start[a + 1]].iter().copied()
    }
}

/// The annealing state: knot values, slope fractions, and the derived slopes.
#[derive(Clone, Debug)]
struct State {
    v: Vec<f64>,
    tau: Vec<f64>,
    d: Vec<f64>,
}

/// Fritsch–Carlson bound: slopes at most 3 times the adjacent secant slopes.
const FC_LIMIT: f64 = 3.0;

/// The largest |slope| allowed at knot k by the secants of its segments (1 / lengths `inv_seg`).
fn slope_bound(v: &[f64], inv_seg: &[f64], k: usize) -> f64 {
    let n = v.len();
    let secant = |i: usize| (v[i] - v[i + 1]) * inv_seg[i];
    let left = if k > 0 { secant(k - 1) } else { f64::INFINITY };
    let right = if k + 1 < n { secant(k) } else { f64::INFINITY };
    FC_LIMIT * left.min(right).max(0.0)
}

impl State {
    /// An isotonic (non-increasing, non-negative) weighted least-squares fit of the raw cells,
    /// read at the knots, with slopes a third of the bound.
    fn initial(problem: &Problem) -> Self {
        let iso = isotonic_non_increasing(&problem.cells, &problem.cell_weights);
        let n = iso.len();
        let knots = problem.knots.len();
        let mut v: Vec<f64> = problem
            .knots
            .iter()
            .map(|&t| {
                if n == 1 {
                    return iso[0].max(0.0);
                }
                let pos = (t * n as f64 - 0.5).clamp(0.0, (n - 1) as f64);
                let i = (pos as usize).min(n - 2);
                let f = pos - i as f64;
                (iso[i] * (1.0 - f) + iso[i + 1] * f).max(0.0)
            })
            .collect();
        // Interpolating inside a flat block can round either way; the annealing relies on
        // the order being exact.
        for k in 1..knots {
            v[k] = v[k].min(v[k - 1]);
        }
        let mut tau = vec![1.0 / 3.0; knots];
        if problem.flat_origin {
            tau[0] = 0.0;
        }
        let d = (0..knots).map(|k| -tau[k] * slope_bound(&v, &problem.inv_seg, k)).collect();
        State { v, tau, d }
    }

    fn coefficients(&self) -> Vec<f64> {
        self.v.iter().chain(&self.d).copied().collect()
    }
}

/// Pool-adjacent-violators for the best weighted non-increasing fit, then clipped at 0 (which
/// keeps it the best non-increasing non-negative fit).
fn isotonic_non_increasing(y: &[f64], weights: &[f64]) -> Vec<f64> {
    // (mean, weight, count)
    let mut blocks: Vec<(f64, f64, usize)> = Vec::with_capacity(y.len());
    for (&x, &w) in y.iter().zip(weights) {
        blocks.push((x, w, 1));
        while blocks.len() > 1 {
            let (m1, w1, n1) = blocks[blocks.len() - 1];
            let (m0, w0, n0) = blocks[blocks.len() - 2];
            if m1 <= m0 {
                break;
            }
            blocks.pop();
            let w = w0 + w1;
            let m = if w > 0.0 { (m0 * w0 + m1 * w1) / w } else { 0.5 * (m0 + m1) };
            *blocks.last_mut().unwrap() = (m, w, n0 + n1);
        }
    }
    blocks.iter().flat_map(|&(m, _, n)| std::iter::repeat_n(m.max(0.0), n)).collect()
}

/// Simulated annealing over (v, tau) with single-coordinate moves. A value move stays inside
/// [v_k+1, v_k-1] (clamping puts mass on the bounds, so flat runs and a zero tail are
/// reachable); a slope move stays inside [0, 1]. Proposal widths follow the thermal width
/// sqrt(2T / curvature) of each coordinate, so the walk refines as the temperature drops.
/// Returns the best state seen.
fn anneal(
    mut state: State,
    quad: &Quadratic,
    problem: &Problem,
    iterations: u64,
    rng: &mut Xoshiro256PlusPlus,
) -> State {
    if iterations == 0 {
        return state;
    }
    let k = state.v.len();
    let dim = quad.dim;
    let mut x = state.coefficients();
    let mut grad = quad.half_gradient(&x);
    let mut energy = quad.energy(&x);
    let mut best_energy = energy;
    let mut best = state.clone();
    let t0 = (0.05 * energy).max(1e-12);
    let t_end = t0 * 1e-9;
    let cooling = (t_end / t0).powf(1.0 / iterations as f64);
    let mut temp = t0;
    let v_max = problem.v_max;
    let inv_seg = &problem.inv_seg;
    // Thermal widths sqrt(2T / curvature) as sqrt(T) times a per-coordinate factor.
    let width = |q: f64| (2.0 / q.max(1e-300)).sqrt();
    let value_width: Vec<f64> = (0..k).map(|i| width(quad.q[i * dim + i])).collect();
    let slope_width: Vec<f64> = (k..2 * k).map(|i| width(quad.q[i * dim + i])).collect();
    let root_cooling = cooling.sqrt();
    let mut root_temp = temp.sqrt();
    // (coefficient index, change, new value); set exactly on acceptance so that the derived
    // slopes never drift from -tau * bound.
    let mut changed: Vec<(usize, f64, f64)> = Vec::with_capacity(k + 2);
    let mut dx = vec![0.0; dim];
    let sparse = Sparse::new(quad);
    // Column sums of Q over v_0..v_p, dense and as nonzeros, and their sums over v_0..v_p:
    // a prefix shift moves p + 1 values at the cost of one.
    let mut prefix_column = vec![0.0; k * dim];
    for p in 0..k {
        for j in 0..dim {
            let previous = if p > 0 { prefix_column[(p - 1) * dim + j] } else { 0.0 };
            prefix_column[p * dim + j] = previous + quad.q[j * dim + p];
        }
    }
    let prefix_nonzeros: Vec<Vec<(usize, f64)>> = (0..k)
        .map(|p| (0..dim).map(|j| (j, prefix_column[p * dim + j])).filter(|&(_, q)| q != 0.0).collect())
        .collect();
    let prefix_curvature: Vec<f64> = (0..k).map(|p| (0..=p).map(|a| prefix_column[p * dim + a]).sum()).collect();
    let prefix_width: Vec<f64> = prefix_curvature.iter().map(|&q| width(q)).collect();
    for it in 0..iterations {
        temp *= cooling;
        root_temp *= root_cooling;
        let i = rng.random_range(0..3 * k);
        let u: f64 = rng.random::<f64>() * 2.0 - 1.0;
        changed.clear();
        let mut new_tau = 0.0;
        // (p, shift) of a prefix move, whose value changes are not in `changed`.
        let mut prefix = None;
        if i >= 2 * k {
            // Shift v_0..v_p together: only the secant after p changes, so this moves along
            // the soft, smooth directions that single-value moves explore slowly.
            let p = i - 2 * k;
            let step = (root_temp * prefix_width[p]).min(0.5) * u;
            let floor = if p + 1 < k { state.v[p + 1] } else { 0.0 };
            let shift = step.clamp((floor - state.v[p]).min(0.0), (v_max - state.v[0]).max(0.0));
            if shift == 0.0 {
                continue;
            }
            // Adding the same number keeps the order of v_0..v_p (rounding is monotone) and the
            // max keeps them above v_p+1, so only the slopes at p and p+1 see a new secant.
            let value = |a: usize| if a <= p { (state.v[a] + shift).max(floor) } else { state.v[a] };
            let secant = |a: usize| (value(a) - value(a + 1)) * inv_seg[a];
            for j in p..=(p + 1).min(k - 1) {
                let left = if j > 0 { secant(j - 1) } else { f64::INFINITY };
                let right = if j + 1 < k { secant(j) } else { f64::INFINITY };
                let dj = -state.tau[j] * FC_LIMIT * left.min(right).max(0.0);
                if dj != state.d[j] {
                    changed.push((k + j, dj - state.d[j], dj));
                }
            }
            prefix = Some((p, shift));
        } else if i < k {
            let step = (root_temp * value_width[i]).min(0.5) * u;
            let lo = if i + 1 < k { state.v[i + 1] } else { 0.0 };
            let hi = if i > 0 { state.v[i - 1] } else { v_max.max(state.v[0]) };
            let old = state.v[i];
            let new = (old + step).max(lo).min(hi);
            if new == old {
                continue;
            }
            state.v[i] = new;
            changed.push((i, new - old, new));
            for j in i.saturating_sub(1)..=(i + 1).min(k - 1) {
                let dj = -state.tau[j] * slope_bound(&state.v, inv_seg, j);
                if dj != state.d[j] {
                    changed.push((k + j, dj - state.d[j], dj));
                }
            }
            state.v[i] = old;
        } else {
            let j = i - k;
            if j == 0 && problem.flat_origin {
                continue;
            }
            let bound = slope_bound(&state.v, inv_seg, j);
            if bound == 0.0 {
                continue;
            }
            let step = (root_temp * slope_width[j] / bound).min(1.0) * u;
            new_tau = (state.tau[j] + step).clamp(0.0, 1.0);
            if new_tau == state.tau[j] {
                continue;
            }
            let dj = -new_tau * bound;
            changed.push((i, dj - state.d[j], dj));
        }
        for &(a, da, _) in &changed {
            dx[a] = da;
        }
        let mut delta = 0.0;
        for &(a, da, _) in &changed {
            let coupled: f64 = sparse.row(a).map(|(b, q)| q * dx[b]).sum();
            delta += da * (2.0 * grad[a] + coupled);
        }
        for &(a, _, _) in &changed {
            dx[a] = 0.0;
        }
        if let Some((p, shift)) = prefix {
            let column = &prefix_column[p * dim..(p + 1) * dim];
            let g: f64 = grad[..=p].iter().sum::<f64>() + changed.iter().map(|&(a, da, _)| da * column[a]).sum::<f64>();
            delta += shift * (2.0 * g + shift * prefix_curvature[p]);
        }
        if delta > 0.0 && rng.random::<f64>() >= (-delta / temp).exp() {
            continue;
        }
        if let Some((p, shift)) = prefix {
            let floor = if p + 1 < k { state.v[p + 1] } else { 0.0 };
            for (v, xa) in state.v[..=p].iter_mut().zip(&mut x[..=p]) {
                *v = (*v + shift).max(floor);
                *xa = *v;
            }
            for &(j, q) in &prefix_nonzeros[p] {
                grad[j] += q * shift;
            }
        }
        for &(a, da, value) in &changed {
            x[a] = value;
            for (b, q) in sparse.row(a) {
                grad[b] += q * da;
            }
            if a < k {
                state.v[a] = value;
            } else {
                state.d[a - k] = value;
            }
        }
        if (k..2 * k).contains(&i) {
            state.tau[i - k] = new_tau;
        }
        energy += delta;
        // Incremental updates drift; resynchronise now and then.
        if it % 4096 == 4095 {
            grad = quad.half_gradient(&x);
            energy = quad.energy(&x);
        }
        if energy < best_energy {
            best_energy = energy;
            best.clone_from(&state);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flat_far_tail_is_found_and_a_falling_one_is_not() {
        let curve = |values: Vec<f64>| bssrdf_api::ChannelProfile {
            smooth: Some(HermiteCurve {
                knots: (0..values.len()).map(|k| k as f64 / (values.len() - 1) as f64).collect(),
                slopes: vec![0.0; values.len()],
                values,
            }),
            ..Default::default()
        };
        // A drop to a plateau of a tenth, from 0.3 on: most of 2 pi r Rd lies far out.
        let flat = curve(vec![1.0, 0.5, 0.2, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]);
        let tail = flat_tail(&flat).expect("a flat tail");
        assert!(tail.far_fraction > 0.3 && tail.ratio > 0.9, "{} {}", tail.far_fraction, tail.ratio);
        // An exponential fall carries almost nothing beyond half the support.
        let falling = curve((0..11).map(|k| (-(k as f64)).exp()).collect());
        assert!(flat_tail(&falling).is_none());
        // Flat but carrying little light: not reported.
        let faint = curve(vec![1.0, 0.2, 0.01, 0.001, 0.001, 0.001, 0.001, 0.001, 0.001, 0.001, 0.001]);
        assert!(flat_tail(&faint).is_none());
    }
    use crate::fit::test_util::{int, run};
    use bssrdf_api::{BasisKind, ChannelProfile, DistanceUnit};

    fn settings() -> Settings {
        decode(&crate::fit::test_util::params(&AnnealHermite, &[])).unwrap()
    }

    /// A smooth monotone truth, in 1/mm^2-like units far from 1.
    fn truth(r: f64, c: usize) -> f64 {
        let decay = [3.0, 2.5, 2.0][c];
        3e-4 * (-r / decay).exp()
    }

    /// Piecewise-constant bins of the truth plus noise of 2% of the peak, with a bin that goes up and negative
    /// bins in the tail.
    fn noisy_profile() -> Profile {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 20, radius: 10.0 };
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let channels = (0..3)
            .map(|c| {
                let mut w: Vec<f64> = (0..basis.count)
                    .map(|h| truth(basis.bin_center(h), c) + 3e-4 * 0.02 * (rng.random::<f64>() * 2.0 - 1.0))
                    .collect();
                w[4] = w[3] * 1.1;
                w[17] = -3e-4 * 0.03;
                w[19] = -3e-4 * 0.02;
                ChannelProfile { raw: Some((basis, w)), ..Default::default() }
            })
            .collect();
        Profile { unit: DistanceUnit::Mm, channels }
    }

    fn smoothed(profile: &Profile, overrides: &[(&str, ron::Value)]) -> Profile {
        let out = run(&AnnealHermite, overrides, vec![("profile", Value::Profile(profile.clone()))]).unwrap();
        match &out["profile"] {
            Value::Profile(p) => p.clone(),
            v => panic!("unexpected {:?}", v.value_type()),
        }
    }

    fn assert_monotone_non_negative(curve: &HermiteCurve, radius: f64) {
        let max = curve.values[0].abs().max(1e-300);
        let mut prev = f64::INFINITY;
        for i in 0..=5000 {
            let r = radius * i as f64 / 5000.0;
            let f = curve.eval(r);
            assert!(f >= -1e-13 * max, "negative at r = {r}: {f}");
            assert!(f <= prev + 1e-13 * max, "increasing at r = {r}: {f} after {prev}");
            prev = f;
        }
    }

    #[test]
    fn result_is_monotone_non_negative_and_close_to_the_truth() {
        let profile = noisy_profile();
        let out = smoothed(&profile, &[]);
        let s = settings();
        for (c, (ch, ch_in)) in out.channels.iter().zip(&profile.channels).enumerate() {
            assert_eq!(ch.raw, ch_in.raw, "the raw expansion is kept");
            let curve = ch.smooth.as_ref().unwrap();
            assert_eq!(curve.knots.len(), DEFAULT_KNOTS as usize);
            assert_eq!(*curve.knots.last().unwrap(), 10.0);
            assert_monotone_non_negative(curve, 10.0);
            assert!(curve.slopes.iter().all(|d| *d <= 0.0));
            // In the radial measure r dr, the weight the image gives each distance: inside the
            // first bin the data cannot tell a peak from a plateau.
            let n = 1000;
            let radii = || (0..n).map(|i| (i as f64 + 0.5) * 10.0 / n as f64);
            let rms =
                (radii().map(|r| r * (curve.eval(r) - truth(r, c)).powi(2)).sum::<f64>() / radii().sum::<f64>()).sqrt();
            let raw_rms =
                (radii().map(|r| r * (ch_in.eval(r) - truth(r, c)).powi(2)).sum::<f64>() / radii().sum::<f64>()).sqrt();
            let (basis, w) = ch_in.raw.as_ref().unwrap();
            let fit = smooth_channel(basis, w, &s, c).unwrap();
            println!(
                "channel {c}: rms error vs truth {:.4} of the peak (raw bins {:.4}); energy {:.3e} -> {:.3e} \
                 (data {:.3e}, positive slope {:.1e}, curvature {:.3e})",
                rms / 3e-4,
                raw_rms / 3e-4,
                fit.initial.total,
                fit.result.total,
                fit.result.data,
                fit.result.positive_slope,
                fit.result.curvature
            );
            // Smoothing removes noise: closer to the truth than the bins it started from.
            assert!(rms < raw_rms && rms < 0.035 * 3e-4, "channel {c}: rms {rms}, raw bins {raw_rms}");
            assert!(fit.result.positive_slope <= 1e-24, "{}", fit.result.positive_slope);
            assert!(fit.result.total < fit.initial.total);
        }
    }

    #[test]
    fn annealing_finds_the_minimum_of_the_energy() {
        // A longer, slower anneal, and the default one, end at nearly the same energy: the
        // default schedule is not stopping early.
        let profile = noisy_profile();
        let s = settings();
        for (c, ch) in profile.channels.iter().enumerate() {
            let (basis, w) = ch.raw.as_ref().unwrap();
            let quick = smooth_channel(basis, w, &s, c).unwrap().result.total;
            let slow = smooth_channel(basis, w, &Settings { iterations: 1_000_000, ..s }, c).unwrap().result.total;
            println!("channel {c}: energy {quick:.6e} (default), {slow:.6e} (1e6 moves)");
            assert!(quick <= slow * (1.0 + 1e-3), "channel {c}: {quick} vs {slow}");
        }
    }

    #[test]
    fn deterministic_for_a_seed_and_valid_for_other_seeds() {
        let profile = noisy_profile();
        let a = smoothed(&profile, &[]);
        let b = smoothed(&profile, &[]);
        assert_eq!(a, b);
        let c = smoothed(&profile, &[("seed", int(2))]);
        assert_ne!(a, c);
        for p in [&a, &c] {
            for ch in &p.channels {
                assert_monotone_non_negative(ch.smooth.as_ref().unwrap(), 10.0);
            }
        }
        for (ch, ch2) in a.channels.iter().zip(&c.channels) {
            // Beyond the first bin (0.5): inside it the data constrain only the bin's average.
            let max_diff =
                (10..=200).map(|i| i as f64 * 0.05).map(|r| (ch.eval(r) - ch2.eval(r)).abs()).fold(0.0, f64::max);
            // The noise (2% of the peak) leaves the curve free within about that much.
            assert!(max_diff < 0.03 * 3e-4, "seeds disagree by {max_diff}");
        }
    }

    #[test]
    fn profiles_without_signal_get_the_zero_curve() {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 8, radius: 1.0 };
        let ch = ChannelProfile { raw: Some((basis, vec![-1.0; 8])), ..Default::default() };
        let out = smoothed(&Profile { unit: DistanceUnit::ObjectWidth, channels: vec![ch] }, &[]);
        let curve = out.channels[0].smooth.as_ref().unwrap();
        assert!(curve.values.iter().chain(&curve.slopes).all(|x| *x == 0.0));
    }

    #[test]
    fn other_bases_are_smoothed_too() {
        let basis = Basis { kind: BasisKind::Gaussian, count: 6, radius: 1.0 };
        let w = vec![0.1, 0.5, 0.3, -0.05, 0.02, 0.01];
        let ch = ChannelProfile { raw: Some((basis, w)), ..Default::default() };
        let out = smoothed(&Profile { unit: DistanceUnit::ObjectWidth, channels: vec![ch] }, &[]);
        assert_monotone_non_negative(out.channels[0].smooth.as_ref().unwrap(), 1.0);
    }

    #[test]
    fn bad_input_and_parameters_are_clear_errors() {
        let mut profile = noisy_profile();
        profile.channels[1].raw = None;
        let e = run(&AnnealHermite, &[], vec![("profile", Value::Profile(profile))]).unwrap_err();
        assert!(e.message.contains("channel 1") && e.message.contains("raw"), "{e}");

        let mut profile = noisy_profile();
        profile.channels[2].raw.as_mut().unwrap().1[5] = f64::NAN;
        let e = run(&AnnealHermite, &[], vec![("profile", Value::Profile(profile))]).unwrap_err();
        assert!(e.message.contains("channel 2") && e.message.contains("NaN"), "{e}");

        let mut profile = noisy_profile();
        profile.channels[0].raw.as_mut().unwrap().1.pop();
        let e = run(&AnnealHermite, &[], vec![("profile", Value::Profile(profile))]).unwrap_err();
        assert!(e.message.contains("channel 0"), "{e}");

        for (name, value) in [
            ("knots", int(1)),
            ("samples", int(4)),
            ("iterations", int(-1)),
            ("w_d", crate::fit::test_util::float(0.0)),
            ("w_s", crate::fit::test_util::float(-1.0)),
        ] {
            let params = crate::fit::test_util::params(&AnnealHermite, &[(name, value)]);
            let e = AnnealHermite.check_params(&params).unwrap_err();
            assert!(e.message.contains(name), "{e}");
        }
    }
}
