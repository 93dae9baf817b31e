//! `detect_lights`: the distant lights of a single image, after Lopez-Moreno et al. 2010
//! (\[LMHRG10\]), as Section 4 of the paper applies it.
//!
//! 1. The contour O' of the matte, its outward 2-D normals (the gradient of the matte
//!    blurred by a gaussian, so the pixel staircase does not show), and the luminance a
//!    little inside the object along each normal.
//! 2. Seeded weighted k-means++ on the contour normals, weighted by how much brighter
//!    than the dark side the contour is there, for k = 1, 2, ... up to `max_lights`. Each
//!    clustering seeds a fit of the contour luminance as a function of the normal's angle
//!    alpha, `L(alpha) = b + sum_k a_k max(0, cos(alpha - theta_k) + e) / (1 + e)`: a
//!    clamped cosine per light (the Lambertian contour, whose normal lies in the image
//!    plane), widened by a wrap `e` shared by all lights, which absorbs both the inset of
//!    the samples from the silhouette and the softening of subsurface scattering, and an
//!    ambient `b` that absorbs the light scattered into the shadowed side. The lobes are
//!    symmetric about theta_k, so the azimuth does not depend on how translucent the
//!    object is. One more light is kept only while it cuts the fit's residual by
//!    `min_gain`, is at least `min_intensity` of the strongest lobe, and is at least
//!    `min_separation` away from the others in azimuth; the first k that fails ends the
//!    search.
//! 3. The direction of each light from the shading inside the object: the normals of the
//!    matte's smooth inflation ([`crate::shape::inflation`]: a sphere over a disc, an
//!    ellipsoid as deep as it is narrow over an ellipse, the same shape `depth_layers`
//!    gives by default), and a robust (Tukey-weighted) fit of
//!    `Y = b + sum_k a_k max(0, n . l_k + e) / (1 + e)` over the interior, with a wrap `e`
//!    for the light that subsurface scattering carries past the terminator. Each light's
//!    zenith starts from a scan, its azimuth from the contour, and a pattern search moves
//!    both and the wrap: the contour sees only the silhouette, whose brightness also depends
//!    on how thick the object is there (an elongated object lit from the side of its end
//!    is brightest along its long side). Matching the whole shading field rather than one
//!    ratio or the position of the brightest point keeps the estimate stable when
//!    scattering blurs the shading and when the capture is noisy or 8-bit.
//!    The contour's choice of the number of lights is only a proposal: one more light is
//!    kept only while it also cuts the interior fit's residual by `min_gain`, with every
//!    light at least `min_intensity` of the strongest.
//! 4. The relative RGB intensities: the same model fitted per channel with the directions
//!    fixed. A single image cannot tell the object's albedo from the lights' common
//!    colour, so the lights' colours are taken relative to their sum (one light comes out
//!    white) and scaled so the strongest has luminance 1.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    luminance, Image, ImageValue, Light, LightSet, Mask, MaskValue, Node, NodeError, ParamSpec, Params, PortSpec,
    RunContext, Value, ValueType,
};
use serde::Deserialize;

use super::downscale;
use super::kmeans::kmeans;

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

/// The fitted model of the contour luminance.
#[derive(Clone, Debug)]
struct ContourFit {
    /// Azimuths in radians, anticlockwise from +x.
    thetas: Vec<f64>,
    amps: Vec<f64>,
    ambient: f64,
    wrap: f64,
    rss: f64,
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
}

/// Outward normal of the matte at pixel (r, c): minus the gradient of the matte blurred by
/// a gaussian of `sigma` pixels, from derivative-of-gaussian weights over a window, with
/// the outside of the image extending the border pixels. `None` where the blurred matte is
/// flat.
fn matte_normal(mask: &Mask, r: usize, c: usize, gauss: &[f64], deriv: &[f64]) -> Option<(f64, f64)> {
    let radius = (gauss.len() / 2) as isize;
    let (w, h) = (mask.width as isize, mask.height as isize);
    // d/dx (G * m)(c) = sum_o G'(o) m(c - o); the kernels run over o = radius - index.
    let (mut gx, mut gy) = (0.0, 0.0);
    for (i, (gi, di)) in gauss.iter().zip(deriv).enumerate() {
        let rr = (r as isize + radius - i as isize).clamp(0, h - 1) as usize;
        for (j, (gj, dj)) in gauss.iter().zip(deriv).enumerate() {
            let cc = (c as isize + radius - j as isize).clamp(0, w - 1) as usize;
            if mask.data[rr * mask.width + cc] {
                gx += gi * dj;
                // Rows grow against y.
                gy -= di * gj;
            }
        }
    }
    let norm = gx.hypot(gy);
    (norm > 1e-9).then(|| (-gx / norm, -gy / norm))
}

/// A normalised gaussian of standard deviation `sigma` and its derivative, sampled at
/// integer offsets out to three sigma.
fn gaussian_kernels(sigma: f64) -> (Vec<f64>, Vec<f64>) {
    let radius = (3.0 * sigma).ceil().max(1.0) as isize;
    let g: Vec<f64> = (-radius..=radius).map(|i| (-(i as f64).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f64 = g.iter().sum();
    let g: Vec<f64> = g.into_iter().map(|v| v / sum).collect();
    let d = (-radius..=radius).zip(&g).map(|(i, v)| -(i as f64) / (sigma * sigma) * v).collect();
    (g, d)
}

/// Bilinear luminance at continuous (col, row) pixel coordinates (pixel centres at
/// integers), from object pixels only; `None` when no object pixel is among the four.
fn sample_inside(lum: &[f64], mask: &Mask, col: f64, row: f64) -> Option<f64> {
    let (c0, r0) = (col.floor(), row.floor());
    let (fc, fr) = (col - c0, row - r0);
    let (mut s, mut wsum) = (0.0, 0.0);
    for (dr, wr) in [(0isize, 1.0 - fr), (1, fr)] {
        for (dc, wc) in [(0isize, 1.0 - fc), (1, fc)] {
            let (r, c) = (r0 as isize + dr, c0 as isize + dc);
            if r < 0 || c < 0 || r >= mask.height as isize || c >= mask.width as isize {
                continue;
            }
            let i = r as usize * mask.width + c as usize;
            let w = wr * wc;
            if mask.data[i] && w > 0.0 {
                s += w * lum[i];
                wsum += w;
            }
        }
    }
    (wsum > 0.25).then(|| s / wsum)
}

/// One contour sample: the outward normal's angle and the luminance just inside, with the
/// number of contour pixels it stands for.
#[derive(Clone, Copy, Debug)]
struct ContourSample {
    cos: f64,
    sin: f64,
    lum: f64,
    weight: f64,
}

impl ContourSample {
    fn new(alpha: f64, lum: f64, weight: f64) -> Self {
        ContourSample { cos: alpha.cos(), sin: alpha.sin(), lum, weight }
    }
}

/// The contour pixels averaged in bins of two degrees of normal angle, which makes the fits'
/// cost independent of the object's size.
fn bin_by_angle(samples: &[(f64, f64)]) -> Vec<ContourSample> {
    const BINS: usize = 180;
    let mut acc = vec![[0.0f64; 4]; BINS];
    for &(alpha, lum) in samples {
        let b =
            ((alpha.rem_euclid(std::f64::consts::TAU) / std::f64::consts::TAU * BINS as f64) as usize).min(BINS - 1);
        acc[b][0] += alpha.cos();
        acc[b][1] += alpha.sin();
        acc[b][2] += lum;
        acc[b][3] += 1.0;
    }
    acc.iter().filter(|a| a[3] > 0.0).map(|a| ContourSample::new(a[1].atan2(a[0]), a[2] / a[3], a[3])).collect()
}

/// (normal angle, luminance) of every usable contour pixel.
fn contour_pixels(lum: &[f64], mask: &Mask, sigma: f64, inset: f64) -> Vec<(f64, f64)> {
    let (w, h) = (mask.width, mask.height);
    let (gauss, deriv) = gaussian_kernels(sigma);
    let mut out = Vec::new();
    for r in 0..h {
        for c in 0..w {
            if !mask.data[r * w + c] {
                continue;
            }
            // Only background inside the image makes a contour: an object cut by the image's
            // edge has no silhouette there.
            let outside = |rr: isize, cc: isize| {
                rr >= 0 && cc >= 0 && rr < h as isize && cc < w as isize && !mask.data[rr as usize * w + cc as usize]
            };
            let (ri, ci) = (r as isize, c as isize);
            if !(outside(ri - 1, ci) || outside(ri + 1, ci) || outside(ri, ci - 1) || outside(ri, ci + 1)) {
                continue;
            }
            let Some((nx, ny)) = matte_normal(mask, r, c, &gauss, &deriv) else { continue };
            let mut s = 0.0;
            let mut n = 0;
            for d in [inset, inset + 1.0] {
                if let Some(v) = sample_inside(lum, mask, c as f64 - d * nx, r as f64 + d * ny) {
                    s += v;
                    n += 1;
                }
            }
            if n > 0 {
                out.push((ny.atan2(nx), s / n as f64));
            }
        }
    }
    out
}

/// Weighted least squares of `y ~ X x`, x >= 0, from features computed per sample;
/// returns the coefficients and the weighted residual sum of squares.
fn solve_nonneg(n: usize, samples: usize, mut row: impl FnMut(usize, &mut [f64]) -> (f64, f64)) -> (Vec<f64>, f64) {
    let mut gram = vec![0.0; n * n];
    let mut rhs = vec![0.0; n];
    let mut yy = 0.0;
    let mut f = vec![0.0; n];
    for s in 0..samples {
        let (y, w) = row(s, &mut f);
        if w == 0.0 {
            continue;
        }
        for i in 0..n {
            rhs[i] += w * f[i] * y;
            for j in 0..=i {
                gram[i * n + j] += w * f[i] * f[j];
            }
        }
        yy += w * y * y;
    }
    for i in 0..n {
        for j in 0..i {
            gram[j * n + i] = gram[i * n + j];
        }
    }
    let x = crate::solve::normal::nnls_gram(&gram, &rhs, n);
    let mut rss = yy;
    for i in 0..n {
        rss -= 2.0 * rhs[i] * x[i];
        for j in 0..n {
            rss += x[i] * gram[i * n + j] * x[j];
        }
    }
    (x, rss.max(0.0))
}

/// The wrapped clamped cosine of the angle between the sample's normal and azimuth
/// (cos t, sin t).
fn lobe(s: &ContourSample, cos_t: f64, sin_t: f64, wrap: f64) -> f64 {
    (s.cos * cos_t + s.sin * sin_t + wrap).max(0.0) / (1.0 + wrap)
}

const WRAP_RANGE: (f64, f64) = (-0.5, 1.0);

fn contour_model(samples: &[ContourSample], thetas: &[f64], wrap: f64) -> ContourFit {
    let k = thetas.len();
    let trig: Vec<(f64, f64)> = thetas.iter().map(|t| (t.cos(), t.sin())).collect();
    let (x, rss) = solve_nonneg(k + 1, samples.len(), |s, f| {
        f[0] = 1.0;
        for (i, (c, sn)) in trig.iter().enumerate() {
            f[i + 1] = lobe(&samples[s], *c, *sn, wrap);
        }
        (samples[s].lum, samples[s].weight)
    });
    ContourFit { thetas: thetas.to_vec(), amps: x[1..].to_vec(), ambient: x[0], wrap, rss }
}

/// Pattern search over the azimuths and the shared wrap from a k-means start.
fn fit_contour(samples: &[ContourSample], start: &[f64]) -> ContourFit {
    let k = start.len();
    let mut params: Vec<f64> = start.to_vec();
    params.push(0.2);
    let eval = |p: &[f64]| contour_model(samples, &p[..k], p[k]);
    let mut best = eval(&params);
    let mut steps: Vec<f64> = vec![8f64.to_radians(); k];
    steps.push(0.2);
    for _ in 0..400 {
        let mut improved = false;
        for i in 0..=k {
            for sign in [1.0, -1.0] {
                let mut trial = params.clone();
                trial[i] += sign * steps[i];
                if i == k {
                    trial[k] = trial[k].clamp(WRAP_RANGE.0, WRAP_RANGE.1);
                }
                let fit = eval(&trial);
                if fit.rss < best.rss * (1.0 - 1e-12) {
                    best = fit;
                    params = trial;
                    improved = true;
                    break;
                }
            }
        }
        if !improved {
            for s in &mut steps {
                *s *= 0.5;
            }
            if steps[0] < 0.05f64.to_radians() {
                break;
            }
        }
    }
    best.thetas = best.thetas.iter().map(|t| t.rem_euclid(std::f64::consts::TAU)).collect();
    best
}

fn angle_between(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

/// The contour fits for k = 1..=max_lights (as far as the contour allows) and the index of
/// the chosen one.
fn choose_lights(samples: &[ContourSample], s: &Settings) -> (Vec<ContourFit>, usize) {
    let mut lums: Vec<f64> = samples.iter().map(|c| c.lum).collect();
    lums.sort_by(f64::total_cmp);
    let dark = lums[lums.len() / 10];
    let points: Vec<[f64; 2]> = samples.iter().map(|c| [c.cos, c.sin]).collect();
    let weights: Vec<f64> = samples.iter().map(|c| c.weight * (c.lum - dark).max(0.0)).collect();
    let variance = contour_variance(samples);
    let mut fits: Vec<ContourFit> = Vec::new();
    for k in 1..=s.max_lights {
        let Some(clusters) = kmeans(&points, &weights, k, s.seed.wrapping_add(k as u64), 4) else {
            break;
        };
        let start: Vec<f64> = clusters.centers.iter().map(|c| c[1].atan2(c[0])).collect();
        let mut fit = fit_contour(samples, &start);
        if let Some(previous) = fits.last() {
            // Also grow the previous fit by the cluster farthest from its lights: the k-means
            // start alone can settle in a worse minimum than k - 1 lights had.
            let far = start.iter().cloned().max_by(|a, b| {
                let gap = |t: f64| previous.thetas.iter().map(|p| angle_between(t, *p)).fold(f64::INFINITY, f64::min);
                gap(*a).total_cmp(&gap(*b))
            });
            let mut grown = previous.thetas.clone();
            grown.extend(far);
            let other = fit_contour(samples, &grown);
            if other.rss < fit.rss {
                fit = other;
            }
        }
        let accept = match fits.last() {
            None => true,
            Some(previous) => {
                let strongest = fit.amps.iter().cloned().fold(0.0, f64::max);
                let strong_enough = fit.amps.iter().all(|a| *a >= s.min_intensity * strongest && *a > 0.0);
                let separated = (0..k)
                    .all(|a| (0..a).all(|b| angle_between(fit.thetas[a], fit.thetas[b]) >= s.min_separation.max(1e-6)));
                // A model that explains all but a sliver of the contour needs no further light.
                let unexplained = previous.rss > EXPLAINED_FLOOR * variance;
                strong_enough && separated && unexplained && fit.rss <= (1.0 - s.min_gain) * previous.rss
            }
        };
        fits.push(fit);
        if !accept {
            let chosen = fits.len() - 2;
            return (fits, chosen);
        }
    }
    if fits.is_empty() {
        // A contour equally bright everywhere: a frontal light, whose azimuth does not matter.
        fits.push(contour_model(samples, &[0.0], 0.0));
    }
    let chosen = fits.len() - 1;
    (fits, chosen)
}

/// The weighted sum of squared deviations of the contour luminance from its mean.
fn contour_variance(samples: &[ContourSample]) -> f64 {
    let total: f64 = samples.iter().map(|c| c.weight).sum();
    let mean = samples.iter().map(|c| c.weight * c.lum).sum::<f64>() / total;
    samples.iter().map(|c| c.weight * (c.lum - mean).powi(2)).sum()
}

/// The fraction of the contour's variance below which a fit is taken as exact.
const EXPLAINED_FLOOR: f64 = 1e-4;

#[derive(Clone, Copy, Debug)]
struct InteriorSample {
    normal: [f64; 3],
    rgb: [f64; 3],
    lum: f64,
}

/// Below this n_z the inflated silhouette's normals and the matte's partial pixels are unreliable.
const MIN_DOME_NZ: f64 = 0.25;
/// The interior fit uses at most about this many pixels, on a regular lattice.
const MAX_INTERIOR: usize = 2500;

fn interior_samples(image: &Image, lum: &[f64], mask: &Mask) -> Vec<InteriorSample> {
    let normals = crate::shape::inflation::silhouette_normals(mask);
    let count = normals.iter().filter(|n| n.is_some_and(|n| n[2] >= MIN_DOME_NZ)).count();
    let stride = ((count as f64 / MAX_INTERIOR as f64).sqrt().ceil() as usize).max(1);
    let mut out = Vec::new();
    for r in (0..mask.height).step_by(stride) {
        for c in (0..mask.width).step_by(stride) {
            let i = r * mask.width + c;
            if let Some(n) = normals[i].filter(|n| n[2] >= MIN_DOME_NZ) {
                out.push(InteriorSample { normal: n, rgb: image.data[i].map(|v| v as f64), lum: lum[i] });
            }
        }
    }
    out
}

fn direction(theta: f64, phi: f64) -> [f64; 3] {
    [phi.sin() * theta.cos(), phi.sin() * theta.sin(), phi.cos()]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The interior's shading model for one channel: `value ~ b + sum_k a_k wrapped(n . l_k)`,
/// fitted with non-negative b and a_k; returns (b, a_1, ...) and the weighted rss.
fn shading_fit(
    samples: &[InteriorSample],
    weights: &[f64],
    dirs: &[[f64; 3]],
    wrap: f64,
    value: impl Fn(&InteriorSample) -> f64,
) -> (Vec<f64>, f64) {
    solve_nonneg(dirs.len() + 1, samples.len(), |s, f| {
        let smp = &samples[s];
        f[0] = 1.0;
        for (k, d) in dirs.iter().enumerate() {
            f[k + 1] = wrapped(dot(smp.normal, *d), wrap);
        }
        (value(smp), weights[s])
    })
}

/// The clamped cosine widened by `wrap`: subsurface light reaches past the terminator.
fn wrapped(cos: f64, wrap: f64) -> f64 {
    (cos + wrap).max(0.0) / (1.0 + wrap)
}

/// Largest wrap of the interior model.
const MAX_WRAP: f64 = 1.0;

/// The interior fit: directions, shared wrap, robust weights and the rss.
struct InteriorFit {
    thetas: Vec<f64>,
    phis: Vec<f64>,
    wrap: f64,
    weights: Vec<f64>,
    rss: f64,
}

/// Each light's azimuth and zenith and the shared wrap, by pattern search inside a
/// Tukey-reweighted least squares, from the contour's azimuths and a scan of zeniths.
/// The azimuths may move from the contour's: the contour sees only the silhouette, whose
/// brightness also depends on how thick the object is there.
fn fit_directions(samples: &[InteriorSample], thetas: &[f64], max_zenith: f64) -> InteriorFit {
    let k = thetas.len();
    let rss_at = |p: &[f64], weights: &[f64]| {
        let dirs: Vec<[f64; 3]> = (0..k).map(|j| direction(p[2 * j], p[2 * j + 1])).collect();
        shading_fit(samples, weights, &dirs, p[2 * k], |s| s.lum).1
    };
    let mut weights = vec![1.0; samples.len()];
    // Start: the contour's azimuths, each zenith from a scan with the others at 45 degrees.
    let mut params: Vec<f64> = Vec::with_capacity(2 * k + 1);
    for &t in thetas {
        params.push(t);
        params.push(45f64.to_radians().min(max_zenith));
    }
    params.push(0.2);
    for j in 0..k {
        let mut best = (params[2 * j + 1], f64::INFINITY);
        let mut phi = 0.0;
        while phi <= max_zenith + 1e-12 {
            let mut trial = params.clone();
            trial[2 * j + 1] = phi;
            let e = rss_at(&trial, &weights);
            if e < best.1 {
                best = (phi, e);
            }
            phi += 5f64.to_radians();
        }
        params[2 * j + 1] = best.0;
    }
    let clamp = |p: &mut Vec<f64>| {
        for j in 0..k {
            p[2 * j + 1] = p[2 * j + 1].clamp(0.0, max_zenith);
        }
        p[2 * k] = p[2 * k].clamp(0.0, MAX_WRAP);
    };
    let mut rss = rss_at(&params, &weights);
    for round in 0..3 {
        let mut steps: Vec<f64> = (0..2 * k).map(|_| 6f64.to_radians()).collect();
        steps.push(0.1);
        if round > 0 {
            steps.iter_mut().for_each(|s| *s /= 4.0);
        }
        rss = rss_at(&params, &weights);
        for _ in 0..2000 {
            let mut improved = false;
            for i in 0..=2 * k {
                for sign in [1.0, -1.0] {
                    let mut trial = params.clone();
                    trial[i] += sign * steps[i];
                    clamp(&mut trial);
                    let e = rss_at(&trial, &weights);
                    if e < rss * (1.0 - 1e-12) {
                        rss = e;
                        params = trial;
                        improved = true;
                        break;
                    }
                }
            }
            if !improved {
                steps.iter_mut().for_each(|s| *s *= 0.5);
                if steps[0] < 0.02f64.to_radians() {
                    break;
                }
            }
        }
        if round == 2 {
            break;
        }
        // Tukey's biweight on the residuals: highlights and fireflies stop pulling the fit.
        let dirs: Vec<[f64; 3]> = (0..k).map(|j| direction(params[2 * j], params[2 * j + 1])).collect();
        let wrap = params[2 * k];
        let (x, _) = shading_fit(samples, &weights, &dirs, wrap, |s| s.lum);
        let residuals: Vec<f64> = samples
            .iter()
            .map(|s| {
                let model =
                    x[0] + dirs.iter().zip(&x[1..]).map(|(d, a)| a * wrapped(dot(s.normal, *d), wrap)).sum::<f64>();
                s.lum - model
            })
            .collect();
        let mut abs: Vec<f64> = residuals.iter().map(|r| r.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let sigma = 1.4826 * abs[abs.len() / 2];
        let scale = 4.685 * sigma;
        if !(scale.is_finite() && scale > 1e-12 * x.iter().cloned().fold(0.0, f64::max)) {
            break;
        }
        weights = residuals.iter().map(|r| (1.0 - (r / scale).powi(2)).max(0.0).powi(2)).collect();
    }
    InteriorFit {
        thetas: (0..k).map(|j| params[2 * j].rem_euclid(std::f64::consts::TAU)).collect(),
        phis: (0..k).map(|j| params[2 * j + 1]).collect(),
        wrap: params[2 * k],
        weights,
        rss,
    }
}

/// Find the lights. `image` and `matte` must have the same size.
pub fn detect(image: &Image, matte: &Mask, s: &Settings) -> Result<Detection, NodeError> {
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

    let interior = interior_samples(&work, &lum, &mask);
    if interior.len() < 16 {
        return Err(NodeError::input(
            "matte",
            format!("leaves only {} interior pixels to find the zenith from; the object is too small", interior.len()),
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
        let (x, plain) = shading_fit(&interior, &uniform, &dirs, candidate.wrap, |smp| smp.lum);
        let strongest = x[1..].iter().cloned().fold(0.0, f64::max);
        let strong_enough = x[1..].iter().all(|a| *a >= s.min_intensity * strongest && *a > 0.0);
        // Two lobes close together are one light whose shading the model fits imperfectly
        // (a translucent object's softened terminator), not two lights.
        let apart = (0..dirs.len())
            .all(|a| (0..a).all(|b| dot(dirs[a], dirs[b]).clamp(-1.0, 1.0).acos() >= 2.0 * s.min_separation));
        match &best {
            None => best = Some((candidate, plain)),
            Some((_, previous)) if strong_enough && apart && plain <= (1.0 - s.min_gain) * previous => {
                best = Some((candidate, plain))
            }
            Some(_) => break,
        }
    }
    let (interior_fit, _) = best.expect("at least one contour fit");
    tracing::debug!(
        lights = interior_fit.thetas.len(),
        wrap = interior_fit.wrap,
        rss = interior_fit.rss,
        "interior fit"
    );
    let weights = &interior_fit.weights;
    let wrap = interior_fit.wrap;
    let dirs: Vec<[f64; 3]> =
        interior_fit.thetas.iter().zip(&interior_fit.phis).map(|(t, p)| direction(*t, *p)).collect();
    let per_channel: Vec<Vec<f64>> =
        (0..3).map(|ch| shading_fit(&interior, weights, &dirs, wrap, |smp| smp.rgb[ch]).0[1..].to_vec()).collect();
    let lum_amps = shading_fit(&interior, weights, &dirs, wrap, |smp| smp.lum).0[1..].to_vec();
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
    if wrap >= MAX_WRAP - 1e-3 {
        warnings.push(format!(
            "the shading is softer than the model's widest wrap ({MAX_WRAP}) explains: strong ambient light or a very \
             translucent object, so the light's zenith is uncertain"
        ));
    }
    Ok(Detection {
        warnings,
        lights: LightSet { lights },
        contour_residuals,
        contour_samples: pixels.len(),
        interior_samples: interior.len(),
        factor,
    })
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
         direction of each light (zenith, and the azimuth refined) comes from a robust fit of wrapped Lambertian \
         shading plus ambient to the interior's luminance, on the normals of the matte's smooth inflation (an \
         object as deep as it is narrow), which keeps an extra light only where the interior needs it too. Outputs unit directions towards the \
         lights (x right, y up, z towards the camera) and relative RGB intensities, the strongest light's \
         luminance 1; one light comes out white, since a single image cannot tell the albedo from the \
         lights' common colour. Assumes distant lights, an orthographic view, a globally convex object \
         surrounded by background, and diffuse shading: the wrap and ambient terms absorb the softening and \
         the lit shadow side of subsurface scattering, and the robust fit ignores highlights. The object is \
         first box-filtered to at most `resolution` pixels across, so the fits cost the same for any \
         photograph."
    }
    fn version(&self) -> u32 {
        bssrdf_api::compose_version(
            4,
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

    #[test]
    fn nnls_drops_a_harmful_column_and_solves_the_rest_exactly() {
        // Rows of a small least-squares problem with correlated columns.
        let rows: Vec<([f64; 3], f64)> = (0..20)
            .map(|i| {
                let t = i as f64 * 0.3;
                (
                    [1.0, t.cos().max(0.0), (t - 2.0).cos().max(0.0)],
                    0.2 + 0.7 * t.cos().max(0.0) - 0.3 * (t - 2.0).cos().max(0.0) + 0.01 * (i as f64).sin(),
                )
            })
            .collect();
        let (x, rss) = solve_nonneg(3, rows.len(), |s, f| {
            f.copy_from_slice(&rows[s].0);
            (rows[s].1, 1.0)
        });
        assert!(x.iter().all(|v| *v >= 0.0), "{x:?}");
        assert_eq!(x[2], 0.0, "{x:?}");
        // The best over the supports {0, 1}: ordinary least squares on two columns.
        let (x2, rss2) = solve_nonneg(2, rows.len(), |s, f| {
            f.copy_from_slice(&rows[s].0[..2]);
            (rows[s].1, 1.0)
        });
        assert!((rss - rss2).abs() < 1e-12 && (x[0] - x2[0]).abs() < 1e-10 && (x[1] - x2[1]).abs() < 1e-10);
    }
}
