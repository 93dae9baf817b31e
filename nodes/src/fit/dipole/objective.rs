//! The residual vector `dipole_fit` minimises, by either route.
//!
//! Two routes. With the linear system (a controlled capture) the fit compares like with like:
//! the kernel projection turns any radial profile into the normal-equation right-hand side
//! g(theta) ~= A^T b(Rd_theta) that the solver would have seen, and the fit minimises
//! (g - G w*)^T G^-1 (g - G w*) with G = A^T A over the kept columns, i.e. the distance, in the
//! system's own metric, between the estimate w* and the basis projection of the dipole. Bias
//! from the coarse basis then cancels: a dipole's own data give back that dipole. Without a
//! system the dipole is fitted to the profile's curve by least squares in r Rd(r).
//!
//! To make one evaluation cheap, the projection is rewritten as a fixed linear map from Rd on
//! a log-spaced grid of distances (cubic interpolation of Rd at every centroid),
//! premultiplied by L^-1, G = L L^T.

use bssrdf_api::{ChannelProfile, ChannelSystem, DipoleParams, NodeError};

use super::eval::DipoleEval;
use crate::fit::channel_name;
use crate::solve::normal::{cholesky, forward_substitute, gram};

/// The residual vector of a fit: `map * (scale .* Rd(nodes)) - target`, `map` dense row-major
/// (rows = target.len()) or the identity.
pub(in crate::fit) struct Objective {
    pub(super) nodes: Vec<f64>,
    pub(super) scale: Vec<f64>,
    pub(super) map: Option<Vec<f64>>,
    pub(super) target: Vec<f64>,
    /// The length scale the grid of extinctions is placed by.
    pub(super) length: f64,
    /// The model is a * dipole with the best amplitude a for each dipole (variable projection).
    pub(in crate::fit) free_scale: bool,
}

/// The ridge added to A^T A, relative to its largest diagonal entry, for the projection
/// metric: far above the rounding of a Gram matrix (about k * 1e-16), far below the
/// spread a usable basis has (the piecewise-constant one: about 1e-6).
const GRAM_RIDGE: f64 = 1e-12;

/// Log-spaced interpolation nodes for the projection route.
const PROJECTION_NODES: usize = 256;
/// Sample points of the curve route.
const CURVE_SAMPLES: usize = 256;

impl Objective {
    pub(in crate::fit) fn projection(sys: &ChannelSystem, ch: &ChannelProfile, c: usize) -> Result<Self, NodeError> {
        let system_error = |m: String| NodeError::input("system", format!("channel {}: {m}", channel_name(c)));
        let profile_error = |m: String| NodeError::input("profile", format!("channel {}: {m}", channel_name(c)));
        let proj = sys.projection.as_ref().ok_or_else(|| system_error("has no kernel projection".into()))?;
        let (basis, w) = ch.raw.as_ref().ok_or_else(|| profile_error("has no raw basis weights".into()))?;
        let m = basis.count;
        let a = &sys.a;
        if w.len() != m || a.cols != m || a.data.len() != a.rows * a.cols {
            return Err(system_error(format!(
                "{} raw weights, a system matrix of {} x {} ({} numbers) for a basis of {m} functions; the system \
                 and profile do not belong together",
                w.len(),
                a.rows,
                a.cols,
                a.data.len()
            )));
        }
        let (pw, pc) = (&proj.weight, &proj.centroid);
        if pw.rows != m || pc.rows != m || pw.cols != pc.cols || pw.data.len() != m * pw.cols {
            return Err(system_error(format!(
                "the kernel projection is {} x {} / {} x {}, expected {m} rows of equal length",
                pw.rows, pw.cols, pc.rows, pc.cols
            )));
        }
        if pc.data.len() != pw.data.len() {
            return Err(system_error("the kernel projection's weight and centroid sizes differ".into()));
        }
        if let Some(h) = w.iter().position(|x| !x.is_finite()) {
            return Err(profile_error(format!(
                "raw weight {h} is {}; the solve did not converge, fix it upstream",
                w[h]
            )));
        }
        if a.data.iter().chain(&pw.data).chain(&pc.data).any(|x| !x.is_finite()) {
            return Err(system_error("holds NaN or infinite numbers; fix the assembly".into()));
        }
        let kept: Vec<usize> = (0..m).filter(|&h| w[h] != 0.0).collect();
        let mk = kept.len();
        if mk == 0 {
            return Err(profile_error("all raw weights are 0: the solver kept no basis function".into()));
        }
        let (g, _) = gram(a, &kept, None);
        // The metric is (G + ridge I)^-1: the smooth bases give a G that is singular to
        // rounding (condition numbers of 1e12 and more, Table 1), and the ridge keeps its
        // Cholesky factor defined while capping the weight of the directions only rounding
        // fills; next to G's own error it changes nothing for a well-posed basis.
        let ridge = GRAM_RIDGE * (0..mk).map(|p| g[p * mk + p]).fold(0.0, f64::max);
        let mut g_ridge = g.clone();
        (0..mk).for_each(|p| g_ridge[p * mk + p] += ridge);
        let l = cholesky(&g_ridge, mk, 0.0).ok_or_else(|| {
            system_error(
                "A^T A over the columns with non-zero weights is zero or not finite (no basis function with a \
                 weight sees any pair); the solver should have dropped them"
                    .into(),
            )
        })?;
        // L^-1 (G w*).
        let mut target: Vec<f64> = (0..mk).map(|p| (0..mk).map(|q| g[p * mk + q] * w[kept[q]]).sum()).collect();
        forward_substitute(&l, mk, &mut target);

        let r_max = kept
            .iter()
            .flat_map(|&h| pw.row(h).iter().zip(pc.row(h)).filter(|(w, _)| **w != 0.0).map(|(_, c)| *c))
            .fold(0.0f64, f64::max);
        if r_max <= 0.0 {
            return Err(system_error("the kernel projection has no pairs at positive distance".into()));
        }
        // Nodes uniform in ln(r + eps): dense near 0, where the dipole varies on the scale of
        // a mean free path, and still fine enough in the tail.
        let eps = r_max * 1e-3;
        let n = PROJECTION_NODES;
        let (x0, x1) = (eps.ln(), (r_max + eps).ln());
        let dx = (x1 - x0) / (n - 1) as f64;
        let nodes: Vec<f64> =
            (0..n).map(|i| if i + 1 == n { r_max } else { ((x0 + i as f64 * dx).exp() - eps).max(0.0) }).collect();
        let mut map = vec![0.0; mk * n];
        for (p, &h) in kept.iter().enumerate() {
            let row = &mut map[p * n..(p + 1) * n];
            for (&weight, &c) in pw.row(h).iter().zip(pc.row(h)) {
                if weight == 0.0 {
                    continue;
                }
                let u = (((c.max(0.0) + eps).ln() - x0) / dx).clamp(0.0, (n - 1) as f64);
                let j0 = (u.floor() as usize).saturating_sub(1).min(n - 4);
                let t = u - j0 as f64;
                for (q, lq) in lagrange4(t).iter().enumerate() {
                    row[j0 + q] += weight * lq;
                }
            }
        }
        // Premultiply by L^-1 column by column.
        let mut col = vec![0.0; mk];
        for j in 0..n {
            (0..mk).for_each(|p| col[p] = map[p * n + j]);
            forward_substitute(&l, mk, &mut col);
            (0..mk).for_each(|p| map[p * n + j] = col[p]);
        }
        Ok(Objective { nodes, scale: vec![1.0; n], map: Some(map), target, length: basis.radius, free_scale: false })
    }

    pub(in crate::fit) fn curve(ch: &ChannelProfile) -> Result<Self, String> {
        // The dipole must not fit itself: evaluate the smooth curve, else the raw expansion.
        let curve = ChannelProfile { dipole: None, ..ch.clone() };
        if curve.smooth.is_none() && curve.raw.is_none() {
            return Err("has neither a smoothed curve nor raw basis weights to fit".into());
        }
        let support = curve.support();
        if !(support.is_finite() && support > 0.0) {
            return Err(format!("the curve's support {support} is not a positive distance"));
        }
        let n = CURVE_SAMPLES;
        let nodes: Vec<f64> = (0..n).map(|j| (j as f64 + 0.5) / n as f64 * support).collect();
        let target: Vec<f64> = nodes.iter().map(|&r| r * curve.eval(r)).collect();
        if target.iter().any(|x| !x.is_finite()) {
            return Err("the curve holds NaN or infinite values; fix the node that produced it".into());
        }
        if !target.iter().any(|&x| x > 0.0) {
            return Err("the curve is nowhere positive; there is nothing to fit".into());
        }
        Ok(Objective { scale: nodes.clone(), nodes, map: None, target, length: support, free_scale: false })
    }

    pub(super) fn residuals(&self, d: &DipoleParams, rd: &mut Vec<f64>, out: &mut Vec<f64>) {
        self.model(d, rd, out);
        let a = self.amplitude(out);
        for (o, t) in out.iter_mut().zip(&self.target) {
            *o = a * *o - t;
        }
    }

    /// The dipole's values as the targets see them, before any amplitude.
    pub(super) fn model(&self, d: &DipoleParams, rd: &mut Vec<f64>, out: &mut Vec<f64>) {
        let eval = DipoleEval::new(d);
        rd.clear();
        rd.extend(self.nodes.iter().zip(&self.scale).map(|(&r, s)| s * eval.rd(r)));
        out.clear();
        match &self.map {
            None => out.extend(rd.iter().copied()),
            Some(map) => {
                let n = rd.len();
                out.extend(
                    (0..self.target.len())
                        .map(|p| map[p * n..(p + 1) * n].iter().zip(rd.iter()).map(|(m, g)| m * g).sum::<f64>()),
                );
            }
        }
    }

    /// The amplitude of the model values `model`: 1, or the least-squares best one.
    pub(super) fn amplitude(&self, model: &[f64]) -> f64 {
        if !self.free_scale {
            return 1.0;
        }
        let mm: f64 = model.iter().map(|m| m * m).sum();
        let mt: f64 = model.iter().zip(&self.target).map(|(m, t)| m * t).sum();
        if mm > 0.0 {
            mt / mm
        } else {
            1.0
        }
    }
}

/// Cubic Lagrange weights of nodes 0..3 at position t (in node spacings from node 0).
fn lagrange4(t: f64) -> [f64; 4] {
    let (a, b, c, d) = (t, t - 1.0, t - 2.0, t - 3.0);
    [-b * c * d / 6.0, a * c * d / 2.0, -a * b * d / 2.0, a * b * c / 6.0]
}

#[cfg(test)]
mod tests {
    use super::super::testing::{synthetic, BINS};
    use super::*;
    use crate::optics::material;

    #[test]
    fn interpolated_projection_matches_the_direct_sum() {
        let dipoles = material("potato").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&dipoles, &[], true);
        let obj = Objective::projection(&system.channels[2], &profile.channels[2], 2).unwrap();
        let proj = system.channels[2].projection.as_ref().unwrap();
        let (basis, w) = profile.channels[2].raw.as_ref().unwrap();
        for d in [dipoles[2], dipoles[0].scaled(0.7), DipoleParams { sigma_s_prime: 3.0, sigma_a: 0.4, eta: 1.3 }] {
            // Direct: L^-1 (g - G w) = L^-1 g - L^T w.
            let g: Vec<f64> = (0..basis.count)
                .map(|h| proj.weight.row(h).iter().zip(proj.centroid.row(h)).map(|(k, c)| k * d.rd(*c)).sum())
                .collect();
            let mut gram = vec![0.0; BINS * BINS];
            for i in 0..system.channels[2].a.rows {
                let row = system.channels[2].a.row(i);
                for p in 0..BINS {
                    for q in 0..BINS {
                        gram[p * BINS + q] += row[p] * row[q];
                    }
                }
            }
            let l = cholesky(&gram, BINS, 0.0).unwrap();
            let mut y = [0.0; BINS];
            for p in 0..BINS {
                y[p] = (g[p] - (0..p).map(|q| l[p * BINS + q] * y[q]).sum::<f64>()) / l[p * BINS + p];
            }
            let direct: Vec<f64> =
                (0..BINS).map(|p| y[p] - (p..BINS).map(|q| l[q * BINS + p] * w[q]).sum::<f64>()).collect();
            let (mut rd, mut res) = (Vec::new(), Vec::new());
            obj.residuals(&d, &mut rd, &mut res);
            let scale = y.iter().map(|x| x * x).sum::<f64>().sqrt();
            let err = direct.iter().zip(&res).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt() / scale;
            println!("interpolation error {err:.2e} relative to |L^-1 g|");
            assert!(err < 1e-6, "{err}");
        }
    }
}
