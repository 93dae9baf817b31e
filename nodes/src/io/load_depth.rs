//! `load_depth`: a depth map from a single-channel OpenEXR file.

use bssrdf_api::node::Outputs;
use bssrdf_api::{Node, NodeError, ParamSpec, Params, PortSpec, RunContext, Value, ValueType};
use serde::Deserialize;

use crate::imageio;

pub struct LoadDepth;

#[derive(Deserialize)]
struct P {
    path: String,
    max_megapixels: f64,
}

impl P {
    fn check(&self) -> Result<std::path::PathBuf, NodeError> {
        super::required_path("path", &self.path, "a single-channel .exr depth map")
    }
}

impl Node for LoadDepth {
    fn kind(&self) -> &'static str {
        "load_depth"
    }
    fn doc(&self) -> &'static str {
        "Load a depth map: the z of the front surface per pixel (towards the camera, in the \
         capture's distance unit), from an OpenEXR file with exactly one channel of any name \
         (`Y`, `Z`, ...). Values are used as stored; NaN or infinite pixels are an error."
    }
    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::imageio::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("depth", ValueType::ScalarMap, "z of the front surface per pixel")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::path("path", "a single-channel .exr file"), imageio::Budget::param()]
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        let p = super::decode::<P>(params)?;
        imageio::Budget::megapixels(p.max_megapixels)?;
        p.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p = ctx.params::<P>()?;
        let path = p.check()?;
        let depth = imageio::read_single_channel_exr_within(&path, imageio::Budget::megapixels(p.max_megapixels)?)?;
        Ok(Outputs::from([("depth".to_string(), Value::from(depth))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::testutil::{groundtruth, run, s};
    use bssrdf_api::{Grid, ScalarMapValue};

    #[test]
    fn round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let map = Grid::from_vec(3, 2, vec![0.0, 1.5, -2.0, 3.25, 0.0, 9.0]);
        let path = dir.path().join("z.exr");
        std::fs::write(&path, imageio::encode_scalar_exr(&map, "Z").unwrap()).unwrap();
        let out = run(&LoadDepth, &[("path", s(path.to_str().unwrap()))], vec![]).unwrap();
        assert_eq!(out["depth"], Value::ScalarMap(ScalarMapValue(map)));

        let rgb = dir.path().join("rgb.exr");
        std::fs::write(&rgb, imageio::encode_rgb_exr(&Grid::filled(2, 2, [0.0; 3])).unwrap()).unwrap();
        let err = run(&LoadDepth, &[("path", s(rgb.to_str().unwrap()))], vec![]).unwrap_err().message;
        assert!(err.contains("rgb.exr") && err.contains("single-channel"), "{err}");

        let mut bad = Grid::filled(3, 3, 1.0f32);
        bad.data[4] = f32::NAN;
        let nan = dir.path().join("nan.exr");
        std::fs::write(&nan, imageio::encode_scalar_exr(&bad, "Y").unwrap()).unwrap();
        let err = run(&LoadDepth, &[("path", s(nan.to_str().unwrap()))], vec![]).unwrap_err().message;
        assert!(err.contains("nan.exr") && err.contains("(row 1, col 1)"), "{err}");

        let err = run(&LoadDepth, &[], vec![]).unwrap_err().message;
        assert!(err.contains("parameter `path`"), "{err}");
    }

    #[test]
    fn groundtruth_depth_channel_y() {
        let Some(dir) = groundtruth("marble-sphere-key") else { return };
        let out = run(&LoadDepth, &[("path", s(dir.join("depth.exr").to_str().unwrap()))], vec![]).unwrap();
        let Value::ScalarMap(ScalarMapValue(d)) = &out["depth"] else { panic!() };
        assert_eq!((d.width, d.height), (200, 200));
        assert_eq!(*d.at(0, 0), 0.0);
        let max = d.data.iter().cloned().fold(f32::MIN, f32::max);
        assert!((max - 10.0).abs() < 0.05, "{max}");
    }
}
