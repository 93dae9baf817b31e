//! The forward model (Eq. 3) on an analytic sphere under distant lights, exactly, as a
//! Legendre series: the report's sphere renders in milliseconds, where the general renderer
//! sums pairs of pixels.
//!
//! Assumptions: the surface is a sphere of radius rho centred at the origin, seen by the
//! orthographic camera down -z, so that the model's front and its mirror through z = 0 are
//! together the whole sphere; each light is distant and unshadowed and gives the irradiance
//! of `irradiance_maps`, E(y) = I T(n_y . l) with T(mu) = Ft(eta, mu) max(mu, 0) (the entry
//! Fresnel transmittance included).
//!
//! The method. The radiosity B(x) = integral over the sphere of E(y) Rd(|x - y|) dA(y)
//! depends only on mu = n_x . l. With T = sum_l tau_l P_l in Legendre polynomials, the
//! Funk-Hecke theorem gives
//!   B(mu) = I sum_l lambda_l tau_l P_l(mu),
//!   tau_l = (2l + 1) / 2 integral_0^1 T(mu) P_l(mu) dmu,
//!   lambda_l = 2 pi integral_0^{2 rho} Rd(d) P_l(1 - d^2 / (2 rho^2)) d dd,
//! d the chord (dA = rho^2 dOmega is inside). tau_l depends on eta alone, lambda_l on one
//! channel's profile and rho; a pixel is Ft(eta, n.z) / pi B(n . l) at its centre, as
//! `render` makes it, without its pixel quadrature or its |n.z| >= 0.05 clamp.
//! - tau_l: composite Gauss-Legendre in theta (mu = cos theta) over [0, theta_c], theta_c
//!   the critical angle (pi/2 for eta >= 1), pieces short enough for P_L; on the last piece
//!   theta = theta_c - width s^2, which absorbs the square-root edge of Ft at total internal
//!   reflection (eta < 1).
//! - lambda_l: composite Gauss-Legendre in d over [0, min(2 rho, support)], with breaks at
//!   the profile's own knots (the Hermite curve's, the raw basis's cell edges) so that every
//!   piecewise polynomial is integrated piece by piece, at steps of equal angle psi
//!   (d = 2 rho sin(psi / 2)) short enough for P_L, and halving towards d = 0 below a
//!   dipole's peak width 1/sigma_t' (a gaussian basis's narrowest sigma). Rd is the
//!   representation `ChannelProfile::eval` picks, as in `render`.
//! - The degree L is [`DEGREE_PER_PIXEL`] rho / pixel, about 2.5 times the pixels' angular
//!   Nyquist limit: a profile narrower than a pixel, whose B is T itself, then shows no
//!   ringing at the terminator (for eta > 1, T has a continuous slope there; the truncation
//!   is 1e-5 of the peak). At eta < 1, Ft's square-root edge at the critical angle converges
//!   more slowly for such a profile.
//! - B is tabulated at [`SAMPLES`] values of mu and read with linear interpolation.
//!
//! The Legendre sums run by the three-term recurrence with points in SIMD lanes, in a fixed
//! order: the result does not depend on threads.
//!
//! The module builds no geometry and reads no node parameters: callers pass the sphere's
//! surface (its mask and normals) with its radius and a profile in its unit.

use std::f64::consts::PI;

use bssrdf_api::{BasisKind, ChannelProfile, Grid, Image, NodeError, Profile, Surface};

use crate::assemble::irradiance_maps::{check_eta, DirectedLight};
use crate::optics::fresnel_transmittance;
use crate::pairs::{check_surface, dispatch, Kernel};
use crate::render::render::check_profile;

/// The code version: a report that embeds these renders folds it into its own.
pub const VERSION: u32 = 1;

/// Legendre degree per pixel of radius: L = DEGREE_PER_PIXEL rho / pixel size. The tests
/// measure a sub-pixel profile's truncation at 1e-5 of the peak with 8, 3e-5 with 4.
pub const DEGREE_PER_PIXEL: f64 = 8.0;

/// Bounds of the degree (a 16-px sphere still gets a smooth terminator; a 512-px one stays
/// within tens of milliseconds).
const MIN_DEGREE: usize = 64;
const MAX_DEGREE: usize = 4096;

/// Samples of B in mu, uniform on [-1, 1] (a whole number of chunks).
pub const SAMPLES: usize = 2048;

/// Gauss-Legendre points per piece, and the phase (L + 1/2) dpsi of P_L a piece may span:
/// one period keeps the rule's error near 1e-10 of the piece.
const POINTS: usize = 8;
const PHASE: f64 = 2.0 * PI;

/// Geometric steps towards d = 0 start this many halvings below a profile's peak width.
const PEAK_HALVINGS: i32 = 4;

/// Points in one chunk of the Legendre kernels (two AVX-512 registers of f64).
const LANES: usize = 16;

/// The Legendre degree for a sphere of `radius` over pixels of `pixel_size`.
pub fn degree(radius: f64, pixel_size: f64) -> usize {
    let l = (DEGREE_PER_PIXEL * radius / pixel_size).ceil();
    if l.is_finite() {
        (l as usize).clamp(MIN_DEGREE, MAX_DEGREE)
    } else {
        MAX_DEGREE
    }
}

/// Gauss-Legendre nodes and weights of [`POINTS`] points on [-1, 1].
fn gauss_legendre() -> ([f64; POINTS], [f64; POINTS]) {
    let mut x = [0.0; POINTS];
    let mut w = [0.0; POINTS];
    for i in 0..POINTS {
        // Newton on P_n from the asymptotic root: a few steps reach rounding, the rest
        // keep it there.
        let mut z = (PI * (i as f64 + 0.75) / (POINTS as f64 + 0.5)).cos();
        for _ in 0..12 {
            let (p, d) = legendre_with_slope(POINTS, z);
            z -= p / d;
        }
        let (_, d) = legendre_with_slope(POINTS, z);
        x[i] = z;
        w[i] = 2.0 / ((1.0 - z * z) * d * d);
    }
    (x, w)
}

/// P_n(z) and P_n'(z).
fn legendre_with_slope(n: usize, z: f64) -> (f64, f64) {
    let (mut prev, mut cur) = (1.0, z);
    for k in 1..n {
        let k = k as f64;
        let next = ((2.0 * k + 1.0) * z * cur - k * prev) / (k + 1.0);
        prev = cur;
        cur = next;
    }
    (cur, n as f64 * (z * cur - prev) / (z * z - 1.0))
}

/// Recurrence coefficients (a_l, b_l) of P_{l+1} = a_l t P_l - b_l P_{l-1}, l < `count`.
fn recurrence(count: usize) -> Vec<(f64, f64)> {
    (0..count).map(|l| ((2 * l + 1) as f64 / (l + 1) as f64, l as f64 / (l + 1) as f64)).collect()
}

/// A chunk of [`LANES`] values.
type Lanes = [f64; LANES];

/// Points t with per-channel weights, in chunks of [`LANES`]; the last chunk is padded
/// with t = 0 and zero weight.
struct Weighted<const C: usize> {
    t: Vec<Lanes>,
    w: Vec<[Lanes; C]>,
    len: usize,
}

impl<const C: usize> Weighted<C> {
    fn new() -> Self {
        Weighted { t: vec![], w: vec![], len: 0 }
    }

    fn push(&mut self, t: f64, w: [f64; C]) {
        let i = self.len % LANES;
        if i == 0 {
            self.t.push([0.0; LANES]);
            self.w.push([[0.0; LANES]; C]);
        }
        let k = self.t.len() - 1;
        self.t[k][i] = t;
        for (v, w) in self.w[k].iter_mut().zip(w) {
            v[i] = w;
        }
        self.len += 1;
    }
}

/// The moments sum_k w_c\[k\] P_l(t_k), l = 0..=degree, of a weighted point set.
///
/// The kernels below are plain indexed loops over whole chunks: [`dispatch`] compiles them
/// for AVX-512 or AVX2, and a closure inside would be compiled without those features.
struct Moments<'a, const C: usize> {
    points: &'a Weighted<C>,
    degree: usize,
    out: Vec<[f64; C]>,
}

impl<const C: usize> Kernel for Moments<'_, C> {
    #[inline(always)]
    fn run(&mut self) {
        let rec = recurrence(self.degree + 1);
        // Per degree and channel one partial sum per lane; each chunk runs through every
        // degree with its recurrence in registers, chunks in order.
        let mut acc = vec![[[0f64; LANES]; C]; self.degree + 1];
        for (t, w) in self.points.t.iter().zip(&self.points.w) {
            let (mut p0, mut p1) = ([1.0; LANES], *t);
            for c in 0..C {
                for i in 0..LANES {
                    acc[0][c][i] += w[c][i];
                }
            }
            for l in 1..=self.degree {
                let (a, b) = rec[l];
                let acc = &mut acc[l];
                for i in 0..LANES {
                    for c in 0..C {
                        acc[c][i] += w[c][i] * p1[i];
                    }
                    let p2 = a * t[i] * p1[i] - b * p0[i];
                    p0[i] = p1[i];
                    p1[i] = p2;
                }
            }
        }
        self.out = acc.iter().map(|a| a.map(|lanes| lanes.iter().sum())).collect();
    }
}

fn moments<const C: usize>(points: &Weighted<C>, degree: usize) -> Vec<[f64; C]> {
    let mut job = Moments { points, degree, out: vec![] };
    dispatch(&mut job);
    job.out
}

/// The series sum_l coef_l\[c\] P_l(t_j) at every point t_j, per channel.
struct Series<'a> {
    t: &'a [Lanes],
    coef: &'a [[f64; 3]],
    out: Vec<[Lanes; 3]>,
}

impl Kernel for Series<'_> {
    #[inline(always)]
    fn run(&mut self) {
        let rec = recurrence(self.coef.len());
        self.out = Vec::with_capacity(self.t.len());
        // One chunk at a time through every degree: the recurrence and the three sums stay
        // in registers.
        for t in self.t {
            let (mut p0, mut p1) = ([1.0; LANES], *t);
            let c0 = self.coef[0];
            let mut out = [[c0[0]; LANES], [c0[1]; LANES], [c0[2]; LANES]];
            for (coef, &(a, b)) in self.coef.iter().zip(&rec).skip(1) {
                for i in 0..LANES {
                    out[0][i] += coef[0] * p1[i];
                    out[1][i] += coef[1] * p1[i];
                    out[2][i] += coef[2] * p1[i];
                    let p2 = a * t[i] * p1[i] - b * p0[i];
                    p0[i] = p1[i];
                    p1[i] = p2;
                }
            }
            self.out.push(out);
        }
    }
}

/// The Legendre coefficients tau_l of T(mu) = Ft(eta, mu) max(mu, 0), the irradiance of a
/// unit distant light, shared by every profile and sphere at one eta.
pub struct Transmission {
    eta: f64,
    tau: Vec<f64>,
}

impl Transmission {
    /// tau_0..=tau_degree.
    pub fn new(eta: f64, degree: usize) -> Result<Self, NodeError> {
        let eta = check_eta(eta, "eta", false)?;
        let degree = degree.clamp(1, MAX_DEGREE);
        // Total internal reflection below mu_c = cos(theta_c) for eta < 1.
        let theta_c = if eta >= 1.0 { PI / 2.0 } else { eta.asin() };
        let pieces = ((degree as f64 + 0.5) * theta_c / PHASE).ceil().max(1.0) as usize;
        let width = theta_c / pieces as f64;
        let (gx, gw) = gauss_legendre();
        let mut points = Weighted::<1>::new();
        for i in 0..pieces {
            for (x, w) in gx.iter().zip(gw) {
                let s = 0.5 * (x + 1.0);
                let (theta, jacobian) = if i + 1 < pieces {
                    (width * (i as f64 + s), 0.5 * width)
                } else {
                    (theta_c - width * s * s, width * s)
                };
                let mu = theta.cos();
                points.push(mu, [w * jacobian * theta.sin() * fresnel_transmittance(eta, mu) * mu]);
            }
        }
        let tau = moments(&points, degree).iter().enumerate().map(|(l, m)| (l as f64 + 0.5) * m[0]).collect();
        Ok(Transmission { eta, tau })
    }

    pub fn degree(&self) -> usize {
        self.tau.len() - 1
    }
}

/// Ends of the pieces of the lambda quadrature over [0, reach].
fn pieces(channels: &[ChannelProfile], radius: f64, degree: usize, reach: f64) -> Vec<f64> {
    let mut ends = vec![0.0, reach];
    let mut peak = f64::INFINITY;
    for ch in channels {
        if let Some(curve) = &ch.smooth {
            ends.extend(&curve.knots);
        } else if let Some(d) = &ch.dipole {
            peak = peak.min(1.0 / d.sigma_t_prime());
        } else if let Some((basis, _)) = &ch.raw {
            let (m, r) = (basis.count, basis.radius);
            match basis.kind {
                BasisKind::PiecewiseLinear if m > 1 => ends.extend((1..m).map(|h| r * h as f64 / (m - 1) as f64)),
                kind => {
                    // Cell edges of the piecewise-constant basis; for the smooth bases a mesh as
                    // fine as their m functions vary.
                    ends.extend((1..=m).map(|h| r * h as f64 / m as f64));
                    if kind == BasisKind::Gaussian {
                        peak = peak.min(basis.gaussian_sigma(0));
                    }
                }
            }
        }
    }
    if peak.is_finite() {
        let mut d = peak * 0.5f64.powi(PEAK_HALVINGS);
        while d < reach {
            ends.push(d);
            d *= 2.0;
        }
    }
    let step = PHASE / (degree as f64 + 0.5);
    let mut j = 1;
    loop {
        let psi = j as f64 * step;
        if psi >= PI {
            break;
        }
        let d = 2.0 * radius * (0.5 * psi).sin();
        if d >= reach {
            break;
        }
        ends.push(d);
        j += 1;
    }
    ends.retain(|d| (0.0..=reach).contains(d));
    ends.sort_by(f64::total_cmp);
    let tiny = 1e-12 * reach;
    ends.dedup_by(|b, a| *b - *a <= tiny);
    ends
}

/// lambda_l per channel, l = 0..=degree.
fn profile_coefficients(channels: &[ChannelProfile], radius: f64, degree: usize) -> Vec<[f64; 3]> {
    let reach = channels.iter().map(ChannelProfile::support).fold(0.0, f64::max).min(2.0 * radius);
    if reach.is_nan() || reach <= 0.0 {
        return vec![[0.0; 3]; degree + 1];
    }
    let ends = pieces(channels, radius, degree, reach);
    let (gx, gw) = gauss_legendre();
    let mut points = Weighted::<3>::new();
    let inv = 0.5 / (radius * radius);
    for e in ends.windows(2) {
        let half = 0.5 * (e[1] - e[0]);
        for (x, w) in gx.iter().zip(gw) {
            let d = e[0] + half * (x + 1.0);
            let scale = 2.0 * PI * w * half * d;
            points.push(1.0 - d * d * inv, std::array::from_fn(|c| scale * channels[c].eval(d)));
        }
    }
    moments(&points, degree)
}

/// B(mu) of one sphere and profile under a unit white distant light, per channel.
pub struct SphereRadiosity {
    eta: f64,
    /// B at mu_j = -1 + 2 j / (SAMPLES - 1).
    table: Vec<[f64; 3]>,
}

impl SphereRadiosity {
    /// The radiosity of a sphere of `radius` (in the profile's unit) with `profile` (3
    /// checked channels), to the degree of `transmission` or `degree`, whichever is lower.
    pub fn new(profile: &Profile, radius: f64, degree: usize, transmission: &Transmission) -> Result<Self, NodeError> {
        check_profile(profile, "profile")?;
        if !(radius.is_finite() && radius > 0.0) {
            return Err(NodeError::new(format!("the sphere's radius must be finite and > 0, got {radius}")));
        }
        let degree = degree.clamp(1, transmission.degree());
        let lambda = profile_coefficients(&profile.channels, radius, degree);
        let coef: Vec<[f64; 3]> = lambda.iter().zip(&transmission.tau).map(|(lam, tau)| lam.map(|v| v * tau)).collect();
        let mu: Vec<Lanes> = (0..SAMPLES / LANES)
            .map(|k| std::array::from_fn(|i| -1.0 + 2.0 * (k * LANES + i) as f64 / (SAMPLES - 1) as f64))
            .collect();
        let mut job = Series { t: &mu, coef: &coef, out: vec![] };
        dispatch(&mut job);
        let table = job.out.iter().flat_map(|b| (0..LANES).map(move |i| b.map(|c| c[i]))).collect();
        Ok(SphereRadiosity { eta: transmission.eta, table })
    }

    /// B at `mu` (clamped to [-1, 1]), linearly interpolated.
    pub fn at(&self, mu: f64) -> [f64; 3] {
        let x = (mu.clamp(-1.0, 1.0) + 1.0) * 0.5 * (SAMPLES - 1) as f64;
        let i = (x as usize).min(SAMPLES - 2);
        let f = x - i as f64;
        let (lo, hi) = (self.table[i], self.table[i + 1]);
        std::array::from_fn(|c| lo[c] + f * (hi[c] - lo[c]))
    }

    /// The image of `render` for this sphere under `light` (a unit direction towards it and
    /// an RGB intensity): Ft(eta, n.z) / pi I B(n . l) on the mask of `sphere`, the surface
    /// this radiosity was made for, zero elsewhere.
    pub fn render(&self, sphere: &Surface, light: &DirectedLight) -> Image {
        self.image(sphere, &self.exit(sphere), light)
    }

    /// Each mask pixel with its normal and exit transmittance Ft(eta, n.z) / pi.
    fn exit(&self, sphere: &Surface) -> Vec<(usize, [f64; 3], f64)> {
        (0..sphere.mask.len())
            .filter(|&p| sphere.mask.data[p])
            .map(|p| {
                let n = sphere.front_normals.data[p].map(|v| v as f64);
                (p, n, fresnel_transmittance(self.eta, n[2]) / PI)
            })
            .collect()
    }

    fn image(&self, sphere: &Surface, pixels: &[(usize, [f64; 3], f64)], light: &DirectedLight) -> Image {
        let (l, intensity) = light;
        let mut image = Grid::filled(sphere.width(), sphere.height(), [0f32; 3]);
        for &(p, n, exit) in pixels {
            let b = self.at(n[0] * l[0] + n[1] * l[1] + n[2] * l[2]);
            image.data[p] = std::array::from_fn(|c| (exit * intensity[c] * b[c]) as f32);
        }
        image
    }
}

/// The images of `render` for a sphere of `radius` whose surface is `sphere` (its mask and
/// normals; a profile in the sphere's unit), one per light.
pub fn render_sphere(
    sphere: &Surface,
    radius: f64,
    profile: &Profile,
    lights: &[DirectedLight],
    transmission: &Transmission,
) -> Result<Vec<Image>, NodeError> {
    check_surface(sphere, "sphere")?;
    for (k, (d, i)) in lights.iter().enumerate() {
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if !((n - 1.0).abs() < 1e-6 && i.iter().all(|v| v.is_finite())) {
            return Err(NodeError::new(format!("light {k} needs a unit direction and a finite intensity")));
        }
    }
    let rad = SphereRadiosity::new(profile, radius, degree(radius, sphere.pixel_size), transmission)?;
    let pixels = rad.exit(sphere);
    Ok(lights.iter().map(|l| rad.image(sphere, &pixels, l)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::irradiance_maps::compute;
    use crate::optics::material;
    use crate::render::analytic_surface;
    use crate::render::render::{render_image_with, Accuracy};
    use bssrdf_api::{Basis, DistanceUnit, HermiteCurve};

    /// A sphere of `diameter` filling 90% of an n x n frame, as the report draws it.
    fn sphere(n: usize, diameter: f64) -> Surface {
        let ps = diameter / (0.9 * n as f64);
        analytic_surface::build(&analytic_surface::Spec { radii: [diameter / 2.0; 3], width: n, height: n, ps })
    }

    fn unit(d: [f64; 3]) -> [f64; 3] {
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        d.map(|v| v / n)
    }

    /// The report's lights: front key, grazing side, back-lit rim.
    fn lights() -> Vec<DirectedLight> {
        [[-0.35, 0.35, 0.868], [0.995, 0.0, 0.1], [0.3, 0.4, -0.866]].map(|d| (unit(d), [1.0; 3])).to_vec()
    }

    fn dipole(name: &str) -> Profile {
        Profile {
            unit: DistanceUnit::Mm,
            channels: material(name)
                .unwrap()
                .dipoles(1.3)
                .iter()
                .map(|d| ChannelProfile { dipole: Some(*d), ..Default::default() })
                .collect(),
        }
    }

    fn raw(count: usize, radius: f64) -> Profile {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count, radius };
        Profile {
            unit: DistanceUnit::Mm,
            channels: (0..3)
                .map(|c| {
                    let w = (0..count).map(|h| (-(h as f64) * 0.25 * (c + 1) as f64).exp()).collect();
                    ChannelProfile { raw: Some((basis, w)), ..Default::default() }
                })
                .collect(),
        }
    }

    fn hermite(knots: usize, spacing: f64) -> Profile {
        let knots: Vec<f64> = (0..knots).map(|k| k as f64 * spacing).collect();
        Profile {
            unit: DistanceUnit::Mm,
            channels: (0..3)
                .map(|c| {
                    let rate = 0.4 * (c + 1) as f64;
                    let values = knots.iter().map(|r| (-r * rate).exp()).collect();
                    let slopes = knots.iter().map(|r| -rate * (-r * rate).exp()).collect();
                    ChannelProfile {
                        smooth: Some(HermiteCurve { knots: knots.clone(), values, slopes }),
                        ..Default::default()
                    }
                })
                .collect(),
        }
    }

    /// Relative RMS of `got` against `want` over the mask, and over pixels with n.z >= `inner`.
    fn rel_rms(s: &Surface, got: &Image, want: &Image, inner: f64) -> (f64, f64) {
        let mut sums = [[0f64; 2]; 2];
        for p in (0..s.mask.len()).filter(|&p| s.mask.data[p]) {
            let interior = s.front_normals.data[p][2] as f64 >= inner;
            for c in 0..3 {
                let (g, w) = (got.data[p][c] as f64, want.data[p][c] as f64);
                for (k, on) in [true, interior].into_iter().enumerate() {
                    if on {
                        sums[k][0] += (g - w).powi(2);
                        sums[k][1] += w * w;
                    }
                }
            }
        }
        ((sums[0][0] / sums[0][1]).sqrt(), (sums[1][0] / sums[1][1]).sqrt())
    }

    /// The largest |B| over mu, per channel.
    fn peak(rad: &SphereRadiosity) -> [f64; 3] {
        std::array::from_fn(|c| rad.table.iter().fold(0.0, |m: f64, v| m.max(v[c].abs())))
    }

    #[test]
    fn agrees_with_the_exact_renderer_to_its_discretisation() {
        // The report's lights on a 64-px, 10 mm sphere (0.17 mm pixels, as a 128-px 20 mm one).
        let (eta, diameter) = (1.3, 10.0);
        let (s, fine) = (sphere(64, diameter), sphere(128, diameter));
        // Coefficients to the finer sphere's degree; each sphere takes its own.
        let tr = Transmission::new(eta, degree(diameter / 2.0, fine.pixel_size)).unwrap();
        // The general renderer's errors grow from the front light to the back light: the
        // light then enters near the silhouette, where its pixels sample the sphere coarsely
        // (and |n.z| >= 0.05 clamps their area). Measured: front <= 8.2e-3, side <= 2.7e-2,
        // back <= 8.6e-2 over the mask; 6e-3, 2.4e-2, 8.2e-2 over n.z >= 0.3.
        let bounds = [1.0e-2, 3.0e-2, 1.0e-1];
        let profiles =
            [("marble dipole", dipole("marble")), ("raw 20 bins", raw(20, 6.0)), ("hermite", hermite(12, 0.5))];
        for (name, p) in &profiles {
            let ours = render_sphere(&s, diameter / 2.0, p, &lights(), &tr).unwrap();
            for (l, light) in lights().iter().enumerate() {
                let exact = render_image_with(
                    &s,
                    &compute(&s, std::slice::from_ref(light), eta),
                    p,
                    Accuracy::Exact,
                    &bssrdf_api::Progress::silent(),
                );
                let (all, inner) = rel_rms(&s, &ours[l], &exact, 0.3);
                println!("{name:14} light {l}: relative RMS {all:.2e} (n.z >= 0.3: {inner:.2e})");
                assert!(all <= bounds[l], "{name}, light {l}: {all:.2e} > {:.0e}", bounds[l]);
            }
        }
        // Twice the pixels: the renderer comes twice as close for every light (measured 3.5e-3,
        // 1.2e-2, 4.1e-2), so the difference is its discretisation.
        let p = raw(20, 6.0);
        let ours = [s.clone(), fine.clone()].map(|s| render_sphere(&s, diameter / 2.0, &p, &lights(), &tr).unwrap());
        for (l, light) in lights().iter().enumerate() {
            let err = [(&s, &ours[0]), (&fine, &ours[1])].map(|(s, ours)| {
                let exact = render_image_with(
                    s,
                    &compute(s, std::slice::from_ref(light), eta),
                    &p,
                    Accuracy::Exact,
                    &bssrdf_api::Progress::silent(),
                );
                rel_rms(s, &ours[l], &exact, 0.3).0
            });
            println!("raw 20 bins, light {l}: {:.2e} at 64 px, {:.2e} at 128 px", err[0], err[1]);
            assert!(err[1] < 0.85 * err[0], "light {l}: {err:?}");
        }
    }

    /// B(mu) by direct integration over the sphere around x, without a series: the chord d by
    /// composite Gauss on the same pieces, the azimuth phi by Gauss over the lit arc.
    fn direct(p: &Profile, radius: f64, eta: f64, mu: f64) -> [f64; 3] {
        let reach = p.channels.iter().map(ChannelProfile::support).fold(0.0, f64::max).min(2.0 * radius);
        let (gx, gw) = gauss_legendre();
        let s = (1.0 - mu * mu).max(0.0).sqrt();
        let mut out = [0.0; 3];
        for e in pieces(&p.channels, radius, 4000, reach).windows(2) {
            let half = 0.5 * (e[1] - e[0]);
            for (x, w) in gx.iter().zip(gw) {
                let d = e[0] + half * (x + 1.0);
                let cos_psi = 1.0 - d * d / (2.0 * radius * radius);
                let sin_psi = (1.0 - cos_psi * cos_psi).max(0.0).sqrt();
                // n_y . l = a + b cos(phi) transmits (exceeds the cosine of the critical angle)
                // for |phi| < phi0; phi = phi0 (1 - u^2) absorbs the square-root edge there.
                let (a, b) = (cos_psi * mu, sin_psi * s);
                let edge = if eta < 1.0 { (1.0 - eta * eta).sqrt() } else { 0.0 };
                let phi0 = if a - b >= edge {
                    PI
                } else if a + b <= edge {
                    0.0
                } else {
                    ((edge - a) / b).acos()
                };
                let arcs = 8;
                let mut ring = 0.0;
                for k in 0..arcs {
                    let (lo, h) = (k as f64 / arcs as f64, 0.5 / arcs as f64);
                    for (y, v) in gx.iter().zip(gw) {
                        let u = lo + h * (y + 1.0);
                        let c = (a + b * (phi0 * (1.0 - u * u)).cos()).max(0.0);
                        ring += 2.0 * v * h * 2.0 * phi0 * u * fresnel_transmittance(eta, c) * c;
                    }
                }
                for (o, ch) in out.iter_mut().zip(&p.channels) {
                    *o += w * half * d * ring * ch.eval(d);
                }
            }
        }
        out
    }

    #[test]
    fn matches_direct_integration_over_the_sphere() {
        // Measured: at most 1e-6 of the peak (4e-7 where the reference is made finer still:
        // the rest is the table's linear interpolation and, at eta < 1, the series' truncation
        // at the critical angle).
        let radius = 5.0;
        for (name, p) in [("marble", dipole("marble")), ("raw", raw(20, 6.0)), ("hermite", hermite(12, 0.5))] {
            for eta in [1.3, 2.5] {
                let tr = Transmission::new(eta, 600).unwrap();
                let rad = SphereRadiosity::new(&p, radius, 600, &tr).unwrap();
                let top = peak(&rad);
                let mut worst = 0f64;
                for mu in [-1.0, -0.6, -0.2, 0.0, 0.1, 0.5, 0.9, 1.0] {
                    let (got, want) = (rad.at(mu), direct(&p, radius, eta, mu));
                    for c in 0..3 {
                        worst = worst.max((got[c] - want[c]).abs() / top[c]);
                    }
                }
                println!("{name}, eta {eta}: {worst:.1e} of the peak");
                assert!(worst < 2e-6, "{name}, eta {eta}: {worst:.1e}");
            }
        }
    }

    #[test]
    fn a_constant_profile_over_the_whole_sphere_gives_the_total_power() {
        // Rd = c for every chord: B = c times the power entering the sphere,
        // rho^2 2 pi integral_0^1 T(mu) dmu, whatever mu.
        let (radius, c) = (3.0, 0.7);
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 1, radius: 2.2 * radius };
        let channel = ChannelProfile { raw: Some((basis, vec![c])), ..Default::default() };
        let p = Profile { unit: DistanceUnit::Mm, channels: vec![channel; 3] };
        for eta in [1.3, 1.0, 2.5] {
            // The midpoint rule on a million steps, to 1e-9 even at the edge of total
            // internal reflection.
            let steps = 1_000_000;
            let integral: f64 = (0..steps)
                .map(|k| {
                    let mu = (k as f64 + 0.5) / steps as f64;
                    fresnel_transmittance(eta, mu) * mu
                })
                .sum::<f64>()
                / steps as f64;
            let want = c * radius * radius * 2.0 * PI * integral;
            let tr = Transmission::new(eta, 400).unwrap();
            let rad = SphereRadiosity::new(&p, radius, 400, &tr).unwrap();
            let worst = (0..=200)
                .map(|k| rad.at(-1.0 + k as f64 / 100.0))
                .flat_map(|b| b.map(|b| (b - want).abs() / want))
                .fold(0.0, f64::max);
            println!("eta {eta}: B within {worst:.1e} of c times the power");
            assert!(worst < 1e-8, "eta {eta}: {worst:.1e}");
        }
    }

    #[test]
    fn a_mirrored_light_gives_the_mirrored_image() {
        let s = sphere(64, 10.0);
        let tr = Transmission::new(1.3, 400).unwrap();
        for p in [dipole("skin1"), hermite(12, 0.5)] {
            let l = unit([-0.6, 0.3, 0.74]);
            let m = [-l[0], l[1], l[2]];
            let images = render_sphere(&s, 5.0, &p, &[(l, [1.0, 0.5, 0.25]), (m, [1.0, 0.5, 0.25])], &tr).unwrap();
            let n = s.width();
            let mirrored = |img: &Image, p: usize| img.data[(p / n) * n + (n - 1 - p % n)];
            let mut asymmetry = 0f32;
            for p in 0..n * n {
                assert_eq!(images[1].data[p], mirrored(&images[0], p), "pixel {p}");
                asymmetry = asymmetry.max((images[0].data[p][0] - mirrored(&images[0], p)[0]).abs());
            }
            // The light is off the vertical plane: the image itself is not symmetric.
            let top = images[0].data.iter().map(|v| v[0]).fold(0.0, f32::max);
            assert!(asymmetry > 0.2 * top, "{asymmetry} of {top}");
        }
    }

    #[test]
    fn a_profile_narrower_than_a_pixel_does_not_ring_at_the_terminator() {
        // A twentieth of a pixel wide: B is (integral of 2 pi r Rd) T(mu) to within
        // (width / rho)^2, so any difference is the series' truncation. Measured: 1e-5 of
        // the peak at DEGREE_PER_PIXEL 8, 3e-5 at 4, 1.2e-4 at 2.
        let (radius, ps, eta) = (5.0, 10.0 / (0.9 * 128.0), 1.3);
        let p = raw(1, 0.05 * ps);
        let total = PI * (0.05 * ps).powi(2);
        let tr = Transmission::new(eta, degree(radius, ps)).unwrap();
        let rad = SphereRadiosity::new(&p, radius, degree(radius, ps), &tr).unwrap();
        let worst = (0..20_000)
            .map(|j| {
                let mu = -1.0 + 2.0 * j as f64 / 19_999.0;
                let t = if mu > 0.0 { fresnel_transmittance(eta, mu) * mu } else { 0.0 };
                (rad.at(mu)[0] - total * t).abs() / total
            })
            .fold(0.0, f64::max);
        println!("narrow profile: {worst:.1e} of the peak");
        assert!(worst < 2e-5, "{worst:.1e}");
    }

    #[test]
    fn bad_inputs_are_errors() {
        let s = sphere(16, 10.0);
        let tr = Transmission::new(1.3, 100).unwrap();
        let p = dipole("marble");
        let light = vec![(unit([0.0, 0.0, 1.0]), [1.0; 3])];
        for r in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(render_sphere(&s, r, &p, &light, &tr).unwrap_err().message.contains("radius"));
        }
        let mut two = p.clone();
        two.channels.pop();
        assert!(render_sphere(&s, 5.0, &two, &light, &tr).unwrap_err().message.contains("channels"));
        let e = render_sphere(&s, 5.0, &p, &[([0.0, 0.0, 2.0], [1.0; 3])], &tr).unwrap_err();
        assert!(e.message.contains("light 0"), "{e}");
        let e = render_sphere(&s, 5.0, &p, &[([0.0, 0.0, 1.0], [f64::NAN; 3])], &tr).unwrap_err();
        assert!(e.message.contains("light 0"), "{e}");
        for eta in [0.0, -1.0, f64::NAN, 5.0] {
            assert!(Transmission::new(eta, 100).is_err());
        }
        let mut broken = s.clone();
        broken.front_normals.0.data.pop();
        assert!(render_sphere(&broken, 5.0, &p, &light, &tr).is_err());
    }
}
