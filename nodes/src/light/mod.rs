//! Node kinds of the `light` stage: preparing a single image and finding its lights.
//!
//! - [`downscale`]: crop to the object and box-filter it to a working size.
//! - [`detect_lights`]: the number, directions and relative intensities of distant lights
//!   from the contour and shading of one image (\[LMHRG10\], Section 4).
//!
//! [`kmeans`] is the seeded weighted k-means++ that light detection clusters the contour with.

use bssrdf_api::{NodeError, Params, Registry};

pub mod detect_lights;
pub mod downscale;
pub mod kmeans;

pub fn register(registry: &mut Registry) {
    registry.register(downscale::Downscale);
    registry.register(detect_lights::DetectLights);
}

/// Decode parameters outside a run, with the same message as [`bssrdf_api::RunContext::params`].
pub(crate) fn decode<T: serde::de::DeserializeOwned>(params: &Params) -> Result<T, NodeError> {
    params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))
}

#[cfg(test)]
pub(crate) mod testing {
    //! Helpers for the tests of the light group.

    use std::collections::BTreeMap;
    use std::path::{Path, PathBuf};
    use std::sync::Arc;

    use bssrdf_api::node::Outputs;
    use bssrdf_api::{Grid, Image, ImageValue, Mask, MaskValue, Node, NodeError, Params, RunContext, Value};

    /// The node's declared defaults with `overrides` on top, checked as the engine does.
    pub fn params(node: &dyn Node, overrides: &[(&str, ron::Value)]) -> Params {
        let specs = node.params();
        let mut values: BTreeMap<String, ron::Value> =
            specs.iter().map(|p| (p.name.to_string(), p.default.clone())).collect();
        for (k, v) in overrides {
            let spec = specs.iter().find(|p| p.name == *k).unwrap_or_else(|| panic!("no parameter `{k}`"));
            values.insert(k.to_string(), spec.ty.check(v).unwrap_or_else(|e| panic!("{k}: {e}")));
        }
        Params { values }
    }

    pub fn int(x: i64) -> ron::Value {
        ron::Value::Number(x.into())
    }

    pub fn num(x: f64) -> ron::Value {
        ron::Value::Number(x.into())
    }

    /// Check the parameters, then run.
    pub fn run(
        node: &dyn Node,
        overrides: &[(&str, ron::Value)],
        inputs: Vec<(&str, Value)>,
    ) -> Result<Outputs, NodeError> {
        let params = params(node, overrides);
        node.check_params(&params)?;
        let inputs: BTreeMap<String, Arc<Value>> =
            inputs.into_iter().map(|(k, v)| (k.to_string(), Arc::new(v))).collect();
        node.run(&RunContext::new("test", &params, &inputs))
    }

    pub fn image_of(v: &Value) -> &Image {
        match v {
            Value::Image(ImageValue(i)) => i,
            other => panic!("expected an image, got {}", other.value_type()),
        }
    }

    pub fn matte_of(v: &Value) -> &Mask {
        match v {
            Value::Mask(MaskValue(m)) => m,
            other => panic!("expected a mask, got {}", other.value_type()),
        }
    }

    /// A ground-truth capture's folder, or `None` (with a message) where `../shared` is absent.
    pub fn groundtruth(case: &str) -> Option<PathBuf> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/groundtruth").join(case);
        if dir.is_dir() {
            Some(dir)
        } else {
            println!("skipping: {} is missing", dir.display());
            None
        }
    }

    /// `image.exr` read with `image` as linear RGB, and `matte.png` as gray > 127.
    pub fn capture(dir: &Path) -> (Image, Mask) {
        let rgb = image::open(dir.join("image.exr")).unwrap().to_rgb32f();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let image = Grid::from_vec(w, h, rgb.pixels().map(|p| p.0).collect());
        let gray = image::open(dir.join("matte.png")).unwrap().to_luma8();
        assert_eq!((gray.width() as usize, gray.height() as usize), (w, h));
        let matte = Grid::from_vec(w, h, gray.pixels().map(|p| p.0[0] > 127).collect());
        (image, matte)
    }

    /// `light_direction_towards_light` of a capture's `case.json`.
    pub fn true_direction(dir: &Path) -> [f64; 3] {
        let text = std::fs::read_to_string(dir.join("case.json")).unwrap();
        let json: serde_json::Value = serde_json::from_str(&text).unwrap();
        let d = &json["light_direction_towards_light"];
        [0, 1, 2].map(|i| d[i].as_f64().unwrap())
    }
}
