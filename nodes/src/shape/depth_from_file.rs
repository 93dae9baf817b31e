//! `depth_from_file`: a known depth map as the shape, with normals from its differences,
//! so the single-image pipeline can be run with exact geometry and the estimators' error
//! told apart from the rest.
//!
//! The file holds z in mm. With `mm_per_pixel` > 0 the surface is in mm with that pixel
//! side. With 0 (the single-image convention) it is in object widths, and the pixel side in
//! mm, which a depth file does not record, is taken from the depth itself under the
//! mirrored-back assumption that the object is as thick as it is wide: thickness
//! 2 max z = width, so mm_per_pixel = 2 max z / width in pixels. That is exact for a
//! sphere centred on z = 0, such as the ground-truth captures; for other shapes give the
//! pixel side.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    DistanceUnit, Grid, Mask, MaskValue, Node, NodeError, ParamSpec, Params, PortSpec, RunContext, ScalarMap, Surface,
    Value, ValueType,
};
use serde::Deserialize;

use crate::imageio;

pub struct DepthFromFile;

#[derive(Deserialize)]
struct P {
    path: String,
    mm_per_pixel: f64,
    max_megapixels: f64,
}

impl P {
    fn check(&self) -> Result<std::path::PathBuf, NodeError> {
        if self.path.is_empty() {
            return Err(NodeError::param("path", "no file given; set it to a single-channel .exr depth map in mm"));
        }
        imageio::Budget::megapixels(self.max_megapixels)?;
        if !(self.mm_per_pixel.is_finite() && self.mm_per_pixel >= 0.0) {
            return Err(NodeError::param(
                "mm_per_pixel",
                format!("must be >= 0 (0 = object widths), got {}", self.mm_per_pixel),
            ));
        }
        Ok(std::path::PathBuf::from(&self.path))
    }
}

/// The depth on the matte in the surface's unit, the unit and the pixel side.
fn surface_depth(
    file: &ScalarMap,
    matte: &Mask,
    mm_per_pixel: f64,
) -> Result<(ScalarMap, DistanceUnit, f64), NodeError> {
    let width_px = super::check_matte(matte)?;
    if !file.same_size(matte) || file.data.len() != matte.len() {
        return Err(NodeError::input(
            "matte",
            format!(
                "the depth file is {}x{} but the matte is {}x{}; use the depth map made for this capture",
                file.width, file.height, matte.width, matte.height
            ),
        ));
    }
    let on = |p: usize| matte.data[p];
    if let Some(p) = (0..matte.len()).find(|&p| on(p) && !file.data[p].is_finite()) {
        return Err(NodeError::input(
            "matte",
            format!("the depth at (row {}, col {}) is not a finite number", p / matte.width, p % matte.width),
        ));
    }
    let (unit, pixel_size, per_mm) = if mm_per_pixel > 0.0 {
        (DistanceUnit::Mm, mm_per_pixel, 1.0)
    } else {
        let zmax = (0..matte.len()).filter(|&p| on(p)).map(|p| file.data[p].abs() as f64).fold(0.0, f64::max);
        if zmax <= 0.0 {
            return Err(NodeError::param(
                "mm_per_pixel",
                "the depth is 0 over the whole matte, so the pixel side cannot be inferred from it; set mm_per_pixel",
            ));
        }
        let width_mm = 2.0 * zmax;
        (DistanceUnit::ObjectWidth, 1.0 / width_px as f64, 1.0 / width_mm)
    };
    let data = (0..matte.len()).map(|p| if on(p) { (file.data[p] as f64 * per_mm) as f32 } else { 0.0 }).collect();
    Ok((Grid::from_vec(matte.width, matte.height, data), unit, pixel_size))
}

impl Node for DepthFromFile {
    fn kind(&self) -> &'static str {
        "depth_from_file"
    }

    fn doc(&self) -> &'static str {
        "A known depth map as the shape: z in mm from a single-channel OpenEXR file (any channel name), kept on the \
         matte, with normals from central differences of the depth and the back mirrored through z = 0. With \
         mm_per_pixel > 0 the surface is in mm; with 0 it is in object widths (the single-image convention), the \
         pixel side being inferred by assuming the object as thick as it is wide (2 max z = width), exact for a \
         sphere centred on z = 0. Takes the same ports as depth_layers (the image is accepted and ignored). Assumes \
         an orthographic view and a back that mirrors the front."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::shape::VERSION, crate::pairs::VERSION, crate::imageio::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::optional("image", ValueType::Image, "ignored; accepted so this kind can replace depth_layers"),
            PortSpec::input("matte", ValueType::Mask, "the object's pixels O"),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("surface", ValueType::Surface, "front depth and normals, mirrored back")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::path("path", "a single-channel .exr depth map, z in mm"),
            ParamSpec::float(
                "mm_per_pixel",
                0.0,
                "side of one pixel in mm (surface in mm); 0 = surface in object widths, pixel side inferred from the depth",
            ),
            imageio::Budget::param(),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        let path = p.check()?;
        let matte = &ctx.input::<MaskValue>("matte")?.0;
        ctx.optional_input::<bssrdf_api::ImageValue>("image")?;
        let file = imageio::read_single_channel_exr_within(&path, imageio::Budget::megapixels(p.max_megapixels)?)?;
        let (depth, unit, pixel_size) = surface_depth(&file, matte, p.mm_per_pixel)?;
        let normals = super::normals_from_depth(&depth, matte, pixel_size);
        let surface = Surface::mirrored(unit, pixel_size, matte.clone(), depth, normals);
        Ok(Outputs::from([("surface".to_string(), Value::Surface(surface))]))
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::*;
    use super::*;

    /// Angles in degrees between two normal maps over the matte, sorted.
    fn angles(a: &Grid<[f32; 3]>, b: &Grid<[f32; 3]>, matte: &Mask) -> Vec<f64> {
        let mut v: Vec<f64> = (0..matte.len())
            .filter(|&p| matte.data[p])
            .map(|p| {
                let d: f64 = (0..3).map(|k| a.data[p][k] as f64 * b.data[p][k] as f64).sum();
                d.clamp(-1.0, 1.0).acos().to_degrees()
            })
            .collect();
        v.sort_by(f64::total_cmp);
        v
    }

    fn write(dir: &std::path::Path, name: &str, map: &ScalarMap) -> String {
        let path = dir.join(name);
        std::fs::write(&path, imageio::encode_scalar_exr(map, "Y").unwrap()).unwrap();
        path.to_str().unwrap().to_string()
    }

    #[test]
    fn round_trip_in_mm_and_in_object_widths() {
        let dir = tempfile::tempdir().unwrap();
        let (mask, depth, normals, _) = sphere(120, 0.2, 10.0, [0.0, 0.0, 1.0]);
        let path = write(dir.path(), "z.exr", &depth);
        let matte = || Value::from(mask.clone());

        let mm = surface_of(
            &run(&DepthFromFile, &[("path", string(&path)), ("mm_per_pixel", num(0.2))], vec![("matte", matte())])
                .unwrap(),
        );
        assert_eq!((mm.unit, mm.pixel_size), (DistanceUnit::Mm, 0.2));
        assert_eq!(mm.front_depth, depth);
        assert_surface_is_sound(&mm);
        let err = angles(&mm.front_normals, &normals, &mask);
        let (median, p90) = (err[err.len() / 2], err[err.len() * 9 / 10]);
        println!("normals from a sphere's depth: median error {median:.3} deg, 90th percentile {p90:.3} deg");
        assert!(median < 0.5 && p90 < 3.0, "{median} {p90}");

        let ow = surface_of(&run(&DepthFromFile, &[("path", string(&path))], vec![("matte", matte())]).unwrap());
        let width_px = crate::pairs::mask_width_px(&mask) as f64;
        assert_eq!((ow.unit, ow.pixel_size), (DistanceUnit::ObjectWidth, 1.0 / width_px));
        // The inferred pixel side is the true one to within the half pixel the matte loses.
        let zmax = depth.data.iter().cloned().fold(0f32, f32::max) as f64;
        let inferred = 2.0 * zmax / width_px;
        assert!((inferred - 0.2).abs() < 0.01 * 0.2, "{inferred}");
        for p in 0..mask.len() {
            let expect = depth.data[p] as f64 / (inferred * width_px);
            assert!((ow.front_depth.data[p] as f64 - expect).abs() < 1e-6);
        }
        // Scaling x, y and z alike leaves the normals as they were.
        let err = angles(&ow.front_normals, &mm.front_normals, &mask);
        assert!(err[err.len() - 1] < 0.5, "{}", err[err.len() - 1]);
    }

    #[test]
    fn groundtruth_normals_follow_from_the_depth() {
        for case in SPHERES {
            let Some((_, matte, truth, dir)) = capture(case) else { return };
            let path = dir.join("depth.exr").to_str().unwrap().to_string();
            let s = surface_of(
                &run(
                    &DepthFromFile,
                    &[("path", string(&path)), ("mm_per_pixel", num(0.14))],
                    vec![("matte", matte.clone().into())],
                )
                .unwrap(),
            );
            assert_surface_is_sound(&s);
            assert_eq!(pearson(&s.front_depth, &truth, &matte), 1.0);
            let normals = crate::imageio::read_rgb(&dir.join("normal.exr")).unwrap();
            let err = angles(&s.front_normals, &normals, &matte);
            let median = err[err.len() / 2];
            println!("{case}: normals from depth.exr vs normal.exr, median {median:.3} deg");
            assert!(median < 1.0, "{median}");
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let matte = disc(10, 4.0);
        let good = write(dir.path(), "z.exr", &Grid::filled(10, 10, 1.0));
        let go = |set: &[(&str, ron::Value)], m: Mask| {
            run(&DepthFromFile, set, vec![("matte", m.into())]).unwrap_err().message
        };

        assert!(go(&[], matte.clone()).contains("parameter `path`"));
        let e = go(&[("path", string(&good)), ("mm_per_pixel", num(-1.0))], matte.clone());
        assert!(e.contains("parameter `mm_per_pixel`"), "{e}");
        let e = go(&[("path", string(&good))], Mask::filled(10, 10, false));
        assert!(e.contains("empty"), "{e}");
        let e = go(&[("path", string(&good))], disc(12, 4.0));
        assert!(e.contains("10x10") && e.contains("12x12"), "{e}");
        let mut nan = Grid::filled(10, 10, 1.0f32);
        nan.data[55] = f32::NAN;
        let bad = write(dir.path(), "nan.exr", &nan);
        let e = go(&[("path", string(&bad))], matte.clone());
        assert!(e.contains("nan.exr") && e.contains("NaN"), "{e}");
        let flat = write(dir.path(), "flat.exr", &Grid::filled(10, 10, 0.0));
        let e = go(&[("path", string(&flat))], matte.clone());
        assert!(e.contains("mm_per_pixel"), "{e}");
        let e = go(&[("path", string(dir.path().join("missing.exr").to_str().unwrap()))], matte);
        assert!(e.contains("missing.exr"), "{e}");
    }
}
