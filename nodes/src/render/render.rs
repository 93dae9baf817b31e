//! `render`: the forward model of Eq. 3 for any diffusion profile, the "dipole renderer"
//! that makes exact test inputs and re-renders estimates.
//!
//! Rd is tabulated per channel as a [`ProfileTable`] ([`super::table`]).
//!
//! The sum over all pairs is O(n^2) (2 x 23,000^2 pairs on a 200-pixel sphere). By default
//! the far field is summarised instead ([`Accuracy::Fast`], [`super::far_field`]);
//! `exact: true` keeps the all-pairs sum ([`forward`]).
//!
//! Every receiver's sum is made by one thread, in a fixed order, so both paths are
//! deterministic.

/// This kind's version, with that of the shared code it runs; other kinds that call its
/// functions compose it into theirs.
pub const VERSION: u32 = bssrdf_api::compose_version(
    3,
    &[
        crate::pairs::VERSION,
        crate::assemble::system::VERSION,
        crate::optics::VERSION,
        crate::assemble::irradiance_maps::VERSION,
    ],
);

use bssrdf_api::node::Outputs;
#[cfg(test)]
use bssrdf_api::ChannelProfile;
use bssrdf_api::{
    DistanceUnit, Grid, Image, Irradiance, Node, NodeError, ParamSpec, Params, PortSpec, Profile, Progress, RunContext,
    Surface, Value, ValueType,
};
use rayon::prelude::*;
use serde::Deserialize;

use super::far_field::{fast_opening, forward_far};
pub(crate) use super::table::profile_table;
pub use super::table::{TABLE_BITS, TABLE_MIN_EXP};
use crate::assemble::irradiance_maps::{check_eta, compute, light_directions, resolve_eta};
use crate::pairs::pyramid::block_order;
use crate::pairs::{
    check_surface, dispatch, mask_width_px, sweep, Kernel, ProfileTable, Receivers, Sources, TableRender,
};

pub struct Render;

#[derive(Deserialize)]
struct P {
    eta: f64,
    specular: f64,
    shininess: f64,
    exact: bool,
}

/// Checked parameters.
struct Settings {
    eta: f64,
    highlight: Option<Phong>,
    accuracy: Accuracy,
}

fn decode(params: &Params) -> Result<Settings, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    let eta = check_eta(p.eta, "eta", false)?;
    if !(p.specular.is_finite() && p.specular >= 0.0) {
        return Err(NodeError::param("specular", format!("must be a finite number >= 0, got {}", p.specular)));
    }
    if !(p.shininess.is_finite() && p.shininess >= 1.0) {
        return Err(NodeError::param("shininess", format!("must be a finite number >= 1, got {}", p.shininess)));
    }
    let highlight = (p.specular > 0.0).then_some(Phong { strength: p.specular, exponent: p.shininess });
    let accuracy = if p.exact { Accuracy::Exact } else { Accuracy::Fast };
    Ok(Settings { eta, highlight, accuracy })
}

/// A Phong highlight, the surface reflection the paper's figures add to the subsurface light.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Phong {
    /// Radiance per unit irradiance at the mirror direction, 1/sr.
    pub strength: f64,
    pub exponent: f64,
}

impl Phong {
    /// Add the highlight of every light to the object pixels of `image`. The view is
    /// orthographic down -z, so the viewer is at (0, 0, 1) from every point.
    pub(crate) fn add_to(&self, image: &mut Image, surface: &Surface, lights: &[([f64; 3], [f64; 3])]) {
        let normals = &surface.front_normals.0.data;
        image.data.par_iter_mut().enumerate().filter(|(p, _)| surface.mask.data[*p]).for_each(|(p, px)| {
            let n = normals[p].map(|v| v as f64);
            for (l, intensity) in lights {
                let cos = n[0] * l[0] + n[1] * l[1] + n[2] * l[2];
                if cos <= 0.0 {
                    continue;
                }
                // z of the mirror direction 2 (n.l) n - l, its cosine with the viewer.
                let mirror_z = 2.0 * cos * n[2] - l[2];
                if mirror_z <= 0.0 {
                    continue;
                }
                let s = self.strength * mirror_z.powf(self.exponent) * cos;
                for c in 0..3 {
                    px[c] += (s * intensity[c]) as f32;
                }
            }
        });
    }
}

/// Receivers per task of the parallel loop.
const BLOCK: usize = 32;

struct RenderJob<'a> {
    src: &'a Sources,
    rec: &'a Receivers,
    table: &'a ProfileTable,
    first: usize,
    out: &'a mut [[f64; 3]],
}

impl Kernel for RenderJob<'_> {
    #[inline(always)]
    fn run(&mut self) {
        for (b, out) in self.out.iter_mut().enumerate() {
            let i = self.first + b;
            let mut tr = TableRender::new(self.table);
            sweep(self.src, self.rec.x[i], self.rec.y[i], self.rec.z[i], &mut tr);
            let (ft, total) = (self.rec.ft_over_pi[i], tr.total());
            for c in 0..3 {
                out[c] = ft * total[c];
            }
        }
    }
}

/// L_i of Eq. 3 for every receiver, Rd from `table`.
/// `progress` advances by one per receiver.
pub(crate) fn forward(src: &Sources, rec: &Receivers, table: &ProfileTable, progress: &Progress) -> Vec<[f64; 3]> {
    let mut out = vec![[0.0; 3]; rec.len()];
    out.par_chunks_mut(BLOCK).enumerate().for_each(|(blk, out)| {
        let receivers = out.len() as u64;
        dispatch(&mut RenderJob { src, rec, table, first: blk * BLOCK, out });
        progress.advance(receivers);
    });
    out
}

/// How [`render_image_with`] evaluates the sum over sources.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Accuracy {
    /// Every pair, as assembly sees them: a raw profile renders to exactly `A w`.
    Exact,
    /// The far field with the opening the profile needs for 1e-3 relative RMS
    /// ([`OPEN_SMOOTH`] or [`OPEN_JUMPS`]).
    ///
    /// [`OPEN_SMOOTH`]: super::far_field::OPEN_SMOOTH
    /// [`OPEN_JUMPS`]: super::far_field::OPEN_JUMPS
    Fast,
}

/// Check a profile's numbers and shapes so that evaluating it cannot fail.
pub(crate) fn check_profile(profile: &Profile, port: &str) -> Result<(), NodeError> {
    if profile.channels.len() != 3 {
        return Err(NodeError::input(port, format!("has {} channels, expected 3 (R, G, B)", profile.channels.len())));
    }
    for (c, ch) in profile.channels.iter().enumerate() {
        let bad = |what: &str| Err(NodeError::input(port, format!("channel {c}: {what}")));
        if let Some((basis, w)) = &ch.raw {
            if !(basis.radius.is_finite() && basis.radius > 0.0) || basis.count == 0 {
                return bad("the raw basis needs a radius > 0 and at least one function");
            }
            if w.len() != basis.count || !w.iter().all(|v| v.is_finite()) {
                return bad("the raw weights must be finite, one per basis function");
            }
        }
        if let Some(curve) = &ch.smooth {
            let n = curve.knots.len();
            if n == 0 || curve.values.len() != n || curve.slopes.len() != n {
                return bad("the smooth curve needs as many values and slopes as knots, at least one");
            }
            if !curve.knots.iter().chain(&curve.values).chain(&curve.slopes).all(|v| v.is_finite()) {
                return bad("the smooth curve holds a non-finite number");
            }
            if curve.knots.windows(2).any(|k| k[1] <= k[0]) || curve.knots[0] < 0.0 {
                return bad("the smooth curve's knots must be >= 0 and increasing");
            }
        }
        if let Some(d) = &ch.dipole {
            let ok = d.sigma_s_prime.is_finite()
                && d.sigma_s_prime > 0.0
                && d.sigma_a.is_finite()
                && d.sigma_a >= 0.0
                && d.eta.is_finite()
                && d.eta > 0.0;
            if !ok {
                return bad("the dipole needs sigma_s' > 0, sigma_a >= 0 and eta > 0");
            }
        }
    }
    Ok(())
}

/// The profile in the surface's unit: an object-width profile is scaled by the object's
/// width (Eq. 11); a millimetre profile cannot be placed on an object-width surface.
pub(crate) fn profile_in_surface_unit(profile: &Profile, surface: &Surface, port: &str) -> Result<Profile, NodeError> {
    match (profile.unit, surface.unit) {
        (a, b) if a == b => Ok(profile.clone()),
        (DistanceUnit::ObjectWidth, DistanceUnit::Mm) => {
            let width = mask_width_px(&surface.mask) as f64 * surface.pixel_size;
            let mut p = profile.scaled(width);
            p.unit = DistanceUnit::Mm;
            Ok(p)
        }
        (a, b) => Err(NodeError::input(
            port,
            format!(
                "is in {} but the surface is in {}; its size in mm is unknown, so scale the profile first",
                a.as_str(),
                b.as_str()
            ),
        )),
    }
}

/// The image of the forward model: L on every mask pixel, zero elsewhere, with the far
/// field summarised ([`Accuracy::Fast`], within 1e-3 relative RMS of the exact sum).
#[cfg(test)]
pub(crate) fn render_image(surface: &Surface, irradiance: &Irradiance, profile: &Profile) -> Image {
    render_image_with(surface, irradiance, profile, Accuracy::Fast, &Progress::silent())
}

/// The image of the forward model with a choice between the exact all-pairs sum and the far
/// field; `progress` advances by one per object pixel.
pub(crate) fn render_image_with(
    surface: &Surface,
    irradiance: &Irradiance,
    profile: &Profile,
    accuracy: Accuracy,
    progress: &Progress,
) -> Image {
    // Row-major sources: neighbours in the sweep have close distances and share table rows.
    let src = Sources::with_order(surface, irradiance, false);
    let max_u = src.max_distance_px().powi(2);
    let table = profile_table(&profile.channels, surface.pixel_size, max_u);
    let (rec, l) = match accuracy {
        Accuracy::Exact => {
            let pixels: Vec<u32> =
                (0..surface.mask.len()).filter(|&p| surface.mask.data[p]).map(|p| p as u32).collect();
            let rec = Receivers::new(surface, irradiance, pixels);
            let l = forward(&src, &rec, &table, progress);
            (rec, l)
        }
        Accuracy::Fast => {
            let open = fast_opening(profile);
            let (pixels, blocks) = block_order(&surface.mask);
            let rec = Receivers::new(surface, irradiance, pixels);
            let size = (surface.width(), surface.height());
            let l = forward_far(&src, &rec, &blocks, &table, size, open, progress);
            (rec, l)
        }
    };
    let mut image = Grid::filled(surface.width(), surface.height(), [0f32; 3]);
    for (&p, v) in rec.pixel.iter().zip(&l) {
        image.data[p as usize] = [v[0] as f32, v[1] as f32, v[2] as f32];
    }
    image
}

impl Node for Render {
    fn kind(&self) -> &'static str {
        "render"
    }

    fn doc(&self) -> &'static str {
        "Renders the forward model of Eq. 3 for a diffusion profile: for every object pixel i, L_i = \
         Ft(eta, n_i.z)/pi * sum over all object pixels j of [Rd(|p_i - p_j|) E_j dA_j + Rd(|p_i - b_j|) Eb_j dA_j], \
         per RGB channel, with Rd the profile's best representation (smoothed curve, then dipole, then raw \
         basis), E and Eb the irradiance maps with entry Fresnel for the given lights and \
         dA_j = pixel_size^2 / max(|n_j.z|, 0.05). Assumes an orthographic view down -z, distant unshadowed \
         lights and the surface's back (by default the front mirrored through z = 0). Rd is tabulated in \
         r^2 with cubic pieces, accurate to about 1e-6 for a dipole. By default near pairs are summed \
         exactly and far tiles of 4^k x 4^k source pixels through their weight, centroid and second \
         moments (an opening-angle criterion), which keeps the image within 1e-3 relative RMS over the mask \
         of the exact sum for dipoles and raw piecewise-constant profiles at about a tenth of the time; \
         `exact: true` sums all pairs. A profile in object widths is scaled \
         to a millimetre surface by the object's width. Zero off the mask. `specular` > 0 adds a Phong \
         highlight, as the paper's figures do; it is off by default so that renders are subsurface light only."
    }

    fn version(&self) -> u32 {
        VERSION
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("profile", ValueType::Profile, "the diffusion profile Rd to render"),
            PortSpec::input("surface", ValueType::Surface, "the object's front and back geometry"),
            PortSpec::input("lights", ValueType::LightSet, "distant lights"),
            PortSpec::optional("eta", ValueType::Scalar, "relative index of refraction; overrides the parameter"),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("image", ValueType::Image, "the rendered radiance, zero off the mask")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::float("eta", 1.3, "relative index of refraction for the Fresnel terms"),
            ParamSpec::float(
                "specular",
                0.0,
                "strength of an added Phong highlight, radiance per unit irradiance at the mirror direction \
                 (1/sr); 0 (the default) renders subsurface light only",
            ),
            ParamSpec::float("shininess", 50.0, "Phong exponent of the highlight, >= 1"),
            ParamSpec::bool(
                "exact",
                false,
                "sum every pair of pixels (slow, O(n^2); a raw profile then renders to exactly A w of its \
                 assembly) instead of summarising far tiles (within 1e-3 relative RMS, about 10x faster)",
            ),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let settings = decode(ctx.params)?;
        let eta = resolve_eta(ctx, settings.eta)?;
        let surface: &Surface = ctx.input("surface")?;
        check_surface(surface, "surface")?;
        let lights = light_directions(ctx.input("lights")?, "lights")?;
        let profile: &Profile = ctx.input("profile")?;
        check_profile(profile, "profile")?;
        let profile = profile_in_surface_unit(profile, surface, "profile")?;
        let irradiance = compute(surface, &lights, eta);
        let progress = ctx.progress(surface.mask.data.iter().filter(|&&m| m).count() as u64);
        let mut image = render_image_with(surface, &irradiance, &profile, settings.accuracy, &progress);
        if let Some(phong) = settings.highlight {
            phong.add_to(&mut image, surface, &lights);
        }
        Ok(Outputs::from([("image".to_string(), Value::from(image))]))
    }
}

/// A raw piecewise-constant profile, for tests of assembly against rendering.
#[cfg(test)]
pub(crate) fn raw_profile(basis: bssrdf_api::Basis, weights: [Vec<f64>; 3]) -> Profile {
    Profile {
        unit: DistanceUnit::Mm,
        channels: weights.into_iter().map(|w| ChannelProfile { raw: Some((basis, w)), ..Default::default() }).collect(),
    }
}

/// A profile of three dipoles, for the tests of the table, the far field and the node.
#[cfg(test)]
pub(super) fn dipole_profile(d: [bssrdf_api::DipoleParams; 3]) -> Profile {
    Profile {
        unit: DistanceUnit::Mm,
        channels: d.iter().map(|d| ChannelProfile { dipole: Some(*d), ..Default::default() }).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::material;
    use crate::pairs::testing::{groundtruth, key_light, run, sphere};
    use bssrdf_api::{Basis, BasisKind, Light, LightSet, NormalMap};

    /// Read a capture's geometry and image the way the shared README describes them.
    fn load_capture(dir: &std::path::Path) -> (Surface, Image, serde_json::Value) {
        let case: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
        let ps = case["mm_per_pixel"].as_f64().unwrap();
        let read_rgb = |name: &str| {
            let img = exr::prelude::read_first_rgba_layer_from_file(
                dir.join(name),
                |res, _| (res.width(), res.height(), vec![[0f32; 3]; res.width() * res.height()]),
                |(w, _, px): &mut (usize, usize, Vec<[f32; 3]>), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
                    px[pos.y() * *w + pos.x()] = [r, g, b];
                },
            )
            .unwrap();
            let (w, h, px) = img.layer_data.channel_data.pixels;
            Grid::from_vec(w, h, px)
        };
        let normals = read_rgb("normal.exr");
        let image = read_rgb("image.exr");
        let depth_img = exr::prelude::read_first_flat_layer_from_file(dir.join("depth.exr")).unwrap();
        let layer = &depth_img.layer_data;
        let (w, h) = (layer.size.width(), layer.size.height());
        let depth: Vec<f32> = layer.channel_data.list[0].sample_data.values_as_f32().collect();
        let matte = image::open(dir.join("matte.png")).unwrap().to_luma8();
        let mask: Vec<bool> = matte.pixels().map(|p| p.0[0] > 127).collect();
        let mask = Grid::from_vec(w, h, mask);
        let depth = Grid::from_vec(w, h, depth);
        (Surface::mirrored(DistanceUnit::Mm, ps, mask, depth, NormalMap(normals)), image, case)
    }

    #[test]
    fn renders_the_shared_dipole_captures_to_1e4() {
        let Some(geometry) = groundtruth("apple-sphere-key") else { return };
        let (surface, _, _) = load_capture(&geometry);
        for case in ["dipole-potato-sphere-key", "dipole-marble-sphere-key"] {
            let Some(dir) = groundtruth(case) else { return };
            let (_, want, info) = load_capture(&dir);
            let mat = material(info["material"].as_str().unwrap()).unwrap();
            let eta = info["eta"].as_f64().unwrap();
            let d: Vec<f64> =
                info["light_direction_towards_light"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            let lights = LightSet { lights: vec![Light { direction: [d[0], d[1], d[2]], intensity: [1.0; 3] }] };
            let out = run(
                &Render,
                &[("eta", crate::pairs::testing::num(eta)), ("exact", ron::Value::Bool(true))],
                vec![
                    ("profile", Value::Profile(dipole_profile(mat.dipoles(eta)))),
                    ("surface", surface.clone().into()),
                    ("lights", lights.into()),
                ],
            )
            .unwrap();
            let Value::Image(got) = &out["image"] else { panic!("not an image") };
            let (mut num, mut den) = (0f64, 0f64);
            for p in (0..surface.mask.len()).filter(|&p| surface.mask.data[p]) {
                for c in 0..3 {
                    let (g, w) = (got.data[p][c] as f64, want.data[p][c] as f64);
                    num += (g - w).powi(2);
                    den += w * w;
                }
            }
            let rel = (num / den).sqrt();
            println!("{case}: relative RMS {rel:.2e}");
            // The captures store f32: the renderer agrees with them to f32 precision.
            assert!(rel < 1e-5, "{case}: relative RMS {rel}");
            assert!(got.data.iter().zip(&surface.mask.data).all(|(v, m)| *m || *v == [0.0; 3]));
        }
    }

    #[test]
    fn exact_is_the_all_pairs_sum_and_the_far_field_is_deterministic() {
        let s = crate::pairs::testing::bumpy(48, 0.2);
        let profile = dipole_profile(material("skin1").unwrap().dipoles(1.3));
        let render_with = |exact: bool| {
            let out = run(
                &Render,
                &[("exact", ron::Value::Bool(exact))],
                vec![
                    ("profile", Value::Profile(profile.clone())),
                    ("surface", s.clone().into()),
                    ("lights", key_light().into()),
                ],
            )
            .unwrap();
            let Value::Image(i) = &out["image"] else { panic!("not an image") };
            i.0.clone()
        };
        // The all-pairs sum as the node computed it before the far field existed.
        let irr = compute(&s, &light_directions(&key_light(), "lights").unwrap(), 1.3);
        let src = Sources::with_order(&s, &irr, false);
        let pixels: Vec<u32> = (0..s.mask.len()).filter(|&p| s.mask.data[p]).map(|p| p as u32).collect();
        let rec = Receivers::new(&s, &irr, pixels);
        let table = profile_table(&profile.channels, s.pixel_size, src.max_distance_px().powi(2));
        let l = forward(&src, &rec, &table, &Progress::silent());
        let exact = render_with(true);
        for (&p, v) in rec.pixel.iter().zip(&l) {
            assert_eq!(exact.data[p as usize], [v[0] as f32, v[1] as f32, v[2] as f32]);
        }
        let (a, b) = (render_with(false), render_with(false));
        assert_eq!(a.data, b.data, "the far field does not depend on scheduling");
        assert_ne!(a.data, exact.data, "the default is the far field");
    }

    #[test]
    fn raw_profile_renders_to_a_times_w() {
        use crate::assemble::system::assemble;
        let s = sphere(33, 0.3, 4.5);
        let lights = light_directions(&key_light(), "lights").unwrap();
        let irr = compute(&s, &lights, 1.3);
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 12, radius: 6.0 };
        let w: [Vec<f64>; 3] = std::array::from_fn(|c| (0..12).map(|h| (-(h as f64) * 0.4 - c as f64).exp()).collect());
        let image = render_image_with(&s, &irr, &raw_profile(basis, w.clone()), Accuracy::Exact, &Progress::silent());
        let pixels: Vec<u32> = (0..s.mask.len()).filter(|&p| s.mask.data[p]).map(|p| p as u32).collect();
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, pixels.clone());
        for projection in [false, true] {
            let rows = assemble(&s, &src, &rec, basis, projection, true, &bssrdf_api::Progress::silent()).rows;
            for (i, &p) in pixels.iter().enumerate() {
                for c in 0..3 {
                    let aw: f64 = (0..12).map(|h| rows[(i * 3 + c) * 12 + h] * w[c][h]).sum();
                    let got = image.data[p as usize][c] as f64;
                    assert!((got - aw).abs() <= 2e-7 * aw.abs(), "pixel {p} channel {c}: {got} vs {aw}");
                }
            }
        }
    }

    #[test]
    fn object_width_profiles_are_scaled_and_bad_inputs_are_named() {
        let s = sphere(25, 0.4, 4.0);
        let mat = material("marble").unwrap().dipoles(1.3);
        let width = mask_width_px(&s.mask) as f64 * 0.4;
        let mm = dipole_profile(mat);
        let mut ow = mm.scaled(1.0 / width);
        ow.unit = DistanceUnit::ObjectWidth;
        let render_with = |p: Profile| {
            run(
                &Render,
                &[],
                vec![("profile", Value::Profile(p)), ("surface", s.clone().into()), ("lights", key_light().into())],
            )
        };
        let (a, b) = (render_with(mm.clone()).unwrap(), render_with(ow).unwrap());
        let (Value::Image(a), Value::Image(b)) = (&a["image"], &b["image"]) else { panic!() };
        for (x, y) in a.data.iter().zip(&b.data) {
            for c in 0..3 {
                assert!((x[c] - y[c]).abs() <= 1e-5 * x[c].abs().max(1e-12));
            }
        }
        let mut two = mm.clone();
        two.channels.pop();
        assert!(render_with(two).unwrap_err().message.contains("channels"));
        let mut bad = mm.clone();
        bad.channels[1].dipole.as_mut().unwrap().sigma_s_prime = -1.0;
        let e = render_with(bad).unwrap_err();
        assert!(e.message.contains("input `profile`") && e.message.contains("channel 1"), "{e}");
        let mut nan = s.clone();
        let centre = 12 * 25 + 12;
        nan.front_depth.data[centre] = f32::NAN;
        let e = run(
            &Render,
            &[],
            vec![("profile", Value::Profile(mm)), ("surface", nan.into()), ("lights", key_light().into())],
        )
        .unwrap_err();
        assert!(e.message.contains("input `surface`"), "{e}");
    }

    #[test]
    fn the_phong_highlight_peaks_at_the_mirror_direction_and_is_off_by_default() {
        let s = sphere(41, 0.25, 5.0);
        let front = LightSet { lights: vec![Light { direction: [0.0, 0.0, 1.0], intensity: [1.0; 3] }] };
        let profile = dipole_profile(material("skimmilk").unwrap().dipoles(1.3));
        let render_with = |overrides: &[(&str, ron::Value)]| {
            let out = run(
                &Render,
                overrides,
                vec![
                    ("profile", Value::Profile(profile.clone())),
                    ("surface", s.clone().into()),
                    ("lights", front.clone().into()),
                ],
            )
            .unwrap();
            let Value::Image(i) = &out["image"] else { panic!() };
            i.0.clone()
        };
        let plain = render_with(&[]);
        let shiny = render_with(&[("specular", ron::Value::Number(2.0.into()))]);
        let added: Vec<f32> = plain.data.iter().zip(&shiny.data).map(|(a, b)| b[1] - a[1]).collect();
        assert!(added.iter().all(|d| *d >= 0.0));
        let peak = (0..added.len()).max_by(|&a, &b| added[a].total_cmp(&added[b])).unwrap();
        // A light behind the viewer is mirrored where the normal faces the viewer: the centre.
        assert_eq!((peak % 41, peak / 41), (20, 20));
        let nz = s.front_normals.0.data[peak][2] as f64;
        assert!((added[peak] as f64 - 2.0 * (2.0 * nz * nz - 1.0).powf(50.0) * nz).abs() < 1e-4);
        let e = Render
            .check_params(&crate::pairs::testing::params(&Render, &[("shininess", ron::Value::Number(0.5.into()))]));
        assert!(e.unwrap_err().message.contains("shininess"));
    }
}
