//! `composite`: put a render into a photograph through the object's matte (material
//! transfer, Figure 8 of the paper).

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    luminance, Image, ImageValue, MaskValue, Node, NodeError, ParamSpec, Params, PortSpec, RunContext, Value, ValueType,
};
use serde::Deserialize;

pub struct Composite;

#[derive(Deserialize)]
struct P {
    match_brightness: bool,
}

impl Node for Composite {
    fn kind(&self) -> &'static str {
        "composite"
    }

    fn doc(&self) -> &'static str {
        "Replaces the object in a photograph by a render of it: inside the matte the output is the render, \
         outside it the photograph. The light's power in a single photograph is unknown, so by default the \
         render is first scaled by one factor (shared by the three channels) that gives it the photograph's \
         mean luminance over the matte; the colour and the shading across the object are the render's. \
         The render must have the photograph's size (render the photograph's own estimated geometry)."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(1, &[crate::pairs::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("photo", ValueType::Image, "the photograph, linear RGB"),
            PortSpec::input("matte", ValueType::Mask, "the object's pixels in the photograph"),
            PortSpec::input("render", ValueType::Image, "the object rendered with the new material"),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("image", ValueType::Image, "the photograph with the object replaced")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::bool(
            "match_brightness",
            true,
            "scale the render to the photograph's mean luminance over the matte (the light's power is unknown)",
        )]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        params.decode::<P>().map(|_| ()).map_err(|e| NodeError::new(format!("parameters: {e}")))
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
        let photo: &ImageValue = ctx.input("photo")?;
        let matte: &MaskValue = ctx.input("matte")?;
        let render: &ImageValue = ctx.input("render")?;
        let size = |w: usize, h: usize| format!("{w}x{h}");
        for (port, w, h) in [("matte", matte.width, matte.height), ("render", render.width, render.height)] {
            if (w, h) != (photo.width, photo.height) {
                return Err(NodeError::input(
                    port,
                    format!(
                        "is {} but the photo is {}; connect images of the same resolution (for example both \
                         after the same downscale node)",
                        size(w, h),
                        size(photo.width, photo.height)
                    ),
                ));
            }
        }
        let object: Vec<usize> = (0..matte.data.len()).filter(|&i| matte.data[i]).collect();
        if object.is_empty() {
            return Err(NodeError::input("matte", "marks no pixel; there is no object to replace"));
        }
        let mean =
            |img: &Image| object.iter().map(|&i| luminance(img.data[i]) as f64).sum::<f64>() / object.len() as f64;
        let gain = if p.match_brightness {
            let (target, rendered) = (mean(photo), mean(render));
            if !(rendered.is_finite() && rendered > 0.0) {
                return Err(NodeError::input(
                    "render",
                    "is black (or not finite) over the matte, so its brightness cannot be matched; check the \
                     light and profile it was rendered with",
                ));
            }
            target / rendered
        } else {
            1.0
        };
        let mut out: Image = (**photo).clone();
        for &i in &object {
            out.data[i] = render.data[i].map(|v| (v as f64 * gain) as f32);
        }
        Ok(Outputs::from([("image".to_string(), Value::from(out))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::testing::run;
    use bssrdf_api::Grid;

    fn inputs(photo: Image, matte: bssrdf_api::Mask, render: Image) -> Vec<(&'static str, Value)> {
        vec![("photo", photo.into()), ("matte", matte.into()), ("render", render.into())]
    }

    #[test]
    fn the_object_is_replaced_at_the_photos_brightness() {
        let mut photo = Grid::filled(4, 3, [0.5f32, 0.4, 0.3]);
        let mut matte = Grid::filled(4, 3, false);
        let mut render = Grid::filled(4, 3, [0f32; 3]);
        for i in [5, 6] {
            matte.data[i] = true;
            photo.data[i] = [2.0, 2.0, 2.0];
            render.data[i] = [0.1, 0.2, 0.3];
        }
        render.data[6] = [0.3, 0.4, 0.5];
        let out = run(&Composite, &[], inputs(photo.clone(), matte.clone(), render.clone())).unwrap();
        let Value::Image(out) = &out["image"] else { panic!() };
        let mean_lum = (luminance(out.data[5]) + luminance(out.data[6])) / 2.0;
        assert!((mean_lum - 2.0).abs() < 1e-5, "{mean_lum}");
        // Colour and shading are the render's: one gain for every channel and pixel.
        let gain = out.data[5][0] / 0.1;
        for (i, c) in [(5, 1), (5, 2), (6, 0), (6, 2)] {
            assert!((out.data[i][c] - gain * render.data[i][c]).abs() < 1e-5);
        }
        for i in (0..12).filter(|i| ![5, 6].contains(i)) {
            assert_eq!(out.data[i], photo.data[i]);
        }
    }

    #[test]
    fn mismatched_sizes_empty_mattes_and_black_renders_are_named() {
        let photo = Grid::filled(4, 3, [0.5f32; 3]);
        let e = run(&Composite, &[], inputs(photo.clone(), Grid::filled(3, 3, true), photo.clone())).unwrap_err();
        assert!(e.message.contains("matte") && e.message.contains("3x3") && e.message.contains("4x3"), "{e}");
        let e = run(&Composite, &[], inputs(photo.clone(), Grid::filled(4, 3, false), photo.clone())).unwrap_err();
        assert!(e.message.contains("marks no pixel"), "{e}");
        let e = run(&Composite, &[], inputs(photo.clone(), Grid::filled(4, 3, true), Grid::filled(4, 3, [0f32; 3])))
            .unwrap_err();
        assert!(e.message.contains("render") && e.message.contains("black"), "{e}");
    }
}
