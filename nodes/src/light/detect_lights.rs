//! `detect_lights`: the distant lights of a single image, after Lopez-Moreno et al. 2010
//! (\[LMHRG10\]), as Section 4 of the paper applies it.
//!
//! The method's parts are in [`super::detect`]. The first two steps, in `detect/contour.rs`,
//! read the contour O' of the matte (its outward normals and the luminance a little inside)
//! and propose the number of lights and their azimuths from a fit of wrapped, clamped cosine
//! lobes that seeded weighted k-means++ starts. The third, in `detect/shading.rs`, finds each
//! light's direction from the shading inside the object, on the normals of the matte's
//! smooth inflation, and keeps an extra light only while the interior needs it too. Here
//! the inflation's swelling is chosen (the ellipsoid or a flatter-topped shape, by the fit's
//! residual on a coarser lattice of samples), and the fourth step is here too, with the
//! checks of the inputs and the parameters:
//!
//! 4. The relative RGB intensities: the same model fitted per channel with the directions
//!    fixed. A single image cannot tell the object's albedo from the lights' common
//!    colour, so the lights' colours are taken relative to their sum (one light comes out
//!    white) and scaled so the strongest has luminance 1.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    luminance, Image, ImageValue, Light, LightSet, Mask, MaskValue, Node, NodeError, ParamSpec, Params, PortSpec,
    RunContext, Value, ValueType,
};
use rayon::prelude::*;
use serde::Deserialize;

use super::detect::{
    bin_by_angle, choose_lights, contour_pixels, contour_variance, direction, dot, fit_directions, interior_samples,
    shading_fit, InteriorFit, Signal, MAX_BLUR, MAX_INTERIOR, MAX_WRAP,
};
use super::downscale;

pub struct DetectLights;

#[derive(Deserialize)]
struct P {
    max_lights: i64,
    seed: i64,
    resolution: i64,
    contour_inset: f64,
    normal_smoothing: f64,
    min_gain: f64,
    min_intensity: f64,
    min_separation: f64,
    max_zenith: f64,
}

/// The checked parameters, in the units the method works in.
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    pub max_lights: usize,
    pub seed: u64,
    pub resolution: usize,
    pub contour_inset: f64,
    pub normal_smoothing: f64,
    pub min_gain: f64,
    pub min_intensity: f64,
    /// Radians.
    pub min_separation: f64,
    /// Radians.
    pub max_zenith: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            max_lights: 3,
            seed: 1,
            resolution: 256,
            contour_inset: 2.0,
            normal_smoothing: 0.02,
            min_gain: 0.5,
            min_intensity: 0.1,
            min_separation: 30f64.to_radians(),
            max_zenith: 90f64.to_radians(),
        }
    }
}

impl P {
    fn settings(&self) -> Result<Settings, NodeError> {
        let range = |name: &str, v: f64, lo: f64, hi: f64, what: &str| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(v)
            } else {
                Err(NodeError::param(name, format!("{v} is outside [{lo}, {hi}]; {what}")))
            }
        };
        if !(1..=8).contains(&self.max_lights) {
            return Err(NodeError::param(
                "max_lights",
                format!("{} is outside [1, 8]; the contour cannot separate more lights", self.max_lights),
            ));
        }
        if !(32..=4096).contains(&self.resolution) {
            return Err(NodeError::param(
                "resolution",
                format!("{} is outside [32, 4096]; it is the object's long side in working pixels", self.resolution),
            ));
        }
        Ok(Settings {
            max_lights: self.max_lights as usize,
            // Any integer is a seed; negative ones map onto the upper half of u64.
            seed: self.seed as u64,
            resolution: self.resolution as usize,
            contour_inset: range("contour_inset", self.contour_inset, 0.0, 20.0, "it is in working pixels")?,
            normal_smoothing: range(
                "normal_smoothing",
                self.normal_smoothing,
                0.0,
                0.2,
                "it is a fraction of the object's long side",
            )?,
            min_gain: range("min_gain", self.min_gain, 0.0, 1.0, "it is a fraction of the contour fit's residual")?,
            min_intensity: range(
                "min_intensity",
                self.min_intensity,
                0.0,
                1.0,
                "it is a fraction of the strongest light",
            )?,
            min_separation: range("min_separation", self.min_separation, 0.0, 180.0, "it is in degrees")?.to_radians(),
            max_zenith: range("max_zenith", self.max_zenith, 1.0, 180.0, "it is in degrees from the view axis")?
                .to_radians(),
        })
    }
}

/// What the detection found, with the evidence behind the choice of the number of lights.
#[derive(Clone, Debug)]
pub struct Detection {
    pub lights: LightSet,
    /// Residual of the contour fit for k = 1, 2, ... lights, relative to the contour's variance.
    pub contour_residuals: Vec<f64>,
    pub contour_samples: usize,
    pub interior_samples: usize,
    /// Source pixels per working pixel.
    pub factor: f64,
    /// Doubtful results, for the user.
    pub warnings: Vec<String>,
    /// The swelling of the matte's inflation whose normals the shading fitted best
    /// ([`SWELLS`]), which `depth_layers` takes for its `inflation` by default.
    pub swell: f64,
}

/// The shapes the interior's normals are taken from (`depth_layers`' `inflation`): the
/// ellipsoid, then flatter-topped ones. A swelling is kept only where it fits the shading
/// better than the ellipsoid by [`SWELL_GAIN`], which is the shape assumed without evidence.
const SWELLS: [f64; 3] = [1.0, 1.6, 2.5];
const SWELL_GAIN: f64 = 0.05;

/// Per working pixel and channel, whether the value is clipped: a channel whose largest
/// value on the object is shared by a plateau of pixels (at least [`CLIP_PLATEAU`] of them,
/// within [`CLIP_AT_MAX`] of it) was cut off there by the camera or an 8-bit encoding, and
/// every pixel near that value ([`CLIP_NEAR`]: the working image averages clipped and
/// unclipped source pixels) holds only a lower bound. A smooth HDR maximum is no plateau.
fn clipped_channels(work: &Image, mask: &Mask) -> Vec<[bool; 3]> {
    let object: Vec<usize> = (0..mask.data.len()).filter(|&i| mask.data[i]).collect();
    // Per channel, the value from which on it is clipped (infinity where it is not).
    let limits: [f64; 3] = std::array::from_fn(|c| {
        let top = object.iter().map(|&i| work.data[i][c] as f64).fold(0.0, f64::max);
        let at_top = object.iter().filter(|&&i| work.data[i][c] as f64 >= top * (1.0 - CLIP_AT_MAX)).count();
        if top > 0.0 && at_top as f64 >= CLIP_PLATEAU * object.len() as f64 {
            top * (1.0 - CLIP_NEAR)
        } else {
            f64::INFINITY
        }
    });
    let mut clipped = vec![[false; 3]; mask.data.len()];
    for &i in &object {
        clipped[i] = std::array::from_fn(|c| work.data[i][c] as f64 >= limits[c]);
    }
    clipped
}

const CLIP_PLATEAU: f64 = 0.01;
const CLIP_AT_MAX: f64 = 1e-3;
const CLIP_NEAR: f64 = 0.03;

/// The swelling of the matte's inflation that the image's shading supports (the light
/// detection's choice with its default settings), for a depth estimate.
pub(crate) fn shading_swell(image: &Image, matte: &Mask) -> Result<f64, NodeError> {
    match run_detection(image, matte, &Settings::default(), Until::Swell)? {
        Found::Swell(swell) => Ok(swell),
        Found::Lights(d) => Ok(d.swell),
    }
}

/// Find the lights. `image` and `matte` must have the same size.
pub fn detect(image: &Image, matte: &Mask, s: &Settings) -> Result<Detection, NodeError> {
    match run_detection(image, matte, s, Until::Lights)? {
        Found::Lights(d) => Ok(d),
        Found::Swell(_) => unreachable!("the detection runs to the lights"),
    }
}

/// How far [`run_detection`] goes.
#[derive(Clone, Copy, PartialEq)]
enum Until {
    /// The inflation's swelling only, all a depth estimate needs.
    Swell,
    Lights,
}

enum Found {
    Swell(f64),
    Lights(Detection),
}

fn run_detection(image: &Image, matte: &Mask, s: &Settings, until: Until) -> Result<Found, NodeError> {
    if !image.same_size(matte) {
        return Err(NodeError::input(
            "matte",
            format!("is {}x{} but the image is {}x{}", matte.width, matte.height, image.width, image.height),
        ));
    }
    let factor = downscale::factor_for(matte, s.resolution)
        .ok_or_else(|| NodeError::input("matte", "is empty: no object pixel"))?;
    let (work, mask) = downscale::resample(image, matte, factor, downscale::MARGIN)?;
    let lum: Vec<f64> = work.data.iter().map(|p| luminance(*p) as f64).collect();
    if let Some(i) = (0..lum.len()).find(|&i| mask.data[i] && !lum[i].is_finite()) {
        return Err(NodeError::input(
            "image",
            format!(
                "non-finite radiance on the object near working pixel (row {}, col {})",
                i / mask.width,
                i % mask.width
            ),
        ));
    }
    let peak = (0..lum.len()).filter(|&i| mask.data[i]).map(|i| lum[i]).fold(0.0, f64::max);
    if !(peak.is_finite() && peak > 0.0) {
        return Err(NodeError::input("image", "the object is black: there is no shading to find a light from"));
    }
    let (r0, c0, r1, c1) = downscale::bounding_box(&mask)
        .ok_or_else(|| NodeError::input("matte", "vanishes at the working resolution; raise `resolution`"))?;
    let long = (r1 - r0 + 1).max(c1 - c0 + 1) as f64;
    let sigma = (s.normal_smoothing * long).max(1.0);
    let pixels = contour_pixels(&lum, &mask, sigma, s.contour_inset);
    let contour = bin_by_angle(&pixels);
    if pixels.len() < 8 {
        return Err(NodeError::input(
            "matte",
            format!(
                "has only {} contour pixels with object pixels inside; the object must be larger and \
                 surrounded by background",
                pixels.len()
            ),
        ));
    }
    let (fits, chosen) = choose_lights(&contour, s);
    let variance = contour_variance(&contour).max(1e-300);
    let contour_residuals: Vec<f64> = fits.iter().map(|f| f.rss / variance).collect();
    let fit = &fits[chosen];
    tracing::debug!(
        lights = fit.thetas.len(),
        residuals = ?contour_residuals,
        azimuths = ?fit.thetas.iter().map(|t| t.to_degrees()).collect::<Vec<_>>(),
        amplitudes = ?fit.amps,
        ambient = fit.ambient,
        wrap = fit.wrap,
        "contour fit"
    );

    let clipped = clipped_channels(&work, &mask);
    let silhouette = crate::shape::inflation::Silhouette::new(&mask);
    let ellipsoid = silhouette.normals(1.0);
    let fit_interior = |swell: f64, limit: usize| -> Result<(Vec<_>, InteriorFit, f64), NodeError> {
        let swollen = if swell == 1.0 { None } else { Some(silhouette.normals(swell)) };
        let normals = swollen.as_deref().unwrap_or(&ellipsoid);
        let interior = interior_samples(&work, &lum, &mask, &ellipsoid, normals, &clipped, limit);
        if interior.len() < 16 {
            return Err(NodeError::input(
                "matte",
                format!(
                    "leaves only {} interior pixels to find the zenith from; the object is too small",
                    interior.len()
                ),
            ));
        }
        // The contour proposes up to `chosen + 1` lights; the interior's shading keeps one more
        // only while it explains the object's shading better by `min_gain`, with every light
        // at least `min_intensity` of the strongest and at least twice `min_separation` from
        // the others: a silhouette of uneven thickness can make one light look like two on the
        // contour alone.
        let uniform = vec![1.0; interior.len()];
        let mut best: Option<(InteriorFit, f64)> = None;
        for contour_fit in &fits[..=chosen] {
            let candidate = fit_directions(&interior, &contour_fit.thetas, s.max_zenith);
            let dirs: Vec<[f64; 3]> =
                candidate.thetas.iter().zip(&candidate.phis).map(|(t, p)| direction(*t, *p)).collect();
            let (x, plain) = shading_fit(&interior, &uniform, &dirs, candidate.softening, Signal::Luminance);
            let strongest = x[1..].iter().cloned().fold(0.0, f64::max);
            let strong_enough = x[1..].iter().all(|a| *a >= s.min_intensity * strongest && *a > 0.0);
            // Two lobes close together are one light whose shading the model fits imperfectly
            // (a translucent object's softened terminator), not two lights.
            let apart = (0..dirs.len())
                .all(|a| (0..a).all(|b| dot(dirs[a], dirs[b]).clamp(-1.0, 1.0).acos() >= 2.0 * s.min_separation));
            tracing::debug!(
                lights = dirs.len(),
                rss = plain,
                strong_enough,
                apart,
                directions = ?dirs,
                softening = ?candidate.softening,
                "interior candidate"
            );
            match &best {
                None => best = Some((candidate, plain)),
                Some((_, previous)) if strong_enough && apart && plain <= (1.0 - s.min_gain) * previous => {
                    best = Some((candidate, plain))
                }
                Some(_) => break,
            }
        }
        let (fit, plain) = best.expect("at least one contour fit");
        Ok((interior, fit, plain))
    };
    // The shape is chosen on a coarser lattice of samples, by independent fits in parallel
    // (the first of the best in the list's order, whatever the scheduling), and the light
    // is then fitted on the full lattice of that shape.
    let trials: Vec<f64> = SWELLS
        .par_iter()
        .map(|&swell| fit_interior(swell, MAX_INTERIOR / 4).map(|(_, _, rss)| rss))
        .collect::<Result<_, _>>()?;
    let mut pick = 0;
    for (k, rss) in trials.iter().enumerate() {
        tracing::debug!(swell = SWELLS[k], rss, "interior fit on the coarse lattice");
        if *rss < trials[pick] && *rss < (1.0 - SWELL_GAIN) * trials[0] {
            pick = k;
        }
    }
    if until == Until::Swell {
        return Ok(Found::Swell(SWELLS[pick]));
    }
    let (interior, interior_fit, _) = fit_interior(SWELLS[pick], MAX_INTERIOR)?;
    tracing::debug!(
        lights = interior_fit.thetas.len(),
        softening = ?interior_fit.softening,
        rss = interior_fit.rss,
        "interior fit"
    );
    let weights = &interior_fit.weights;
    let softening = interior_fit.softening;
    let dirs: Vec<[f64; 3]> =
        interior_fit.thetas.iter().zip(&interior_fit.phis).map(|(t, p)| direction(*t, *p)).collect();
    let per_channel: Vec<Vec<f64>> = (0..3)
        .map(|ch| shading_fit(&interior, weights, &dirs, softening, Signal::Channel(ch)).0[1..].to_vec())
        .collect();
    let lum_amps = shading_fit(&interior, weights, &dirs, softening, Signal::Luminance).0[1..].to_vec();
    let mut lights: Vec<Light> = dirs
        .iter()
        .enumerate()
        .map(|(k, d)| {
            let total_lum: f64 = lum_amps.iter().sum();
            let share = if total_lum > 0.0 { lum_amps[k] / total_lum } else { 1.0 / dirs.len() as f64 };
            let intensity = [0, 1, 2].map(|ch| {
                let total: f64 = per_channel[ch].iter().sum();
                if total > 0.0 {
                    per_channel[ch][k] / total
                } else {
                    share
                }
            });
            Light { direction: *d, intensity }
        })
        .collect();
    let lum_of = |l: &Light| luminance(l.intensity.map(|v| v as f32)) as f64;
    lights.sort_by(|a, b| lum_of(b).total_cmp(&lum_of(a)));
    let strongest = lights.first().map(lum_of).unwrap_or(0.0);
    // A lobe on the contour that the interior's shading gives nothing to is not a light.
    if lights.len() > 1 {
        lights.retain(|l| lum_of(l) > 1e-9 * strongest);
    }
    if strongest > 0.0 {
        for l in &mut lights {
            l.intensity = l.intensity.map(|v| v / strongest);
        }
    }
    let mut warnings = Vec::new();
    for (k, l) in lights.iter().enumerate() {
        let zenith = l.direction[2].clamp(-1.0, 1.0).acos();
        if zenith >= s.max_zenith - 2f64.to_radians() {
            warnings.push(format!(
                "light {} lies {:.1} degrees from the view axis, on the bound `max_zenith` = {:.0} degrees of the \
                 search: the shading puts it at least that low, and it may be lower or behind the object; check the \
                 matte and the light, or raise max_zenith",
                k + 1,
                zenith.to_degrees(),
                s.max_zenith.to_degrees()
            ));
        }
    }
    if softening.wrap >= MAX_WRAP - 1e-3 || softening.blur >= MAX_BLUR - 1e-3 {
        warnings.push(format!(
            "the shading is softer than the model's widest wrap ({MAX_WRAP}) and blur ({MAX_BLUR}) explain (fitted: \
             wrap {:.2}, blur {:.2}): strong ambient light, a very translucent object, or a light the model could \
             not place, so the light's zenith is uncertain",
            softening.wrap, softening.blur
        ));
    }
    Ok(Found::Lights(Detection {
        warnings,
        swell: SWELLS[pick],
        lights: LightSet { lights },
        contour_residuals,
        contour_samples: pixels.len(),
        interior_samples: interior.len(),
        factor,
    }))
}

impl Node for DetectLights {
    fn kind(&self) -> &'static str {
        "detect_lights"
    }
    fn doc(&self) -> &'static str {
        "Find the distant lights of a single image with the two steps of Lopez-Moreno et al. 2010 (Section \
         4): on the contour of the matte, seeded k-means++ of the outward normals weighted by the contour's \
         luminance gives each light's azimuth and how many lights there are (one more is kept while it cuts \
         the residual of a fit of clamped, wrapped cosine lobes to the contour luminance by `min_gain`, is at \
         least `min_intensity` of the strongest and `min_separation` degrees from the others); then the \
         direction of each light (zenith, and the azimuth refined) comes from a robust fit of Lambertian lobes, \
         wrapped past the terminator and rounded there (the light scattering carries into the shadow), plus \
         ambient to the interior's luminance, on the normals of the matte's smooth inflation (an \
         object as deep as it is narrow: the ellipsoid, or a flatter-topped swelling of it, a soap bar, where that \
         explains the shading better), which keeps an extra light only where the interior needs it too. Outputs unit directions towards the \
         lights (x right, y up, z towards the camera) and relative RGB intensities, the strongest light's \
         luminance 1; one light comes out white, since a single image cannot tell the albedo from the \
         lights' common colour. Assumes distant lights, an orthographic view, a globally convex object \
         surrounded by background, and diffuse shading: the wrap and ambient terms absorb the softening and \
         the lit shadow side of subsurface scattering, and the robust fit ignores highlights. A channel clipped \
         on a plateau of pixels (an 8-bit photo of a saturated or overexposed object) is fitted there as a lower \
         bound. The object is \
         first box-filtered to at most `resolution` pixels across, so the fits cost the same for any \
         photograph."
    }
    fn version(&self) -> u32 {
        // 7: the interior model's lobes are rounded at the terminator (`blur`) as well as wrapped.
        bssrdf_api::compose_version(
            7,
            &[crate::shape::inflation::VERSION, crate::shape::VERSION, crate::imageio::VERSION],
        )
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("image", ValueType::Image, "linear RGB radiance"),
            PortSpec::input("matte", ValueType::Mask, "the object's pixels, of the image's size"),
        ]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("lights", ValueType::LightSet, "the detected lights, strongest first")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::int("max_lights", 3, "most lights to look for, in [1, 8]"),
            ParamSpec::int("seed", 1, "seed of the k-means++ initialisation; the result is a function of it"),
            ParamSpec::int(
                "resolution",
                256,
                "the object's long side is box-filtered down to at most this many pixels first, in [32, 4096]",
            ),
            ParamSpec::float(
                "contour_inset",
                2.0,
                "how far inside the silhouette the contour luminance is read, in working pixels, in [0, 20]; \
                 keeps partly covered edge pixels out",
            ),
            ParamSpec::float(
                "normal_smoothing",
                0.02,
                "gaussian blur of the matte for the contour normals, as a fraction of the object's long side, \
                 in [0, 0.2] (at least one pixel)",
            ),
            ParamSpec::float(
                "min_gain",
                0.5,
                "an extra light must cut the contour fit's residual by this fraction, in [0, 1]",
            ),
            ParamSpec::float(
                "min_intensity",
                0.1,
                "an extra light's contour lobe must be at least this fraction of the strongest, in [0, 1]",
            ),
            ParamSpec::float("min_separation", 30.0, "least azimuth between two lights, degrees, in [0, 180]"),
            ParamSpec::float(
                "max_zenith",
                90.0,
                "largest zenith (angle from the view axis) searched, degrees, in [1, 180]; above 90 allows lights \
                 behind the object",
            ),
        ]
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.settings().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        let settings = p.settings()?;
        let image = &ctx.input::<ImageValue>("image")?.0;
        let matte = &ctx.input::<MaskValue>("matte")?.0;
        let detection = detect(image, matte, &settings)?;
        for w in &detection.warnings {
            ctx.warn(w.clone());
        }
        tracing::info!(
            node = ctx.node_id,
            lights = detection.lights.lights.len(),
            directions = ?detection.lights.lights.iter().map(|l| l.direction).collect::<Vec<_>>(),
            contour_residuals = ?detection.contour_residuals,
            contour_pixels = detection.contour_samples,
            interior_pixels = detection.interior_samples,
            factor = detection.factor,
            "detected lights"
        );
        Ok(Outputs::from([("lights".to_string(), Value::LightSet(detection.lights))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::light::testing::{capture, groundtruth, int, num, run, true_direction};
    use bssrdf_api::Grid;

    fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
        let n = |v: [f64; 3]| dot(v, v).sqrt();
        (dot(a, b) / (n(a) * n(b))).clamp(-1.0, 1.0).acos().to_degrees()
    }

    fn azimuth_deg(d: [f64; 3]) -> f64 {
        d[1].atan2(d[0]).to_degrees().rem_euclid(360.0)
    }

    /// A Lambertian sphere filling most of an n x n image, lit by `lights` (direction,
    /// intensity), with a little ambient.
    fn lambertian_sphere(n: usize, lights: &[([f64; 3], f64)]) -> (Image, Mask) {
        let radius = 0.4 * n as f64;
        let mut image = Grid::filled(n, n, [0.0f32; 3]);
        let mut matte = Grid::filled(n, n, false);
        for i in 0..n * n {
            let [x, y] = matte.pixel_center(i, 1.0);
            let s = 1.0 - (x * x + y * y) / (radius * radius);
            if s > 0.0 {
                let normal = [x / radius, y / radius, s.sqrt()];
                let mut v = 0.02;
                for (d, e) in lights {
                    let norm = dot(*d, *d).sqrt();
                    v += e * dot(normal, d.map(|c| c / norm)).max(0.0);
                }
                matte.data[i] = true;
                image.data[i] = [0.8 * v as f32, 0.6 * v as f32, 0.4 * v as f32];
            }
        }
        (image, matte)
    }

    fn lights_of(out: &Outputs) -> &LightSet {
        match &out["lights"] {
            Value::LightSet(l) => l,
            v => panic!("{:?}", v.value_type()),
        }
    }

    /// An image clipped as an 8-bit photo can be gives about the light of the unclipped
    /// image: the clipped values are fitted as lower bounds. Red clipped at a third of its
    /// peak (a saturated object) moves the light by under 2 degrees; every channel clipped at
    /// half its peak (an overexposed photo, flat over much of the lit side) by under 8 (13
    /// when the clipped values are fitted as values).
    #[test]
    fn clipping_barely_moves_the_light() {
        let truth = direction(70f64.to_radians(), 55f64.to_radians());
        let (image, matte) = lambertian_sphere(160, &[(truth, 1.0)]);
        let light = |image: &Image| detect(image, &matte, &Settings::default()).unwrap().lights.lights[0].direction;
        let unclipped = light(&image);
        let peak: [f32; 3] = std::array::from_fn(|c| image.data.iter().map(|p| p[c]).fold(0.0, f32::max));
        for (levels, bound) in [([1.0 / 3.0, 1.0, 1.0], 2.0), ([0.5, 0.5, 0.5], 8.0)] {
            let mut clipped = image.clone();
            clipped.data.iter_mut().for_each(|p| *p = std::array::from_fn(|c| p[c].min(peak[c] * levels[c])));
            let flat = matte.data.iter().zip(&clipped.data).filter(|(&m, p)| m && p[0] >= peak[0] * levels[0]).count();
            assert!(flat as f64 > 0.2 * matte.data.iter().filter(|&&m| m).count() as f64);
            let moved = angle_deg(light(&clipped), unclipped);
            assert!(moved < bound, "clipped at {levels:?} of the peak: the light moved {moved} degrees");
        }
    }

    #[test]
    fn one_light_on_a_lambertian_sphere() {
        let truth = direction(200f64.to_radians(), 35f64.to_radians());
        let (image, matte) = lambertian_sphere(200, &[(truth, 1.0)]);
        let d = detect(&image, &matte, &Settings::default()).unwrap();
        assert_eq!(d.lights.lights.len(), 1, "{:?} residuals {:?}", d.lights, d.contour_residuals);
        let l = &d.lights.lights[0];
        let err = angle_deg(l.direction, truth);
        println!("lambertian one light: {err:.2} degrees");
        assert!(err < 2.0, "{:?} vs {truth:?}: {err} degrees", l.direction);
        assert!((dot(l.direction, l.direction) - 1.0).abs() < 1e-12);
        // One light is white: the object's colour is not the light's.
        assert!(l.intensity.iter().all(|v| (v - 1.0).abs() < 1e-9), "{:?}", l.intensity);
    }

    #[test]
    fn two_lights_from_different_azimuths() {
        for (second_azimuth, second_zenith) in [(210.0f64, 65.0f64), (120.0, 40.0)] {
            let a = direction(30f64.to_radians(), 55f64.to_radians());
            let b = direction(second_azimuth.to_radians(), second_zenith.to_radians());
            let (image, matte) = lambertian_sphere(200, &[(a, 1.0), (b, 0.6)]);
            let out =
                run(&DetectLights, &[], vec![("image", Value::from(image)), ("matte", Value::from(matte))]).unwrap();
            let lights = lights_of(&out);
            assert_eq!(lights.lights.len(), 2, "{lights:?}");
            let (first, second) = (&lights.lights[0], &lights.lights[1]);
            let ea = (azimuth_deg(first.direction) - 30.0).abs();
            let eb = (azimuth_deg(second.direction) - second_azimuth).abs();
            println!(
                "lambertian two lights at azimuths 30 and {second_azimuth}: azimuth errors {ea:.2}, {eb:.2}; \
                 direction errors {:.2}, {:.2} degrees; intensity ratio {:.3} for 0.6",
                angle_deg(first.direction, a),
                angle_deg(second.direction, b),
                luminance(second.intensity.map(|v| v as f32))
            );
            assert!(ea < 10.0 && eb < 10.0, "{lights:?}");
            assert!(angle_deg(first.direction, a) < 5.0 && angle_deg(second.direction, b) < 5.0, "{lights:?}");
            assert!((luminance(first.intensity.map(|v| v as f32)) - 1.0).abs() < 1e-6);
            let ratio = luminance(second.intensity.map(|v| v as f32)) as f64;
            assert!((ratio - 0.6).abs() < 0.1, "intensity ratio {ratio}");
        }
    }

    #[test]
    fn a_frontal_light_has_zenith_zero() {
        let (image, matte) = lambertian_sphere(150, &[([0.0, 0.0, 1.0], 1.0)]);
        let d = detect(&image, &matte, &Settings::default()).unwrap();
        assert_eq!(d.lights.lights.len(), 1, "{:?}", d.lights);
        let err = angle_deg(d.lights.lights[0].direction, [0.0, 0.0, 1.0]);
        assert!(err < 2.0, "{:?}: {err} degrees", d.lights);
    }

    #[test]
    fn highlights_do_not_pull_the_zenith() {
        let truth = direction(300f64.to_radians(), 50f64.to_radians());
        let (mut image, matte) = lambertian_sphere(200, &[(truth, 1.0)]);
        // A Blinn-Phong highlight twice as bright as the diffuse peak, around the half vector.
        let half = {
            let h = [truth[0], truth[1], truth[2] + 1.0];
            let n = dot(h, h).sqrt();
            h.map(|v| v / n)
        };
        let radius = 0.4 * 200.0;
        for i in 0..image.len() {
            if matte.data[i] {
                let [x, y] = matte.pixel_center(i, 1.0);
                let normal = [x / radius, y / radius, (1.0 - (x * x + y * y) / (radius * radius)).max(0.0).sqrt()];
                let spec = 2.0 * dot(normal, half).max(0.0).powi(200) as f32;
                image.data[i] = image.data[i].map(|v| v + spec);
            }
        }
        let d = detect(&image, &matte, &Settings::default()).unwrap();
        assert_eq!(d.lights.lights.len(), 1, "{:?}", d.lights);
        let err = angle_deg(d.lights.lights[0].direction, truth);
        println!("lambertian with a highlight: {err:.2} degrees");
        assert!(err < 3.0, "{:?}: {err} degrees", d.lights);
    }

    #[test]
    fn an_ellipsoid_keeps_its_azimuth() {
        // Semi-axes 90 x 50 x 50 pixels: the contour model holds for any convex shape, the
        // dome's normals only approximately.
        let truth = direction(60f64.to_radians(), 45f64.to_radians());
        let (n, a, b) = (240usize, 90.0, 50.0);
        let mut image = Grid::filled(n, n, [0.0f32; 3]);
        let mut matte = Grid::filled(n, n, false);
        for i in 0..n * n {
            let [x, y] = matte.pixel_center(i, 1.0);
            let s = 1.0 - (x / a).powi(2) - (y / b).powi(2);
            if s > 0.0 {
                // The gradient of the implicit function, with z semi-axis b.
                let g = [x / (a * a), y / (b * b), s.sqrt() * b / (b * b)];
                let norm = dot(g, g).sqrt();
                let v = 0.02 + dot(g.map(|c| c / norm), truth).max(0.0);
                matte.data[i] = true;
                image.data[i] = [v as f32; 3];
            }
        }
        let d = detect(&image, &matte, &Settings::default()).unwrap();
        assert_eq!(d.lights.lights.len(), 1, "{:?} residuals {:?}", d.lights, d.contour_residuals);
        let l = d.lights.lights[0].direction;
        let (az, err) = ((azimuth_deg(l) - 60.0).abs(), angle_deg(l, truth));
        println!("lambertian ellipsoid: azimuth error {az:.2}, direction error {err:.2} degrees");
        assert!(az < 3.0 && err < 15.0, "{l:?} vs {truth:?}");
    }

    #[test]
    fn the_light_set_serialises_for_light_json() {
        let (image, matte) = lambertian_sphere(100, &[(direction(1.0, 0.5), 1.0)]);
        let out = run(
            &DetectLights,
            &[("max_lights", int(1))],
            vec![("image", Value::from(image)), ("matte", Value::from(matte))],
        )
        .unwrap();
        let json = serde_json::to_value(lights_of(&out)).unwrap();
        assert_eq!(json["lights"].as_array().unwrap().len(), 1);
        assert_eq!(json["lights"][0]["direction"].as_array().unwrap().len(), 3);
        assert_eq!(json["lights"][0]["intensity"].as_array().unwrap().len(), 3);
    }

    #[test]
    fn deterministic_for_a_seed() {
        let a = direction(100f64.to_radians(), 50f64.to_radians());
        let b = direction(300f64.to_radians(), 70f64.to_radians());
        let (image, matte) = lambertian_sphere(120, &[(a, 1.0), (b, 0.8)]);
        let go = |seed| {
            let s = Settings { seed, ..Settings::default() };
            detect(&image, &matte, &s).unwrap().lights
        };
        assert_eq!(go(5), go(5));
        assert_eq!(go(1), go(1));
        // Another seed starts k-means elsewhere but the fit lands on nearly the same lights.
        let (x, y) = (go(1), go(99));
        assert_eq!(x.lights.len(), y.lights.len());
        for (p, q) in x.lights.iter().zip(&y.lights) {
            assert!(angle_deg(p.direction, q.direction) < 1.5, "{x:?} vs {y:?}");
        }
    }

    #[test]
    fn declared_defaults_are_the_default_settings() {
        let p: P = crate::light::decode(&crate::light::testing::params(&DetectLights, &[])).unwrap();
        let s = p.settings().unwrap();
        let d = Settings::default();
        assert!((s.min_separation - d.min_separation).abs() < 1e-12 && (s.max_zenith - d.max_zenith).abs() < 1e-12);
        assert_eq!(
            Settings { min_separation: 0.0, max_zenith: 0.0, ..s },
            Settings { min_separation: 0.0, max_zenith: 0.0, ..d }
        );
    }

    #[test]
    fn bad_inputs_and_parameters_are_errors() {
        let (image, matte) = lambertian_sphere(40, &[([0.0, 0.0, 1.0], 1.0)]);
        let err = run(
            &DetectLights,
            &[],
            vec![("image", Value::from(image.clone())), ("matte", Value::from(Grid::filled(40, 40, false)))],
        )
        .unwrap_err();
        assert!(err.message.contains("empty"), "{err}");
        let err = run(
            &DetectLights,
            &[],
            vec![("image", Value::from(image.clone())), ("matte", Value::from(Grid::filled(40, 41, true)))],
        )
        .unwrap_err();
        assert!(err.message.contains("40x41"), "{err}");
        let black = Grid::filled(40, 40, [0.0f32; 3]);
        let err = detect(&black, &matte, &Settings::default()).unwrap_err();
        assert!(err.message.contains("black"), "{err}");
        let mut nan = image.clone();
        nan.data[20 * 40 + 20] = [f32::NAN; 3];
        assert!(detect(&nan, &matte, &Settings::default()).unwrap_err().message.contains("non-finite"));
        let tiny = Grid::from_vec(3, 1, vec![false, true, false]);
        assert!(detect(&Grid::filled(3, 1, [1.0f32; 3]), &tiny, &Settings::default()).is_err());
        for (name, value) in [("max_lights", int(0)), ("resolution", int(8)), ("min_gain", num(1.5))] {
            let err = run(&DetectLights, &[(name, value)], vec![]).unwrap_err();
            assert!(err.message.contains(&format!("parameter `{name}`")), "{err}");
        }
    }

    /// The captures' directions from image.exr, image.hdr and an 8-bit sRGB rendition.
    #[test]
    fn groundtruth_captures() {
        for case in ["apple-sphere-key", "marble-sphere-key", "skimmilk-sphere-key"] {
            let Some(dir) = groundtruth(case) else { return };
            let truth = true_direction(&dir);
            let (image, matte) = capture(&dir);
            // The fastest of a few runs: the first pays for cold caches.
            let mut elapsed = std::time::Duration::MAX;
            for _ in 0..5 {
                let start = std::time::Instant::now();
                detect(&image, &matte, &Settings::default()).unwrap();
                elapsed = elapsed.min(start.elapsed());
            }
            let d = detect(&image, &matte, &Settings::default()).unwrap();
            assert_eq!(d.lights.lights.len(), 1, "{case}: {:?} residuals {:?}", d.lights, d.contour_residuals);
            let exr = d.lights.lights[0].direction;
            let err = angle_deg(exr, truth);

            let hdr_image = crate::imageio::read_rgb(&dir.join("image.hdr")).unwrap();
            let hdr = detect(&hdr_image, &matte, &Settings::default()).unwrap();
            assert_eq!(hdr.lights.lights.len(), 1, "{case} hdr: {:?}", hdr.lights);
            let hdr_dir = hdr.lights.lights[0].direction;

            let ldr = detect(&srgb8_round_trip(&image, &matte), &matte, &Settings::default()).unwrap();
            assert_eq!(ldr.lights.lights.len(), 1, "{case} png: {:?}", ldr.lights);
            let ldr_dir = ldr.lights.lights[0].direction;
            println!(
                "{case}: exr {err:.2} degrees from the truth (azimuth {:.2} for {:.2}, zenith {:.2} for {:.2}; \
                 {:.2} ms; contour residuals {:?}); hdr {:.2} from exr ({:.2} from truth); 8-bit png {:.2} from \
                 exr ({:.2} from truth)",
                azimuth_deg(exr),
                azimuth_deg(truth),
                exr[2].acos().to_degrees(),
                truth[2].acos().to_degrees(),
                elapsed.as_secs_f64() * 1e3,
                d.contour_residuals,
                angle_deg(hdr_dir, exr),
                angle_deg(hdr_dir, truth),
                angle_deg(ldr_dir, exr),
                angle_deg(ldr_dir, truth),
            );
            assert!(err < 20.0, "{case}: {exr:?} is {err} degrees from {truth:?}");
            assert!(angle_deg(hdr_dir, exr) < 5.0, "{case}: hdr {hdr_dir:?} vs exr {exr:?}");
            assert!(angle_deg(ldr_dir, exr) < 5.0, "{case}: png {ldr_dir:?} vs exr {exr:?}");
        }
    }

    /// The renders before firefly removal, and the dipole renders with a refracting boundary.
    #[test]
    fn raw_and_dipole_captures() {
        let cases = [
            ("apple-sphere-key", "image_raw.exr"),
            ("marble-sphere-key", "image_raw.exr"),
            ("skimmilk-sphere-key", "image_raw.exr"),
            ("dipole-potato-sphere-key", "image.exr"),
            ("dipole-marble-sphere-key", "image.exr"),
        ];
        for (case, file) in cases {
            let Some(dir) = groundtruth(case) else { return };
            let truth = true_direction(&dir);
            let (_, matte) = capture(&dir);
            let image = crate::imageio::read_rgb(&dir.join(file)).unwrap();
            let d = detect(&image, &matte, &Settings::default()).unwrap();
            assert_eq!(d.lights.lights.len(), 1, "{case}/{file}: {:?} residuals {:?}", d.lights, d.contour_residuals);
            let l = d.lights.lights[0].direction;
            let err = angle_deg(l, truth);
            println!(
                "{case}/{file}: {err:.2} degrees from the truth (azimuth {:.2}, zenith {:.2})",
                azimuth_deg(l),
                l[2].acos().to_degrees()
            );
            assert!(err < 20.0, "{case}/{file}: {l:?} is {err} degrees from {truth:?}");
        }
    }

    /// The bundled example, an ellipsoid, directly and through `downscale` to 100 pixels.
    #[test]
    fn bundled_ellipsoid_example() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/marble-ellipsoid");
        if !dir.join("image.exr").is_file() {
            println!("skipping: {} is missing", dir.display());
            return;
        }
        let truth = true_direction(&dir);
        let (image, matte) = capture(&dir);
        let direct = detect(&image, &matte, &Settings::default()).unwrap();
        assert_eq!(direct.lights.lights.len(), 1, "{:?}", direct.lights);
        let l = direct.lights.lights[0].direction;
        let out = run(
            &super::super::downscale::Downscale,
            &[("target", int(100))],
            vec![("image", Value::from(image)), ("matte", Value::from(matte))],
        )
        .unwrap();
        let small = detect(
            crate::light::testing::image_of(&out["image"]),
            crate::light::testing::matte_of(&out["matte"]),
            &Settings::default(),
        )
        .unwrap();
        let s = small.lights.lights[0].direction;
        println!(
            "marble-ellipsoid example: {:.2} degrees from the truth (azimuth {:.2}, zenith {:.2}); downscaled to 100 \
             pixels: {:.2} from the truth",
            angle_deg(l, truth),
            azimuth_deg(l),
            l[2].acos().to_degrees(),
            angle_deg(s, truth)
        );
        assert!(angle_deg(l, truth) < 20.0 && angle_deg(s, truth) < 20.0, "{l:?} {s:?} vs {truth:?}");
    }

    /// An 8-bit sRGB PNG of the image, decoded back to linear: scaled so the 99th percentile
    /// of the object's channels is 0.9, encoded, quantised, written and read as a PNG file.
    fn srgb8_round_trip(image: &Image, matte: &Mask) -> Image {
        use crate::imageio::{encode_png_rgb8, linear_to_srgb8, srgb_to_linear};
        let mut values: Vec<f32> =
            image.data.iter().zip(&matte.data).filter(|(_, m)| **m).flat_map(|(p, _)| *p).collect();
        values.sort_by(f32::total_cmp);
        let p99 = values[(values.len() * 99) / 100];
        let scale = 0.9 / p99;
        let bytes: Vec<u8> = image.data.iter().flat_map(|p| p.map(|v| linear_to_srgb8(v * scale))).collect();
        let png = encode_png_rgb8(image.width, image.height, &bytes).unwrap();
        let decoded = image::load_from_memory_with_format(&png, image::ImageFormat::Png).unwrap().to_rgb8();
        let data = decoded.pixels().map(|p| p.0.map(|b| srgb_to_linear(b as f32 / 255.0))).collect();
        Grid::from_vec(image.width, image.height, data)
    }
}
