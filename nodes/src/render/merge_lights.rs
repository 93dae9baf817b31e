//! `merge_lights`: one light set from two, so a graph can light an object with several
//! known lights (chain the node for more than two).

use bssrdf_api::node::Outputs;
use bssrdf_api::{LightSet, Node, NodeError, ParamSpec, Params, PortSpec, RunContext, Value, ValueType};

pub struct MergeLights;

impl Node for MergeLights {
    fn kind(&self) -> &'static str {
        "merge_lights"
    }

    fn doc(&self) -> &'static str {
        "The lights of `a` followed by those of `b`, as one light set: several distant lights at once, for \
         rendering and for the irradiance maps (which sum over the set). Chain it for more than two."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::pairs::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("a", ValueType::LightSet, "the first lights"),
            PortSpec::input("b", ValueType::LightSet, "the lights added to them"),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("lights", ValueType::LightSet, "the lights of a, then those of b")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![]
    }

    fn check_params(&self, _: &Params) -> Result<(), NodeError> {
        Ok(())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let a: &LightSet = ctx.input("a")?;
        let b: &LightSet = ctx.input("b")?;
        let lights = a.lights.iter().chain(&b.lights).cloned().collect();
        Ok(Outputs::from([("lights".to_string(), Value::LightSet(LightSet { lights }))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::testing::run;
    use bssrdf_api::Light;

    #[test]
    fn the_lights_of_both_sets_in_order() {
        let l = |z: f64, i: f64| Light { direction: [0.0, (1.0 - z * z).sqrt(), z], intensity: [i; 3] };
        let a = LightSet { lights: vec![l(1.0, 1.0)] };
        let b = LightSet { lights: vec![l(0.6, 2.0), l(0.8, 3.0)] };
        let out = run(&MergeLights, &[], vec![("a", Value::LightSet(a)), ("b", Value::LightSet(b))]).unwrap();
        let Value::LightSet(set) = &out["lights"] else { panic!("not a light set") };
        assert_eq!(set.lights, vec![l(1.0, 1.0), l(0.6, 2.0), l(0.8, 3.0)]);
    }
}
