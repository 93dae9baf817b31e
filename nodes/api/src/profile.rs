//! Diffusion profiles Rd(r) and the basis functions they are expanded in (Eq. 5).
//!
//! A [`Profile`] holds, per RGB channel, any of: the raw basis expansion found by a solver,
//! the smoothed piecewise cubic Hermite curve (Eq. 10), and analytic dipole parameters.
//! [`ChannelProfile::eval`] picks the best one present: smooth, then dipole, then raw.

use serde::{Deserialize, Serialize};

use crate::value::DistanceUnit;

/// The families of basis functions of Table 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BasisKind {
    /// m indicator functions of uniform bins over [0, R) (the paper's choice).
    PiecewiseConstant,
    /// m hat functions centred on m uniform points over [0, R] (\[MSY09\]).
    PiecewiseLinear,
    /// m zero-mean gaussians exp(-r^2 / (2 s_h^2)), s_h geometric from R/100 to R.
    Gaussian,
    /// Hermite polynomials H_h(t), t = 2r/R - 1, on [0, R].
    Hermite,
    /// Legendre polynomials P_h(t), t = 2r/R - 1, on [0, R].
    Legendre,
}

impl BasisKind {
    pub fn name(self) -> &'static str {
        match self {
            BasisKind::PiecewiseConstant => "piecewise_constant",
            BasisKind::PiecewiseLinear => "piecewise_linear",
            BasisKind::Gaussian => "gaussian",
            BasisKind::Hermite => "hermite",
            BasisKind::Legendre => "legendre",
        }
    }
}

/// A set of m basis functions B_h(r) on [0, radius]; every function is 0 beyond `radius`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Basis {
    pub kind: BasisKind,
    pub count: usize,
    pub radius: f64,
}

impl Basis {
    /// Evaluate all m functions at distance r into `out` (length m).
    pub fn eval_all(&self, r: f64, out: &mut [f64]) {
        let m = self.count;
        debug_assert_eq!(out.len(), m);
        out.iter_mut().for_each(|o| *o = 0.0);
        if !(0.0..=self.radius).contains(&r) || m == 0 {
            return;
        }
        let big_r = self.radius;
        match self.kind {
            BasisKind::PiecewiseConstant => {
                let h = ((r / big_r) * m as f64) as usize;
                if h < m {
                    out[h] = 1.0;
                }
            }
            BasisKind::PiecewiseLinear => {
                if m == 1 {
                    out[0] = 1.0 - r / big_r;
                    return;
                }
                let step = big_r / (m - 1) as f64;
                let t = r / step;
                let h = (t.floor() as usize).min(m - 1);
                let f = t - h as f64;
                out[h] = 1.0 - f;
                if h + 1 < m {
                    out[h + 1] = f;
                }
            }
            BasisKind::Gaussian => {
                for (h, o) in out.iter_mut().enumerate() {
                    let s = self.gaussian_sigma(h);
                    *o = (-(r * r) / (2.0 * s * s)).exp();
                }
            }
            BasisKind::Hermite => {
                // Physicists' recurrence H_{k+1} = 2t H_k - 2k H_{k-1}.
                let t = 2.0 * r / big_r - 1.0;
                let (mut prev, mut cur) = (1.0, 2.0 * t);
                out[0] = 1.0;
                if m > 1 {
                    out[1] = cur;
                }
                for k in 1..m.saturating_sub(1) {
                    let next = 2.0 * t * cur - 2.0 * k as f64 * prev;
                    prev = cur;
                    cur = next;
                    out[k + 1] = cur;
                }
            }
            BasisKind::Legendre => {
                // Bonnet: (k+1) P_{k+1} = (2k+1) t P_k - k P_{k-1}.
                let t = 2.0 * r / big_r - 1.0;
                let (mut prev, mut cur) = (1.0, t);
                out[0] = 1.0;
                if m > 1 {
                    out[1] = cur;
                }
                for k in 1..m.saturating_sub(1) {
                    let kf = k as f64;
                    let next = ((2.0 * kf + 1.0) * t * cur - kf * prev) / (kf + 1.0);
                    prev = cur;
                    cur = next;
                    out[k + 1] = cur;
                }
            }
        }
    }

    /// Standard deviation of gaussian h, geometric from radius/100 to radius.
    pub fn gaussian_sigma(&self, h: usize) -> f64 {
        let m = self.count.max(2) as f64;
        self.radius * 0.01f64.powf(1.0 - h as f64 / (m - 1.0))
    }

    /// The expansion sum_h w_h B_h(r).
    pub fn expand(&self, weights: &[f64], r: f64) -> f64 {
        let mut b = vec![0.0; self.count];
        self.eval_all(r, &mut b);
        b.iter().zip(weights).map(|(b, w)| b * w).sum()
    }

    /// Centre of piecewise-constant bin h (for plots and tables of raw bins).
    pub fn bin_center(&self, h: usize) -> f64 {
        match self.kind {
            BasisKind::PiecewiseConstant => (h as f64 + 0.5) * self.radius / self.count as f64,
            BasisKind::PiecewiseLinear => h as f64 * self.radius / (self.count.max(2) - 1) as f64,
            _ => (h as f64 + 0.5) * self.radius / self.count as f64,
        }
    }
}

/// A piecewise cubic Hermite curve through knots (r_k, v_k) with slopes d_k; 0 beyond the
/// last knot, clamped to the first value before the first knot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HermiteCurve {
    pub knots: Vec<f64>,
    pub values: Vec<f64>,
    pub slopes: Vec<f64>,
}

impl HermiteCurve {
    pub fn eval(&self, r: f64) -> f64 {
        let k = &self.knots;
        let n = k.len();
        if n == 0 || r > k[n - 1] {
            return 0.0;
        }
        if r <= k[0] {
            return self.values[0];
        }
        let seg = k.partition_point(|&x| x <= r).saturating_sub(1).min(n - 2);
        let (r0, r1) = (k[seg], k[seg + 1]);
        let h = r1 - r0;
        let t = (r - r0) / h;
        let (t2, t3) = (t * t, t * t * t);
        let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
        let h10 = t3 - 2.0 * t2 + t;
        let h01 = -2.0 * t3 + 3.0 * t2;
        let h11 = t3 - t2;
        h00 * self.values[seg]
            + h10 * h * self.slopes[seg]
            + h01 * self.values[seg + 1]
            + h11 * h * self.slopes[seg + 1]
    }
}

/// Parameters of the classical dipole (Jensen et al. 2001), per channel, in 1/unit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DipoleParams {
    pub sigma_s_prime: f64,
    pub sigma_a: f64,
    pub eta: f64,
}

/// The profile of one channel, in whichever representations are known.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct ChannelProfile {
    /// The solver's basis expansion: basis and one weight per function.
    pub raw: Option<(Basis, Vec<f64>)>,
    /// The smoothed, monotone curve.
    pub smooth: Option<HermiteCurve>,
    /// An analytic dipole.
    pub dipole: Option<DipoleParams>,
}

/// Rd(r) of the three RGB channels, distances in `unit`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Profile {
    pub unit: DistanceUnit,
    pub channels: Vec<ChannelProfile>,
}

impl DipoleParams {
    /// Diffuse Fresnel reflectance, the polynomial fit of Jensen et al. 2001.
    pub fn fdr(eta: f64) -> f64 {
        -1.4399 / (eta * eta) + 0.7099 / eta + 0.6681 + 0.0636 * eta
    }
    pub fn sigma_t_prime(&self) -> f64 {
        self.sigma_s_prime + self.sigma_a
    }
    pub fn reduced_albedo(&self) -> f64 {
        self.sigma_s_prime / self.sigma_t_prime()
    }
    /// Effective transport coefficient sigma_tr = sqrt(3 sigma_a sigma_t').
    pub fn sigma_tr(&self) -> f64 {
        (3.0 * self.sigma_a * self.sigma_t_prime()).sqrt()
    }
    /// The classical dipole Rd(r) (Jensen et al. 2001, Eq. 4), in 1/unit^2.
    pub fn rd(&self, r: f64) -> f64 {
        let st = self.sigma_t_prime();
        let alpha = self.sigma_s_prime / st;
        let fdr = Self::fdr(self.eta);
        let a = (1.0 + fdr) / (1.0 - fdr);
        let zr = 1.0 / st;
        let zv = zr * (1.0 + 4.0 * a / 3.0);
        let str_ = self.sigma_tr();
        let r2 = r * r;
        let dr = (r2 + zr * zr).sqrt();
        let dv = (r2 + zv * zv).sqrt();
        alpha / (4.0 * std::f64::consts::PI)
            * (zr * (str_ * dr + 1.0) * (-str_ * dr).exp() / (dr * dr * dr)
                + zv * (str_ * dv + 1.0) * (-str_ * dv).exp() / (dv * dv * dv))
    }
    /// Eq. 11 for a dipole: Rd(r/s)/s^2 is the dipole with coefficients divided by s.
    pub fn scaled(&self, s: f64) -> Self {
        DipoleParams { sigma_s_prime: self.sigma_s_prime / s, sigma_a: self.sigma_a / s, eta: self.eta }
    }
}

impl ChannelProfile {
    /// Rd(r): the smoothed curve if present, else the dipole, else the raw expansion.
    pub fn eval(&self, r: f64) -> f64 {
        if let Some(curve) = &self.smooth {
            curve.eval(r)
        } else if let Some(d) = &self.dipole {
            d.rd(r)
        } else if let Some((basis, w)) = &self.raw {
            basis.expand(w, r)
        } else {
            0.0
        }
    }

    /// The largest distance at which this profile can be non-zero (infinite for a dipole).
    pub fn support(&self) -> f64 {
        if let Some(curve) = &self.smooth {
            curve.knots.last().copied().unwrap_or(0.0)
        } else if self.dipole.is_some() {
            f64::INFINITY
        } else if let Some((basis, _)) = &self.raw {
            basis.radius
        } else {
            0.0
        }
    }

    /// Eq. 11 applied to every representation: R'(r) = R(r/s) / s^2.
    pub fn scaled(&self, s: f64) -> Self {
        let s2 = s * s;
        ChannelProfile {
            raw: self
                .raw
                .as_ref()
                .map(|(b, w)| (Basis { radius: b.radius * s, ..*b }, w.iter().map(|w| w / s2).collect())),
            smooth: self.smooth.as_ref().map(|c| HermiteCurve {
                knots: c.knots.iter().map(|k| k * s).collect(),
                values: c.values.iter().map(|v| v / s2).collect(),
                slopes: c.slopes.iter().map(|d| d / (s2 * s)).collect(),
            }),
            dipole: self.dipole.map(|d| d.scaled(s)),
        }
    }
}

impl Profile {
    pub fn scaled(&self, s: f64) -> Self {
        Profile { unit: self.unit, channels: self.channels.iter().map(|c| c.scaled(s)).collect() }
    }
}
