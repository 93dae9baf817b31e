//! `scale_profile`: change the apparent size of a material (Section 4, "Size of the
//! object", Eq. 11): R'(r) = R(r / s) / s^2.

use bssrdf_api::node::Outputs;
use bssrdf_api::{Node, NodeError, ParamSpec, Params, PortSpec, Profile, RunContext, Value, ValueType};

use super::channel_name;

pub struct ScaleProfile;

fn decode(params: &Params) -> Result<f64, NodeError> {
    positive_number(params, "factor")
}

/// The parameter `name`, which must be a finite number > 0: a scale of distances.
pub(crate) fn positive_number(params: &Params, name: &str) -> Result<f64, NodeError> {
    let value = params.values.get(name).cloned().ok_or_else(|| NodeError::param(name, "is missing"))?;
    let x: f64 = value.into_rust().map_err(|e| NodeError::param(name, format!("must be a number: {e}")))?;
    if !(x.is_finite() && x > 0.0) {
        return Err(NodeError::param(name, format!("must be a finite number > 0, got {x}")));
    }
    Ok(x)
}

impl Node for ScaleProfile {
    fn kind(&self) -> &'static str {
        "scale_profile"
    }

    fn doc(&self) -> &'static str {
        "Scales a diffusion profile by a factor s as in Eq. 11 of the paper, R'(r) = R(r/s) / s^2, in every \
         representation it carries: the raw basis expansion (basis radius times s, weights over s^2), the \
         smoothed Hermite curve (knots times s, values over s^2, slopes over s^3) and the dipole \
         (coefficients over s). s > 1 makes the material look more translucent, as if the object were \
         smaller; the total diffuse reflectance, the integral of R(r) 2 pi r dr, is unchanged. Distances keep \
         the profile's unit, so use this to move a profile estimated in object widths to another size."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::optics::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("profile", ValueType::Profile, "the diffusion profile to scale")]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("profile", ValueType::Profile, "the scaled profile, R(r / s) / s^2")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::float("factor", 1.0, "scale factor s > 0 of Eq. 11; distances are multiplied by s")]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let s = decode(ctx.params)?;
        let profile: &Profile = ctx.input("profile")?;
        check_finite(profile, "profile")?;
        Ok(Outputs::from([("profile".to_string(), Value::Profile(profile.scaled(s)))]))
    }
}

/// A profile with NaN or infinite numbers is an error on `port`: scaling would spread them.
pub(crate) fn check_finite(profile: &Profile, port: &str) -> Result<(), NodeError> {
    {
        for (c, ch) in profile.channels.iter().enumerate() {
            let finite = ch.raw.as_ref().is_none_or(|(b, w)| b.radius.is_finite() && w.iter().all(|x| x.is_finite()))
                && ch
                    .smooth
                    .as_ref()
                    .is_none_or(|h| h.knots.iter().chain(&h.values).chain(&h.slopes).all(|x| x.is_finite()))
                && ch.dipole.is_none_or(|d| d.sigma_s_prime.is_finite() && d.sigma_a.is_finite());
            if !finite {
                return Err(NodeError::input(
                    port,
                    format!("channel {} holds NaN or infinite numbers; fix the node that produced it", channel_name(c)),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::test_util::{float, run};
    use crate::optics::material;
    use bssrdf_api::{Basis, BasisKind, ChannelProfile, DistanceUnit, HermiteCurve};

    fn sample_profile() -> Profile {
        let dipoles = material("potato").unwrap().dipoles(1.3);
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 20, radius: 12.0 };
        let channels = dipoles
            .iter()
            .map(|d| {
                let weights: Vec<f64> = (0..basis.count).map(|h| d.rd(basis.bin_center(h))).collect();
                let n = 16;
                let knots: Vec<f64> = (0..n).map(|k| k as f64 * basis.radius / (n - 1) as f64).collect();
                let values = knots.iter().map(|&r| d.rd(r)).collect();
                let slopes = knots.iter().map(|&r| (d.rd(r + 1e-5) - d.rd((r - 1e-5).max(0.0))) / 2e-5).collect();
                ChannelProfile {
                    raw: Some((basis, weights)),
                    smooth: Some(HermiteCurve { knots, values, slopes }),
                    dipole: Some(*d),
                }
            })
            .collect();
        Profile { unit: DistanceUnit::Mm, channels }
    }

    fn scaled(profile: &Profile, s: f64) -> Profile {
        let out =
            run(&ScaleProfile, &[("factor", float(s))], vec![("profile", Value::Profile(profile.clone()))]).unwrap();
        match &out["profile"] {
            Value::Profile(p) => p.clone(),
            v => panic!("unexpected {:?}", v.value_type()),
        }
    }

    /// The three representations of a channel, evaluated one at a time.
    fn representations(ch: &ChannelProfile) -> [ChannelProfile; 3] {
        [
            ChannelProfile { raw: ch.raw.clone(), ..Default::default() },
            ChannelProfile { smooth: ch.smooth.clone(), ..Default::default() },
            ChannelProfile { dipole: ch.dipole, ..Default::default() },
        ]
    }

    /// Midpoint rule for the integral of R(r) 2 pi r dr over [0, r_max].
    fn total_reflectance(ch: &ChannelProfile, r_max: f64) -> f64 {
        let n = 200_000;
        let dr = r_max / n as f64;
        (0..n).map(|i| (i as f64 + 0.5) * dr).map(|r| ch.eval(r) * 2.0 * std::f64::consts::PI * r * dr).sum()
    }

    #[test]
    fn scaled_profile_satisfies_eq_11_pointwise_in_every_representation() {
        let profile = sample_profile();
        for s in [0.37, 1.0, 2.5] {
            let out = scaled(&profile, s);
            assert_eq!(out.unit, profile.unit);
            for (ch, ch2) in profile.channels.iter().zip(&out.channels) {
                for (a, b) in representations(ch).iter().zip(representations(ch2).iter()) {
                    for i in 0..500 {
                        // Points strictly inside bins and segments: the piecewise-constant bin edges
                        // move with s and a point exactly on an edge is ill-posed.
                        let r = (i as f64 + 0.31) * 14.0 * s / 500.0;
                        let expected = a.eval(r / s) / (s * s);
                        let got = b.eval(r);
                        assert!(
                            (got - expected).abs() <= 1e-12 * expected.abs().max(1e-6),
                            "s {s}, r {r}: {got} vs {expected}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn total_diffuse_reflectance_is_size_invariant() {
        let profile = sample_profile();
        for s in [0.5, 3.0] {
            let out = scaled(&profile, s);
            for (ch, ch2) in profile.channels.iter().zip(&out.channels) {
                for (a, b) in representations(ch).iter().zip(representations(ch2).iter()) {
                    // The dipole has infinite support; 300 mm times s holds all but e^-100 of it.
                    let r_max = if a.dipole.is_some() { 300.0 } else { a.support() };
                    let before = total_reflectance(a, r_max);
                    let after = total_reflectance(b, r_max * s);
                    assert!(before > 0.0);
                    assert!((after - before).abs() <= 1e-6 * before, "s {s}: {after} vs {before}");
                }
            }
        }
    }

    #[test]
    fn bad_factor_and_bad_profile_are_clear_errors() {
        for bad in [0.0, -2.0, f64::NAN, f64::INFINITY] {
            let params = crate::fit::test_util::params(&ScaleProfile, &[("factor", float(bad))]);
            let e = ScaleProfile.check_params(&params).unwrap_err();
            assert!(e.message.contains("factor"), "{e}");
        }
        let mut profile = sample_profile();
        profile.channels[1].raw.as_mut().unwrap().1[3] = f64::NAN;
        let e = run(&ScaleProfile, &[], vec![("profile", Value::Profile(profile))]).unwrap_err();
        assert!(e.message.contains("channel 1"), "{e}");
        let e = run(&ScaleProfile, &[], vec![]).unwrap_err();
        assert!(e.message.contains("profile"), "{e}");
    }
}
