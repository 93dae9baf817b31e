//! `load_image`: a linear RGB image from an EXR, Radiance HDR, PNG or JPEG file.

use bssrdf_api::node::Outputs;
use bssrdf_api::{Node, NodeError, ParamSpec, Params, PortSpec, RunContext, Value, ValueType};
use serde::Deserialize;

use crate::imageio::{self, RgbFormat};

pub struct LoadImage;

#[derive(Deserialize)]
struct P {
    path: String,
    max_megapixels: f64,
}

impl P {
    fn path(&self) -> Result<std::path::PathBuf, NodeError> {
        let path = super::required_path("path", &self.path, "an .exr, .hdr, .png or .jpg image")?;
        RgbFormat::from_path(&path).map_err(|e| NodeError::param("path", e))?;
        Ok(path)
    }
}

impl Node for LoadImage {
    fn kind(&self) -> &'static str {
        "load_image"
    }
    fn doc(&self) -> &'static str {
        "Load a photograph as linear RGB radiance. OpenEXR (channels R, G, B) and Radiance .hdr \
         are taken as linear; PNG and JPEG are decoded from sRGB, with a warning, since 8-bit \
         input clips highlights and quantises the faint tails the profile is estimated from (the \
         paper uses RGBE for that reason). Alpha is ignored; NaN or infinite pixels, an image with no positive \
         value and values above 1e12 are errors; negative values are read as 0, with a warning."
    }
    fn version(&self) -> u32 {
        // 2: 8-bit input is a warning of the result. 3: negative radiance is read as 0 with a warning.
        bssrdf_api::compose_version(3, &[crate::imageio::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("image", ValueType::Image, "linear RGB radiance")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::path("path", "the image file: .exr, .hdr, .png or .jpg"), imageio::Budget::param()]
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        let p = super::decode::<P>(params)?;
        imageio::Budget::megapixels(p.max_megapixels)?;
        p.path().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p = ctx.params::<P>()?;
        let path = p.path()?;
        let (image, negative) = imageio::read_radiance(&path, imageio::Budget::megapixels(p.max_megapixels)?)?;
        for warning in imageio::eight_bit_warning(&path, "parameter `path`: the image").into_iter().chain(negative) {
            ctx.warn(warning);
        }
        Ok(Outputs::from([("image".to_string(), Value::from(image))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::testutil::{groundtruth, run, run_warned, s};
    use bssrdf_api::{Grid, ImageValue};

    fn image(out: &Outputs) -> &bssrdf_api::Image {
        match &out["image"] {
            Value::Image(ImageValue(i)) => i,
            v => panic!("{:?}", v.value_type()),
        }
    }

    #[test]
    fn loads_exr_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let img = Grid::from_vec(2, 2, vec![[1.0, 2.0, 3.0], [0.0; 3], [1e-4, 5.0, 0.25], [7.0; 3]]);
        let path = dir.path().join("i.exr");
        std::fs::write(&path, imageio::encode_rgb_exr(&img).unwrap()).unwrap();
        let out = run(&LoadImage, &[("path", s(path.to_str().unwrap()))], vec![]).unwrap();
        assert_eq!(image(&out), &img);
    }

    #[test]
    fn an_8_bit_png_is_decoded_from_srgb_with_a_warning_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("photo.png");
        std::fs::write(&png, imageio::encode_png_rgb8(2, 1, &[255, 128, 0, 50, 50, 50]).unwrap()).unwrap();
        let (out, warnings) = run_warned(&LoadImage, &[("path", s(png.to_str().unwrap()))], vec![]).unwrap();
        assert_eq!(image(&out).data[0][0], 1.0);
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        let w = &warnings[0];
        assert!(w.starts_with("parameter `path`: the image ") && w.contains("photo.png"), "{w}");
        assert!(w.contains("8-bit PNG") && w.contains(".exr or .hdr"), "{w}");
        let exr = dir.path().join("photo.exr");
        std::fs::write(&exr, imageio::encode_rgb_exr(&image(&out).clone()).unwrap()).unwrap();
        let (_, none) = run_warned(&LoadImage, &[("path", s(exr.to_str().unwrap()))], vec![]).unwrap();
        assert!(none.is_empty(), "{none:?}");
    }

    #[test]
    fn loads_groundtruth_hdr() {
        let Some(dir) = groundtruth("apple-sphere-key") else { return };
        let out = run(&LoadImage, &[("path", s(dir.join("image.hdr").to_str().unwrap()))], vec![]).unwrap();
        let img = image(&out);
        assert_eq!((img.width, img.height), (200, 200));
        assert!(img.data.iter().any(|p| p[0] > 0.0));
    }

    #[test]
    fn missing_path_and_bad_extension_are_param_errors() {
        let err = run(&LoadImage, &[], vec![]).unwrap_err().message;
        assert!(err.contains("parameter `path`") && err.contains("no file given"), "{err}");
        let err = run(&LoadImage, &[("path", s("/x/photo.bmp"))], vec![]).unwrap_err().message;
        assert!(err.contains("parameter `path`") && err.contains("photo.bmp"), "{err}");
    }

    #[test]
    fn nan_pixels_name_file_count_and_first_pixel() {
        let dir = tempfile::tempdir().unwrap();
        let mut img = Grid::filled(4, 3, [1.0f32; 3]);
        img.data[6][2] = f32::NAN;
        let path = dir.path().join("nan.exr");
        std::fs::write(&path, imageio::encode_rgb_exr(&img).unwrap()).unwrap();
        let err = run(&LoadImage, &[("path", s(path.to_str().unwrap()))], vec![]).unwrap_err().message;
        assert!(err.contains("nan.exr") && err.contains("1 pixel is") && err.contains("(row 1, col 2)"), "{err}");
    }

    #[test]
    fn negative_values_are_read_as_zero_with_a_warning_and_absurd_images_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, img: &bssrdf_api::Image| {
            let path = dir.path().join(name);
            std::fs::write(&path, imageio::encode_rgb_exr(img).unwrap()).unwrap();
            path
        };
        let mut img = Grid::filled(4, 3, [0.5f32; 3]);
        img.data[5] = [-0.25, 0.5, 0.5];
        let path = write("undershoot.exr", &img);
        let (out, warnings) = run_warned(&LoadImage, &[("path", s(path.to_str().unwrap()))], vec![]).unwrap();
        assert_eq!(image(&out).data[5], [0.0, 0.5, 0.5]);
        assert!(warnings.len() == 1 && warnings[0].contains("1 channel value is negative"), "{warnings:?}");

        for (name, value, says) in [
            ("negative.exr", -1.0f32, "no positive radiance"),
            ("black.exr", 0.0, "no positive radiance"),
            ("huge.exr", 1e37, "above the 1e12"),
        ] {
            let path = write(name, &Grid::filled(4, 3, [value; 3]));
            let err = run(&LoadImage, &[("path", s(path.to_str().unwrap()))], vec![]).unwrap_err().message;
            assert!(err.contains(name) && err.contains(says), "{name}: {err}");
        }
    }

    #[test]
    fn a_fifo_or_a_folder_given_as_the_image_is_an_error_not_a_wait() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("image.exr");
        if !std::process::Command::new("mkfifo").arg(&fifo).status().is_ok_and(|s| s.success()) {
            println!("skipping: mkfifo is not available");
            return;
        }
        let err = run(&LoadImage, &[("path", s(fifo.to_str().unwrap()))], vec![]).unwrap_err().message;
        assert!(err.contains("image.exr") && err.contains("not a regular file"), "{err}");
        let folder = dir.path().join("folder.exr");
        std::fs::create_dir(&folder).unwrap();
        let err = run(&LoadImage, &[("path", s(folder.to_str().unwrap()))], vec![]).unwrap_err().message;
        assert!(err.contains("is a folder"), "{err}");
    }
}
