//! `save_lights`: a light set as `light.json`, `{"lights": [{"direction": [x, y, z], "intensity": ..}]}`.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    luminance, Files, LightSet, Node, NodeError, OutputFile, ParamSpec, Params, PortSpec, RunContext, Value, ValueType,
};
use serde::Deserialize;

pub struct SaveLights;

#[derive(Deserialize)]
struct P {
    file: String,
}

impl Node for SaveLights {
    fn kind(&self) -> &'static str {
        "save_lights"
    }
    fn doc(&self) -> &'static str {
        "Save a light set as JSON: per light the unit direction from the object towards the light in the \
         capture frame (x right, y up, z towards the camera), its scalar intensity (the luminance of its RGB \
         irradiance) and the RGB irradiance itself."
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("lights", ValueType::LightSet, "the lights to save")]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("files", ValueType::Files, "the JSON file")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::string("file", "light.json", "file name relative to the output folder")]
    }
    fn output_files(&self, params: &Params) -> Vec<String> {
        super::declared_files(params, |p: P| super::output_name("file", &p.file).map(|file| vec![file]))
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::output_name("file", &super::decode::<P>(params)?.file).map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let file = super::output_name("file", &ctx.params::<P>()?.file)?;
        let lights = ctx.input::<LightSet>("lights")?;
        let list: Vec<serde_json::Value> = lights
            .lights
            .iter()
            .map(|l| {
                let rgb = l.intensity.map(|v| v as f32);
                serde_json::json!({"direction": l.direction, "intensity": luminance(rgb) as f64, "rgb": l.intensity})
            })
            .collect();
        let bytes = super::json_bytes(&file, &serde_json::json!({ "lights": list }))?;
        Ok(Outputs::from([("files".to_string(), Value::from(Files(vec![OutputFile { name: file, bytes }])))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::testutil::run;
    use bssrdf_api::Light;

    #[test]
    fn writes_the_light_json_contract() {
        let set = LightSet { lights: vec![Light { direction: [0.0, 0.6, 0.8], intensity: [1.0, 1.0, 1.0] }] };
        let out = run(&SaveLights, &[], vec![("lights", Value::LightSet(set))]).unwrap();
        let Value::Files(files) = &out["files"] else { panic!() };
        assert_eq!(files.0[0].name, "light.json");
        let json: serde_json::Value = serde_json::from_slice(&files.0[0].bytes).unwrap();
        assert_eq!(json["lights"][0]["direction"], serde_json::json!([0.0, 0.6, 0.8]));
        assert!((json["lights"][0]["intensity"].as_f64().unwrap() - 1.0).abs() < 1e-6);
    }
}
