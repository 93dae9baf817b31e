//! `save_surface`: a surface's depth (EXR and gray PNG) and normals (PNG) for inspection.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Files, Node, NodeError, OutputFile, ParamSpec, Params, PortSpec, RunContext, Surface, Value, ValueType,
};
use serde::Deserialize;

use crate::imageio;

pub struct SaveSurface;

#[derive(Deserialize)]
struct P {
    name: String,
}

impl P {
    fn check(&self) -> Result<String, NodeError> {
        super::output_name("name", &self.name)
    }
}

/// Gray level of the farthest object pixel: above 0 so the object stays distinct from the
/// black background.
const FAR_GRAY: f32 = 40.0;

/// Front depth as gray over the mask: nearest (largest z) white, farthest dark gray,
/// background black. A flat surface is white.
pub(crate) fn depth_gray(surface: &Surface) -> Vec<u8> {
    let on = || surface.front_depth.data.iter().zip(&surface.mask.data).filter(|(_, m)| **m).map(|(z, _)| *z);
    let lo = on().fold(f32::INFINITY, f32::min);
    let hi = on().fold(f32::NEG_INFINITY, f32::max);
    surface
        .front_depth
        .data
        .iter()
        .zip(&surface.mask.data)
        .map(|(z, m)| {
            if !m {
                0
            } else if hi > lo {
                (FAR_GRAY + (255.0 - FAR_GRAY) * (z - lo) / (hi - lo)).round() as u8
            } else {
                255
            }
        })
        .collect()
}

/// Normals as n * 0.5 + 0.5 in RGB (no sRGB curve: the colour encodes a vector), black off the mask.
pub(crate) fn normal_rgb(surface: &Surface) -> Vec<u8> {
    surface
        .front_normals
        .data
        .iter()
        .zip(&surface.mask.data)
        .flat_map(|(n, m)| if *m { n.map(|c| ((c * 0.5 + 0.5).clamp(0.0, 1.0) * 255.0).round() as u8) } else { [0; 3] })
        .collect()
}

impl Node for SaveSurface {
    fn kind(&self) -> &'static str {
        "save_surface"
    }
    fn doc(&self) -> &'static str {
        "Save a surface's front for inspection: `{name}.exr` (depth, one float channel Y, as \
         stored), `{name}.png` (depth normalised over the mask: nearest white, farthest dark \
         gray, background black) and `normals.png` next to it (n * 0.5 + 0.5 as RGB, black off \
         the mask)."
    }
    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::imageio::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("surface", ValueType::Surface, "the surface to save")]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("files", ValueType::Files, "{name}.exr, {name}.png and normals.png")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::string("name", "depth", "depth file name without extension, relative to the output folder")]
    }
    fn output_files(&self, params: &Params) -> Vec<String> {
        super::declared_files(params, |p: P| {
            p.check()
                .map(|name| vec![format!("{name}.exr"), format!("{name}.png"), super::sibling(&name, "normals.png")])
        })
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let name = ctx.params::<P>()?.check()?;
        let surface = ctx.input::<Surface>("surface")?;
        let (w, h) = (surface.width(), surface.height());
        if !surface.front_depth.same_size(&surface.mask) || !surface.front_normals.same_size(&surface.mask) {
            return Err(NodeError::input("surface", "its depth, normal and mask grids differ in size"));
        }
        let normals_name = super::sibling(&name, "normals.png");
        if normals_name == format!("{name}.png") {
            return Err(NodeError::param("name", "\"normals\" would overwrite normals.png; choose another name"));
        }
        let files = vec![
            OutputFile { name: format!("{name}.exr"), bytes: imageio::encode_scalar_exr(&surface.front_depth, "Y")? },
            OutputFile { name: format!("{name}.png"), bytes: imageio::encode_png_gray8(w, h, &depth_gray(surface))? },
            OutputFile { name: normals_name, bytes: imageio::encode_png_rgb8(w, h, &normal_rgb(surface))? },
        ];
        Ok(Outputs::from([("files".to_string(), Value::from(Files(files)))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::testutil::{run, s};
    use bssrdf_api::{DistanceUnit, Grid, NormalMap};

    fn surface() -> Surface {
        let mask = Grid::from_vec(3, 1, vec![true, true, false]);
        let depth = Grid::from_vec(3, 1, vec![1.0, 3.0, 0.0]);
        let normals = NormalMap(Grid::from_vec(3, 1, vec![[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]));
        Surface::mirrored(DistanceUnit::Mm, 1.0, mask, depth, normals)
    }

    #[test]
    fn writes_depth_and_normals() {
        let out = run(&SaveSurface, &[("name", s("geo/depth"))], vec![("surface", Value::from(surface()))]).unwrap();
        let Value::Files(files) = &out["files"] else { panic!() };
        let names: Vec<&str> = files.0.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["geo/depth.exr", "geo/depth.png", "geo/normals.png"]);
        let tmp = tempfile::tempdir().unwrap();
        let exr = tmp.path().join("d.exr");
        std::fs::write(&exr, &files.0[0].bytes).unwrap();
        assert_eq!(imageio::read_single_channel_exr(&exr).unwrap(), surface().front_depth);
        let gray = image::load_from_memory(&files.0[1].bytes).unwrap().to_luma8();
        assert_eq!(gray.as_raw(), &vec![40, 255, 0]);
        let rgb = image::load_from_memory(&files.0[2].bytes).unwrap().to_rgb8();
        assert_eq!(rgb.as_raw(), &vec![128, 128, 255, 0, 128, 128, 0, 0, 0]);
    }

    #[test]
    fn name_normals_is_refused() {
        let err = run(&SaveSurface, &[("name", s("normals"))], vec![("surface", Value::from(surface()))])
            .unwrap_err()
            .message;
        assert!(err.contains("parameter `name`"), "{err}");
    }
}
