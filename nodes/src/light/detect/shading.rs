//! The interior half of [`super::super::detect_lights`] (step 3 of the method): each
//! light's direction from the shading inside the object.
//!
//! 3. The direction of each light from the shading inside the object: the normals of the
//!    matte's smooth inflation ([`crate::shape::inflation`]: a sphere over a disc, an
//!    ellipsoid as deep as it is narrow over an ellipse, the same shape `depth_layers`
//!    gives by default, or one of its flatter-topped swellings where that fits the shading
//!    better: a box-like object's flat face, shaded evenly, would otherwise be read as a
//!    light near the view axis), and a robust (Tukey-weighted) fit of
//!    `Y = b + sum_k a_k S(n . l_k)` over the interior. S is the clamped cosine softened two
//!    ways by the light that subsurface scattering carries past the terminator: shifted by a
//!    wrap `e`, c = (n . l + e) / (1 + e), and rounded there, max(0, c) averaged over a normal
//!    spread of c of deviation `blur`, which leaves the cosine's contrast away from the
//!    terminator as it is. The wrap alone flattens the whole lobe, and a fit of two lights
//!    with it trades their heights for each other. Each light's
//!    zenith starts from a scan, its azimuth from the contour, and a pattern search moves
//!    both and the wrap: the contour sees only the silhouette, whose brightness also depends
//!    on how thick the object is there (an elongated object lit from the side of its end
//!    is brightest along its long side). Matching the whole shading field rather than one
//!    ratio or the position of the brightest point keeps the estimate stable when
//!    scattering blurs the shading and when the capture is noisy or 8-bit.
//!    The contour's choice of the number of lights is only a proposal: one more light is
//!    kept only while it also cuts the interior fit's residual by `min_gain`, with every
//!    light at least `min_intensity` of the strongest.

use bssrdf_api::{Image, Mask};

use super::nnls::solve_nonneg;

#[derive(Clone, Copy, Debug)]
pub(in crate::light) struct InteriorSample {
    normal: [f64; 3],
    pub(in crate::light) rgb: [f64; 3],
    pub(in crate::light) lum: f64,
    /// Per channel, whether the value is clipped: the truth is at least the value read.
    clipped: [bool; 3],
}

/// What a shading fit reads of each sample.
#[derive(Clone, Copy, Debug)]
pub(in crate::light) enum Signal {
    Luminance,
    Channel(usize),
}

impl InteriorSample {
    /// The value and whether it is only a lower bound of the truth (clipped).
    fn read(&self, signal: Signal) -> (f64, bool) {
        match signal {
            Signal::Luminance => (self.lum, self.clipped.iter().any(|&c| c)),
            Signal::Channel(c) => (self.rgb[c], self.clipped[c]),
        }
    }

    /// The residual of a model value: a clipped value below the model is no error.
    fn residual(&self, signal: Signal, model: f64) -> f64 {
        match self.read(signal) {
            (value, true) if model >= value => 0.0,
            (value, _) => value - model,
        }
    }
}

/// Below this n_z the inflated silhouette's normals and the matte's partial pixels are unreliable.
const MIN_DOME_NZ: f64 = 0.25;
/// The interior fit uses at most about this many pixels, on a regular lattice.
pub(in crate::light) const MAX_INTERIOR: usize = 2500;

/// At most about `limit` samples of the interior on a regular lattice, with `normals` (of
/// some swelling of the matte's inflation) where the ellipsoid's, `selection`, are steep
/// enough to trust: the same pixels whatever the swelling.
pub(in crate::light) fn interior_samples(
    image: &Image,
    lum: &[f64],
    mask: &Mask,
    selection: &[Option<[f64; 3]>],
    normals: &[Option<[f64; 3]>],
    clipped: &[[bool; 3]],
    limit: usize,
) -> Vec<InteriorSample> {
    let count = selection.iter().filter(|n| n.is_some_and(|n| n[2] >= MIN_DOME_NZ)).count();
    let stride = ((count as f64 / limit as f64).sqrt().ceil() as usize).max(1);
    let mut out = Vec::new();
    for r in (0..mask.height).step_by(stride) {
        for c in (0..mask.width).step_by(stride) {
            let i = r * mask.width + c;
            if let (Some(_), Some(n)) = (selection[i].filter(|n| n[2] >= MIN_DOME_NZ), normals[i]) {
                let rgb = image.data[i].map(|v| v as f64);
                out.push(InteriorSample { normal: n, rgb, lum: lum[i], clipped: clipped[i] });
            }
        }
    }
    out
}

pub(in crate::light) fn direction(theta: f64, phi: f64) -> [f64; 3] {
    [phi.sin() * theta.cos(), phi.sin() * theta.sin(), phi.cos()]
}

pub(in crate::light) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The interior's shading model for one signal: `value ~ b + sum_k a_k softened(n . l_k)`,
/// fitted with non-negative b and a_k; returns (b, a_1, ...) and the weighted rss.
///
/// A clipped value only bounds the truth from below, so the model may exceed it: after the
/// first fit, the clipped samples it already exceeds are left out and the fit is made again,
/// a one-step approximation of the censored least squares. Without clipped samples that is
/// the plain fit.
pub(in crate::light) fn shading_fit(
    samples: &[InteriorSample],
    weights: &[f64],
    dirs: &[[f64; 3]],
    softening: Softening,
    signal: Signal,
) -> (Vec<f64>, f64) {
    let fit = |weights: &[f64]| {
        solve_nonneg(dirs.len() + 1, samples.len(), |s, f| {
            let smp = &samples[s];
            f[0] = 1.0;
            for (k, d) in dirs.iter().enumerate() {
                f[k + 1] = softened(dot(smp.normal, *d), softening);
            }
            (smp.read(signal).0, weights[s])
        })
    };
    let first = fit(weights);
    if !samples.iter().any(|smp| smp.read(signal).1) {
        return first;
    }
    let x = &first.0;
    let kept: Vec<f64> = samples
        .iter()
        .zip(weights)
        .map(|(smp, &w)| match smp.read(signal) {
            (value, true) if model(smp, dirs, softening, x) >= value => 0.0,
            _ => w,
        })
        .collect();
    fit(&kept)
}

/// The shading model's value at a sample, for coefficients (b, a_1, ...).
fn model(smp: &InteriorSample, dirs: &[[f64; 3]], softening: Softening, x: &[f64]) -> f64 {
    x[0] + dirs.iter().zip(&x[1..]).map(|(d, a)| a * softened(dot(smp.normal, *d), softening)).sum::<f64>()
}

/// How scattering softens a light's shading: `wrap` shifts the terminator past 90 degrees
/// (light carried into the object's shadowed side), `blur` rounds the clamped cosine's corner
/// there (the shading blurred over the surface) and leaves it unchanged far from it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(in crate::light) struct Softening {
    pub(in crate::light) wrap: f64,
    pub(in crate::light) blur: f64,
}

/// The clamped cosine widened by `wrap` and rounded by `blur`: the ramp max(0, c) averaged
/// over a normal distribution of c of deviation `blur`, c = (cos + wrap) / (1 + wrap).
fn softened(cos: f64, soft: Softening) -> f64 {
    let c = (cos + soft.wrap) / (1.0 + soft.wrap);
    if soft.blur < 1e-9 {
        return c.max(0.0);
    }
    let t = c / soft.blur;
    let density = (-0.5 * t * t).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let below = 0.5 * libm::erfc(-t / std::f64::consts::SQRT_2);
    c * below + soft.blur * density
}

/// Largest blur of the interior model.
pub(in crate::light) const MAX_BLUR: f64 = 0.5;

/// Largest wrap of the interior model.
pub(in crate::light) const MAX_WRAP: f64 = 1.0;

/// The interior fit: directions, the shared softening, robust weights and the rss.
pub(in crate::light) struct InteriorFit {
    pub(in crate::light) thetas: Vec<f64>,
    pub(in crate::light) phis: Vec<f64>,
    pub(in crate::light) softening: Softening,
    pub(in crate::light) weights: Vec<f64>,
    pub(in crate::light) rss: f64,
}

/// Each light's azimuth and zenith and the shared softening, by pattern search inside a
/// Tukey-reweighted least squares, from the contour's azimuths and a scan of zeniths.
/// The azimuths may move from the contour's: the contour sees only the silhouette, whose
/// brightness also depends on how thick the object is there.
pub(in crate::light) fn fit_directions(samples: &[InteriorSample], thetas: &[f64], max_zenith: f64) -> InteriorFit {
    let k = thetas.len();
    let rss_at = |p: &[f64], weights: &[f64]| {
        let dirs: Vec<[f64; 3]> = (0..k).map(|j| direction(p[2 * j], p[2 * j + 1])).collect();
        shading_fit(samples, weights, &dirs, Softening { wrap: p[2 * k], blur: p[2 * k + 1] }, Signal::Luminance).1
    };
    let mut weights = vec![1.0; samples.len()];
    // Start: the contour's azimuths, each zenith from a scan with the others at 45 degrees.
    let mut params: Vec<f64> = Vec::with_capacity(2 * k + 1);
    for &t in thetas {
        params.push(t);
        params.push(45f64.to_radians().min(max_zenith));
    }
    params.push(0.2);
    params.push(0.0);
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
        p[2 * k + 1] = p[2 * k + 1].clamp(0.0, MAX_BLUR);
    };
    let mut rss = rss_at(&params, &weights);
    for round in 0..3 {
        let mut steps: Vec<f64> = (0..2 * k).map(|_| 6f64.to_radians()).collect();
        steps.push(0.1);
        steps.push(0.05);
        if round > 0 {
            steps.iter_mut().for_each(|s| *s /= 4.0);
        }
        rss = rss_at(&params, &weights);
        for _ in 0..2000 {
            let mut improved = false;
            for i in 0..2 * k + 2 {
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
        let softening = Softening { wrap: params[2 * k], blur: params[2 * k + 1] };
        let (x, _) = shading_fit(samples, &weights, &dirs, softening, Signal::Luminance);
        let residuals: Vec<f64> =
            samples.iter().map(|s| s.residual(Signal::Luminance, model(s, &dirs, softening, &x))).collect();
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
        softening: Softening { wrap: params[2 * k], blur: params[2 * k + 1] },
        weights,
        rss,
    }
}
