//! `load_normals`: a normal map from an RGB OpenEXR file.

use bssrdf_api::node::Outputs;
use bssrdf_api::{Node, NodeError, NormalMap, ParamSpec, Params, PortSpec, RunContext, Value, ValueType};
use serde::Deserialize;

use crate::imageio;

pub struct LoadNormals;

#[derive(Deserialize)]
struct P {
    path: String,
    max_megapixels: f64,
}

impl P {
    fn check(&self) -> Result<std::path::PathBuf, NodeError> {
        let path = super::required_path("path", &self.path, "an RGB .exr normal map")?;
        if imageio::RgbFormat::from_path(&path).map_err(|e| NodeError::param("path", e))? != imageio::RgbFormat::Exr {
            return Err(NodeError::param(
                "path",
                format!("{}: a normal map needs signed floats, so it must be an .exr file", path.display()),
            ));
        }
        Ok(path)
    }
}

impl Node for LoadNormals {
    fn kind(&self) -> &'static str {
        "load_normals"
    }
    fn doc(&self) -> &'static str {
        "Load a normal map from an OpenEXR file whose R, G, B channels hold x (right), y (up) and \
         z (towards the camera) of the unit surface normal, zero off the object. Values are used \
         as stored (not renormalised); NaN or infinite pixels are an error."
    }
    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::imageio::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("normals", ValueType::NormalMap, "unit normals, zero off the object")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::path("path", "an RGB .exr file with R, G, B = x, y, z"), imageio::Budget::param()]
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        let p = super::decode::<P>(params)?;
        imageio::Budget::megapixels(p.max_megapixels)?;
        p.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p = ctx.params::<P>()?;
        let path = p.check()?;
        let normals = NormalMap(imageio::read_rgb_within(&path, imageio::Budget::megapixels(p.max_megapixels)?)?);
        Ok(Outputs::from([("normals".to_string(), Value::from(normals))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::testutil::{groundtruth, run, s};
    use bssrdf_api::Grid;

    #[test]
    fn round_trip_keeps_signs() {
        let dir = tempfile::tempdir().unwrap();
        let grid = Grid::from_vec(2, 1, vec![[-0.6, 0.0, 0.8], [0.0, -1.0, 0.0]]);
        let path = dir.path().join("n.exr");
        std::fs::write(&path, imageio::encode_rgb_exr(&grid).unwrap()).unwrap();
        let out = run(&LoadNormals, &[("path", s(path.to_str().unwrap()))], vec![]).unwrap();
        assert_eq!(out["normals"], Value::NormalMap(NormalMap(grid)));
    }

    #[test]
    fn png_normals_are_refused() {
        let err = run(&LoadNormals, &[("path", s("/x/n.png"))], vec![]).unwrap_err().message;
        assert!(err.contains("parameter `path`") && err.contains("n.png") && err.contains(".exr"), "{err}");
    }

    #[test]
    fn groundtruth_normals_are_unit_on_the_object() {
        let Some(dir) = groundtruth("apple-sphere-key") else { return };
        let out = run(&LoadNormals, &[("path", s(dir.join("normal.exr").to_str().unwrap()))], vec![]).unwrap();
        let Value::NormalMap(n) = &out["normals"] else { panic!() };
        let centre = n.at(100, 100);
        assert!(centre[2] > 0.99, "{centre:?}");
        assert_eq!(*n.at(0, 0), [0.0; 3]);
    }
}
