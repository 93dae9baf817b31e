//! `dipole_fit`: the validation fit of Section 3 ("Validation", Table 2): the classical
//! dipole of Jensen et al. 2001 fitted to an estimated profile, per channel, giving reduced
//! albedo and reduced extinction.
//!
//! The parts are in [`super::dipole`]: the residuals of the two routes, in the linear
//! system's own metric or on the profile's curve (`dipole/objective.rs`), the fast dipole
//! (`dipole/eval.rs`), the grid search and Levenberg–Marquardt descent
//! (`dipole/levenberg.rs`), and the record's bound warnings and comparison with a known truth
//! (`dipole/record.rs`).

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    LinearSystem, Node, NodeError, ParamSpec, Params, PortSpec, Profile, Record, RunContext, Scalar, Value, ValueType,
};
use rayon::prelude::*;
use serde::Deserialize;

use super::channel_name;
use super::dipole::{bound_warnings, compare_with_truth, fit, Fit, Objective};

pub struct DipoleFit;

#[derive(Deserialize)]
struct P {
    eta: f64,
    free_scale: bool,
}

/// Checked parameters.
struct Settings {
    eta: f64,
    free_scale: bool,
}

fn decode(params: &Params) -> Result<Settings, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    Ok(Settings { eta: crate::optics::check_eta(p.eta, "eta", false)?, free_scale: p.free_scale })
}

impl Node for DipoleFit {
    fn kind(&self) -> &'static str {
        "dipole_fit"
    }

    fn doc(&self) -> &'static str {
        "Fits the classical dipole (Jensen et al. 2001) to each channel of an estimated profile and reports \
         reduced albedo, reduced extinction, sigma_s' and sigma_a, as in the paper's validation (Table 2). \
         With the linear system connected and carrying a kernel projection, the fit uses the estimator's own \
         discretisation: the dipole whose basis projection, in the metric A^T A of the kept columns, is closest \
         to the solver's raw weights (columns with weight exactly 0 count as dropped), so that the coarse basis \
         biases estimate and model alike. Otherwise the dipole is fitted by least squares in r Rd(r) to the \
         profile's smoothed curve, or to its raw expansion, over its support. Coefficients are per unit of the \
         profile's distances (mm for a controlled capture, object widths otherwise; the record says which). \
         Assumes a multiple-scattering diffusion profile of an optically thick medium (the dipole's \
         semi-infinite slab) and a known index of refraction eta (the `eta` input wins over the parameter)."
    }

    fn version(&self) -> u32 {
        // 8: a system without projection and a coefficient on its search bound are warnings;
        // 9: a poor fit is one too; 10: a fit that explains nothing is an error; 11: an albedo
        // on its bound names the depth scale; 12: the `truth` input.
        bssrdf_api::compose_version(12, &[crate::optics::VERSION, crate::solve::normal::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("profile", ValueType::Profile, "the estimated profile"),
            PortSpec::optional(
                "system",
                ValueType::System,
                "the linear system the profile was solved from; with its kernel projection the fit is consistent \
                 with the estimator",
            ),
            PortSpec::optional("eta", ValueType::Scalar, "relative index of refraction; wins over the parameter"),
            PortSpec::optional(
                "truth",
                ValueType::Record,
                "the true material (load_capture's `truth`); when known, the record compares the fit with it",
            ),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::output(
                "dipole",
                ValueType::Record,
                "reduced_albedo, reduced_extinction_per_U, sigma_s_prime_per_U, sigma_a_per_U (per channel, U the \
                 distance_unit: mm, or object_width for a single-image profile), eta, distance_unit, fit_residual \
                 (relative, per channel), amplitude (per channel), method; with a known `truth`, also `truth` \
                 (its reduced_albedo and reduced_extinction_per_mm) and `error_percent` (100 (fit - truth) / truth \
                 per channel: reduced_albedo, and reduced_extinction for a profile in mm)",
            ),
            PortSpec::output("profile", ValueType::Profile, "the input profile with `dipole` set per channel"),
        ]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::float("eta", 1.3, "relative index of refraction, used when the `eta` input is unconnected"),
            ParamSpec::bool(
                "free_scale",
                false,
                "fit the dipole's shape with a free amplitude per channel (reported as `amplitude`): for a single \
                 photo, whose light power is unknown, so that the profile's scale is arbitrary; the albedo then \
                 comes from the shape alone",
            ),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let settings = decode(ctx.params)?;
        let mut eta = settings.eta;
        if let Some(Scalar(e)) = ctx.optional_input::<Scalar>("eta")? {
            eta = crate::optics::check_eta(*e, "eta", true)?;
        }
        let profile: &Profile = ctx.input("profile")?;
        if profile.channels.is_empty() {
            return Err(NodeError::input("profile", "has no channels"));
        }
        let system: Option<&LinearSystem> = ctx.optional_input("system")?;
        let projection = match system {
            Some(sys) => {
                check_system(sys, profile)?;
                if sys.channels.iter().all(|c| c.projection.is_some()) {
                    check_raw_basis(sys, profile)?;
                    Some(sys)
                } else {
                    ctx.warn(
                        "the input `system` carries no kernel projection, so the dipole is fitted to the \
                         profile's curve (method \"curve\") instead of in the estimator's own discretisation, \
                         and the coarse basis biases the estimate but not the model. Assemble the system with \
                         `projection: true`, or leave `system` unconnected to fit the curve on purpose.",
                    );
                    None
                }
            }
            None => None,
        };
        let fits: Vec<Fit> = profile
            .channels
            .par_iter()
            .enumerate()
            .map(|(c, ch)| {
                let mut objective = match projection {
                    Some(sys) => Objective::projection(&sys.channels[c], ch, c)?,
                    None => Objective::curve(ch)
                        .map_err(|e| NodeError::input("profile", format!("channel {}: {e}", channel_name(c))))?,
                };
                objective.free_scale = settings.free_scale;
                fit(&objective, eta).map_err(|e| {
                    NodeError::new(format!("channel {}: {e}; check the profile and system", channel_name(c)))
                })
            })
            .collect::<Result<_, NodeError>>()?;

        if let Some((c, f)) = fits.iter().enumerate().find(|(_, f)| f.residual.is_nan() || f.residual > NO_FIT) {
            return Err(NodeError::input(
                "profile",
                format!(
                    "channel {}: the best dipole explains almost none of the profile (relative RMS of the fit {:.0} \
                     %), so it is not a diffusion profile: check the image (its radiance, its exposure) and the \
                     solve's diagnostics before trusting anything made from it",
                    channel_name(c),
                    100.0 * f.residual
                ),
            ));
        }
        for (c, f) in fits.iter().enumerate() {
            for warning in bound_warnings(c, f, profile.unit.as_str()) {
                ctx.warn(warning);
            }
            if f.residual > POOR_FIT {
                ctx.warn(format!(
                    "channel {}: the best dipole misses the estimated profile by {:.0} % (relative RMS of the \
                     fit, above the {:.0} % this node trusts), so the dipole coefficients describe it poorly; \
                     the profile itself (profile.json) is the better description of the material",
                    channel_name(c),
                    100.0 * f.residual,
                    100.0 * POOR_FIT
                ));
            }
        }
        let method = if projection.is_some() { "projection" } else { "curve" };
        let per = |f: fn(&Fit) -> f64| serde_json::json!(fits.iter().map(f).collect::<Vec<_>>());
        // Coefficients are per unit of the profile's distances, and their keys say which: a
        // single-image profile is in object widths, not millimetres.
        let unit = profile.unit.as_str();
        let record = serde_json::Value::Object(serde_json::Map::from_iter([
            ("reduced_albedo".to_string(), per(|f| f.dipole.reduced_albedo())),
            (format!("reduced_extinction_per_{unit}"), per(|f| f.dipole.sigma_t_prime())),
            (format!("sigma_s_prime_per_{unit}"), per(|f| f.dipole.sigma_s_prime)),
            (format!("sigma_a_per_{unit}"), per(|f| f.dipole.sigma_a)),
            ("eta".to_string(), serde_json::json!(eta)),
            ("distance_unit".to_string(), serde_json::json!(unit)),
            ("fit_residual".to_string(), per(|f| f.residual)),
            ("amplitude".to_string(), per(|f| f.amplitude)),
            ("method".to_string(), serde_json::json!(method)),
        ]));
        let record = match ctx.optional_input::<Record>("truth")? {
            Some(Record(truth)) => compare_with_truth(record, truth, &fits, profile.unit)?,
            None => record,
        };
        let mut out = profile.clone();
        for (ch, f) in out.channels.iter_mut().zip(&fits) {
            ch.dipole = Some(f.dipole);
        }
        Ok(Outputs::from([
            ("dipole".to_string(), Value::Record(Record(record))),
            ("profile".to_string(), Value::Profile(out)),
        ]))
    }
}

/// The system must describe the same channels, in the same unit, as the profile.
fn check_system(sys: &LinearSystem, profile: &Profile) -> Result<(), NodeError> {
    if sys.channels.len() != profile.channels.len() {
        return Err(NodeError::input(
            "system",
            format!(
                "has {} channels but the profile has {}; connect the system the profile was solved from",
                sys.channels.len(),
                profile.channels.len()
            ),
        ));
    }
    if sys.unit != profile.unit {
        return Err(NodeError::input(
            "system",
            format!(
                "distances are in {} but the profile's are in {}; connect the system the profile was solved from",
                sys.unit.as_str(),
                profile.unit.as_str()
            ),
        ));
    }
    Ok(())
}

/// The projection route fits the solver's own weights, on the system's basis.
fn check_raw_basis(sys: &LinearSystem, profile: &Profile) -> Result<(), NodeError> {
    for (c, ch) in profile.channels.iter().enumerate() {
        let Some((basis, _)) = &ch.raw else {
            return Err(NodeError::input(
                "profile",
                format!(
                    "channel {} has no raw basis weights, which the projection fit needs; connect the solver's \
                     profile, or leave `system` unconnected to fit the curve",
                    channel_name(c)
                ),
            ));
        };
        if *basis != sys.basis {
            return Err(NodeError::input(
                "profile",
                format!(
                    "channel {}: the raw basis ({} {}, radius {}) is not the system's ({} {}, radius {}); fit the \
                     solver's profile before scaling it, or leave `system` unconnected",
                    channel_name(c),
                    basis.count,
                    basis.kind.name(),
                    basis.radius,
                    sys.basis.count,
                    sys.basis.kind.name(),
                    sys.basis.radius
                ),
            ));
        }
    }
    Ok(())
}

/// A fit whose relative residual exceeds this is reported as poor.
const POOR_FIT: f64 = 0.1;

/// A fit whose relative residual exceeds this explains nothing: an error, so that nothing
/// (no export) is made from it.
const NO_FIT: f64 = 0.9;

#[cfg(test)]
mod tests {
    use super::super::dipole::testing::{synthetic, synthetic_with, BINS};
    use super::*;
    use crate::fit::test_util::{float, run};
    use crate::optics::material;
    use bssrdf_api::{ChannelProfile, DipoleParams, DistanceUnit, HermiteCurve};

    fn fit_node(inputs: Vec<(&str, Value)>) -> (serde_json::Value, Profile) {
        let out = run(&DipoleFit, &[], inputs).unwrap();
        let record = match &out["dipole"] {
            Value::Record(Record(r)) => r.clone(),
            v => panic!("unexpected {:?}", v.value_type()),
        };
        let profile = match &out["profile"] {
            Value::Profile(p) => p.clone(),
            v => panic!("unexpected {:?}", v.value_type()),
        };
        (record, profile)
    }

    /// Relative errors of albedo and extinction per channel, after checking the record.
    fn errors(record: &serde_json::Value, truth: &[DipoleParams]) -> Vec<(f64, f64)> {
        let get = |key: &str| -> Vec<f64> {
            record[key].as_array().unwrap_or_else(|| panic!("{key}")).iter().map(|x| x.as_f64().unwrap()).collect()
        };
        let (albedo, ext, ss, sa) = (
            get("reduced_albedo"),
            get("reduced_extinction_per_mm"),
            get("sigma_s_prime_per_mm"),
            get("sigma_a_per_mm"),
        );
        assert_eq!(get("fit_residual").len(), truth.len());
        (0..truth.len())
            .map(|c| {
                assert!((ss[c] + sa[c] - ext[c]).abs() <= 1e-12 * ext[c]);
                assert!((ss[c] / ext[c] - albedo[c]).abs() <= 1e-12);
                let t = &truth[c];
                (
                    (albedo[c] - t.reduced_albedo()).abs() / t.reduced_albedo(),
                    (ext[c] - t.sigma_t_prime()).abs() / t.sigma_t_prime(),
                )
            })
            .collect()
    }

    #[test]
    fn projection_route_recovers_apple_and_potato() {
        for name in ["apple", "potato"] {
            let truth = material(name).unwrap().dipoles(1.3);
            let (system, profile) = synthetic(&truth, &[], true);
            let (record, out) =
                fit_node(vec![("profile", Value::Profile(profile.clone())), ("system", Value::System(system))]);
            assert_eq!(record["method"], "projection");
            assert_eq!(record["distance_unit"], "mm");
            assert_eq!(record["eta"], 1.3);
            for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
                println!(
                    "{name} channel {c}: albedo error {:.2e}, extinction error {:.2e}, residual {:.2e}",
                    ea,
                    ee,
                    record["fit_residual"][c].as_f64().unwrap()
                );
                assert!(ea < 0.005 && ee < 0.02, "{name} channel {c}: {ea} {ee}");
            }
            for (ch, ch_in) in out.channels.iter().zip(&profile.channels) {
                assert_eq!(ch.raw, ch_in.raw);
                assert!(ch.dipole.is_some());
            }
        }
    }

    #[test]
    fn a_known_truth_adds_the_percentage_errors_to_the_record() {
        let truth = material("apple").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&truth, &[], true);
        let truth_record = serde_json::json!({
            "known": true,
            "material": "apple",
            "reduced_albedo": truth.iter().map(|d| d.reduced_albedo()).collect::<Vec<_>>(),
            "reduced_extinction_per_mm": truth.iter().map(|d| d.sigma_t_prime()).collect::<Vec<_>>(),
        });
        let inputs = |truth: serde_json::Value| {
            vec![
                ("profile", Value::Profile(profile.clone())),
                ("system", Value::System(system.clone())),
                ("truth", Value::Record(Record(truth))),
            ]
        };
        let (record, _) = fit_node(inputs(truth_record.clone()));
        assert_eq!(record["truth"]["material"], "apple");
        for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
            let percent = |key: &str| record["error_percent"][key][c].as_f64().unwrap();
            assert!((percent("reduced_albedo").abs() - 100.0 * ea).abs() < 1e-9, "{record}");
            assert!((percent("reduced_extinction").abs() - 100.0 * ee).abs() < 1e-9, "{record}");
        }
        // Unknown truth: the record is the plain fit.
        let (plain, _) = fit_node(inputs(serde_json::json!({ "known": false })));
        assert!(plain.get("truth").is_none() && plain.get("error_percent").is_none(), "{plain}");
        // A malformed truth names the port.
        let mut bad = truth_record;
        bad["reduced_albedo"] = serde_json::json!([1.0]);
        let err = run(&DipoleFit, &[], inputs(bad)).unwrap_err().message;
        assert!(err.contains("truth") && err.contains("reduced_albedo"), "{err}");
    }

    #[test]
    fn projection_route_fits_a_system_whose_gram_matrix_is_singular() {
        // Two proportional columns, as a smooth basis's near-duplicate functions give: A^T A
        // is singular, and the fit must still recover the material from the other columns.
        let truth = material("apple").unwrap().dipoles(1.3);
        let (system, profile) = synthetic_with(&truth, &[], true, true);
        let (record, _) = fit_node(vec![("profile", Value::Profile(profile)), ("system", Value::System(system))]);
        for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
            println!("channel {c}: albedo error {ea:.2e}, extinction error {ee:.2e}");
            assert!(ea < 0.005 && ee < 0.02, "channel {c}: {ea} {ee}");
        }
    }

    #[test]
    fn projection_route_honours_dropped_columns() {
        let truth = material("apple").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&truth, &[BINS - 1, BINS - 2], true);
        let (record, _) = fit_node(vec![("profile", Value::Profile(profile)), ("system", Value::System(system))]);
        for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
            println!("apple, two columns dropped, channel {c}: albedo error {ea:.2e}, extinction error {ee:.2e}");
            assert!(ea < 0.005 && ee < 0.02, "channel {c}: {ea} {ee}");
        }
    }

    /// A profile holding only a dense Hermite sampling of each dipole.
    fn sampled_curve(dipoles: &[DipoleParams], radius: f64) -> Profile {
        let channels = dipoles
            .iter()
            .map(|d| {
                let n = 96;
                let knots: Vec<f64> = (0..n).map(|k| radius * (k as f64 / (n - 1) as f64).powi(2)).collect();
                let values = knots.iter().map(|&r| d.rd(r)).collect();
                let h = 1e-6;
                let slopes =
                    knots.iter().map(|&r| (d.rd(r + h) - d.rd((r - h).abs())) / (r + h - (r - h).abs())).collect();
                ChannelProfile { smooth: Some(HermiteCurve { knots, values, slopes }), ..Default::default() }
            })
            .collect();
        Profile { unit: DistanceUnit::Mm, channels }
    }

    #[test]
    fn curve_route_recovers_a_dipole_from_its_own_curve() {
        for name in ["apple", "potato", "ketchup"] {
            let truth = material(name).unwrap().dipoles(1.3);
            let (record, _) = fit_node(vec![("profile", Value::Profile(sampled_curve(&truth, 30.0)))]);
            assert_eq!(record["method"], "curve");
            for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
                println!("{name} curve channel {c}: albedo error {ea:.2e}, extinction error {ee:.2e}");
                assert!(ea < 1e-3 && ee < 1e-2, "{name} channel {c}: {ea} {ee}");
            }
        }
    }
    #[test]
    fn free_scale_recovers_a_dipole_from_its_shape_whatever_the_lights_power() {
        for name in ["apple", "marble"] {
            let truth = material(name).unwrap().dipoles(1.3);
            // A single photo's profile is known up to the light's power: here 1/300 of the truth.
            let dim = sampled_curve(&truth, 30.0).scaled(1.0);
            let dim = Profile {
                channels: dim
                    .channels
                    .into_iter()
                    .map(|mut ch| {
                        let curve = ch.smooth.as_mut().unwrap();
                        curve.values.iter_mut().chain(curve.slopes.iter_mut()).for_each(|v| *v /= 300.0);
                        ch
                    })
                    .collect(),
                ..dim
            };
            let out = run(
                &DipoleFit,
                &[("free_scale", ron::Value::Bool(true))],
                vec![("profile", Value::Profile(dim.clone()))],
            )
            .unwrap();
            let Value::Record(Record(record)) = &out["dipole"] else { panic!() };
            for (c, (ea, ee)) in errors(record, &truth).into_iter().enumerate() {
                let amplitude = record["amplitude"][c].as_f64().unwrap();
                println!("{name} free-scale channel {c}: albedo error {ea:.2e}, extinction error {ee:.2e}, amplitude {amplitude:.4e}");
                assert!(ea < 1e-3 && ee < 1e-2, "{name} channel {c}: {ea} {ee}");
                assert!((amplitude * 300.0 - 1.0).abs() < 1e-2, "{name} channel {c}: amplitude {amplitude}");
            }
            // Without the free amplitude the dim profile is a different material.
            let (fixed, _) = fit_node(vec![("profile", Value::Profile(dim))]);
            assert!(errors(&fixed, &truth).iter().any(|(ea, _)| *ea > 1e-2));
        }
    }

    #[test]
    fn coefficient_keys_name_the_profiles_distance_unit() {
        let truth = material("apple").unwrap().dipoles(1.3);
        let widths = Profile { unit: DistanceUnit::ObjectWidth, ..sampled_curve(&truth, 30.0) };
        let (record, _) = fit_node(vec![("profile", Value::Profile(widths))]);
        assert_eq!(record["distance_unit"], "object_width");
        for key in ["reduced_extinction", "sigma_s_prime", "sigma_a"] {
            assert!(record[format!("{key}_per_object_width")].is_array(), "{key} per object width: {record}");
            assert!(record.get(format!("{key}_per_mm")).is_none(), "{key} is not per mm: {record}");
        }
        let (record, _) = fit_node(vec![("profile", Value::Profile(sampled_curve(&truth, 30.0)))]);
        assert!(record["reduced_extinction_per_mm"].is_array());
    }

    #[test]
    fn a_system_without_projection_falls_back_to_the_curve() {
        let truth = material("potato").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&truth, &[], false);
        let inputs = vec![("profile", Value::Profile(profile.clone())), ("system", Value::System(system))];
        let (out, warnings) = crate::fit::test_util::run_warned(&DipoleFit, &[], inputs).unwrap();
        let Value::Record(Record(record)) = &out["dipole"] else { panic!() };
        assert_eq!(record["method"], "curve");
        // The raw bins' steps fit a smooth dipole poorly, and the fit says so too.
        let (system_warnings, others): (Vec<&String>, Vec<&String>) =
            warnings.iter().partition(|w| w.contains("input `system`"));
        assert_eq!(system_warnings.len(), 1, "{warnings:?}");
        assert!(system_warnings[0].contains("projection: true"), "{warnings:?}");
        assert!(others.iter().all(|w| w.contains("misses the estimated profile")), "{warnings:?}");
        // Without a system, fitting the curve is what was asked for: no warning about it.
        let (_, none) =
            crate::fit::test_util::run_warned(&DipoleFit, &[], vec![("profile", Value::Profile(profile))]).unwrap();
        assert!(none.iter().all(|w| !w.contains("input `system`")), "{none:?}");
    }

    #[test]
    fn a_profile_no_dipole_explains_is_an_error_not_a_result() {
        // All the energy far out, none near: a ring, not a diffusion profile (what an image of
        // negative or absurd radiance solves to).
        let n = 96;
        let knots: Vec<f64> = (0..n).map(|k| 30.0 * k as f64 / (n - 1) as f64).collect();
        let values: Vec<f64> = knots.iter().map(|&r| if (24.0..26.0).contains(&r) { 1.0 } else { 0.0 }).collect();
        let slopes = vec![0.0; n];
        let curve = HermiteCurve { knots, values, slopes };
        let channels = (0..3).map(|_| ChannelProfile { smooth: Some(curve.clone()), ..Default::default() }).collect();
        let profile = Profile { unit: DistanceUnit::Mm, channels };
        let err = crate::fit::test_util::run_warned(&DipoleFit, &[], vec![("profile", Value::Profile(profile))])
            .unwrap_err()
            .message;
        assert!(err.contains("explains almost none of the profile"), "{err}");
    }

    #[test]
    fn eta_input_wins_over_the_parameter() {
        let truth = material("apple").unwrap().dipoles(1.5);
        let (record, out) = fit_node(vec![
            ("profile", Value::Profile(sampled_curve(&truth, 30.0))),
            ("eta", Value::Scalar(Scalar(1.5))),
        ]);
        assert_eq!(record["eta"], 1.5);
        assert!(out.channels.iter().all(|c| c.dipole.unwrap().eta == 1.5));
        for (ea, ee) in errors(&record, &truth) {
            assert!(ea < 1e-3 && ee < 1e-2);
        }
    }

    #[test]
    fn bad_inputs_are_clear_errors() {
        let truth = material("apple").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&truth, &[], true);

        let mut two = profile.clone();
        two.channels.pop();
        let e = run(&DipoleFit, &[], vec![("profile", Value::Profile(two)), ("system", Value::System(system.clone()))])
            .unwrap_err();
        assert!(e.message.contains("system") && e.message.contains("3 channels"), "{e}");

        let mut nan = profile.clone();
        nan.channels[1].raw.as_mut().unwrap().1[2] = f64::NAN;
        let e = run(&DipoleFit, &[], vec![("profile", Value::Profile(nan)), ("system", Value::System(system.clone()))])
            .unwrap_err();
        assert!(e.message.contains("channel 1") && e.message.contains("NaN"), "{e}");

        let scaled = profile.scaled(2.0);
        let e = run(&DipoleFit, &[], vec![("profile", Value::Profile(scaled)), ("system", Value::System(system))])
            .unwrap_err();
        assert!(e.message.contains("basis"), "{e}");

        let empty = Profile { unit: DistanceUnit::Mm, channels: vec![ChannelProfile::default()] };
        let e = run(&DipoleFit, &[], vec![("profile", Value::Profile(empty))]).unwrap_err();
        assert!(e.message.contains("channel 0"), "{e}");

        let e = run(
            &DipoleFit,
            &[],
            vec![("profile", Value::Profile(profile.clone())), ("eta", Value::Scalar(Scalar(0.5)))],
        )
        .unwrap_err();
        assert!(e.message.contains("eta"), "{e}");
        let params = crate::fit::test_util::params(&DipoleFit, &[("eta", float(f64::NAN))]);
        assert!(DipoleFit.check_params(&params).unwrap_err().message.contains("eta"));
    }
}
