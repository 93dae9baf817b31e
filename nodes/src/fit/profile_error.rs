//! `profile_error`: how far an estimated profile is from a reference, the error measure of
//! the paper's Table 1: the integral over [0, 1] of (R_ref - R_est)^2 dr, with r in units of
//! the estimate's basis radius (the object's width).

use bssrdf_api::node::Outputs;
use bssrdf_api::{Node, NodeError, ParamSpec, PortSpec, Profile, Record, RunContext, Value, ValueType};
use serde::Deserialize;

use super::channel_name;

pub struct ProfileError;

#[derive(Deserialize)]
struct P {
    samples: i64,
    representation: String,
}

impl Node for ProfileError {
    fn kind(&self) -> &'static str {
        "profile_error"
    }

    fn doc(&self) -> &'static str {
        "Compares an estimated profile with a reference (for example a dipole_profile of the material a \
         test capture was rendered with): per channel the integral over u in [0, 1] of \
         (R_ref(u R) - R_est(u R))^2 du, R the estimate's basis radius, by the midpoint rule; the measure of \
         Table 1 of the paper. `representation` picks the raw basis expansion (Table 1) or the smoothed curve."
    }

    fn version(&self) -> u32 {
        1
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("profile", ValueType::Profile, "the estimate"),
            PortSpec::input("reference", ValueType::Profile, "the truth, in the same distance unit"),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("error", ValueType::Record, "{\"error\": [r, g, b], \"error_mean\": ..}")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::int("samples", 4096, "midpoint-rule samples over [0, 1]"),
            ParamSpec::choice("representation", &["raw", "smooth"], "raw", "which representation of the estimate"),
        ]
    }

    fn check_params(&self, params: &bssrdf_api::Params) -> Result<(), NodeError> {
        let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
        if p.samples < 16 {
            return Err(NodeError::param("samples", "must be at least 16"));
        }
        Ok(())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        let est: &Profile = ctx.input("profile")?;
        let reference: &Profile = ctx.input("reference")?;
        if est.unit != reference.unit {
            return Err(NodeError::input(
                "reference",
                format!("is in {} but the estimate is in {}", reference.unit.as_str(), est.unit.as_str()),
            ));
        }
        if est.channels.len() != reference.channels.len() {
            return Err(NodeError::input("reference", "has a different number of channels than the estimate"));
        }
        let mut errors = Vec::new();
        for (c, (e, r)) in est.channels.iter().zip(&reference.channels).enumerate() {
            let (basis, weights) = e.raw.as_ref().ok_or_else(|| {
                NodeError::input("profile", format!("channel {} has no raw basis expansion", channel_name(c)))
            })?;
            let radius = basis.radius;
            let n = p.samples as usize;
            let estimate = |x: f64| match p.representation.as_str() {
                "smooth" => e.eval(x),
                _ => basis.expand(weights, x),
            };
            let sum: f64 = (0..n)
                .map(|k| {
                    let x = (k as f64 + 0.5) / n as f64 * radius;
                    (r.eval(x) - estimate(x)).powi(2)
                })
                .sum();
            errors.push(sum / n as f64);
        }
        let mean = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
        let record = Record(serde_json::json!({ "error": errors, "error_mean": mean }));
        Ok([("error".to_string(), Value::Record(record))].into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bssrdf_api::{Basis, BasisKind, ChannelProfile, DipoleParams, DistanceUnit};

    fn run(est: Profile, reference: Profile) -> Vec<f64> {
        let params = crate::fit::test_util::params(&ProfileError, &[]);
        let inputs = [
            ("profile".to_string(), std::sync::Arc::new(Value::Profile(est))),
            ("reference".to_string(), std::sync::Arc::new(Value::Profile(reference))),
        ]
        .into();
        let ctx = RunContext::new("e", &params, &inputs);
        let out = ProfileError.run(&ctx).unwrap();
        let Value::Record(r) = &out["error"] else { panic!() };
        r.0["error"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect()
    }

    #[test]
    fn zero_for_the_projection_of_a_constant_and_positive_otherwise() {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 4, radius: 2.0 };
        let flat = |w: f64| Profile {
            unit: DistanceUnit::Mm,
            channels: vec![ChannelProfile { raw: Some((basis, vec![w; 4])), ..Default::default() }; 3],
        };
        let dipole = DipoleParams { sigma_s_prime: 1.0, sigma_a: 0.01, eta: 1.3 };
        let reference = Profile {
            unit: DistanceUnit::Mm,
            channels: vec![ChannelProfile { dipole: Some(dipole), ..Default::default() }; 3],
        };
        assert!(run(flat(0.5), flat(0.5)).iter().all(|&e| e < 1e-20));
        let e = run(flat(0.0), reference);
        // The integral of Rd^2 over [0, R] divided by R, by a finer independent sum.
        let truth: f64 = (0..200_000).map(|k| dipole.rd((k as f64 + 0.5) / 100_000.0).powi(2)).sum::<f64>() / 200_000.0;
        assert!((e[0] - truth).abs() / truth < 1e-3, "{} vs {truth}", e[0]);
    }
}
