//! `load_matte`: the object matte O from an image file.

use bssrdf_api::node::Outputs;
use bssrdf_api::{ImageValue, Node, NodeError, ParamSpec, Params, PortSpec, RunContext, Value, ValueType};
use serde::Deserialize;

use crate::imageio::{MatteChannel, RgbFormat};

pub struct LoadMatte;

#[derive(Deserialize)]
struct P {
    path: String,
    channel: String,
    threshold: f64,
    max_megapixels: f64,
}

impl P {
    fn channel(&self) -> Result<MatteChannel, NodeError> {
        match self.channel.as_str() {
            "auto" => Ok(MatteChannel::Auto),
            "gray" => Ok(MatteChannel::Gray),
            "alpha" => Ok(MatteChannel::Alpha),
            other => Err(NodeError::param("channel", format!("{other:?} is not one of \"auto\", \"gray\", \"alpha\""))),
        }
    }

    fn check(&self) -> Result<std::path::PathBuf, NodeError> {
        self.channel()?;
        crate::imageio::Budget::megapixels(self.max_megapixels)?;
        let path = super::required_path("path", &self.path, "the matte image (white object on black)")?;
        RgbFormat::from_path(&path).map_err(|e| NodeError::param("path", e))?;
        if !(self.threshold >= 0.0 && self.threshold < 1.0) {
            return Err(NodeError::param(
                "threshold",
                format!(
                    "{} is outside [0, 1); coverage above it is object, 0.5 takes pixels more than half covered",
                    self.threshold
                ),
            ));
        }
        Ok(path)
    }
}

impl Node for LoadMatte {
    fn kind(&self) -> &'static str {
        "load_matte"
    }
    fn doc(&self) -> &'static str {
        "Load the object matte O: a pixel belongs to the object when its coverage exceeds \
         `threshold`. Coverage is the mean of R, G, B (`gray`), the alpha channel (`alpha`), or \
         alpha when the file has a non-constant alpha channel and gray otherwise (`auto`); \
         stored values are used as they are, without sRGB decoding. When `image` is connected \
         the matte must have its size. An empty matte, or one covering the whole image (likely \
         inverted), is an error."
    }
    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::imageio::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::optional("image", ValueType::Image, "the image the matte belongs to, to check its size")]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("matte", ValueType::Mask, "the object's pixels")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::path("path", "the matte image: white (or opaque) on the object"),
            ParamSpec::choice("channel", &["auto", "gray", "alpha"], "auto", "which channel holds coverage"),
            ParamSpec::float("threshold", 0.5, "coverage above which a pixel is object, in [0, 1)"),
            crate::imageio::Budget::param(),
        ]
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        let path = p.check()?;
        let image = ctx.optional_input::<ImageValue>("image")?;
        let reference = image.map(|i| ("the image on input `image`", (i.width, i.height)));
        let budget = crate::imageio::Budget::megapixels(p.max_megapixels)?;
        let matte = super::read_checked_matte(&path, p.channel()?, p.threshold as f32, reference, budget)?;
        Ok(Outputs::from([("matte".to_string(), Value::from(matte))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imageio::encode_png_gray8;
    use crate::io::testutil::{disc, groundtruth, run, s};
    use bssrdf_api::{Grid, MaskValue};

    fn matte(out: &Outputs) -> &bssrdf_api::Mask {
        match &out["matte"] {
            Value::Mask(MaskValue(m)) => m,
            v => panic!("{:?}", v.value_type()),
        }
    }

    fn write_gray(dir: &std::path::Path, name: &str, w: usize, h: usize, f: impl Fn(usize) -> u8) -> String {
        let path = dir.join(name);
        std::fs::write(&path, encode_png_gray8(w, h, &(0..w * h).map(f).collect::<Vec<_>>()).unwrap()).unwrap();
        path.to_str().unwrap().to_string()
    }

    #[test]
    fn threshold_and_size_check() {
        let dir = tempfile::tempdir().unwrap();
        let d = disc(10, 8);
        let path = write_gray(dir.path(), "m.png", 10, 8, |i| if d.data[i] { 200 } else { 30 });
        let image = Value::from(Grid::filled(10, 8, [1.0f32; 3]));
        let out = run(&LoadMatte, &[("path", s(&path))], vec![("image", image)]).unwrap();
        assert_eq!(matte(&out), &d);
        // 200/255 = 0.78: a threshold of 0.8 drops every pixel.
        let err = run(&LoadMatte, &[("path", s(&path)), ("threshold", ron::Value::Number(0.8.into()))], vec![])
            .unwrap_err()
            .message;
        assert!(err.contains("m.png") && err.contains("empty"), "{err}");

        let other = Value::from(Grid::filled(20, 20, [1.0f32; 3]));
        let err = run(&LoadMatte, &[("path", s(&path))], vec![("image", other)]).unwrap_err().message;
        assert!(
            err.contains("matte") && err.contains("m.png is 10x8 but the image on input `image` is 20x20"),
            "{err}"
        );
    }

    #[test]
    fn whole_image_matte_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_gray(dir.path(), "white.png", 4, 4, |_| 255);
        let err = run(&LoadMatte, &[("path", s(&path))], vec![]).unwrap_err().message;
        assert!(err.contains("white.png") && err.contains("whole") && err.contains("inverted"), "{err}");
    }

    #[test]
    fn bad_threshold_is_a_param_error() {
        let err = run(&LoadMatte, &[("path", s("/m.png")), ("threshold", ron::Value::Number(1.5.into()))], vec![])
            .unwrap_err()
            .message;
        assert!(err.contains("parameter `threshold`"), "{err}");
    }

    #[test]
    fn groundtruth_matte_is_a_disc() {
        let Some(dir) = groundtruth("apple-sphere-key") else { return };
        let path = dir.join("matte.png");
        let out = run(&LoadMatte, &[("path", s(path.to_str().unwrap()))], vec![]).unwrap();
        let m = matte(&out);
        // Radius 10 mm at 0.14 mm per pixel: about pi * 71.4^2 pixels.
        let area = m.data.iter().filter(|&&b| b).count() as f64;
        let expected = std::f64::consts::PI * (10.0f64 / 0.14).powi(2);
        assert!((area / expected - 1.0).abs() < 0.02, "{area} vs {expected}");
    }
}
