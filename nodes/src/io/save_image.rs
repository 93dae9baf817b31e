//! `save_image`: an image as linear EXR plus a tone-mapped sRGB PNG preview.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    luminance, Files, Image, ImageValue, Node, NodeError, OutputFile, ParamSpec, Params, PortSpec, RunContext, Value,
    ValueType,
};
use serde::Deserialize;

use crate::imageio;

pub struct SaveImage;

#[derive(Deserialize)]
struct P {
    name: String,
    exposure: f64,
    auto_exposure: bool,
}

impl P {
    fn check(&self) -> Result<String, NodeError> {
        if !(self.exposure.is_finite() && self.exposure.abs() <= 64.0) {
            return Err(NodeError::param("exposure", format!("{} EV is outside [-64, 64]", self.exposure)));
        }
        super::output_name("name", &self.name)
    }
}

/// Luminance that auto exposure maps the 99th percentile to: bright but below clipping,
/// so the object fills the range while the hottest 1% (highlights, fireflies) may clip.
const AUTO_TARGET: f64 = 0.9;

/// The factor linear radiance is multiplied by before sRGB encoding.
pub(crate) fn display_scale(image: &Image, exposure: f64, auto: bool) -> f64 {
    let mut scale = 2f64.powf(exposure);
    if auto {
        let mut lum: Vec<f32> =
            image.data.iter().map(|p| luminance(*p)).filter(|l| *l > 0.0 && l.is_finite()).collect();
        if !lum.is_empty() {
            let k = ((lum.len() - 1) as f64 * 0.99).round() as usize;
            let (_, p99, _) = lum.select_nth_unstable_by(k, f32::total_cmp);
            scale *= AUTO_TARGET / *p99 as f64;
        }
    }
    scale
}

/// 8-bit sRGB preview of linear radiance times `scale`, clamped.
pub(crate) fn preview_png(image: &Image, scale: f64) -> Result<Vec<u8>, NodeError> {
    let bytes: Vec<u8> =
        image.data.iter().flat_map(|p| p.map(|c| imageio::linear_to_srgb8((c as f64 * scale) as f32))).collect();
    imageio::encode_png_rgb8(image.width, image.height, &bytes)
}

impl Node for SaveImage {
    fn kind(&self) -> &'static str {
        "save_image"
    }
    fn doc(&self) -> &'static str {
        "Save an image as `{name}.exr` (linear RGB, 32-bit float, unchanged) and a preview \
         `{name}.png`: radiance scaled by 2^exposure and, with auto_exposure, further so that the \
         99th percentile of luminance over non-zero pixels maps to 0.9; then clamped to [0, 1], \
         sRGB-encoded and quantised to 8 bits."
    }
    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::imageio::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("image", ValueType::Image, "linear RGB radiance")]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("files", ValueType::Files, "{name}.exr and {name}.png")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::string("name", "render", "file name without extension, relative to the output folder"),
            ParamSpec::float("exposure", 0.0, "preview exposure in stops (EV)"),
            ParamSpec::bool("auto_exposure", true, "scale the preview so the 99th luminance percentile is 0.9"),
        ]
    }
    fn output_files(&self, params: &Params) -> Vec<String> {
        super::declared_files(params, |p: P| p.check().map(|name| vec![format!("{name}.exr"), format!("{name}.png")]))
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        let name = p.check()?;
        let image = &ctx.input::<ImageValue>("image")?.0;
        let exr = imageio::encode_rgb_exr(image)?;
        let png = preview_png(image, display_scale(image, p.exposure, p.auto_exposure))?;
        Ok(Outputs::from([(
            "files".to_string(),
            Value::from(Files(vec![
                OutputFile { name: format!("{name}.exr"), bytes: exr },
                OutputFile { name: format!("{name}.png"), bytes: png },
            ])),
        )]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::testutil::{run, s};
    use bssrdf_api::Grid;

    fn save(image: Image, set: &[(&str, ron::Value)]) -> Files {
        let out = run(&SaveImage, set, vec![("image", Value::from(image))]).unwrap();
        let Value::Files(f) = &out["files"] else { panic!() };
        f.clone()
    }

    #[test]
    fn exr_is_lossless_and_png_is_exposed() {
        let image = Grid::from_vec(3, 1, vec![[0.25, 0.5, 1.0], [0.0; 3], [-1.0, 2.0, 0.125]]);
        let files = save(image.clone(), &[("name", s("a/b")), ("auto_exposure", ron::Value::Bool(false))]);
        assert_eq!(files.0[0].name, "a/b.exr");
        assert_eq!(files.0[1].name, "a/b.png");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.exr");
        std::fs::write(&path, &files.0[0].bytes).unwrap();
        assert_eq!(imageio::read_rgb(&path).unwrap(), image);
        let png = image::load_from_memory(&files.0[1].bytes).unwrap().to_rgb8();
        assert_eq!(png.get_pixel(0, 0).0, [137, 188, 255]);
        assert_eq!(png.get_pixel(2, 0).0, [0, 255, 99]);

        // +1 EV doubles radiance before encoding.
        let files =
            save(image, &[("exposure", ron::Value::Number(1.0.into())), ("auto_exposure", ron::Value::Bool(false))]);
        let png = image::load_from_memory(&files.0[1].bytes).unwrap().to_rgb8();
        assert_eq!(png.get_pixel(0, 0).0, [188, 255, 255]);
    }

    #[test]
    fn auto_exposure_maps_the_99th_percentile_to_0_9() {
        // 1000 gray pixels of 0.1 and 5 hot ones: the hot ones are above the 99th percentile.
        let mut data = vec![[0.1f32; 3]; 1000];
        data.extend([[50.0f32; 3]; 5]);
        data.extend([[0.0f32; 3]; 500]);
        let image = Grid::from_vec(data.len(), 1, data);
        let scale = display_scale(&image, 0.0, true);
        assert!((scale * 0.1 - 0.9).abs() < 1e-6, "{scale}");
        assert!((display_scale(&image, -1.0, true) - scale / 2.0).abs() < 1e-9);
        assert_eq!(display_scale(&Grid::filled(2, 2, [0.0; 3]), 0.0, true), 1.0);
        let files = save(image, &[]);
        let png = image::load_from_memory(&files.0[1].bytes).unwrap().to_rgb8();
        assert_eq!(png.get_pixel(0, 0).0, [imageio::linear_to_srgb8(0.9); 3]);
    }

    #[test]
    fn bad_exposure_is_a_param_error() {
        let err = run(
            &SaveImage,
            &[("exposure", ron::Value::Number(1e9.into()))],
            vec![("image", Value::from(Grid::filled(1, 1, [0.0f32; 3])))],
        )
        .unwrap_err()
        .message;
        assert!(err.contains("parameter `exposure`"), "{err}");
    }
}
