//! `dense_solve`: a direct alternative to `qmr_solve` with the same ports and diagnostics.
//! After the same column dropping, the least-squares problem `min ||A x - b||` (A's kept
//! columns scaled to unit norm) is reduced to k x k, `min ||R y - q||` with R^T R = A^T A, and
//! solved there: unconstrained by back substitution, or with non-negative (and, for
//! "monotone", non-increasing) weights by the Lawson–Hanson active-set method. R comes from
//! the normal equations by Cholesky when the columns are clearly independent, else from a
//! Householder QR of [A | b].
//!
//! With `ambient`, a non-negative uniform radiance per channel is solved with the weights, as
//! one more column of ones outside the monotone chain: uniform light in a photo (ambient
//! light, and light the model does not carry round a curved object, which acts much the
//! same) would otherwise be taken up by the profile's far bins as a flat tail.

use bssrdf_api::node::Outputs;
use bssrdf_api::{LinearSystem, Matrix, Node, NodeError, ParamSpec, Params, PortSpec, RunContext};
use faer::prelude::*;
use faer::Mat;
use serde::Deserialize;
use serde_json::json;

use super::normal::{self, norm, ChannelProblem, ChannelSolution};
use super::qmr_solve::check_drop_tolerance;
use crate::vector_state;

pub struct DenseSolve;

const METHODS: &[&str] = &["qr", "nnls", "monotone"];

#[derive(Deserialize)]
struct P {
    method: String,
    drop_tolerance: f64,
    ambient: bool,
}

impl P {
    fn validate(&self) -> Result<(), NodeError> {
        if !METHODS.contains(&self.method.as_str()) {
            return Err(NodeError::param(
                "method",
                format!("must be \"qr\", \"nnls\" or \"monotone\", got {:?}", self.method),
            ));
        }
        if self.ambient && self.method == "qr" {
            return Err(NodeError::param(
                "ambient",
                "needs method \"nnls\" or \"monotone\": the ambient term is non-negative, and the unconstrained \
                 solve would trade it against the profile freely",
            ));
        }
        check_drop_tolerance(self.drop_tolerance)
    }
}

/// The kept columns of A divided by their norms, in `rows` rows (zero rows beyond A's,
/// which change no least-squares problem), with b appended as a last column.
fn scaled_matrix(problem: &ChannelProblem, rows: usize) -> Mat<f64> {
    let kept = &problem.columns.kept;
    let k = kept.len();
    let inv: Vec<f64> = kept.iter().map(|&j| 1.0 / problem.columns.norms[j]).collect();
    let (a, b) = (problem.a, problem.b);
    Mat::from_fn(rows, k + 1, |i, p| {
        if i >= a.rows {
            0.0
        } else if p < k {
            a.get(i, kept[p]) * inv[p]
        } else {
            b[i]
        }
    })
}

/// Undo the column scaling: x_j = y_j / ||a_j||.
fn unscale(problem: &ChannelProblem, y: impl Iterator<Item = f64>) -> Vec<f64> {
    y.zip(&problem.columns.kept).map(|(y, &j)| y / problem.columns.norms[j]).collect()
}

/// Smallest Cholesky pivot r_pp accepted on the unit-norm columns (the distance of column p
/// from the span of the columns before it): above it, squaring the condition number in the
/// Gram matrix costs fewer than about eight of the sixteen digits.
const GRAM_MIN_PIVOT: f64 = 1e-3;

/// The least-squares problem of a channel reduced to k unknowns: with A_s the kept columns of
/// A scaled to unit norm and R (k x k upper triangular, row-major) and q such that
/// R^T R = A_s^T A_s and R^T q = A_s^T b, `||A_s y - b||^2 = ||R y - q||^2 + const`, so every
/// method solves a k x k problem.
struct Reduced {
    k: usize,
    r: Vec<f64>,
    q: Vec<f64>,
}

impl Reduced {
    /// From the normal equations the solve already formed, by Cholesky: no further pass over
    /// the n rows. When the columns are too close to dependent for that (a pivot below
    /// [`GRAM_MIN_PIVOT`]), from a Householder QR of [A_s | b] instead, which keeps the
    /// precision but is much slower on a tall matrix (faer runs it at about 2 GFLOP/s).
    fn new(problem: &ChannelProblem) -> Reduced {
        Reduced::by_cholesky(problem).unwrap_or_else(|| {
            tracing::debug!("dense_solve: columns close to dependent; reducing by Householder QR");
            Reduced::by_qr(problem)
        })
    }

    fn by_cholesky(problem: &ChannelProblem) -> Option<Reduced> {
        let k = problem.columns.kept.len();
        let scale: Vec<f64> = problem.columns.kept.iter().map(|&j| 1.0 / problem.columns.norms[j]).collect();
        // A_s^T A_s is G scaled by its diagonal (the squared column norms): R = L^T, and
        // R^T q = A_s^T b.
        let l = normal::cholesky(&problem.normal.jacobi_scaled()?, k, GRAM_MIN_PIVOT * GRAM_MIN_PIVOT)?;
        let c = &problem.normal.c;
        let mut q: Vec<f64> = (0..k).map(|p| c[p] * scale[p]).collect();
        normal::forward_substitute(&l, k, &mut q);
        let r = (0..k * k).map(|e| l[(e % k) * k + e / k]).collect();
        Some(Reduced { k, r, q })
    }

    fn by_qr(problem: &ChannelProblem) -> Reduced {
        let k = problem.columns.kept.len();
        // At least k + 1 rows, so that R is (k + 1) x (k + 1) with q in its last column.
        let m = scaled_matrix(problem, problem.a.rows.max(k + 1));
        let qr = vector_state::faer(|| m.qr());
        let r_aug = qr.thin_R();
        Reduced {
            k,
            r: (0..k * k).map(|e| r_aug[(e / k, e % k)]).collect(),
            q: (0..k).map(|i| r_aug[(i, k)]).collect(),
        }
    }

    /// Plain least squares cannot solve a rank-deficient problem: a negligible diagonal entry
    /// of R marks a column that depends on the ones before it.
    fn check_rank(&self, problem: &ChannelProblem) -> Result<(), String> {
        let k = self.k;
        let diag: Vec<f64> = (0..k).map(|p| self.r[p * k + p].abs()).collect();
        let largest = diag.iter().copied().fold(0.0, f64::max);
        let threshold = largest * f64::EPSILON * problem.a.rows.max(k) as f64;
        match diag.iter().position(|d| d.is_nan() || *d <= threshold) {
            None => Ok(()),
            Some(p) => Err(format!(
                "A is rank-deficient: basis function {} is a linear combination of the others (|R[{p}, {p}]| = \
                 {:.1e}); try fewer basis functions (basis.count) or --swap solve=qmr_solve",
                problem.columns.kept[p], diag[p]
            )),
        }
    }
}

fn solve_qr(problem: &ChannelProblem) -> Result<ChannelSolution, String> {
    let (n, k) = (problem.a.rows, problem.columns.kept.len());
    if n < k {
        return Err(format!(
            "A has {n} rows but {k} kept columns: the least-squares problem is underdetermined; use fewer basis \
             functions (basis.count) or a larger usable set"
        ));
    }
    let reduced = Reduced::new(problem);
    reduced.check_rank(problem)?;
    // Back substitution R y = q.
    let (r, q) = (&reduced.r, &reduced.q);
    let mut y = vec![0.0; k];
    for p in (0..k).rev() {
        let dot: f64 = (p + 1..k).map(|j| r[p * k + j] * y[j]).sum();
        y[p] = (q[p] - dot) / r[p * k + p];
    }
    let weights = unscale(problem, y.into_iter());
    let residual = problem.normal.relative_residual(&weights);
    Ok(ChannelSolution { weights, iterations: 1, residual, ambient: None })
}

/// `min ||R s - q||` over the columns of R in `passive`; zero elsewhere.
fn passive_least_squares(r: &[f64], q: &[f64], k: usize, passive: &[bool]) -> Vec<f64> {
    let cols: Vec<usize> = (0..k).filter(|&j| passive[j]).collect();
    let m = Mat::<f64>::from_fn(k, cols.len(), |i, p| r[i * k + cols[p]]);
    let rhs = Mat::<f64>::from_fn(k, 1, |i, _| q[i]);
    let sol = vector_state::faer(|| m.qr().solve_lstsq(&rhs));
    let mut s = vec![0.0; k];
    for (p, &j) in cols.iter().enumerate() {
        s[j] = sol[(p, 0)];
    }
    s
}

/// Lawson–Hanson non-negative least squares `min ||R x - q||, x >= 0` for a k x k (row-major)
/// R. Returns the solution and the number of passive-set least-squares
/// solves.
pub(crate) fn lawson_hanson(r: &[f64], q: &[f64], k: usize) -> Result<(Vec<f64>, usize), String> {
    let mut x = vec![0.0; k];
    let q_norm = norm(q);
    if q_norm == 0.0 || k == 0 {
        return Ok((x, 0));
    }
    let gradient = |x: &[f64]| -> Vec<f64> {
        let res: Vec<f64> = (0..k).map(|i| q[i] - (0..k).map(|j| r[i * k + j] * x[j]).sum::<f64>()).collect();
        (0..k).map(|j| (0..k).map(|i| r[i * k + j] * res[i]).sum()).collect()
    };
    let tol = 10.0 * f64::EPSILON * k as f64 * norm(r) * q_norm;
    let max_solves = 30 * k + 30;
    let mut solves = 0;
    let mut passive = vec![false; k];
    // A column whose passive solve came out non-positive right after entering, which only
    // rounding can cause; skipped until x moves, so the outer loop cannot cycle on it.
    let mut excluded = vec![false; k];
    let mut w = gradient(&x);
    loop {
        let candidate = (0..k).filter(|&j| !passive[j] && !excluded[j]).max_by(|&i, &j| w[i].total_cmp(&w[j]));
        let Some(t) = candidate.filter(|&t| w[t] > tol) else { break };
        passive[t] = true;
        let mut moved = false;
        loop {
            solves += 1;
            if solves > max_solves {
                return Err(format!("NNLS did not terminate in {max_solves} active-set iterations"));
            }
            let s = passive_least_squares(r, q, k, &passive);
            if s.iter().any(|v| !v.is_finite()) {
                return Err("NNLS met a singular passive set; try fewer basis functions (basis.count)".into());
            }
            if !moved && s[t] <= 0.0 {
                passive[t] = false;
                excluded[t] = true;
                break;
            }
            moved = true;
            if (0..k).all(|j| !passive[j] || s[j] > 0.0) {
                x = s;
                break;
            }
            // Walk from x towards s until the first passive weight reaches zero.
            let (mut alpha, mut blocking) = (f64::INFINITY, t);
            for j in (0..k).filter(|&j| passive[j] && s[j] <= 0.0) {
                let a = x[j] / (x[j] - s[j]);
                if a < alpha {
                    alpha = a;
                    blocking = j;
                }
            }
            for j in 0..k {
                x[j] += alpha * (s[j] - x[j]);
            }
            for j in 0..k {
                if passive[j] && (j == blocking || x[j] <= 0.0) {
                    passive[j] = false;
                    x[j] = 0.0;
                }
            }
        }
        if moved {
            excluded.iter_mut().for_each(|e| *e = false);
            w = gradient(&x);
        }
    }
    Ok((x, solves))
}

fn solve_nnls(problem: &ChannelProblem) -> Result<ChannelSolution, String> {
    let reduced = Reduced::new(problem);
    let (y, iterations) = lawson_hanson(&reduced.r, &reduced.q, reduced.k)?;
    let weights = unscale(problem, y.into_iter());
    let residual = problem.normal.relative_residual(&weights);
    Ok(ChannelSolution { weights, iterations, residual, ambient: None })
}

/// Least squares over non-negative, non-increasing weights (in the order of the kept
/// columns) for the first `chain` kept columns and non-negative ones for the rest: with
/// x_p = sum_{p <= q < chain} u_q and u >= 0, A x = C u where column q of C is the sum of
/// A's columns up to q, so the constrained problem is an NNLS in u. It is solved on the
/// reduced problem: R D x = R_C u with D the column norms and column q of R_C the sum of
/// R's columns up to q, each times its norm.
fn solve_monotone(problem: &ChannelProblem, chain: usize) -> Result<ChannelSolution, String> {
    let reduced = Reduced::new(problem);
    let k = reduced.k;
    let norms: Vec<f64> = problem.columns.kept.iter().map(|&j| problem.columns.norms[j]).collect();
    let mut rc = vec![0.0; k * k];
    let mut cumulative = vec![0.0; k];
    let mut scale = Vec::with_capacity(k);
    for q in 0..k {
        if q >= chain {
            cumulative.iter_mut().for_each(|s| *s = 0.0);
        }
        for (i, s) in cumulative.iter_mut().enumerate() {
            *s += reduced.r[i * k + q] * norms[q];
        }
        // Unit columns, as for the other methods: the cumulative sums grow with q. R is an
        // isometry on A's columns, so this is the norm of C's column q.
        let n = cumulative.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(n > 0.0 && n.is_finite()) {
            return Err(format!("cumulative column {q} of A has norm {n}; the system has no signal"));
        }
        for (i, s) in cumulative.iter().enumerate() {
            rc[i * k + q] = s / n;
        }
        scale.push(n);
    }
    let (y, iterations) = lawson_hanson(&rc, &reduced.q, k)?;
    let mut weights = vec![0.0; k];
    let mut suffix = 0.0;
    for p in (0..chain).rev() {
        suffix += y[p] / scale[p];
        weights[p] = suffix;
    }
    for p in chain..k {
        weights[p] = y[p] / scale[p];
    }
    let residual = problem.normal.relative_residual(&weights);
    Ok(ChannelSolution { weights, iterations, residual, ambient: None })
}

/// Solve with one more, non-negative unknown: a uniform radiance (a column of ones, kept
/// whatever its norm and outside the monotone chain). The weights returned are the
/// profile's; the ambient value is returned beside them.
fn solve_with_ambient(
    problem: &ChannelProblem,
    solve: impl Fn(&ChannelProblem, usize) -> Result<ChannelSolution, String>,
) -> Result<ChannelSolution, String> {
    let (n, m) = (problem.a.rows, problem.a.cols);
    let mut a = Matrix::zeros(n, m + 1);
    for i in 0..n {
        let row = a.row_mut(i);
        row[..m].copy_from_slice(problem.a.row(i));
        row[m] = 1.0;
    }
    let mut columns = problem.columns.clone();
    columns.norms.push((n as f64).sqrt());
    columns.kept.push(m);
    let normal = normal::NormalEquations::form(&a, problem.b, &columns.kept);
    let augmented = ChannelProblem { a: &a, b: problem.b, columns, normal };
    let k = problem.columns.kept.len();
    let mut solution = solve(&augmented, k)?;
    let ambient = solution.weights.pop().filter(|v| v.is_finite()).ok_or("the ambient term is not finite")?;
    solution.ambient = Some(ambient.max(0.0));
    Ok(solution)
}

impl Node for DenseSolve {
    fn kind(&self) -> &'static str {
        "dense_solve"
    }

    fn doc(&self) -> &'static str {
        "Solves the assembled system per channel directly, as a reference for qmr_solve with the same outputs: \
         columns of A with a norm below drop_tolerance times the largest are dropped (weight 0), the rest are \
         scaled to unit norm and min ||A x - b|| is reduced to k unknowns (R^T R = A^T A, by Cholesky of the \
         normal equations, or by Householder QR when columns are close to dependent) and solved either \
         unconstrained (method \"qr\", which refuses a rank-deficient A), with x >= 0 by the Lawson-Hanson active-set method (method \
         \"nnls\", meant for the few tens of basis functions of a profile), or with x non-negative and \
         non-increasing in basis order (method \"monotone\": the best profile of that shape in the image's own \
         least-squares sense, an NNLS in the differences of x). The diagnostics record reports the \
         relative residual of the normal equations (not zero for nnls when constraints are active), the \
         photo's (`image_residual`, ||A x - b|| / ||b||, a warning above 20 %) and the condition numbers of A^T A \
         before and after Jacobi scaling. With `ambient`, a non-negative uniform radiance per channel is solved \
         with the weights and left out of the profile (reported as `ambient`, and `ambient_share` of the photo's \
         mean radiance, a warning above 10 %)."
    }

    fn version(&self) -> u32 {
        // 3: the `ambient` term.
        bssrdf_api::compose_version(3, &[crate::solve::normal::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        normal::inputs()
    }

    fn outputs(&self) -> Vec<PortSpec> {
        normal::outputs()
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::choice(
                "method",
                METHODS,
                "qr",
                "\"qr\": unconstrained least squares; \"nnls\": least squares with non-negative weights; \
                 \"monotone\": non-negative and non-increasing weights (for bases ordered by distance).",
            ),
            ParamSpec::float(
                "drop_tolerance",
                1e-9,
                "Columns of A with a norm below this times the largest column norm are dropped (weight 0).",
            ),
            ParamSpec::bool(
                "ambient",
                false,
                "Also solve for a non-negative uniform radiance per channel (with \"nnls\" or \"monotone\"), left \
                 out of the profile: ambient light, and light the model does not carry round the object, which a \
                 profile could explain only with a flat far tail. Reported as `ambient` and `ambient_share` (of \
                 the photo's mean); a share above 10 % is a warning.",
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
            ("solver", json!("dense")),
            ("method", json!(p.method)),
            ("drop_tolerance", json!(p.drop_tolerance)),
            ("ambient", json!(p.ambient)),
        ];
        let method = p.method.clone();
        let chained = |problem: &ChannelProblem, chain: usize| match method.as_str() {
            "nnls" => solve_nnls(problem),
            "monotone" => solve_monotone(problem, chain),
            _ => solve_qr(problem),
        };
        normal::solve_system(ctx, system, p.drop_tolerance, header, |problem| {
            if p.ambient {
                solve_with_ambient(problem, chained)
            } else {
                chained(problem, problem.columns.kept.len())
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::testing::{diagnostics, mul, profile_weights, random_matrix, run, string, system};
    use bssrdf_api::{Matrix, Value};

    fn nnls_params() -> Vec<(&'static str, ron::Value)> {
        vec![("method", string("nnls"))]
    }

    fn objective(a: &Matrix, b: &[f64], x: &[f64]) -> f64 {
        mul(a, x).iter().zip(b).map(|(p, b)| (p - b) * (p - b)).sum()
    }

    /// The exact NNLS optimum by enumerating supports: the optimum is the unconstrained
    /// least-squares solution on its support, with positive entries there.
    fn brute_force_nnls(a: &Matrix, b: &[f64]) -> Vec<f64> {
        let m = a.cols;
        let mut best = (objective(a, b, &vec![0.0; m]), vec![0.0; m]);
        for set in 1u32..(1 << m) {
            let cols: Vec<usize> = (0..m).filter(|j| set & (1 << j) != 0).collect();
            if cols.len() > a.rows {
                continue;
            }
            let am = Mat::<f64>::from_fn(a.rows, cols.len(), |i, p| a.get(i, cols[p]));
            let bm = Mat::<f64>::from_fn(a.rows, 1, |i, _| b[i]);
            let s = am.qr().solve_lstsq(&bm);
            if (0..cols.len()).all(|p| s[(p, 0)] > 0.0) {
                let mut x = vec![0.0; m];
                for (p, &j) in cols.iter().enumerate() {
                    x[j] = s[(p, 0)];
                }
                let f = objective(a, b, &x);
                if f < best.0 {
                    best = (f, x);
                }
            }
        }
        best.1
    }

    #[test]
    fn qr_recovers_exact_solution_with_one_iteration() {
        let a = random_matrix(40, 6, 21);
        let w = [0.5, -1.0, 2.0, 3.0, -0.25, 1.0];
        let b = mul(&a, &w);
        let out = run(&DenseSolve, &[], vec![("system", Value::System(system(vec![(a, b)])))]).unwrap();
        for (x, t) in profile_weights(&out)[0].iter().zip(&w) {
            assert!((x - t).abs() < 1e-10, "{x} vs {t}");
        }
        let diag = diagnostics(&out);
        assert_eq!(diag["solver"], "dense");
        assert_eq!(diag["method"], "qr");
        assert_eq!(diag["channels"][0]["iterations"], 1);
        assert!(diag["channels"][0]["residual"].as_f64().unwrap() < 1e-10);
    }

    #[test]
    fn a_photo_the_profile_cannot_explain_is_reported_and_warned_of() {
        let a = random_matrix(60, 4, 5);
        let w = [1.0, 0.5, 0.25, 0.1];
        let fitted = mul(&a, &w);
        // A photo the basis explains up to small noise, and one it cannot (alternating
        // signs lie outside the span of four positive columns).
        let noisy: Vec<f64> =
            fitted.iter().enumerate().map(|(i, v)| v * (1.0 + 0.01 * ((i % 3) as f64 - 1.0))).collect();
        let alien: Vec<f64> =
            fitted.iter().enumerate().map(|(i, v)| if i % 2 == 0 { 2.0 * v } else { 0.1 * v }).collect();
        for (b, warned) in [(noisy, false), (alien, true)] {
            let expected = {
                let x = profile_weights(
                    &run(&DenseSolve, &[], vec![("system", Value::System(system(vec![(a.clone(), b.clone())])))])
                        .unwrap(),
                )[0]
                .clone();
                normal::image_residual(&a, &b, &x)
            };
            let (out, warnings) = crate::testing::run_warned(
                &DenseSolve,
                &[],
                vec![("system", Value::System(system(vec![(a.clone(), b.clone())])))],
            )
            .unwrap();
            let reported = diagnostics(&out)["channels"][0]["image_residual"].as_f64().unwrap();
            assert!((reported - expected).abs() < 1e-12, "{reported} vs {expected}");
            assert_eq!(reported > normal::UNEXPLAINED_WARNING, warned, "residual {reported}");
            assert_eq!(warnings.len(), usize::from(warned), "{warnings:?}");
            if warned {
                assert!(warnings[0].contains("channel r") && warnings[0].contains("unexplained"), "{}", warnings[0]);
            }
        }
    }

    #[test]
    fn nnls_weights_are_non_negative_and_optimal() {
        let a = random_matrix(30, 5, 8);
        let w = [1.0, -2.0, 0.5, 3.0, -1.0];
        let mut b = mul(&a, &w);
        b.iter_mut().enumerate().for_each(|(i, v)| *v += 0.05 * ((i * 7 % 5) as f64 - 2.0));
        let out =
            run(&DenseSolve, &nnls_params(), vec![("system", Value::System(system(vec![(a.clone(), b.clone())])))])
                .unwrap();
        let x = profile_weights(&out).remove(0);
        assert!(x.iter().all(|v| *v >= 0.0), "{x:?}");
        assert!(x.contains(&0.0), "some constraint must be active: {x:?}");
        let exact = brute_force_nnls(&a, &b);
        for (x, e) in x.iter().zip(&exact) {
            assert!((x - e).abs() < 1e-9, "{x} vs {e}");
        }
        let iterations = diagnostics(&out)["channels"][0]["iterations"].as_u64().unwrap();
        assert!(iterations >= 1);
    }

    #[test]
    fn nnls_equals_unconstrained_solution_when_that_is_non_negative() {
        let a = random_matrix(50, 7, 3);
        let w: Vec<f64> = (0..7).map(|j| 0.5 + 0.3 * j as f64).collect();
        let mut b = mul(&a, &w);
        b.iter_mut().enumerate().for_each(|(i, v)| *v += 1e-3 * ((i % 3) as f64 - 1.0));
        let sys = Value::System(system(vec![(a, b)]));
        let qr = profile_weights(&run(&DenseSolve, &[], vec![("system", sys.clone())]).unwrap()).remove(0);
        let nnls = profile_weights(&run(&DenseSolve, &nnls_params(), vec![("system", sys)]).unwrap()).remove(0);
        assert!(qr.iter().all(|v| *v > 0.0));
        for (n, q) in nnls.iter().zip(&qr) {
            assert!((n - q).abs() < 1e-10, "{n} vs {q}");
        }
    }

    #[test]
    fn dropped_columns_get_zero_weight_in_both_methods() {
        let mut a = random_matrix(30, 5, 4);
        for i in 0..a.rows {
            a.row_mut(i)[1] *= 1e-11;
        }
        let b = mul(&a, &[1.0, 5.0, 2.0, 3.0, 4.0]);
        let sys = Value::System(system(vec![(a, b)]));
        for params in [vec![], nnls_params()] {
            let out = run(&DenseSolve, &params, vec![("system", sys.clone())]).unwrap();
            let x = profile_weights(&out).remove(0);
            assert_eq!(x[1], 0.0);
            assert!((x[3] - 3.0).abs() < 1e-8, "{x:?}");
            assert_eq!(diagnostics(&out)["channels"][0]["dropped_columns"], json!([1]));
        }
    }

    #[test]
    fn rank_deficient_and_nan_systems_are_named_errors() {
        let mut a = random_matrix(20, 4, 9);
        for i in 0..a.rows {
            let v = a.row(i)[0] * 2.0;
            a.row_mut(i)[2] = v;
        }
        let b = mul(&a, &[1.0, 1.0, 1.0, 1.0]);
        let good = random_matrix(20, 4, 10);
        let sys = system(vec![(good.clone(), b.clone()), (a, b.clone())]);
        let err = run(&DenseSolve, &[], vec![("system", Value::System(sys))]).unwrap_err();
        assert!(err.message.starts_with("channel g: A is rank-deficient"), "{}", err.message);

        let mut bad = b.clone();
        bad[0] = f64::NAN;
        let sys = system(vec![(good.clone(), bad)]);
        let err = run(&DenseSolve, &nnls_params(), vec![("system", Value::System(sys))]).unwrap_err();
        assert!(err.message.contains("input `system`: channel r: b[0]"), "{}", err.message);

        let sys = system(vec![(random_matrix(3, 4, 1), vec![1.0; 3])]);
        let err = run(&DenseSolve, &[], vec![("system", Value::System(sys))]).unwrap_err();
        assert!(err.message.contains("channel r: A has 3 rows but 4 kept columns"), "{}", err.message);
    }

    #[test]
    fn nnls_handles_fewer_rows_than_columns() {
        let a = random_matrix(3, 5, 12);
        let b = vec![1.0, 0.5, 2.0];
        let out =
            run(&DenseSolve, &nnls_params(), vec![("system", Value::System(system(vec![(a.clone(), b.clone())])))])
                .unwrap();
        let x = profile_weights(&out).remove(0);
        assert!(x.iter().all(|v| *v >= 0.0 && v.is_finite()), "{x:?}");
        let exact = brute_force_nnls(&a, &b);
        assert!(objective(&a, &b, &x) <= objective(&a, &b, &exact) + 1e-12);
    }

    #[test]
    fn method_is_checked() {
        // Validation refuses an unknown choice first; the node refuses it too, for callers
        // that bypass validation.
        let mut params = crate::solve::testing::params_for(&DenseSolve, &[]);
        params.values.insert("method".into(), string("svd"));
        assert!(DenseSolve.check_params(&params).unwrap_err().message.contains("`method`"));
    }

    #[test]
    fn an_ambient_term_is_found_beside_the_profile_and_left_out_of_it() {
        let a = random_matrix(200, 8, 7);
        let truth = [4.0, 3.0, 3.0, 1.5, 0.5, 0.25, 0.0, 0.0];
        let photo = mul(&a, &truth);
        let solve = |b: &[f64], method: &str| {
            let params = vec![("method", string(method)), ("ambient", ron::Value::Bool(true))];
            let sys = Value::System(system(vec![(a.clone(), b.to_vec())]));
            crate::testing::run_warned(&DenseSolve, &params, vec![("system", sys)]).unwrap()
        };
        let mean = photo.iter().sum::<f64>() / photo.len() as f64;
        for method in ["monotone", "nnls"] {
            // A uniform offset of a fifth of the mean: found, reported, warned of, and the
            // profile is the truth's.
            let lifted: Vec<f64> = photo.iter().map(|v| v + 0.2 * mean).collect();
            let (out, warnings) = solve(&lifted, method);
            for (x, t) in profile_weights(&out)[0].iter().zip(&truth) {
                assert!((x - t).abs() < 1e-8, "{method}: {x} vs {t}");
            }
            let report = &diagnostics(&out)["channels"][0];
            assert!((report["ambient"].as_f64().unwrap() - 0.2 * mean).abs() < 1e-8 * mean, "{report}");
            assert!((report["ambient_share"].as_f64().unwrap() - 0.2 / 1.2).abs() < 1e-8, "{report}");
            assert!(report["image_residual"].as_f64().unwrap() < 1e-9, "{report}");
            assert!(
                warnings.len() == 1 && warnings[0].contains("ambient") && warnings[0].contains("17 %"),
                "{warnings:?}"
            );
            // No offset: no ambient, no warning.
            let (out, warnings) = solve(&photo, method);
            assert!(diagnostics(&out)["channels"][0]["ambient"].as_f64().unwrap() < 1e-9 * mean);
            assert!(warnings.is_empty(), "{warnings:?}");
        }
        // The unconstrained solve cannot have one.
        let params = vec![("method", string("qr")), ("ambient", ron::Value::Bool(true))];
        let err = DenseSolve.check_params(&crate::solve::testing::params_for(&DenseSolve, &params)).unwrap_err();
        assert!(err.to_string().contains("ambient"), "{err}");
    }

    #[test]
    fn monotone_weights_are_non_increasing_non_negative_and_exact_when_the_truth_is() {
        let a = random_matrix(60, 8, 5);
        let monotone = |b: Vec<f64>| {
            let params = vec![("method", string("monotone"))];
            let sys = Value::System(system(vec![(a.clone(), b)]));
            profile_weights(&run(&DenseSolve, &params, vec![("system", sys)]).unwrap()).remove(0)
        };
        // A monotone truth is found exactly.
        let truth = [4.0, 3.0, 3.0, 1.5, 0.5, 0.25, 0.0, 0.0];
        for (x, t) in monotone(mul(&a, &truth)).iter().zip(&truth) {
            assert!((x - t).abs() < 1e-9, "{x} vs {t}");
        }
        // Data from a profile with a bump and a negative lobe give a monotone best fit that is
        // better than every monotone profile near it.
        let bumpy = [4.0, 1.0, 2.0, -1.0, 0.5, -0.5, 0.3, 0.0];
        let b = mul(&a, &bumpy);
        let x = monotone(b.clone());
        assert!(x.windows(2).all(|w| w[1] <= w[0] + 1e-12) && x.iter().all(|v| *v >= -1e-12), "{x:?}");
        let best = objective(&a, &b, &x);
        for k in 0..8 {
            for step in [-0.01, 0.01] {
                let mut y = x.clone();
                for v in &mut y[..=k] {
                    *v += step;
                }
                if y.windows(2).all(|w| w[1] <= w[0]) && y.iter().all(|v| *v >= 0.0) {
                    assert!(
                        objective(&a, &b, &y) >= best - 1e-12,
                        "moving the first {} weights by {step} is better",
                        k + 1
                    );
                }
            }
        }
    }
}
