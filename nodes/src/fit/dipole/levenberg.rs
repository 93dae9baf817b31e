//! The search of `dipole_fit`: the unknowns are theta = (ln sigma_t', logit alpha'); a coarse
//! grid over both gives the starts of a Levenberg–Marquardt descent on the residual vector.

use bssrdf_api::DipoleParams;
use rayon::prelude::*;

use super::objective::Objective;

/// A fitted channel.
#[derive(Clone, Copy, Debug)]
pub(in crate::fit) struct Fit {
    pub(in crate::fit) dipole: DipoleParams,
    /// ||residual|| / ||target||.
    pub(in crate::fit) residual: f64,
    /// The factor the dipole was multiplied by (1 unless `free_scale`).
    pub(in crate::fit) amplitude: f64,
    /// Per coefficient (reduced extinction, reduced albedo): the range the fit searches,
    /// and which end of it the fit rests on, if any.
    pub(super) limits: [(f64, f64); 2],
    pub(super) ends: [Option<End>; 2],
}

/// An end of a coefficient's search range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum End {
    Lower,
    Upper,
}

/// theta = (ln sigma_t', logit alpha') to the dipole.
fn dipole(theta: [f64; 2], eta: f64) -> DipoleParams {
    let st = theta[0].exp();
    let albedo = 1.0 / (1.0 + (-theta[1]).exp());
    DipoleParams { sigma_s_prime: albedo * st, sigma_a: (1.0 - albedo) * st, eta }
}

/// Where theta may go, for a length scale `length` of the data.
fn bounds(length: f64) -> [(f64, f64); 2] {
    [((1e-3 / length).ln(), (1e5 / length).ln()), (-15.0, 20.0)]
}

/// A relative residual below which no further start is tried. Far below what a wrong valley
/// leaves: on a sphere lit along the view axis the extinction is told apart only by the dim
/// rim, and a wrong minimum fits to 1e-3 where the right one reaches 1e-4.
const GOOD_FIT: f64 = 1e-5;

/// Grid search, then Levenberg–Marquardt from the best few grid minima, each as found and
/// refined on a finer local grid.
pub(in crate::fit) fn fit(obj: &Objective, eta: f64) -> Result<Fit, String> {
    let mut work = Work::default();
    let norm2: f64 = obj.target.iter().map(|t| t * t).sum();
    let (n_ext, n_alb) = (13, 12);
    let (ext0, ext1) = ((0.3 / obj.length).ln(), (3000.0 / obj.length).ln());
    let (alb0, alb1) = (-4.0, 11.5);
    let theta_at = |i: usize, j: usize| {
        [ext0 + (ext1 - ext0) * i as f64 / (n_ext - 1) as f64, alb0 + (alb1 - alb0) * j as f64 / (n_alb - 1) as f64]
    };
    // The grid's costs are independent: in parallel, one scratch per rayon job.
    let grid: Vec<f64> = (0..n_ext * n_alb)
        .into_par_iter()
        .map_init(Work::default, |work, e| work.cost(obj, theta_at(e / n_alb, e % n_alb), eta))
        .collect();
    let at = |i: usize, j: usize| grid[i * n_alb + j];
    let mut minima: Vec<(f64, [f64; 2])> = Vec::new();
    for i in 0..n_ext {
        for j in 0..n_alb {
            let c = at(i, j);
            let lower_neighbour = (i.saturating_sub(1)..=(i + 1).min(n_ext - 1))
                .flat_map(|a| (j.saturating_sub(1)..=(j + 1).min(n_alb - 1)).map(move |b| (a, b)))
                .any(|(a, b)| at(a, b) < c);
            if c.is_finite() && !lower_neighbour {
                minima.push((c, theta_at(i, j)));
            }
        }
    }
    minima.sort_by(|a, b| a.0.total_cmp(&b.0));
    if minima.is_empty() {
        minima.push((f64::INFINITY, theta_at(n_ext / 2, n_alb / 2)));
    }
    let bounds = bounds(obj.length);
    let spacing = [(ext1 - ext0) / (n_ext - 1) as f64, (alb1 - alb0) / (n_alb - 1) as f64];
    let mut result = (f64::INFINITY, minima[0].1);
    for &(c, start) in minima.iter().take(3) {
        // Halve the grid around the start a few times: the valleys of the dipole family are
        // narrow and curved, and a closer start saves many damped steps.
        let (mut best, mut theta, mut h) = (c, start, spacing);
        for _ in 0..3 {
            h = [h[0] / 2.0, h[1] / 2.0];
            let centre = theta;
            for a in [-1.0, 0.0, 1.0] {
                for b in [-1.0, 0.0, 1.0] {
                    if a == 0.0 && b == 0.0 {
                        continue;
                    }
                    let t = [centre[0] + a * h[0], centre[1] + b * h[1]];
                    let c = work.cost(obj, t, eta);
                    if c < best {
                        (best, theta) = (c, t);
                    }
                }
            }
        }
        // The refined point can sit across a ridge from the grid point, in a neighbouring
        // valley: descend from both.
        for from in [start, theta] {
            let fitted = levenberg_marquardt(obj, from, eta, &bounds, &mut work);
            if fitted.0 < result.0 {
                result = fitted;
            }
        }
        // A close fit is the global one; other grid minima are only worth a descent when
        // the data are far from any dipole.
        if result.0 <= GOOD_FIT * GOOD_FIT * norm2 {
            break;
        }
    }
    let (cost, theta) = result;
    if !cost.is_finite() {
        return Err("no dipole gives a finite misfit (the data hold NaN or infinite numbers)".into());
    }
    let fitted = dipole(theta, eta);
    let (mut rd, mut model) = (Vec::new(), Vec::new());
    obj.model(&fitted, &mut rd, &mut model);
    let amplitude = obj.amplitude(&model);
    // A descent that leaves the box is clamped onto its side.
    let end = |p: usize| {
        let (lo, hi) = bounds[p];
        if theta[p] <= lo + 1e-6 {
            Some(End::Lower)
        } else if theta[p] >= hi - 1e-6 {
            Some(End::Upper)
        } else {
            None
        }
    };
    let logistic = |x: f64| 1.0 / (1.0 + (-x).exp());
    let limits = [(bounds[0].0.exp(), bounds[0].1.exp()), (logistic(bounds[1].0), logistic(bounds[1].1))];
    Ok(Fit { dipole: fitted, residual: (cost / norm2).sqrt(), amplitude, limits, ends: [end(0), end(1)] })
}

#[derive(Default)]
struct Work {
    rd: Vec<f64>,
    res: Vec<f64>,
}

impl Work {
    fn residuals(&mut self, obj: &Objective, theta: [f64; 2], eta: f64) -> &[f64] {
        obj.residuals(&dipole(theta, eta), &mut self.rd, &mut self.res);
        &self.res
    }

    fn cost(&mut self, obj: &Objective, theta: [f64; 2], eta: f64) -> f64 {
        let c: f64 = self.residuals(obj, theta, eta).iter().map(|r| r * r).sum();
        if c.is_finite() {
            c
        } else {
            f64::INFINITY
        }
    }
}

/// The largest change of ln sigma_t' or logit alpha' in one step.
const MAX_STEP: f64 = 1.0;

/// Minimise ||residuals(theta)||^2 from `start`; central-difference Jacobian. Returns (cost, theta).
fn levenberg_marquardt(
    obj: &Objective,
    start: [f64; 2],
    eta: f64,
    bounds: &[(f64, f64); 2],
    work: &mut Work,
) -> (f64, [f64; 2]) {
    let clamp = |t: [f64; 2]| [t[0].clamp(bounds[0].0, bounds[0].1), t[1].clamp(bounds[1].0, bounds[1].1)];
    let mut theta = clamp(start);
    let mut r = work.residuals(obj, theta, eta).to_vec();
    let mut cost: f64 = r.iter().map(|x| x * x).sum();
    if !cost.is_finite() {
        return (f64::INFINITY, theta);
    }
    let mut lambda = 1e-3;
    let h = 1e-5;
    let mut jac = vec![[0.0; 2]; r.len()];
    for _ in 0..100 {
        for p in 0..2 {
            let mut tp = theta;
            tp[p] += h;
            let rp = work.residuals(obj, tp, eta).to_vec();
            let mut tm = theta;
            tm[p] -= h;
            let rm = work.residuals(obj, tm, eta);
            for (k, jk) in jac.iter_mut().enumerate() {
                jk[p] = (rp[k] - rm[k]) / (2.0 * h);
            }
        }
        let mut jtj = [[0.0; 2]; 2];
        let mut jtr = [0.0; 2];
        for (jk, rk) in jac.iter().zip(&r) {
            for a in 0..2 {
                jtr[a] += jk[a] * rk;
                for b in 0..2 {
                    jtj[a][b] += jk[a] * jk[b];
                }
            }
        }
        if !jtj.iter().flatten().chain(&jtr).all(|x| x.is_finite()) {
            break;
        }
        let floor = 1e-15 * (jtj[0][0] + jtj[1][1]).max(1e-300);
        // A parameter on its bound whose descent points out of the box is held there. On
        // the albedo -> 1 plateau its column is nearly zero, so a joint step would be almost
        // all albedo, clamped away, and the extinction would never move.
        let held: [bool; 2] = std::array::from_fn(|p| {
            (theta[p] <= bounds[p].0 && jtr[p] > 0.0) || (theta[p] >= bounds[p].1 && jtr[p] < 0.0)
        });
        if held[0] && held[1] {
            break;
        }
        let mut improved = false;
        let mut step = [0.0; 2];
        while lambda < 1e15 {
            let a = jtj[0][0] + lambda * jtj[0][0].max(floor);
            let d = jtj[1][1] + lambda * jtj[1][1].max(floor);
            let b = jtj[0][1];
            let det = a * d - b * b;
            if held[0] || held[1] {
                let (q, diag) = if held[0] { (1, d) } else { (0, a) };
                if diag.is_nan() || diag <= 0.0 {
                    lambda *= 4.0;
                    continue;
                }
                step = [0.0; 2];
                step[q] = -jtr[q] / diag;
            } else if det.is_nan() || det <= 0.0 {
                lambda *= 4.0;
                continue;
            } else {
                step = [-(d * jtr[0] - b * jtr[1]) / det, -(a * jtr[1] - b * jtr[0]) / det];
            }
            // A trust region in theta: far steps land on the flat plateaus of the family
            // (albedo -> 1, no decay) and take many damped steps to come back.
            let longest = step[0].abs().max(step[1].abs());
            if longest > MAX_STEP {
                step = [step[0] * MAX_STEP / longest, step[1] * MAX_STEP / longest];
            }
            let candidate = clamp([theta[0] + step[0], theta[1] + step[1]]);
            let c = work.cost(obj, candidate, eta);
            if c < cost {
                theta = candidate;
                r.copy_from_slice(&work.res);
                let relative_gain = (cost - c) / cost;
                cost = c;
                lambda = (lambda / 3.0).max(1e-12);
                improved = relative_gain > 1e-14;
                break;
            }
            lambda *= 4.0;
        }
        if !improved || step[0].abs().max(step[1].abs()) < 1e-12 {
            break;
        }
    }
    (cost, theta)
}

#[cfg(test)]
mod tests {
    use super::super::record::bound_warnings;
    use super::*;

    #[test]
    fn a_fit_pressed_against_the_albedo_bound_still_finds_the_best_extinction() {
        // Data with a longer tail than any dipole of their decay: the best fit wants an
        // albedo above 1 and rests on its bound, where the extinction must still be refined,
        // not left where the start grid put it (steps of about 10 %).
        let d = DipoleParams { sigma_s_prime: 1.7, sigma_a: 1e-4, eta: 1.3 };
        let support = 30.0;
        for free_scale in [false, true] {
            let n = 256;
            let nodes: Vec<f64> = (0..n).map(|j| (j as f64 + 0.5) / n as f64 * support).collect();
            let target = nodes.iter().map(|&r| r * d.rd(r) * (1.0 + r / 3.0)).collect();
            let obj = Objective { scale: nodes.clone(), nodes, map: None, target, length: support, free_scale };
            let f = fit(&obj, 1.3).unwrap();
            let theta =
                [f.dipole.sigma_t_prime().ln(), (f.dipole.reduced_albedo() / (1.0 - f.dipole.reduced_albedo())).ln()];
            assert!(theta[1] > bounds(support)[1].1 - 1e-6, "the albedo should rest on its bound: {theta:?}");
            assert_eq!(f.ends, [None, Some(End::Upper)], "{theta:?}");
            let warnings = bound_warnings(2, &f, "mm");
            assert_eq!(warnings.len(), 1, "{warnings:?}");
            assert!(
                warnings[0].starts_with("channel 2 (B): the fitted reduced albedo is 0.999999998, at the upper end")
                    && warnings[0].contains("doubtful"),
                "{warnings:?}"
            );
            let mut work = Work::default();
            let best = work.cost(&obj, theta, 1.3);
            for step in [1e-3, 1e-2, 3e-2] {
                for sign in [-1.0, 1.0] {
                    let c = work.cost(&obj, [theta[0] + sign * step, theta[1]], 1.3);
                    assert!(
                        c >= best * (1.0 - 1e-9),
                        "free scale {free_scale}: ln sigma_t' {sign} * {step} lowers the misfit {best} to {c}"
                    );
                }
            }
        }
    }
}
