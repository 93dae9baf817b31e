//! `profile_to_mm`: express a profile in millimetres, given how many mm one of its distance
//! units is. A single-image estimate is in object widths; a renderer, an export or another
//! capture needs mm, and the size is the user's to give (Section 4, "Size of the object").

use bssrdf_api::node::Outputs;
use bssrdf_api::{DistanceUnit, Node, NodeError, ParamSpec, Params, PortSpec, Profile, RunContext, Value, ValueType};

use super::scale_profile::{check_finite, positive_number};

pub struct ProfileToMm;

/// The width a single-image profile is sized for when none is given: a hand-held object.
const ASSUMED_WIDTH_MM: f64 = 50.0;

/// `Some(mm per unit)`, or `None` for 0: not known.
fn decode(params: &Params) -> Result<Option<f64>, NodeError> {
    match params.values.get("mm_per_unit").cloned().map(|v| v.into_rust::<f64>()) {
        Some(Ok(0.0)) => Ok(None),
        _ => positive_number(params, "mm_per_unit").map(Some),
    }
}

impl Node for ProfileToMm {
    fn kind(&self) -> &'static str {
        "profile_to_mm"
    }

    fn doc(&self) -> &'static str {
        "Expresses a diffusion profile in millimetres: one distance unit of the input (an object width, or \
         a millimetre) is `mm_per_unit` mm, and the profile is scaled by Eq. 11 with s = mm_per_unit, \
         R'(r) = R(r/s) / s^2, in every representation it carries (raw bins, smoothed curve, dipole). \
         For a single-image estimate (distances in object widths) give the object's width in mm; for a \
         profile already in mm the default 1 leaves it unchanged and any other value rescales it as if \
         the material were that much more translucent. With mm_per_unit 0 (not known) a profile in object \
         widths is sized for an object 50 mm wide and a warning says so: no photograph gives the object's size. \
         The `mm_per_unit` output is the factor used, for exports that state the size they assume."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(2, &[crate::optics::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("profile", ValueType::Profile, "a profile in object widths or mm")]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::output("profile", ValueType::Profile, "the profile with distances in mm"),
            PortSpec::output(
                "mm_per_unit",
                ValueType::Scalar,
                "the millimetres per input unit used: for a single-image profile, the object width it assumes",
            ),
        ]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::float(
            "mm_per_unit",
            1.0,
            "millimetres per distance unit of the input profile, > 0: the object's width in mm for a single-image \
             profile; 0 = not known (an object 50 mm wide is assumed, with a warning)",
        )]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let given = decode(ctx.params)?;
        let profile: &Profile = ctx.input("profile")?;
        check_finite(profile, "profile")?;
        let s = match given {
            Some(s) => s,
            None if profile.unit == DistanceUnit::ObjectWidth => {
                ctx.warn(format!(
                    "the object's width is not known: the profile and every export are sized for an object \
                     {ASSUMED_WIDTH_MM} mm wide; set mm_per_unit to the object's real width in mm"
                ));
                ASSUMED_WIDTH_MM
            }
            None => 1.0,
        };
        let mut out = profile.scaled(s);
        out.unit = DistanceUnit::Mm;
        Ok(Outputs::from([
            ("profile".to_string(), Value::Profile(out)),
            ("mm_per_unit".to_string(), Value::Scalar(bssrdf_api::Scalar(s))),
        ]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::test_util::{float, run};
    use crate::optics::material;
    use bssrdf_api::ChannelProfile;

    fn in_mm(profile: Profile, mm_per_unit: f64) -> Result<Profile, NodeError> {
        let out =
            run(&ProfileToMm, &[("mm_per_unit", float(mm_per_unit))], vec![("profile", Value::Profile(profile))])?;
        match &out["profile"] {
            Value::Profile(p) => Ok(p.clone()),
            v => panic!("unexpected {:?}", v.value_type()),
        }
    }

    fn potato(unit: DistanceUnit) -> Profile {
        let channels = material("potato")
            .unwrap()
            .dipoles(1.3)
            .iter()
            .map(|d| ChannelProfile { dipole: Some(*d), ..Default::default() })
            .collect();
        Profile { unit, channels }
    }

    #[test]
    fn object_widths_become_millimetres_by_eq_11() {
        let widths = potato(DistanceUnit::ObjectWidth);
        let mm = in_mm(widths.clone(), 25.0).unwrap();
        assert_eq!(mm.unit, DistanceUnit::Mm);
        for (a, b) in widths.channels.iter().zip(&mm.channels) {
            for r in [0.0, 0.01, 0.1, 0.4] {
                let want = a.eval(r) / 625.0;
                assert!((b.eval(25.0 * r) - want).abs() <= 1e-12 * want.abs().max(1e-300), "r {r}");
            }
        }
    }

    #[test]
    fn a_profile_in_mm_is_unchanged_by_the_default() {
        let mm = potato(DistanceUnit::Mm);
        assert_eq!(in_mm(mm.clone(), 1.0).unwrap(), mm);
    }

    /// The node's outputs and warnings for `profile` at `mm_per_unit`.
    fn sized(profile: &Profile, mm_per_unit: f64) -> (Outputs, Vec<String>) {
        crate::fit::test_util::run_warned(
            &ProfileToMm,
            &[("mm_per_unit", float(mm_per_unit))],
            vec![("profile", Value::Profile(profile.clone()))],
        )
        .unwrap()
    }

    #[test]
    fn an_unknown_width_is_assumed_with_a_warning_and_a_given_one_is_not() {
        let widths = potato(DistanceUnit::ObjectWidth);
        let (out, warnings) = sized(&widths, 0.0);
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].contains("50 mm") && warnings[0].contains("mm_per_unit"), "{warnings:?}");
        assert_eq!(out["mm_per_unit"], Value::Scalar(bssrdf_api::Scalar(ASSUMED_WIDTH_MM)));
        assert_eq!(out["profile"], Value::Profile(in_mm(widths.clone(), ASSUMED_WIDTH_MM).unwrap()));
        let (out, warnings) = sized(&widths, 24.0);
        assert!(warnings.is_empty(), "{warnings:?}");
        assert_eq!(out["mm_per_unit"], Value::Scalar(bssrdf_api::Scalar(24.0)));
        // A profile already in mm is left as it is by 0, without a warning.
        let mm = potato(DistanceUnit::Mm);
        let (out, warnings) = sized(&mm, 0.0);
        assert!(warnings.is_empty() && out["profile"] == Value::Profile(mm));
    }

    #[test]
    fn bad_sizes_and_profiles_are_clear_errors() {
        let e = ProfileToMm.check_params(&crate::fit::test_util::params(&ProfileToMm, &[("mm_per_unit", float(-1.0))]));
        assert!(e.unwrap_err().message.contains("mm_per_unit"));
        let mut bad = potato(DistanceUnit::ObjectWidth);
        bad.channels[1].dipole.as_mut().unwrap().sigma_a = f64::NAN;
        let e = in_mm(bad, 2.0).unwrap_err();
        assert!(e.message.contains("profile") && e.message.contains("channel 1"), "{e}");
    }
}
