//! `irradiance_maps`: the front and back irradiance maps E and E_b of Eq. 2 for distant
//! lights, with the Fresnel transmittance on entry, and the exit transmittance of Eq. 1.

/// This kind's version, with that of the shared code it runs; other kinds that call its
/// functions compose it into theirs.
pub const VERSION: u32 = bssrdf_api::compose_version(1, &[crate::optics::VERSION, crate::pairs::VERSION]);

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Grid, Irradiance, LightSet, Node, NodeError, ParamSpec, Params, PortSpec, RunContext, Scalar, Surface, Value,
    ValueType,
};
use serde::Deserialize;

use crate::optics::fresnel_transmittance;
use crate::pairs::check_surface;

pub struct IrradianceMaps;

#[derive(Deserialize)]
struct P {
    eta: f64,
}

/// Check an index of refraction from a parameter or an input.
pub(crate) use crate::optics::check_eta;

fn decode(params: &Params) -> Result<f64, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    check_eta(p.eta, "eta", false)
}

/// The eta to use: the optional `eta` input wins over the parameter.
pub(crate) fn resolve_eta(ctx: &RunContext, param: f64) -> Result<f64, NodeError> {
    match ctx.optional_input::<Scalar>("eta")? {
        Some(s) => check_eta(s.0, "eta", true),
        None => Ok(param),
    }
}

/// A distant light as (unit direction towards it, RGB intensity).
pub(crate) type DirectedLight = ([f64; 3], [f64; 3]);

/// Unit light directions, or an error naming the light.
pub(crate) fn light_directions(lights: &LightSet, port: &str) -> Result<Vec<DirectedLight>, NodeError> {
    let mut out = Vec::with_capacity(lights.lights.len());
    for (k, l) in lights.lights.iter().enumerate() {
        let n = l.direction.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(n.is_finite() && n > 0.0) {
            return Err(NodeError::input(port, format!("light {k} has no direction (zero or not finite)")));
        }
        if !l.intensity.iter().all(|v| v.is_finite()) {
            return Err(NodeError::input(port, format!("light {k} has a non-finite intensity")));
        }
        out.push(([l.direction[0] / n, l.direction[1] / n, l.direction[2] / n], l.intensity));
    }
    Ok(out)
}

/// E = sum_l I_l Ft(eta, n.l) max(0, n.l) for one normal.
fn irradiance_at(n: [f32; 3], lights: &[DirectedLight], eta: f64) -> [f32; 3] {
    let mut e = [0f64; 3];
    for (d, intensity) in lights {
        let cos = n[0] as f64 * d[0] + n[1] as f64 * d[1] + n[2] as f64 * d[2];
        if cos > 0.0 {
            let f = fresnel_transmittance(eta, cos) * cos;
            for c in 0..3 {
                e[c] += intensity[c] * f;
            }
        }
    }
    [e[0] as f32, e[1] as f32, e[2] as f32]
}

/// The irradiance maps of a checked surface under checked lights.
pub(crate) fn compute(surface: &Surface, lights: &[DirectedLight], eta: f64) -> Irradiance {
    let (w, h) = (surface.width(), surface.height());
    let mut front = Grid::filled(w, h, [0f32; 3]);
    let mut back = Grid::filled(w, h, [0f32; 3]);
    let mut exit = Grid::filled(w, h, 0f32);
    for p in (0..w * h).filter(|&p| surface.mask.data[p]) {
        front.data[p] = irradiance_at(surface.front_normals.data[p], lights, eta);
        back.data[p] = irradiance_at(surface.back_normals.data[p], lights, eta);
        exit.data[p] = fresnel_transmittance(eta, surface.front_normals.data[p][2] as f64) as f32;
    }
    Irradiance { eta, front, back, exit_transmittance: exit }
}

impl Node for IrradianceMaps {
    fn kind(&self) -> &'static str {
        "irradiance_maps"
    }

    fn doc(&self) -> &'static str {
        "Builds the front and back irradiance maps E and E_b of Eq. 2 for distant lights: per RGB channel, \
         E_j = sum over lights of I_l Ft(eta, n_j . l) max(0, n_j . l), with n_j the front normal for E and the \
         back normal (by default the front mirrored through z = 0) for E_b, so the Fresnel transmittance on \
         entry is included. Also stores the exit transmittance Ft(eta, n_i . c) of each pixel for the \
         orthographic view c = (0, 0, 1). Lights are distant and unshadowed; every value is zero off the \
         object's mask. The optional `eta` input wins over the parameter."
    }

    fn version(&self) -> u32 {
        VERSION
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("surface", ValueType::Surface, "the object's front and back geometry"),
            PortSpec::input("lights", ValueType::LightSet, "distant lights: directions towards the light, RGB"),
            PortSpec::optional("eta", ValueType::Scalar, "relative index of refraction; overrides the parameter"),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("irradiance", ValueType::Irradiance, "E, E_b per channel and the exit Ft")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::float("eta", 1.3, "relative index of refraction of the material (the paper uses 1.3)")]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let eta = resolve_eta(ctx, decode(ctx.params)?)?;
        let surface: &Surface = ctx.input("surface")?;
        check_surface(surface, "surface")?;
        let lights = light_directions(ctx.input("lights")?, "lights")?;
        Ok(Outputs::from([("irradiance".to_string(), Value::Irradiance(compute(surface, &lights, eta)))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::testing::{key_light, num, run, sphere};
    use bssrdf_api::{Light, LightSet};

    fn irradiance(out: &Outputs) -> &Irradiance {
        match &out["irradiance"] {
            Value::Irradiance(i) => i,
            v => panic!("unexpected {:?}", v.value_type()),
        }
    }

    #[test]
    fn a_normal_facing_the_light_receives_ft_times_intensity() {
        let s = sphere(41, 0.5, 10.0);
        let lights = LightSet { lights: vec![Light { direction: [0.0, 0.0, 2.0], intensity: [1.0, 0.5, 0.25] }] };
        let out = run(&IrradianceMaps, &[], vec![("surface", s.clone().into()), ("lights", lights.into())]).unwrap();
        let irr = irradiance(&out);
        let centre = 20 * 41 + 20;
        let n = s.front_normals.data[centre];
        let cos = n[2] as f64;
        let ft = fresnel_transmittance(1.3, cos);
        for c in 0..3 {
            let want = [1.0, 0.5, 0.25][c] * ft * cos;
            assert!((irr.front.data[centre][c] as f64 - want).abs() < 1e-6);
        }
        // The mirrored back faces away from a light in front.
        assert_eq!(irr.back.data[centre], [0.0; 3]);
        assert!((irr.exit_transmittance.data[centre] as f64 - ft).abs() < 1e-6);
        assert!((ft - (1.0 - (0.3f64 / 2.3).powi(2))).abs() < 1e-4);
        // Off the mask everything is zero.
        assert_eq!(irr.front.data[0], [0.0; 3]);
        assert_eq!(irr.exit_transmittance.data[0], 0.0);
    }

    #[test]
    fn back_map_uses_the_mirrored_normal_and_lights_add_up() {
        let s = sphere(31, 0.5, 7.0);
        let back_light = Light { direction: [0.0, 0.0, -1.0], intensity: [1.0; 3] };
        let key = key_light().lights[0].clone();
        let both = LightSet { lights: vec![back_light.clone(), key.clone()] };
        let run_with = |l: LightSet| {
            irradiance(&run(&IrradianceMaps, &[], vec![("surface", s.clone().into()), ("lights", l.into())]).unwrap())
                .clone()
        };
        let a = run_with(LightSet { lights: vec![back_light] });
        let b = run_with(LightSet { lights: vec![key] });
        let ab = run_with(both);
        for p in 0..s.mask.len() {
            for c in 0..3 {
                assert!((ab.front.data[p][c] - a.front.data[p][c] - b.front.data[p][c]).abs() < 1e-6);
                assert!((ab.back.data[p][c] - a.back.data[p][c] - b.back.data[p][c]).abs() < 1e-6);
            }
            if s.mask.data[p] {
                // A light straight behind lights the back as a frontal light lights the front.
                let n = s.front_normals.data[p];
                let cos = n[2] as f64;
                let want = fresnel_transmittance(1.3, cos) * cos;
                assert!((a.back.data[p][0] as f64 - want).abs() < 1e-6);
                assert_eq!(a.front.data[p][0], 0.0);
            }
        }
    }

    #[test]
    fn eta_input_wins_and_bad_values_are_named() {
        let s = sphere(11, 1.0, 4.0);
        let inputs = |eta: f64| {
            vec![("surface", s.clone().into()), ("lights", key_light().into()), ("eta", Value::Scalar(Scalar(eta)))]
        };
        let out = run(&IrradianceMaps, &[("eta", num(1.5))], inputs(1.0)).unwrap();
        let irr = irradiance(&out);
        assert_eq!(irr.eta, 1.0);
        assert!(irr.exit_transmittance.data.iter().zip(&s.mask.data).all(|(t, m)| !m || *t == 1.0));
        let e = run(&IrradianceMaps, &[], inputs(-1.0)).unwrap_err();
        assert!(e.message.contains("input `eta`"), "{e}");
        let e = IrradianceMaps.check_params(&crate::pairs::testing::params(&IrradianceMaps, &[("eta", num(0.0))]));
        assert!(e.unwrap_err().message.contains("parameter `eta`"));
        let dark = LightSet { lights: vec![Light { direction: [0.0; 3], intensity: [1.0; 3] }] };
        let e = run(&IrradianceMaps, &[], vec![("surface", s.clone().into()), ("lights", dark.into())]).unwrap_err();
        assert!(e.message.contains("lights") && e.message.contains("light 0"), "{e}");
    }
}
