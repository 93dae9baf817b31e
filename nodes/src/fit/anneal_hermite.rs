//! `anneal_hermite`: the smoothing step of Section 3.1 (Eq. 10). The raw basis expansion
//! of each channel becomes a piecewise cubic Hermite curve found by simulated annealing,
//! non-negative and monotonically non-increasing by construction.
//!
//! The parts are in [`super::anneal`]: the knots and the Hermite basis (`anneal/hermite.rs`),
//! Eq. 10 in the chosen measure as one quadratic form (`anneal/objective.rs`), the state that
//! is a monotone curve whatever the moves do and the annealing itself (`anneal/moves.rs`), and
//! the check for a flat far tail (`anneal/tail.rs`).

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Basis, HermiteCurve, Node, NodeError, ParamSpec, Params, PortSpec, Profile, RunContext, Value, ValueType,
};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::Deserialize;

use super::anneal::{anneal, flat_tail, knot_positions, Problem, Quadratic, State};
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::test_util::{int, run};
    use bssrdf_api::{BasisKind, ChannelProfile, DistanceUnit};
    use rand::Rng;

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
