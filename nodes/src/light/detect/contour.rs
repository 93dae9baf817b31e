//! The contour half of [`super::super::detect_lights`]: what the silhouette says about the
//! lights' azimuths and their number (steps 1 and 2 of the method).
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

use bssrdf_api::Mask;

use super::nnls::solve_nonneg;
use crate::light::detect_lights::Settings;
use crate::light::kmeans::kmeans;

/// The fitted model of the contour luminance.
#[derive(Clone, Debug)]
pub(in crate::light) struct ContourFit {
    /// Azimuths in radians, anticlockwise from +x.
    pub(in crate::light) thetas: Vec<f64>,
    pub(in crate::light) amps: Vec<f64>,
    pub(in crate::light) ambient: f64,
    pub(in crate::light) wrap: f64,
    pub(in crate::light) rss: f64,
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
pub(in crate::light) struct ContourSample {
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
pub(in crate::light) fn bin_by_angle(samples: &[(f64, f64)]) -> Vec<ContourSample> {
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
pub(in crate::light) fn contour_pixels(lum: &[f64], mask: &Mask, sigma: f64, inset: f64) -> Vec<(f64, f64)> {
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
pub(in crate::light) fn choose_lights(samples: &[ContourSample], s: &Settings) -> (Vec<ContourFit>, usize) {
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
pub(in crate::light) fn contour_variance(samples: &[ContourSample]) -> f64 {
    let total: f64 = samples.iter().map(|c| c.weight).sum();
    let mean = samples.iter().map(|c| c.weight * c.lum).sum::<f64>() / total;
    samples.iter().map(|c| c.weight * (c.lum - mean).powi(2)).sum()
}

/// The fraction of the contour's variance below which a fit is taken as exact.
const EXPLAINED_FLOOR: f64 = 1e-4;
