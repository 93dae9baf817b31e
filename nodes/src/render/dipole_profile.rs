//! `dipole_profile`: the classical dipole of Jensen et al. 2001 as a profile, from a measured
//! material or from coefficients.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    ChannelProfile, DipoleParams, DistanceUnit, Node, NodeError, ParamSpec, Params, PortSpec, Profile, RunContext,
    Value, ValueType,
};
use serde::Deserialize;

use crate::assemble::irradiance_maps::resolve_eta;
use crate::optics::{material, MATERIALS};

pub struct DipoleProfile;

#[derive(Deserialize)]
struct P {
    material: String,
    sigma_s_prime: Vec<f64>,
    sigma_a: Vec<f64>,
    eta: f64,
    unit: String,
}

struct Spec {
    sigma_s_prime: [f64; 3],
    sigma_a: [f64; 3],
    eta: f64,
    unit: DistanceUnit,
}

fn known_names() -> String {
    MATERIALS.iter().map(|m| m.name).collect::<Vec<_>>().join(", ")
}

fn decode(params: &Params) -> Result<Spec, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    let sigma_s_prime = super::vec3_param("sigma_s_prime", &p.sigma_s_prime)?;
    let sigma_a = super::vec3_param("sigma_a", &p.sigma_a)?;
    let unit = match p.unit.as_str() {
        "mm" => DistanceUnit::Mm,
        "object_width" => DistanceUnit::ObjectWidth,
        other => {
            return Err(NodeError::param("unit", format!("unknown unit {other:?}; use \"mm\" or \"object_width\"")))
        }
    };
    let eta = crate::optics::check_eta(p.eta, "eta", false)?;
    let (sigma_s_prime, sigma_a) = if p.material.is_empty() {
        (sigma_s_prime, sigma_a)
    } else {
        let Some(m) = material(&p.material) else {
            return Err(NodeError::param(
                "material",
                format!("unknown material {:?}; known: {} (or \"\" for the coefficients)", p.material, known_names()),
            ));
        };
        if unit != DistanceUnit::Mm {
            return Err(NodeError::param(
                "unit",
                "measured materials are given per mm; use \"mm\", or give sigma_s_prime and sigma_a per object width",
            ));
        }
        (m.sigma_s_prime, m.sigma_a)
    };
    if !sigma_s_prime.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(NodeError::param("sigma_s_prime", "every channel must be a finite number > 0"));
    }
    if !sigma_a.iter().all(|s| s.is_finite() && *s >= 0.0) {
        return Err(NodeError::param("sigma_a", "every channel must be a finite number >= 0"));
    }
    Ok(Spec { sigma_s_prime, sigma_a, eta, unit })
}

impl Node for DipoleProfile {
    fn kind(&self) -> &'static str {
        "dipole_profile"
    }

    fn doc(&self) -> &'static str {
        "The classical dipole diffusion profile Rd(r) of Jensen et al. 2001 per RGB channel, from a measured \
         material of their table (sigma_s' and sigma_a in 1/mm) or from the coefficients given, in 1/unit. \
         Assumes a semi-infinite, optically thick, homogeneous medium with the diffuse Fresnel fit for \
         relative index eta (the optional `eta` input wins over the parameter). Feed it to `render` to make \
         exact inputs for the estimator."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(
            1,
            &[crate::optics::VERSION, crate::pairs::VERSION, crate::assemble::irradiance_maps::VERSION],
        )
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::optional("eta", ValueType::Scalar, "relative index of refraction; overrides the parameter")]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::output("profile", ValueType::Profile, "a profile with a dipole in every channel"),
            PortSpec::output("eta", ValueType::Scalar, "the relative index of refraction used"),
            PortSpec::output(
                "record",
                ValueType::Record,
                "the coefficients as case.json fields (sigma_s_prime_per_mm, sigma_a_per_mm, reduced_albedo, ...)",
            ),
        ]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::string(
                "material",
                "",
                "a measured material by lower-case name, or \"\" to use the coefficients",
            ),
            ParamSpec::vec3("sigma_s_prime", [1.0, 1.0, 1.0], "reduced scattering coefficient per channel, 1/unit"),
            ParamSpec::vec3("sigma_a", [0.01, 0.01, 0.01], "absorption coefficient per channel, 1/unit"),
            ParamSpec::float("eta", 1.3, "relative index of refraction"),
            ParamSpec::choice("unit", &["mm", "object_width"], "mm", "the distance unit of the coefficients"),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let spec = decode(ctx.params)?;
        let eta = crate::optics::check_eta(resolve_eta(ctx, spec.eta)?, "eta", true)?;
        let channels = (0..3)
            .map(|c| ChannelProfile {
                dipole: Some(DipoleParams { sigma_s_prime: spec.sigma_s_prime[c], sigma_a: spec.sigma_a[c], eta }),
                ..Default::default()
            })
            .collect();
        let unit = spec.unit.as_str();
        let reduced_extinction: Vec<f64> = (0..3).map(|c| spec.sigma_s_prime[c] + spec.sigma_a[c]).collect();
        let record = serde_json::json!({
            "material": ctx.params.get("material").and_then(|v| match v { ron::Value::String(s) => Some(s.clone()), _ => None }).unwrap_or_default(),
            "distance_unit": unit,
            "sigma_s_prime_per_mm": spec.sigma_s_prime,
            "sigma_a_per_mm": spec.sigma_a,
            "reduced_extinction_per_mm": reduced_extinction,
            "reduced_albedo": (0..3).map(|c| spec.sigma_s_prime[c] / reduced_extinction[c]).collect::<Vec<_>>(),
            "eta": eta,
        });
        Ok(Outputs::from([
            ("profile".to_string(), Value::Profile(Profile { unit: spec.unit, channels })),
            ("eta".to_string(), Value::Scalar(bssrdf_api::Scalar(eta))),
            ("record".to_string(), Value::Record(bssrdf_api::Record(record))),
        ]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::testing::{num, params, run, string, vec3};
    use bssrdf_api::Scalar;

    fn profile(overrides: &[(&str, ron::Value)], eta: Option<f64>) -> Result<Profile, NodeError> {
        let inputs = eta.map(|e| vec![("eta", Value::Scalar(Scalar(e)))]).unwrap_or_default();
        let out = run(&DipoleProfile, overrides, inputs)?;
        match &out["profile"] {
            Value::Profile(p) => Ok(p.clone()),
            v => panic!("unexpected {:?}", v.value_type()),
        }
    }

    #[test]
    fn a_material_gives_its_measured_coefficients() {
        let p = profile(&[("material", string("potato"))], None).unwrap();
        assert_eq!(p.unit, DistanceUnit::Mm);
        let want = material("potato").unwrap().dipoles(1.3);
        for (ch, want) in p.channels.iter().zip(want) {
            assert_eq!(ch.dipole, Some(want));
            assert!(ch.raw.is_none() && ch.smooth.is_none());
            assert_eq!(ch.eval(0.5), want.rd(0.5));
        }
    }

    #[test]
    fn coefficients_units_and_the_eta_input_are_used() {
        let p = profile(
            &[
                ("sigma_s_prime", vec3([2.0, 3.0, 4.0])),
                ("sigma_a", vec3([0.1, 0.2, 0.3])),
                ("unit", string("object_width")),
            ],
            Some(1.4),
        )
        .unwrap();
        assert_eq!(p.unit, DistanceUnit::ObjectWidth);
        assert_eq!(p.channels[2].dipole, Some(DipoleParams { sigma_s_prime: 4.0, sigma_a: 0.3, eta: 1.4 }));
    }

    #[test]
    fn unknown_materials_list_the_known_ones() {
        let e = DipoleProfile.check_params(&params(&DipoleProfile, &[("material", string("jelly"))])).unwrap_err();
        assert!(
            e.message.contains("parameter `material`") && e.message.contains("marble") && e.message.contains("skin2"),
            "{e}"
        );
        let e = DipoleProfile
            .check_params(&params(&DipoleProfile, &[("material", string("apple")), ("unit", string("object_width"))]))
            .unwrap_err();
        assert!(e.message.contains("parameter `unit`"), "{e}");
        let e = DipoleProfile.check_params(&params(&DipoleProfile, &[("sigma_s_prime", vec3([1.0, 0.0, 1.0]))]));
        assert!(e.unwrap_err().message.contains("sigma_s_prime"));
        let e = DipoleProfile.check_params(&params(&DipoleProfile, &[("eta", num(0.5))])).unwrap_err();
        assert!(e.message.contains("parameter `eta`"), "{e}");
        assert!(profile(&[], Some(f64::NAN)).unwrap_err().message.contains("input `eta`"));
    }
}
