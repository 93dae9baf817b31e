//! Node kinds of the `light` stage: preparing a single image and finding its lights.
//!
//! - [`downscale`]: crop to the object and box-filter it to a working size.
//! - [`detect_lights`]: the number, directions and relative intensities of distant lights
//!   from the contour and shading of one image (\[LMHRG10\], Section 4).
//!
//! [`kmeans`] is the seeded weighted k-means++ that light detection clusters the contour with;
//! the contour and shading fits of [`detect_lights`] are in `detect/`.

use bssrdf_api::{NodeError, Params, Registry};

mod detect;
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

    pub use crate::testing::{groundtruth, int, num, params, run};

    use std::path::Path;

    use bssrdf_api::{Grid, Image, ImageValue, Mask, MaskValue, Value};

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
