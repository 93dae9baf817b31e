//! `depth_layers`: the paper's depth from a single image (Section 4, after [KRFB06, Joh02]):
//! base and detail layers of the luminance, the base inflated against the contour, their
//! weighted sum as depth, normals from the depth, the back mirrored.
//!
//! The steps, over the object pixels only:
//!
//! 1. Luminance L (Rec. 709) of the linear image, and its range `lrange` over the matte.
//! 2. Base layer `base` = bilateral filter of L, sigma_spatial times the object width in
//!    pixels, sigma_intensity times `lrange` ([`super::bilateral`]); detail layer
//!    `detail` = (L - base) / lrange.
//! 3. The silhouette's inflation: `q` = h / max h with h the smooth Poisson inflation of
//!    the matte ([`super::inflation`]): 1 at the deepest point, falling to 0 on the
//!    silhouette, with no crease along the medial axis.
//! 4. Bas-relief choice: luminance says "dark is deep" \[KRFB06\] only up to a reversal of
//!    the whole signal. The reading kept is the one in which the base is brighter inside
//!    than at the contour (its correlation with `q` is >= 0), which is what global
//!    convexity asks; otherwise base and detail are negated.
//! 5. Inflation (the reshaping spline): with `b` = base rescaled to [0, 1] over the matte,
//!    `t = q (1 - shading + shading b)` rescaled to a maximum of 1, and
//!    `B = t^(1 / (2 inflation))`. At inflation 1 and shading 0 this is exactly the
//!    hemisphere over a disc and the ellipsoid over an ellipse (square root of the Poisson
//!    solution); a larger inflation swells the object towards a box, a smaller one flattens
//!    it towards a paraboloid (0.5) and a cone (below). The luminance shifts the bulge
//!    towards the brighter side by at most `shading` of the height.
//! 6. Depth `z = depth_scale D B (1 + detail_weight / base_weight detail)`, with D the depth
//!    that makes the object as deep as its outline is narrow (the minor axis of its second
//!    moments; exact for a sphere and for a prolate ellipsoid seen side on). The detail
//!    rides on the inflated base (scaled by B), so it vanishes on the silhouette, which
//!    lies on z = 0 as the paper assumes.
//! 7. Normals by the chain rule from the smooth fields (q, the base and the detail), not by
//!    differencing z, whose square-root rise at the silhouette differences badly.
//!
//! Distances are in object widths (the larger side of the matte's bounding box), the
//! paper's normalisation: `pixel_size` = 1 / width in pixels.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    luminance, DistanceUnit, Grid, Image, ImageValue, Mask, MaskValue, Node, NodeError, NormalMap, ParamSpec, Params,
    PortSpec, RunContext, ScalarMap, Surface, Value, ValueType,
};
use serde::Deserialize;

use super::bilateral::bilateral;
use super::inflation;
use crate::light::detect_lights::DetectLights;

pub struct DepthLayers;

#[derive(Clone, Debug, Deserialize)]
pub(crate) struct P {
    pub sigma_spatial: f64,
    pub sigma_intensity: f64,
    pub inflation: f64,
    pub shading: f64,
    pub base_weight: f64,
    pub detail_weight: f64,
    pub depth_scale: f64,
}

impl P {
    fn check(&self) -> Result<(), NodeError> {
        super::positive_up_to("sigma_spatial", self.sigma_spatial, 1.0)?;
        super::positive_up_to("sigma_intensity", self.sigma_intensity, 10.0)?;
        if self.inflation != 0.0 {
            super::in_range("inflation", self.inflation, 0.05, 20.0)?;
        }
        super::in_range("shading", self.shading, 0.0, 1.0)?;
        super::positive_up_to("base_weight", self.base_weight, 10.0)?;
        super::in_range("detail_weight", self.detail_weight, 0.0, 10.0)?;
        super::positive_up_to("depth_scale", self.depth_scale, 100.0)
    }
}

/// What the estimate found besides the depth, for the log and the tests.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Estimate {
    pub depth: ScalarMap,
    pub normals: NormalMap,
    pub width_px: usize,
    /// The luminance signal was negated to keep the object convex (step 3).
    pub reversed: bool,
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        ab += (x - ma) * (y - mb);
        aa += (x - ma) * (x - ma);
        bb += (y - mb) * (y - mb);
    }
    if aa > 0.0 && bb > 0.0 {
        ab / (aa * bb).sqrt()
    } else {
        0.0
    }
}

pub(crate) fn estimate(image: &Image, matte: &Mask, p: &P) -> Result<Estimate, NodeError> {
    let width_px = super::check_matte(matte)?;
    super::check_image(image, matte)?;
    let (w, h) = (matte.width, matte.height);
    let obj: Vec<usize> = (0..w * h).filter(|&i| matte.data[i]).collect();

    let lum: Vec<f32> =
        image.data.iter().zip(&matte.data).map(|(&rgb, &m)| if m { luminance(rgb) } else { 0.0 }).collect();
    let (lo, hi) = obj
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &i| (lo.min(lum[i] as f64), hi.max(lum[i] as f64)));
    let lrange = hi - lo;
    // A flat image carries no shading: the shape is the inflated silhouette alone.
    let flat = lrange.is_nan() || lrange <= 1e-12 * hi.abs().max(1e-30);
    // Neither layer is used with both weights at 0: skip the filter.
    let unused = p.shading == 0.0 && p.detail_weight == 0.0;
    let base = if flat || unused {
        lum.clone()
    } else {
        bilateral(&lum, &matte.data, w, h, p.sigma_spatial * width_px as f64, p.sigma_intensity * lrange)
    };
    let mut detail = vec![0f64; w * h];
    if !flat && !unused {
        for &i in &obj {
            detail[i] = (lum[i] - base[i]) as f64 / lrange;
        }
    }

    let field = inflation::poisson(matte);
    let hmax = obj.iter().map(|&i| field[i]).fold(0.0, f64::max);
    if !(hmax.is_finite() && hmax > 0.0) {
        return Err(NodeError::input("matte", "the object has no interior to inflate; check the matte"));
    }
    let q: Vec<f64> = field.iter().map(|v| v / hmax).collect();

    let (blo, bhi) = obj
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &i| (lo.min(base[i] as f64), hi.max(base[i] as f64)));
    let mut b: Vec<f64> = vec![0.0; w * h];
    if !flat && bhi > blo {
        for &i in &obj {
            b[i] = (base[i] as f64 - blo) / (bhi - blo);
        }
    }
    let reversed = {
        let bs: Vec<f64> = obj.iter().map(|&i| b[i]).collect();
        let qs: Vec<f64> = obj.iter().map(|&i| q[i]).collect();
        correlation(&bs, &qs) < 0.0
    };
    if reversed {
        for &i in &obj {
            b[i] = 1.0 - b[i];
            detail[i] = -detail[i];
        }
    }

    // The tilt towards the bright side: q scaled by 1 - shading + shading b, renormalised.
    let tilt: Vec<f64> = (0..w * h).map(|i| 1.0 - p.shading + p.shading * b[i]).collect();
    let tmax = obj.iter().map(|&i| q[i] * tilt[i]).fold(0.0, f64::max).max(1e-300);
    let exponent = 1.0 / (2.0 * p.inflation);
    let relief = p.detail_weight / p.base_weight;
    let aspect = inflation::aspect_ratio(matte);
    // The silhouette's depth in pixels: as deep as the outline is narrow (module doc of
    // `inflation`), times depth_scale.
    let top_px = p.depth_scale * (inflation::depth_factor(aspect) * hmax).sqrt();

    let grad_q = super::gradient(&q, matte, 1.0, true);
    let grad_b = super::gradient(&b, matte, 1.0, false);
    let grad_d = super::gradient(&detail, matte, 1.0, false);
    let mut depth = vec![0f32; w * h];
    let mut normals = vec![[0f32; 3]; w * h];
    for &i in &obj {
        let qn = (q[i] * tilt[i] / tmax).max(1e-300);
        let base_height = qn.powf(exponent);
        let m = 1.0 + relief * detail[i];
        depth[i] = (top_px * base_height * m / width_px as f64) as f32;
        // z = top B(qn) m, differentiated by the chain rule, in pixels per pixel.
        let d_b = exponent * base_height / qn;
        let grad = [0, 1].map(|a| {
            let d_qn = (grad_q[i][a] * tilt[i] + q[i] * p.shading * grad_b[i][a]) / tmax;
            top_px * (d_b * d_qn * m + base_height * relief * grad_d[i][a])
        });
        normals[i] = super::normal_of_gradient(grad).map(|v| v as f32);
    }
    if let Some(&i) = obj.iter().find(|&&i| !depth[i].is_finite() || !normals[i].iter().all(|v| v.is_finite())) {
        return Err(NodeError::new(format!(
            "the depth at (row {}, col {}) is not a finite number; check the image's range",
            i / w,
            i % w
        )));
    }
    tracing::debug!(width_px, reversed, flat, aspect, "depth from base and detail layers");
    Ok(Estimate {
        depth: Grid::from_vec(w, h, depth),
        normals: NormalMap(Grid::from_vec(w, h, normals)),
        width_px,
        reversed,
    })
}

impl Node for DepthLayers {
    fn kind(&self) -> &'static str {
        "depth_layers"
    }

    fn doc(&self) -> &'static str {
        "Depth and normals from a single image (Section 4, after [KRFB06]): the luminance over the matte is split by \
         a bilateral filter (sigma_spatial of the object width, sigma_intensity of the luminance range) into a base \
         layer and a detail layer; the silhouette is inflated smoothly (the square root of the Poisson solution \
         -lap h = 1 on the matte, exact for a sphere and for an ellipsoid as deep as its outline is narrow, with no \
         crease along the medial axis), B = t^(1 / (2 inflation)) with t = h / max h tilted by the normalised base \
         (`shading`), so the silhouette lies on z = 0 and the interior bulges; by default the inflation is \
         chosen from the shading, the ellipsoid's (1) unless a flatter-topped one (1.6, 2.5) fits the light \
         detection's shading model clearly better; the depth is depth_scale D B (1 + \
         detail_weight / base_weight detail), D the depth of an object as deep as its outline's minor axis, with the \
         luminance signal reversed if needed to keep the object globally convex (the bas-relief ambiguity). Normals \
         come from the smooth fields by the chain rule. Assumes an orthographic view, a globally convex object as \
         deep as it is narrow, whose silhouette lies on the image plane, \"dark is deep\" shading, and a back that \
         mirrors the front through z = 0. Distances are in object widths."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(
            4,
            &[crate::shape::inflation::VERSION, crate::shape::VERSION, crate::imageio::VERSION, DetectLights.version()],
        )
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::optional(
                "image",
                ValueType::Image,
                "linear RGB photograph; without it the shape is the inflated silhouette",
            ),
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
        vec![
            ParamSpec::float(
                "sigma_spatial",
                0.09,
                "spatial sigma of the bilateral filter, as a fraction of the object width (paper: 0.08-0.1)",
            ),
            ParamSpec::float(
                "sigma_intensity",
                0.4,
                "intensity sigma of the bilateral filter, as a fraction of the luminance range in the matte (paper: 0.3-0.5)",
            ),
            ParamSpec::float(
                "inflation",
                0.0,
                "exponent of the inflation curve B = t^(1 / (2 inflation)): 1 = the square root of the Poisson \
                 inflation (a disc becomes a hemisphere), larger = more swollen (towards a box), 0.5 = parabolic; 0 \
                 (the default) = chosen from the shading as `detect_lights` chooses its normals: 1 unless 1.6 or 2.5 \
                 explains the shading clearly better (1 without an image)",
            ),
            ParamSpec::float(
                "shading",
                0.0,
                "how much the base layer tilts the inflated shape towards its bright side, 0 (silhouette only) to 1; \
                 0 by default: on translucent objects the bright side is the lit side, not the near one",
            ),
            ParamSpec::float("base_weight", 0.8, "weight of the inflated base layer (paper: 0.8)"),
            ParamSpec::float(
                "detail_weight",
                0.0,
                "weight of the detail layer (paper: 0.2); 0 by default: subsurface light blurs the shading, and what \
                 detail is left is mostly noise; raise it for objects with a surface relief",
            ),
            ParamSpec::float(
                "depth_scale",
                1.0,
                "depth of the inflated base relative to an object as deep as its outline is narrow (the minor axis of \
                 the matte's second moments): 1 makes a sphere a sphere and an ellipse a prolate ellipsoid",
            ),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check()
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let mut p: P = ctx.params()?;
        p.check()?;
        let matte = &ctx.input::<MaskValue>("matte")?.0;
        let photo = ctx.optional_input::<ImageValue>("image")?;
        let image = match photo {
            Some(image) => image.0.clone(),
            // Without a photograph every pixel looks the same: the silhouette decides alone.
            None => Image::filled(matte.width, matte.height, [1.0; 3]),
        };
        let mut unchosen = None;
        if p.inflation == 0.0 {
            p.inflation = 1.0;
            if photo.is_some() {
                match crate::light::detect_lights::shading_swell(&image, matte) {
                    Ok(swell) => p.inflation = swell,
                    Err(e) => unchosen = Some(e.message),
                }
            }
            tracing::debug!(inflation = p.inflation, "inflation chosen from the shading");
        }
        // The estimate checks the inputs first: its errors name them better than the shading
        // fit's.
        let est = estimate(&image, matte, &p)?;
        if let Some(why) = unchosen {
            ctx.warn(format!(
                "the inflation could not be chosen from the shading ({why}), so the ellipsoid's (1) is used; set \
                 `inflation` to choose it"
            ));
        }
        let pixel_size = 1.0 / est.width_px as f64;
        let surface = Surface::mirrored(DistanceUnit::ObjectWidth, pixel_size, matte.clone(), est.depth, est.normals);
        Ok(Outputs::from([("surface".to_string(), Value::Surface(surface))]))
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::*;
    use super::*;

    /// The defaults with the inflation the node would choose for a shading-free sphere.
    fn defaults() -> P {
        P { inflation: 1.0, ..super::super::decode::<P>(&params(&DepthLayers, &[])).unwrap() }
    }

    fn inputs(image: &Image, matte: &Mask) -> Vec<(&'static str, Value)> {
        vec![("image", image.clone().into()), ("matte", matte.clone().into())]
    }

    /// Mean depth off the contour minus mean depth on it: > 0 for a convex object.
    fn bulge(depth: &ScalarMap, matte: &Mask) -> f64 {
        let c = super::super::contour(matte);
        let mean = |on: bool| {
            let v: Vec<f64> =
                (0..matte.len()).filter(|&p| matte.data[p] && c[p] == on).map(|p| depth.data[p] as f64).collect();
            v.iter().sum::<f64>() / v.len() as f64
        };
        mean(false) - mean(true)
    }

    /// The image with its shading turned upside down on the object: bright becomes dark.
    fn inverted(image: &Image, matte: &Mask) -> Image {
        let top = (0..matte.len())
            .filter(|&p| matte.data[p])
            .map(|p| image.data[p])
            .fold([0f32; 3], |m, v| [m[0].max(v[0]), m[1].max(v[1]), m[2].max(v[2])]);
        let data = (0..matte.len())
            .map(|p| if matte.data[p] { [0, 1, 2].map(|k| top[k] - image.data[p][k]) } else { [0.0; 3] })
            .collect();
        Grid::from_vec(matte.width, matte.height, data)
    }

    #[test]
    fn sphere_captures_correlate_with_the_true_depth() {
        for case in SPHERES {
            let Some((image, matte, truth, dir)) = capture(case) else { return };
            let t = std::time::Instant::now();
            let out = run(&DepthLayers, &[], inputs(&image, &matte)).unwrap();
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let s = surface_of(&out);
            let r = pearson(&s.front_depth, &truth, &matte);
            let est = estimate(&image, &matte, &defaults()).unwrap();
            let top = (0..matte.len()).filter(|&p| matte.data[p]).map(|p| s.front_depth.data[p]).fold(0f32, f32::max);
            let normals = crate::imageio::read_rgb(&dir.join("normal.exr")).unwrap();
            let mut err: Vec<f64> = (0..matte.len())
                .filter(|&p| matte.data[p])
                .map(|p| {
                    let d: f64 = (0..3).map(|k| (s.front_normals.data[p][k] * normals.data[p][k]) as f64).sum();
                    d.clamp(-1.0, 1.0).acos().to_degrees()
                })
                .collect();
            err.sort_by(f64::total_cmp);
            let median = err[err.len() / 2];
            println!(
                "{case}: Pearson r = {r:.4}, depth range {top:.3} object widths, normals median error {median:.1} deg, \
                 reversed {}, node {ms:.1} ms",
                est.reversed
            );
            assert!(r >= 0.9, "{case}: r = {r}");
            assert!(median < 3.0, "{case}: {median}");
            assert_eq!(s.unit, DistanceUnit::ObjectWidth);
            assert!((s.pixel_size - 1.0 / est.width_px as f64).abs() < 1e-12);
            assert!((0.4..0.6).contains(&top), "{case}: {top}");
            assert!(bulge(&s.front_depth, &matte) > 0.2);
            assert_surface_is_sound(&s);
            // The silhouette lies on z = 0: contour pixel centres, half a pixel inside it, are
            // low (a sphere's rise steeply there).
            let c = super::super::contour(&matte);
            assert!((0..matte.len()).filter(|&p| c[p]).all(|p| s.front_depth.data[p] < 0.12), "{case}");
            if case == "marble-sphere-key" {
                write_depth_png(&s.front_depth, &matte, std::path::Path::new("/tmp/depth_layers-marble-sphere.png"));
            }
        }
    }

    #[test]
    fn inverted_shading_still_gives_a_convex_depth() {
        let key = [-0.45047324549222567, 0.45047324549222567, 0.7708097756200306];
        let (matte, truth, _, image) = sphere(160, 1.0, 60.0, key);
        let mut cases = vec![("lambertian sphere", image, matte, truth)];
        if let Some((image, matte, truth, _)) = capture("apple-sphere-key") {
            cases.push(("apple-sphere-key", image, matte, truth));
        }
        for (name, image, matte, truth) in cases {
            for shading in [0.3, 1.0] {
                let mut p = defaults();
                p.shading = shading;
                let upright = estimate(&image, &matte, &p).unwrap();
                let flipped = estimate(&inverted(&image, &matte), &matte, &p).unwrap();
                let (r0, r1) = (pearson(&upright.depth, &truth, &matte), pearson(&flipped.depth, &truth, &matte));
                println!("{name}, shading {shading}: r = {r0:.4} upright, {r1:.4} inverted");
                assert!(!upright.reversed && flipped.reversed, "{name}");
                assert!(bulge(&flipped.depth, &matte) > 0.2, "{name}");
                assert!(flipped.depth.data.iter().all(|&z| z >= 0.0), "{name}");
                if shading == 0.3 {
                    assert!(r1 >= 0.9, "{name}: {r1}");
                }
                // Reversing undoes the inversion: the two readings agree.
                assert!(pearson(&upright.depth, &flipped.depth, &matte) > 0.999, "{name}");
            }
        }
    }

    /// Centroid (x, y) of a depth map, in pixels from the grid centre.
    fn centroid(z: &ScalarMap, matte: &Mask) -> [f64; 2] {
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        for p in (0..matte.len()).filter(|&p| matte.data[p]) {
            let [x, y] = matte.pixel_center(p, 1.0);
            let w = z.data[p] as f64;
            sx += w * x;
            sy += w * y;
            sw += w;
        }
        [sx / sw, sy / sw]
    }

    #[test]
    fn the_bulge_leans_towards_the_bright_side() {
        // Lit from the upper left, "dark is deep" lifts the upper left; the silhouette
        // alone is centred.
        let (matte, _, _, image) = sphere(160, 1.0, 60.0, [-0.6, 0.6, 0.53]);
        let layers = estimate(&image, &matte, &P { shading: 0.3, ..defaults() }).unwrap();
        let (dome, _) = super::super::silhouette_depth::dome(&matte, 1.0).unwrap();
        let [dx, dy] = centroid(&dome, &matte);
        assert!(dx.abs() < 0.1 && dy.abs() < 0.1, "{dx} {dy}");
        let [x, y] = centroid(&layers.depth, &matte);
        println!("centroid of the depth lit from the upper left: ({x:.2}, {y:.2}) px");
        assert!(x < -0.5 && y > 0.5 && (x + y).abs() < 0.1, "{x} {y}");
        let none = estimate(&image, &matte, &P { shading: 0.0, ..defaults() }).unwrap();
        let [x0, _] = centroid(&none.depth, &matte);
        assert!(x0 > x + 0.5, "{x0} vs {x}");
    }

    #[test]
    fn image_detail_becomes_relief() {
        let (matte, _, _, image) = sphere(160, 1.0, 60.0, [0.0, 0.0, 1.0]);
        // A small bright spot 20 px right of the centre.
        let mut spotted = image.clone();
        for p in (0..matte.len()).filter(|&p| matte.data[p]) {
            let [x, y] = matte.pixel_center(p, 1.0);
            let g = 0.2 * (-((x - 20.0).powi(2) + y * y) / (2.0 * 2.0 * 2.0)).exp() as f32;
            spotted.data[p] = spotted.data[p].map(|c| c + g);
        }
        let relief = P { detail_weight: 0.2, ..defaults() };
        let plain = estimate(&image, &matte, &relief).unwrap();
        let bumpy = estimate(&spotted, &matte, &relief).unwrap();
        let rise = |x: f64, y: f64| {
            let p = (0..matte.len()).find(|&p| matte.pixel_center(p, 1.0) == [x, y]).unwrap();
            (bumpy.depth.data[p] - plain.depth.data[p]) as f64
        };
        let (at, away) = (rise(20.5, 0.5), rise(-20.5, 0.5));
        println!("relief of a bright spot: {at:.4} object widths on it, {away:.4} across the object");
        assert!(at > 0.005 && away.abs() < at / 4.0, "{at} {away}");
        // Without the detail layer the spot barely shows.
        let smooth = defaults();
        let (p0, p1) = (estimate(&image, &matte, &smooth).unwrap(), estimate(&spotted, &matte, &smooth).unwrap());
        let p = (0..matte.len()).find(|&p| matte.pixel_center(p, 1.0) == [20.5, 0.5]).unwrap();
        assert!(((p1.depth.data[p] - p0.depth.data[p]) as f64).abs() < at / 3.0);
    }

    #[test]
    fn without_shading_the_layers_are_the_inflated_silhouette() {
        let matte = disc(90, 30.0);
        let alone = surface_of(&run(&DepthLayers, &[], vec![("matte", matte.clone().into())]).unwrap());
        let flat = surface_of(&run(&DepthLayers, &[], inputs(&Image::filled(90, 90, [0.4; 3]), &matte)).unwrap());
        assert_eq!(alone, flat);
        // A disc inflates to the hemisphere, without the crease at the centre that a dome
        // over the distance to the contour has.
        let hemisphere = Grid::from_vec(
            90,
            90,
            (0..matte.len())
                .map(|p| {
                    let [x, y] = matte.pixel_center(p, 1.0);
                    (900.0 - x * x - y * y).max(0.0).sqrt() as f32
                })
                .collect(),
        );
        let r = pearson(&alone.front_depth, &hemisphere, &matte);
        assert!(r > 0.999, "{r}");
        // More inflation swells the shape: higher everywhere between the contour and the top.
        let fat = estimate(&Image::filled(90, 90, [0.4; 3]), &matte, &P { inflation: 3.0, ..defaults() }).unwrap();
        let c = super::super::contour(&matte);
        for p in (0..matte.len()).filter(|&p| matte.data[p] && !c[p]) {
            assert!(fat.depth.data[p] >= alone.front_depth.data[p] - 1e-6);
        }
    }

    #[test]
    fn bad_inputs_and_parameters_are_errors() {
        let matte = disc(20, 8.0);
        let image = Image::filled(20, 20, [0.5; 3]);
        let e = run(&DepthLayers, &[], inputs(&image, &Mask::filled(20, 20, false))).unwrap_err().message;
        assert!(e.contains("empty"), "{e}");
        let e = run(&DepthLayers, &[], inputs(&Image::filled(21, 20, [0.5; 3]), &matte)).unwrap_err().message;
        assert!(e.contains("21x20"), "{e}");
        let mut nan = image.clone();
        nan.data[210] = [f32::NAN, 0.0, 0.0];
        let e = run(&DepthLayers, &[], inputs(&nan, &matte)).unwrap_err().message;
        assert!(e.contains("NaN") && e.contains("(row 10, col 10)"), "{e}");
        for (name, v) in [
            ("sigma_spatial", 0.0),
            ("sigma_intensity", -1.0),
            ("inflation", 0.01),
            ("shading", 1.5),
            ("detail_weight", -0.1),
            ("depth_scale", f64::NAN),
        ] {
            let e = DepthLayers.check_params(&params(&DepthLayers, &[(name, num(v))])).unwrap_err().message;
            assert!(e.contains(&format!("parameter `{name}`")), "{name}: {e}");
        }
        let both = params(&DepthLayers, &[("base_weight", num(0.0)), ("detail_weight", num(0.0))]);
        assert!(DepthLayers.check_params(&both).is_err());
        // Huge and tiny radiances are fine: only relative luminance matters.
        for scale in [1e-30f32, 1e30] {
            let (m, truth, _, img) = sphere(64, 1.0, 25.0, [0.0, 0.0, 1.0]);
            let img = Grid::from_vec(64, 64, img.data.iter().map(|v| v.map(|c| c * scale)).collect());
            let est = estimate(&img, &m, &defaults()).unwrap();
            assert!(pearson(&est.depth, &truth, &m) > 0.95);
        }
    }

    /// By default the inflation follows the shading: a soap bar (a superellipsoid of
    /// exponent 4, as deep as it is narrow) rendered in marble under a key light comes out
    /// flatter-topped and closer to its true depth than the ellipsoid's inflation makes it,
    /// and a sphere keeps the ellipsoid's.
    #[test]
    fn the_inflation_follows_the_shading() {
        use crate::render::{analytic_surface::AnalyticSurface, dipole_profile::DipoleProfile, render::Render};
        use crate::testing::{string, vec3};
        let key = Value::LightSet(crate::pairs::testing::key_light());
        let material = run(&DipoleProfile, &[("material", string("marble"))], vec![]).unwrap();
        let depth_error = |shape: &str, radii: [f64; 3], inflation: f64| {
            let geometry = run(
                &AnalyticSurface,
                &[("shape", string(shape)), ("radii", vec3(radii)), ("exponent", num(4.0))],
                vec![],
            )
            .unwrap();
            let image = run(
                &Render,
                &[],
                vec![
                    ("profile", material["profile"].clone()),
                    ("surface", geometry["surface"].clone()),
                    ("lights", key.clone()),
                ],
            )
            .unwrap();
            let estimate = run(
                &DepthLayers,
                &[("inflation", num(inflation))],
                vec![("image", image["image"].clone()), ("matte", geometry["matte"].clone())],
            )
            .unwrap();
            let (Value::Surface(truth), Value::Surface(est)) = (&geometry["surface"], &estimate["surface"]) else {
                panic!("surfaces")
            };
            // Both in mm (the estimate is in object widths), compared after an offset.
            let width_mm = truth.pixel_size / est.pixel_size;
            let pixels: Vec<usize> = (0..truth.mask.len()).filter(|&p| truth.mask.data[p]).collect();
            let d: Vec<f64> = pixels
                .iter()
                .map(|&p| est.front_depth.data[p] as f64 * width_mm - truth.front_depth.data[p] as f64)
                .collect();
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            (d.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt() / width_mm
        };
        let soap = [12.0, 8.0, 8.0];
        let (chosen, ellipsoid) = (depth_error("superellipsoid", soap, 0.0), depth_error("superellipsoid", soap, 1.0));
        assert!(chosen < 0.7 * ellipsoid, "soap bar: depth error {chosen} of the width, {ellipsoid} with inflation 1");
        let sphere = [9.0, 9.0, 9.0];
        assert_eq!(depth_error("sphere", sphere, 0.0), depth_error("sphere", sphere, 1.0));
    }
}
