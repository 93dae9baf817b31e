//! `silhouette_depth`: a dome over the matte from the distance to its contour alone, the
//! baseline against which the shading-based estimate of [`super::depth_layers`] is judged.
//!
//! With d the distance of a pixel to the nearest contour pixel and R the largest such
//! distance, z = depth_scale sqrt(d (2R - d)): a disc of radius R becomes a hemisphere of
//! radius R, and any other outline a dome whose silhouette rises vertically from z = 0.
//! It takes the same ports as `depth_layers`, with the image optional and ignored, so the
//! two can be swapped in a graph.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    DistanceUnit, Grid, Mask, MaskValue, Node, NodeError, ParamSpec, Params, PortSpec, RunContext, ScalarMap, Surface,
    Value, ValueType,
};
use serde::Deserialize;

pub struct SilhouetteDepth;

#[derive(Deserialize)]
struct P {
    depth_scale: f64,
}

impl P {
    fn check(&self) -> Result<(), NodeError> {
        super::positive_up_to("depth_scale", self.depth_scale, 100.0)
    }
}

/// The dome in object widths, and the object's width in pixels.
pub(crate) fn dome(matte: &Mask, depth_scale: f64) -> Result<(ScalarMap, usize), NodeError> {
    let width_px = super::check_matte(matte)?;
    let dist = super::contour_distance(matte);
    let radius = dist.data.iter().fold(0f32, |m, &d| m.max(d)) as f64;
    let data = dist
        .data
        .iter()
        .zip(&matte.data)
        .map(
            |(&d, &on)| {
                if on {
                    (depth_scale * radius * super::arc(d as f64, radius) / width_px as f64) as f32
                } else {
                    0.0
                }
            },
        )
        .collect();
    Ok((Grid::from_vec(matte.width, matte.height, data), width_px))
}

impl Node for SilhouetteDepth {
    fn kind(&self) -> &'static str {
        "silhouette_depth"
    }

    fn doc(&self) -> &'static str {
        "Depth and normals from the matte alone: a dome z = depth_scale sqrt(d (2R - d)) over the distance d of each \
         pixel to the contour, R the largest distance, so a disc becomes a hemisphere and contour pixels lie on \
         z = 0. Normals come from the depth by central differences. A baseline for depth_layers with the same ports \
         (the image is accepted and ignored). Assumes an orthographic view, a globally convex object as deep as its \
         outline is wide, and a back that mirrors the front through z = 0. Distances are in object widths."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::shape::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::optional("image", ValueType::Image, "ignored; accepted so this kind can replace depth_layers"),
            PortSpec::input("matte", ValueType::Mask, "the object's pixels O"),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output(
            "surface",
            ValueType::Surface,
            "front depth and normals, mirrored back, in object widths",
        )]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::float("depth_scale", 1.0, "height of the dome relative to a hemisphere over the outline")]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check()
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        p.check()?;
        let matte = &ctx.input::<MaskValue>("matte")?.0;
        // The image is optional and unused, but a wrong type on its port is still a wiring mistake.
        ctx.optional_input::<bssrdf_api::ImageValue>("image")?;
        let (depth, width_px) = dome(matte, p.depth_scale)?;
        let pixel_size = 1.0 / width_px as f64;
        let normals = super::normals_from_depth(&depth, matte, pixel_size);
        let surface = Surface::mirrored(DistanceUnit::ObjectWidth, pixel_size, matte.clone(), depth, normals);
        Ok(Outputs::from([("surface".to_string(), Value::Surface(surface))]))
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::*;
    use super::*;
    use bssrdf_api::Image;

    #[test]
    fn a_disc_becomes_a_hemisphere() {
        let (n, radius) = (160, 60.0);
        let matte = disc(n, radius);
        let out = run(&SilhouetteDepth, &[], vec![("matte", matte.clone().into())]).unwrap();
        let s = surface_of(&out);
        assert_surface_is_sound(&s);
        assert_eq!(s.unit, DistanceUnit::ObjectWidth);
        assert_eq!(s.pixel_size, 1.0 / 120.0);
        let truth = Grid::from_vec(
            n,
            n,
            (0..n * n)
                .map(|p| {
                    let [x, y] = matte.pixel_center(p, 1.0);
                    (radius * radius - x * x - y * y).max(0.0).sqrt() as f32
                })
                .collect(),
        );
        let r = pearson(&s.front_depth, &truth, &matte);
        println!("disc: Pearson r against sqrt(R^2 - rho^2) = {r:.5}");
        assert!(r >= 0.99, "{r}");
        // Half the width high, like the hemisphere, less the pixel or two between the
        // outline and the centres of the contour pixels, which sit on z = 0.
        let top = s.front_depth.data.iter().cloned().fold(0f32, f32::max) as f64;
        assert!(top < 0.5 && top > 0.5 - 2.0 / 120.0, "{top}");
        // Normals point away from the centre, as a sphere's.
        let c = super::super::contour(&matte);
        for p in (0..n * n).filter(|&p| matte.data[p] && !c[p]) {
            let [x, y] = matte.pixel_center(p, 1.0);
            let nrm = s.front_normals.data[p];
            assert!(nrm[0] as f64 * x + nrm[1] as f64 * y >= -1e-3, "{p}: {nrm:?}");
        }
        for p in (0..n * n).filter(|&p| c[p]) {
            assert_eq!(s.front_depth.data[p], 0.0);
        }
    }

    #[test]
    fn the_image_is_ignored_and_the_ports_match_depth_layers() {
        let matte = disc(50, 20.0);
        let plain = surface_of(&run(&SilhouetteDepth, &[], vec![("matte", matte.clone().into())]).unwrap());
        let mut image = Image::filled(50, 50, [0.3, 0.2, 0.1]);
        image.data[3] = [f32::NAN; 3];
        let with = surface_of(
            &run(&SilhouetteDepth, &[], vec![("image", image.into()), ("matte", matte.clone().into())]).unwrap(),
        );
        assert_eq!(plain, with);
        let ports = |node: &dyn Node| {
            let i: Vec<_> = node.inputs().iter().map(|p| (p.name.to_string(), p.ty, p.required)).collect();
            let o: Vec<_> = node.outputs().iter().map(|p| (p.name.to_string(), p.ty)).collect();
            (i, o)
        };
        assert_eq!(ports(&SilhouetteDepth), ports(&super::super::depth_layers::DepthLayers));
        assert_eq!(ports(&SilhouetteDepth), ports(&super::super::depth_from_file::DepthFromFile));
    }

    #[test]
    fn bad_inputs_are_errors() {
        let err = run(&SilhouetteDepth, &[], vec![("matte", Mask::filled(4, 4, false).into())]).unwrap_err().message;
        assert!(err.contains("empty"), "{err}");
        let err = run(&SilhouetteDepth, &[], vec![]).unwrap_err().message;
        assert!(err.contains("input `matte`"), "{err}");
        let err = run(&SilhouetteDepth, &[("depth_scale", num(-1.0))], vec![("matte", disc(9, 3.0).into())])
            .unwrap_err()
            .message;
        assert!(err.contains("parameter `depth_scale`"), "{err}");
        let err = run(&SilhouetteDepth, &[], vec![("image", disc(9, 3.0).into()), ("matte", disc(9, 3.0).into())])
            .unwrap_err()
            .message;
        assert!(err.contains("input `image`"), "{err}");
    }
}
