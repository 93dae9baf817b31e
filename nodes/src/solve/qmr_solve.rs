//! `qmr_solve`: the paper's resolution method (Section 3.1). Per channel, negligible columns
//! of A are dropped, the normal equations `A^T A x = A^T b` are Jacobi-preconditioned and
//! solved with the quasi-minimal residual method of Freund and Nachtigal, without
//! look-ahead, as given in Barrett et al. 1994, "Templates for the Solution of Linear
//! Systems", Fig. 2.17.

use bssrdf_api::node::Outputs;
use bssrdf_api::{LinearSystem, Node, NodeError, ParamSpec, Params, PortSpec, Record, RunContext, Value};
use serde::Deserialize;
use serde_json::json;

use super::normal::{self, dot, norm, ChannelProblem, ChannelSolution, NormalEquations};

pub struct QmrSolve;

#[derive(Deserialize)]
struct P {
    tolerance: f64,
    accept_residual: f64,
    max_iterations: i64,
    drop_tolerance: f64,
}

impl P {
    fn validate(&self) -> Result<(), NodeError> {
        if !(self.tolerance > 0.0 && self.tolerance < 1.0) {
            return Err(NodeError::param("tolerance", format!("must be in (0, 1), got {}", self.tolerance)));
        }
        if !(self.accept_residual >= self.tolerance && self.accept_residual < 1.0) {
            return Err(NodeError::param(
                "accept_residual",
                format!("must be in [tolerance, 1), got {} (tolerance {})", self.accept_residual, self.tolerance),
            ));
        }
        if self.max_iterations < 0 {
            return Err(NodeError::param(
                "max_iterations",
                format!("must be 0 (automatic) or positive, got {}", self.max_iterations),
            ));
        }
        check_drop_tolerance(self.drop_tolerance)
    }
}

/// Shared with `dense_solve`, which has the same parameter.
pub(crate) fn check_drop_tolerance(drop_tolerance: f64) -> Result<(), NodeError> {
    if (0.0..1.0).contains(&drop_tolerance) {
        Ok(())
    } else {
        Err(NodeError::param("drop_tolerance", format!("must be in [0, 1), got {drop_tolerance}")))
    }
}

/// How QMR ended without a solution.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum QmrFailure {
    /// A scalar of the recurrences became zero or non-finite.
    Breakdown { quantity: &'static str, value: f64, iteration: usize },
    /// The iteration limit was reached; `x` is the last iterate.
    NotConverged { iterations: usize, residual: f64, x: Vec<f64> },
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct QmrOutcome {
    pub x: Vec<f64>,
    pub iterations: usize,
    /// `||r|| / ||c||` of the recursively updated residual that the stopping rule tests.
    pub residual: f64,
}

/// Solve `G x = c` from x0 = 0 with QMR (Templates, Fig. 2.17). `jacobi` is `diag(G)`, all
/// positive, used as the split preconditioner `M1 = M2 = D^1/2`; `None` runs without one.
/// Stops when `||r|| / ||c|| <= tolerance`.
pub(crate) fn qmr(
    system: &NormalEquations,
    jacobi: Option<&[f64]>,
    tolerance: f64,
    max_iterations: usize,
) -> Result<QmrOutcome, QmrFailure> {
    let n = system.k;
    let mut x = vec![0.0; n];
    let c_norm = norm(&system.c);
    if c_norm == 0.0 {
        return Ok(QmrOutcome { x, iterations: 0, residual: 0.0 });
    }
    // M1 and M2 are the same diagonal, so every solve with them or their transposes is a
    // multiplication by D^-1/2.
    let inv_sqrt: Option<Vec<f64>> = jacobi.map(|d| d.iter().map(|d| 1.0 / d.sqrt()).collect());
    let precondition = |v: &[f64], out: &mut [f64]| match &inv_sqrt {
        Some(s) => out.iter_mut().zip(v.iter().zip(s)).for_each(|(o, (v, s))| *o = v * s),
        None => out.copy_from_slice(v),
    };
    let broke = |quantity: &'static str, value: f64, iteration: usize| {
        if value == 0.0 || !value.is_finite() {
            Err(QmrFailure::Breakdown { quantity, value, iteration })
        } else {
            Ok(())
        }
    };

    let mut r = system.c.clone();
    let mut residual = norm(&r) / c_norm;
    if residual <= tolerance {
        return Ok(QmrOutcome { x, iterations: 0, residual });
    }
    let mut v_tld = r.clone();
    let mut y = vec![0.0; n];
    precondition(&v_tld, &mut y);
    let mut rho = norm(&y);
    let mut w_tld = r.clone();
    let mut z = vec![0.0; n];
    precondition(&w_tld, &mut z);
    let mut xi = norm(&z);
    let (mut gamma, mut eta, mut theta) = (1.0f64, -1.0f64, 0.0f64);
    let mut epsilon = 0.0f64;

    let mut v = vec![0.0; n];
    let mut w = vec![0.0; n];
    let mut y_tld = vec![0.0; n];
    let mut z_tld = vec![0.0; n];
    let mut p = vec![0.0; n];
    let mut q = vec![0.0; n];
    let mut p_tld = vec![0.0; n];
    let mut gq = vec![0.0; n];
    let mut d = vec![0.0; n];
    let mut s = vec![0.0; n];

    for i in 1..=max_iterations {
        broke("rho", rho, i)?;
        broke("xi", xi, i)?;
        for k in 0..n {
            v[k] = v_tld[k] / rho;
            y[k] /= rho;
            w[k] = w_tld[k] / xi;
            z[k] /= xi;
        }
        let delta = dot(&z, &y);
        broke("delta", delta, i)?;
        precondition(&y, &mut y_tld);
        precondition(&z, &mut z_tld);
        if i == 1 {
            p.copy_from_slice(&y_tld);
            q.copy_from_slice(&z_tld);
        } else {
            let (fp, fq) = (xi * delta / epsilon, rho * delta / epsilon);
            for k in 0..n {
                p[k] = y_tld[k] - fp * p[k];
                q[k] = z_tld[k] - fq * q[k];
            }
        }
        system.apply(&p, &mut p_tld);
        epsilon = dot(&q, &p_tld);
        broke("epsilon", epsilon, i)?;
        let beta = epsilon / delta;
        broke("beta", beta, i)?;
        for k in 0..n {
            v_tld[k] = p_tld[k] - beta * v[k];
        }
        precondition(&v_tld, &mut y);
        let rho_prev = rho;
        rho = norm(&y);
        // G is symmetric, so G^T q is G q.
        system.apply(&q, &mut gq);
        for k in 0..n {
            w_tld[k] = gq[k] - beta * w[k];
        }
        precondition(&w_tld, &mut z);
        xi = norm(&z);
        let (gamma_prev, theta_prev) = (gamma, theta);
        theta = rho / (gamma_prev * beta.abs());
        gamma = 1.0 / (1.0 + theta * theta).sqrt();
        broke("gamma", gamma, i)?;
        eta = -eta * rho_prev * gamma * gamma / (beta * gamma_prev * gamma_prev);
        if i == 1 {
            for k in 0..n {
                d[k] = eta * p[k];
                s[k] = eta * p_tld[k];
            }
        } else {
            let f = (theta_prev * gamma) * (theta_prev * gamma);
            for k in 0..n {
                d[k] = eta * p[k] + f * d[k];
                s[k] = eta * p_tld[k] + f * s[k];
            }
        }
        for k in 0..n {
            x[k] += d[k];
            r[k] -= s[k];
        }
        residual = norm(&r) / c_norm;
        if !residual.is_finite() {
            return Err(QmrFailure::Breakdown { quantity: "the residual", value: residual, iteration: i });
        }
        if residual <= tolerance {
            return Ok(QmrOutcome { x, iterations: i, residual });
        }
    }
    Err(QmrFailure::NotConverged { iterations: max_iterations, residual, x })
}

const ADVICE: &str =
    "the system is too ill-conditioned: try fewer basis functions (basis.count) or --swap solve=dense_solve";

fn solve_channel(problem: &ChannelProblem, p: &P) -> Result<ChannelSolution, String> {
    let normal = &problem.normal;
    let diagonal = normal.diagonal();
    if let Some(j) = diagonal.iter().position(|d| d.is_nan() || *d <= 0.0) {
        return Err(format!(
            "column {} of A is zero, so A^T A is singular and has no Jacobi preconditioner; set drop_tolerance \
             above 0 to drop such columns",
            problem.columns.kept[j]
        ));
    }
    let max_iterations = if p.max_iterations == 0 { 20 * normal.k } else { p.max_iterations as usize };
    match qmr(normal, Some(&diagonal), p.tolerance, max_iterations) {
        Ok(o) => Ok(ChannelSolution { weights: o.x, iterations: o.iterations, residual: o.residual, ambient: None }),
        Err(QmrFailure::Breakdown { quantity, value, iteration }) => {
            Err(format!("QMR broke down in iteration {iteration} ({quantity} = {value:e}); {ADVICE}"))
        }
        // Short of the tolerance but close enough that the profile cannot tell: kept, and the
        // node warns (from the diagnostics, where the residual is recorded).
        Err(QmrFailure::NotConverged { iterations, residual, x }) if residual <= p.accept_residual => {
            Ok(ChannelSolution { weights: x, iterations, residual, ambient: None })
        }
        Err(QmrFailure::NotConverged { iterations, residual, .. }) => Err(format!(
            "QMR did not converge in {iterations} iterations (relative residual {residual:.1e} > accept_residual \
             {:e}); {ADVICE}",
            p.accept_residual
        )),
    }
}

impl Node for QmrSolve {
    fn kind(&self) -> &'static str {
        "qmr_solve"
    }

    fn doc(&self) -> &'static str {
        "Solves the assembled system per channel as the paper does: columns of A whose norm is below \
         drop_tolerance times the largest column norm are dropped (their weights set to 0), the normal \
         equations A^T A x = A^T b over the remaining columns are Jacobi-preconditioned (split form \
         D^-1/2 A^T A D^-1/2) and solved with the quasi-minimal residual method without look-ahead \
         (Barrett et al. 1994, Fig. 2.17), stopping when the relative residual of the normal equations falls \
         below tolerance. Breakdown or non-convergence is an error naming the channel, never a NaN profile. \
         Outputs the raw basis expansion of every channel and a diagnostics record with iterations, residuals \
         and the condition numbers of A^T A before and after preconditioning."
    }

    fn version(&self) -> u32 {
        // 2: a result short of the tolerance but within accept_residual is kept, with a warning.
        bssrdf_api::compose_version(2, &[crate::solve::normal::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        normal::inputs()
    }

    fn outputs(&self) -> Vec<PortSpec> {
        normal::outputs()
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::float(
                "tolerance",
                1e-12,
                "Stop when ||A^T b - A^T A x|| / ||A^T b|| falls below this (the QMR-updated residual).",
            ),
            ParamSpec::float(
                "accept_residual",
                1e-6,
                "A result that has not reached `tolerance` within max_iterations is kept, with a warning, while its \
                 relative residual is at most this (far below what changes a profile); above it the node fails.",
            ),
            ParamSpec::int("max_iterations", 0, "Iteration limit; 0 means 20 times the number of unknowns."),
            ParamSpec::float(
                "drop_tolerance",
                1e-9,
                "Columns of A with a norm below this times the largest column norm are dropped (weight 0).",
            ),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
        p.validate()
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        p.validate()?;
        let system: &LinearSystem = ctx.input("system")?;
        let header = [
            ("solver", json!("qmr")),
            ("preconditioner", json!("jacobi")),
            ("tolerance", json!(p.tolerance)),
            ("drop_tolerance", json!(p.drop_tolerance)),
        ];
        let out = normal::solve_system(ctx, system, p.drop_tolerance, header, |problem| solve_channel(problem, &p))?;
        if let Some(Value::Record(Record(diagnostics))) = out.get("diagnostics") {
            for channel in diagnostics["channels"].as_array().into_iter().flatten() {
                let residual = channel["residual"].as_f64().unwrap_or(0.0);
                if residual > p.tolerance {
                    ctx.warn(format!(
                        "channel {}: QMR stopped after {} iterations at a relative residual of {residual:.1e}, above \
                         its tolerance {:e} but within accept_residual {:e}: the profile is kept",
                        channel["channel"].as_str().unwrap_or("?"),
                        channel["iterations"],
                        p.tolerance,
                        p.accept_residual
                    ));
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::dense_solve::DenseSolve;
    use crate::solve::testing::{diagnostics, float, int, mul, profile_weights, random_matrix, run, system};
    use bssrdf_api::{Matrix, Value};

    fn weights_of(out: &Outputs) -> Vec<f64> {
        profile_weights(out).remove(0)
    }

    /// A well-conditioned 60 x 8 system with an exact solution.
    fn known_system() -> (Matrix, Vec<f64>, Vec<f64>) {
        let a = random_matrix(60, 8, 11);
        let w: Vec<f64> = (0..8).map(|j| 1.0 + 0.25 * j as f64).collect();
        let b = mul(&a, &w);
        (a, b, w)
    }

    #[test]
    fn solves_spd_normal_equations_to_tolerance_and_matches_qr() {
        let (a, b, w_true) = known_system();
        let sys = system(vec![(a.clone(), b.clone()), (a.clone(), b.iter().map(|v| 2.0 * v).collect())]);
        let out = run(&QmrSolve, &[], vec![("system", Value::System(sys.clone()))]).unwrap();
        let diag = diagnostics(&out);
        assert_eq!(diag["solver"], "qmr");
        let ch = &diag["channels"][0];
        assert_eq!(ch["channel"], "r");
        assert!(ch["residual"].as_f64().unwrap() <= 1e-12, "{ch}");
        assert!(ch["true_residual"].as_f64().unwrap() < 1e-10, "{ch}");
        let iterations = ch["iterations"].as_u64().unwrap();
        assert!((1..=160).contains(&iterations), "{ch}");
        assert!(ch["condition_number"].as_f64().unwrap() > 1.0);

        let weights = profile_weights(&out);
        for (x, t) in weights[0].iter().zip(&w_true) {
            assert!((x - t).abs() < 1e-8 * t, "{x} vs {t}");
        }
        for (x, t) in weights[1].iter().zip(&w_true) {
            assert!((x - 2.0 * t).abs() < 2e-8 * t, "{x} vs {}", 2.0 * t);
        }

        let dense = run(&DenseSolve, &[], vec![("system", Value::System(sys))]).unwrap();
        for (q, d) in weights.iter().flatten().zip(profile_weights(&dense).iter().flatten()) {
            assert!((q - d).abs() < 1e-8 * d.abs().max(1.0), "qmr {q} vs qr {d}");
        }
        match &out["profile"] {
            Value::Profile(p) => {
                assert_eq!(p.unit, bssrdf_api::DistanceUnit::Mm);
                assert!(p.channels.iter().all(|c| c.smooth.is_none() && c.dipole.is_none()));
            }
            _ => unreachable!(),
        }
    }

    #[test]
    fn jacobi_preconditioner_needs_no_more_iterations_on_badly_scaled_system() {
        let mut a = random_matrix(80, 10, 5);
        let scales: Vec<f64> = (0..10).map(|j| 10f64.powi(j - 5)).collect();
        for i in 0..a.rows {
            for (v, s) in a.row_mut(i).iter_mut().zip(&scales) {
                *v *= s;
            }
        }
        let w: Vec<f64> = scales.iter().map(|s| 1.0 / s).collect();
        let b = mul(&a, &w);
        let kept: Vec<usize> = (0..10).collect();
        let ne = NormalEquations::form(&a, &b, &kept);
        let max_iterations = 200;
        let iterations = |r: Result<QmrOutcome, QmrFailure>| match r {
            Ok(o) => o.iterations,
            Err(_) => max_iterations + 1,
        };
        let preconditioned = qmr(&ne, Some(&ne.diagonal()), 1e-10, max_iterations);
        assert!(preconditioned.is_ok(), "{preconditioned:?}");
        let with = iterations(preconditioned);
        let without = iterations(qmr(&ne, None, 1e-10, max_iterations));
        assert!(with <= without, "jacobi {with} > plain {without}");
        assert!(with < max_iterations);
        let plain_cond = normal::condition_number(10, &ne.g);
        let jacobi_cond = normal::condition_number(10, &ne.jacobi_scaled().unwrap());
        assert!(plain_cond > 1e12 && jacobi_cond < 1e-6 * plain_cond, "{plain_cond:e} -> {jacobi_cond:e}");
    }

    #[test]
    fn unpreconditioned_qmr_solves_a_small_spd_system() {
        let ne = NormalEquations { k: 3, g: vec![4.0, 1.0, 0.0, 1.0, 3.0, 1.0, 0.0, 1.0, 2.0], c: vec![1.0, 2.0, 3.0] };
        let o = qmr(&ne, None, 1e-13, 30).unwrap();
        assert!(ne.relative_residual(&o.x) < 1e-12);
        assert!(o.iterations <= 5, "{o:?}");
    }

    #[test]
    fn zero_column_without_dropping_is_a_named_channel_error() {
        let (mut a, _, _) = known_system();
        for i in 0..a.rows {
            a.row_mut(i)[3] = 0.0;
        }
        let b = mul(&a, &[1.0; 8]);
        let sys = system(vec![(a.clone(), b.clone()), (a.clone(), b.clone()), (a, b)]);
        let err = run(&QmrSolve, &[("drop_tolerance", float(0.0))], vec![("system", Value::System(sys))]).unwrap_err();
        assert!(err.message.starts_with("channel r:") && err.message.contains("singular"), "{}", err.message);
    }

    #[test]
    fn nan_in_a_or_b_is_a_named_error() {
        let (a, b, _) = known_system();
        let mut bad_b = b.clone();
        bad_b[7] = f64::NAN;
        let sys = system(vec![(a.clone(), b.clone()), (a.clone(), b.clone()), (a.clone(), bad_b)]);
        let err = run(&QmrSolve, &[], vec![("system", Value::System(sys))]).unwrap_err();
        assert!(err.message.contains("input `system`") && err.message.contains("channel b: b[7]"), "{}", err.message);
        let mut bad_a = a.clone();
        bad_a.data[17] = f64::INFINITY;
        let sys = system(vec![(a, b.clone()), (bad_a, b)]);
        let err = run(&QmrSolve, &[], vec![("system", Value::System(sys))]).unwrap_err();
        assert!(err.message.contains("channel g: A[2, 1]"), "{}", err.message);
    }

    #[test]
    fn non_convergence_names_channel_and_advises() {
        // The 10 x 10 Hilbert-like matrix is far too ill-conditioned for 3 iterations.
        let n = 40;
        let m = 10;
        let data = (0..n * m).map(|e| 1.0 / ((e / m) as f64 / 4.0 + (e % m) as f64 + 1.0)).collect();
        let a = Matrix { rows: n, cols: m, data };
        let b = mul(&a, &[1.0; 10]);
        let sys = system(vec![(a.clone(), b.clone()), (a, b)]);
        let strict = [("max_iterations", int(3)), ("accept_residual", float(1e-12))];
        let err = run(&QmrSolve, &strict, vec![("system", Value::System(sys.clone()))]).unwrap_err();
        let msg = err.message;
        assert!(msg.starts_with("channel r: QMR did not converge in 3 iterations (relative residual "), "{msg}");
        assert!(msg.contains("> accept_residual 1e-12") && msg.contains("basis.count") && msg.contains("dense_solve"));
        // Short of the tolerance but within accept_residual: kept, with a warning per channel.
        let lenient = [("max_iterations", int(3)), ("accept_residual", float(0.9))];
        let (out, warnings) =
            crate::testing::run_warned(&QmrSolve, &lenient, vec![("system", Value::System(sys))]).unwrap();
        assert!(out.contains_key("profile"));
        assert_eq!(warnings.len(), 2, "{warnings:?}");
        assert!(warnings[0].contains("channel r: QMR stopped after 3 iterations"), "{warnings:?}");
    }

    #[test]
    fn negligible_columns_are_dropped_with_zero_weight() {
        let (mut a, _, _) = known_system();
        for i in 0..a.rows {
            a.row_mut(i)[2] *= 1e-12;
            a.row_mut(i)[6] = 0.0;
        }
        let w: Vec<f64> = vec![1.0, 2.0, 5.0, 3.0, 4.0, 1.5, 7.0, 0.5];
        let b = mul(&a, &w);
        let sys = system(vec![(a, b)]);
        let out = run(&QmrSolve, &[], vec![("system", Value::System(sys))]).unwrap();
        let weights = weights_of(&out);
        assert_eq!(weights[2], 0.0);
        assert_eq!(weights[6], 0.0);
        for j in [0, 1, 3, 4, 5, 7] {
            assert!((weights[j] - w[j]).abs() < 1e-6, "w[{j}] = {}", weights[j]);
        }
        let ch = &diagnostics(&out)["channels"][0];
        assert_eq!(ch["dropped_columns"], json!([2, 6]));
        assert_eq!(ch["kept_columns"], 6);
    }

    #[test]
    fn zero_right_hand_side_gives_zero_weights() {
        let (a, b, _) = known_system();
        let sys = system(vec![(a, vec![0.0; b.len()])]);
        let out = run(&QmrSolve, &[], vec![("system", Value::System(sys))]).unwrap();
        assert!(weights_of(&out).iter().all(|w| *w == 0.0));
    }

    #[test]
    fn empty_and_mismatched_systems_are_errors() {
        let mut sys = system(vec![]);
        let err = run(&QmrSolve, &[], vec![("system", Value::System(sys.clone()))]).unwrap_err();
        assert!(err.message.contains("no channels"), "{}", err.message);
        sys = system(vec![(Matrix::zeros(0, 4), vec![])]);
        let err = run(&QmrSolve, &[], vec![("system", Value::System(sys))]).unwrap_err();
        assert!(err.message.contains("channel r: A has no rows"), "{}", err.message);
        let sys = system(vec![(Matrix::zeros(5, 3), vec![1.0; 5])]);
        let err = run(&QmrSolve, &[], vec![("system", Value::System(sys))]).unwrap_err();
        assert!(err.message.contains("channel r: every column of A is zero"), "{}", err.message);
    }

    #[test]
    fn params_are_range_checked() {
        let params = crate::solve::testing::params_for(&QmrSolve, &[("tolerance", float(0.0))]);
        assert!(QmrSolve.check_params(&params).unwrap_err().message.contains("`tolerance`"));
        let params = crate::solve::testing::params_for(&QmrSolve, &[("max_iterations", int(-1))]);
        assert!(QmrSolve.check_params(&params).unwrap_err().message.contains("`max_iterations`"));
        let params = crate::solve::testing::params_for(&QmrSolve, &[("drop_tolerance", float(1.5))]);
        assert!(QmrSolve.check_params(&params).unwrap_err().message.contains("`drop_tolerance`"));
        assert!(QmrSolve.check_params(&crate::solve::testing::params_for(&QmrSolve, &[])).is_ok());
    }
}
