//! `known_light`: one distant light of known direction and colour, for controlled captures.

use bssrdf_api::node::Outputs;
use bssrdf_api::{Light, LightSet, Node, NodeError, ParamSpec, Params, PortSpec, RunContext, Value, ValueType};
use serde::Deserialize;

pub struct KnownLight;

#[derive(Deserialize)]
struct P {
    direction: Vec<f64>,
    intensity: f64,
    color: Vec<f64>,
}

fn decode(params: &Params) -> Result<Light, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    let direction = super::vec3_param("direction", &p.direction)?;
    let color = super::vec3_param("color", &p.color)?;
    let norm = direction.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > 0.0) {
        return Err(NodeError::param("direction", "must be a non-zero finite vector towards the light"));
    }
    if !(p.intensity.is_finite() && p.intensity >= 0.0) {
        return Err(NodeError::param("intensity", format!("must be a finite number >= 0, got {}", p.intensity)));
    }
    if !color.iter().all(|c| c.is_finite() && *c >= 0.0) {
        return Err(NodeError::param("color", "every component must be a finite number >= 0"));
    }
    Ok(Light { direction: direction.map(|v| v / norm), intensity: color.map(|c| c * p.intensity) })
}

impl Node for KnownLight {
    fn kind(&self) -> &'static str {
        "known_light"
    }

    fn doc(&self) -> &'static str {
        "A light set of one distant light: the unit vector from the object towards the light (the \
         `direction` parameter, normalised) and an RGB irradiance `intensity * color` delivered to a surface \
         facing it. For controlled captures, where the light is known; a distant light casts parallel rays \
         and no shadows inside the orthographic view."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::pairs::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("lights", ValueType::LightSet, "the one light")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::vec3("direction", [0.0, 0.0, 1.0], "direction from the object towards the light (normalised)"),
            ParamSpec::float("intensity", 1.0, "irradiance on a surface facing the light"),
            ParamSpec::vec3("color", [1.0, 1.0, 1.0], "RGB colour, multiplied by the intensity"),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let light = decode(ctx.params)?;
        Ok(Outputs::from([("lights".to_string(), Value::LightSet(LightSet { lights: vec![light] }))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::testing::{num, params, run, vec3};

    #[test]
    fn direction_is_normalised_and_colour_scales_intensity() {
        let out = run(
            &KnownLight,
            &[("direction", vec3([0.0, 3.0, 4.0])), ("intensity", num(2.0)), ("color", vec3([1.0, 0.5, 0.25]))],
            vec![],
        )
        .unwrap();
        let Value::LightSet(set) = &out["lights"] else { panic!("not a light set") };
        assert_eq!(set.lights.len(), 1);
        let l = &set.lights[0];
        assert!((l.direction[1] - 0.6).abs() < 1e-15 && (l.direction[2] - 0.8).abs() < 1e-15);
        assert_eq!(l.intensity, [2.0, 1.0, 0.5]);
        let default = run(&KnownLight, &[], vec![]).unwrap();
        let Value::LightSet(set) = &default["lights"] else { panic!() };
        assert_eq!(set.lights[0], Light { direction: [0.0, 0.0, 1.0], intensity: [1.0; 3] });
    }

    #[test]
    fn a_zero_direction_or_negative_intensity_is_refused() {
        let e = KnownLight.check_params(&params(&KnownLight, &[("direction", vec3([0.0; 3]))])).unwrap_err();
        assert!(e.message.contains("parameter `direction`"), "{e}");
        let e = KnownLight.check_params(&params(&KnownLight, &[("intensity", num(-1.0))])).unwrap_err();
        assert!(e.message.contains("parameter `intensity`"), "{e}");
        let e = KnownLight.check_params(&params(&KnownLight, &[("color", vec3([1.0, f64::NAN, 1.0]))]));
        assert!(e.unwrap_err().message.contains("parameter `color`"));
    }
}
