//! What every solver of the assembled system shares: input validation, the dropping of
//! negligible columns (Section 3.1, "Resolution method"), the normal equations
//! `G = A^T A`, `c = A^T b` over the kept columns, condition numbers, and the `profile` and
//! `diagnostics` outputs.
//!
//! A solver only supplies the per-channel solve; [`solve_system`] does the rest, so that the
//! solvers report the same quantities in the same format and can be swapped in a graph.

/// The version of column dropping, the normal equations, Cholesky and condition numbers: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
// 2: the passive-set solves of nnls_gram use the shared Cholesky (rounding-level changes).
// 3: the diagnostics report `image_residual`, and a large one is a warning.
// 4: an ambient term, where a solver has one, is reported and enters `image_residual`.
pub const VERSION: u32 = 4;

/// The share of the photo a profile may leave unexplained (`image_residual`, relative RMS)
/// before the solver warns: with the true shape and light of a path-traced capture the
/// model explains all but 5-17 %; more says the shape, the light or an assumption is off.
pub(crate) const UNEXPLAINED_WARNING: f64 = 0.2;

/// The share of the photo's mean radiance an ambient term may explain before the solver
/// warns: on the path-traced captures, which have no ambient light, it takes up to 40 % of
/// a strongly absorbing material's shadowed channels, light the half-space model does not
/// carry round a curved object.
pub(crate) const AMBIENT_WARNING: f64 = 0.1;

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    ChannelProfile, LinearSystem, Matrix, NodeError, PortSpec, Profile, Record, RunContext, Value, ValueType,
};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par, Side};
use rayon::prelude::*;
use serde_json::{json, Map, Value as Json};

use crate::vector_state;

/// The input port of every solver.
pub(crate) fn inputs() -> Vec<PortSpec> {
    vec![PortSpec::input("system", ValueType::System, "The assembled system A x = b of every channel.")]
}

/// The output ports of every solver.
pub(crate) fn outputs() -> Vec<PortSpec> {
    vec![
        PortSpec::output("profile", ValueType::Profile, "The raw basis expansion of Rd per channel."),
        PortSpec::output(
            "diagnostics",
            ValueType::Record,
            "Per channel: iterations, residuals (of the normal equations, and `image_residual`: the share of the \
             photo the profile leaves unexplained, ||A x - b|| / ||b||), condition numbers, dropped columns.",
        ),
    ]
}

/// The usual name of channel `index`: r, g, b; the index beyond three channels.
pub(crate) fn channel_name(index: usize) -> String {
    match index {
        0 => "r".into(),
        1 => "g".into(),
        2 => "b".into(),
        i => i.to_string(),
    }
}

/// Shape and finiteness checks on the `system` input, so that no solver sees a matrix that
/// does not match its right-hand side or basis.
pub(crate) fn validate(system: &LinearSystem) -> Result<(), NodeError> {
    let port = |msg: String| NodeError::input("system", msg);
    if system.channels.is_empty() {
        return Err(port("the system has no channels".into()));
    }
    if system.basis.count == 0 {
        return Err(port("the basis has no functions (basis.count is 0)".into()));
    }
    for (index, ch) in system.channels.iter().enumerate() {
        let name = channel_name(index);
        let a = &ch.a;
        if a.data.len() != a.rows * a.cols {
            return Err(port(format!(
                "channel {name}: A is declared {} x {} but holds {} values",
                a.rows,
                a.cols,
                a.data.len()
            )));
        }
        if a.rows == 0 {
            return Err(port(format!("channel {name}: A has no rows (no receivers in the usable set)")));
        }
        if a.cols != system.basis.count {
            return Err(port(format!(
                "channel {name}: A has {} columns but the basis has {} functions",
                a.cols, system.basis.count
            )));
        }
        if ch.b.len() != a.rows {
            return Err(port(format!("channel {name}: A has {} rows but b has {} entries", a.rows, ch.b.len())));
        }
        if system.receivers.len() != a.rows {
            return Err(port(format!(
                "channel {name}: A has {} rows but the system lists {} receivers",
                a.rows,
                system.receivers.len()
            )));
        }
        if let Some(k) = a.data.iter().position(|v| !v.is_finite()) {
            return Err(port(format!(
                "channel {name}: A[{}, {}] is {} (non-finite values in the assembled matrix)",
                k / a.cols,
                k % a.cols,
                a.data[k]
            )));
        }
        if let Some(i) = ch.b.iter().position(|v| !v.is_finite()) {
            return Err(port(format!("channel {name}: b[{i}] is {} (non-finite radiance)", ch.b[i])));
        }
    }
    Ok(())
}

/// Which columns of A take part in the solve.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Columns {
    /// Euclidean norm of every column of A.
    pub norms: Vec<f64>,
    /// Indices of the kept columns, increasing.
    pub kept: Vec<usize>,
    /// Indices of the dropped columns, increasing; their weights are 0.
    pub dropped: Vec<usize>,
}

impl Columns {
    /// Drop every column whose norm is below `drop_tolerance` times the largest column norm:
    /// its basis function is (almost) never sampled, so it only adds ill-conditioning.
    pub fn select(a: &Matrix, drop_tolerance: f64) -> Result<Self, String> {
        let mut sq = vec![0.0; a.cols];
        for i in 0..a.rows {
            for (s, v) in sq.iter_mut().zip(a.row(i)) {
                *s += v * v;
            }
        }
        let norms: Vec<f64> = sq.into_iter().map(f64::sqrt).collect();
        let largest = norms.iter().copied().fold(0.0, f64::max);
        if largest == 0.0 {
            return Err("every column of A is zero: no irradiance reaches the receivers in this channel".into());
        }
        let threshold = drop_tolerance * largest;
        let (kept, dropped) = (0..a.cols).partition(|&j| norms[j] >= threshold);
        Ok(Columns { norms, kept, dropped })
    }

    /// Scatter weights of the kept columns into a full weight vector, 0 for dropped columns.
    pub fn expand(&self, kept_weights: &[f64]) -> Vec<f64> {
        let mut w = vec![0.0; self.norms.len()];
        for (&j, &x) in self.kept.iter().zip(kept_weights) {
            w[j] = x;
        }
        w
    }
}

/// The normal equations `G x = c` over the kept columns; `G` is k x k, row-major, symmetric.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct NormalEquations {
    pub k: usize,
    pub g: Vec<f64>,
    pub c: Vec<f64>,
}

/// `G = A^T A` over the columns `kept` of A (row-major, k x k, exactly symmetric) and, when
/// b is given, `A^T b` over them (else empty): matrix products over a column-major copy of
/// the kept columns.
pub(crate) fn gram(a: &Matrix, kept: &[usize], b: Option<&[f64]>) -> (Vec<f64>, Vec<f64>) {
    let (n, k) = (a.rows, kept.len());
    // The kept columns, row-major like A and read row by row (a column-major copy would
    // stride through A once per column).
    let copy: Vec<f64>;
    let data = if kept.iter().copied().eq(0..a.cols) {
        &a.data[..]
    } else {
        copy = (0..n).flat_map(|i| kept.iter().map(move |&j| a.data[i * a.cols + j])).collect();
        &copy[..]
    };
    let columns = MatRef::from_row_major_slice(data, n, k);
    let mut product = Mat::<f64>::zeros(k, k);
    vector_state::faer(|| matmul(product.as_mut(), Accum::Replace, columns.transpose(), columns, 1.0, Par::Seq));
    // The upper triangle mirrored, so G is exactly symmetric whatever the product's
    // summation order.
    let g = (0..k * k).map(|e| (e / k, e % k)).map(|(p, q)| product[(p.min(q), p.max(q))]).collect();
    let c = match b {
        Some(b) => {
            let mut rhs = Mat::<f64>::zeros(k, 1);
            let b = MatRef::from_column_major_slice(b, n, 1);
            vector_state::faer(|| matmul(rhs.as_mut(), Accum::Replace, columns.transpose(), b, 1.0, Par::Seq));
            (0..k).map(|p| rhs[(p, 0)]).collect()
        }
        None => vec![],
    };
    (g, c)
}

impl NormalEquations {
    pub fn form(a: &Matrix, b: &[f64], kept: &[usize]) -> Self {
        let (g, c) = gram(a, kept, Some(b));
        NormalEquations { k: kept.len(), g, c }
    }

    /// `out = G x`.
    pub fn apply(&self, x: &[f64], out: &mut [f64]) {
        for (p, o) in out.iter_mut().enumerate() {
            *o = dot(&self.g[p * self.k..(p + 1) * self.k], x);
        }
    }

    pub fn diagonal(&self) -> Vec<f64> {
        (0..self.k).map(|p| self.g[p * self.k + p]).collect()
    }

    /// `||c - G x|| / ||c||`, or `||G x||` when c = 0.
    pub fn relative_residual(&self, x: &[f64]) -> f64 {
        let mut gx = vec![0.0; self.k];
        self.apply(x, &mut gx);
        let r = gx.iter().zip(&self.c).map(|(g, c)| (c - g) * (c - g)).sum::<f64>().sqrt();
        let c = norm(&self.c);
        if c > 0.0 {
            r / c
        } else {
            r
        }
    }

    /// `D^-1/2 G D^-1/2` with `D = diag(G)`: the Jacobi-scaled matrix, whose diagonal is 1.
    /// `None` when a diagonal entry is not positive.
    pub fn jacobi_scaled(&self) -> Option<Vec<f64>> {
        let s = self.diagonal().iter().map(|d| (*d > 0.0).then(|| 1.0 / d.sqrt())).collect::<Option<Vec<_>>>()?;
        let k = self.k;
        Some((0..k * k).map(|e| self.g[e] * s[e / k] * s[e % k]).collect())
    }
}

/// Lower-triangular L (row-major n x n) with L L^T = G, or `None` when a pivot (a squared
/// diagonal entry of L) is NaN or not above `min_pivot`: 0 asks only for positive
/// definiteness, a larger floor refuses columns too close to the span of those before.
pub(crate) fn cholesky(g: &[f64], n: usize, min_pivot: f64) -> Option<Vec<f64>> {
    factor(g, n, |s| (!s.is_nan() && s > min_pivot).then(|| s.sqrt()))
}

/// [`cholesky`] of a positive semi-definite G that never fails: a pivot at or below
/// `floor` is raised to it, so a direction G does not constrain gets a tiny, finite weight.
pub(crate) fn cholesky_semidefinite(g: &[f64], n: usize, floor: f64) -> Vec<f64> {
    factor(g, n, |s| Some(s.max(floor).sqrt())).expect("a raised pivot never fails")
}

/// The Cholesky recurrence, with `diagonal` turning each pivot into L's diagonal entry.
fn factor(g: &[f64], n: usize, diagonal: impl Fn(f64) -> Option<f64>) -> Option<Vec<f64>> {
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = g[i * n + j] - (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum::<f64>();
            if i == j {
                l[i * n + i] = diagonal(s)?;
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    Some(l)
}

/// Solve L x = b in place for a lower-triangular L (row-major n x n).
pub(crate) fn forward_substitute(l: &[f64], n: usize, b: &mut [f64]) {
    for p in 0..n {
        let s: f64 = (0..p).map(|q| l[p * n + q] * b[q]).sum();
        b[p] = (b[p] - s) / l[p * n + p];
    }
}

/// Solve L^T x = b in place for a lower-triangular L (row-major n x n).
pub(crate) fn back_substitute_transposed(l: &[f64], n: usize, b: &mut [f64]) {
    for p in (0..n).rev() {
        let s: f64 = (p + 1..n).map(|q| l[q * n + p] * b[q]).sum();
        b[p] = (b[p] - s) / l[p * n + p];
    }
}

/// Lawson–Hanson active-set solution of min x^T G x - 2 g^T x over x >= 0, G positive
/// semi-definite (m x m) and small: the one non-negative least squares on normal equations
/// (light intensities, smoothed profiles; `dense_solve` works on the R factor instead).
pub(crate) fn nnls_gram(g: &[f64], rhs: &[f64], m: usize) -> Vec<f64> {
    let scale = (0..m).map(|i| g[i * m + i]).fold(0.0f64, f64::max).max(1e-300);
    let tol = 1e-12 * scale * rhs.iter().map(|r| r.abs()).fold(0.0f64, f64::max).max(1e-300) / scale.sqrt();
    let mut x = vec![0.0; m];
    let mut passive = vec![false; m];
    for _ in 0..3 * m {
        let w: Vec<f64> = (0..m).map(|i| rhs[i] - (0..m).map(|j| g[i * m + j] * x[j]).sum::<f64>()).collect();
        let Some((add, &wmax)) = w.iter().enumerate().filter(|(i, _)| !passive[*i]).max_by(|a, b| a.1.total_cmp(b.1))
        else {
            break;
        };
        if wmax <= tol {
            break;
        }
        passive[add] = true;
        loop {
            let z = solve_passive(g, rhs, &passive, m);
            if (0..m).all(|i| !passive[i] || z[i] > 0.0) {
                x = z;
                break;
            }
            let alpha = (0..m)
                .filter(|&i| passive[i] && z[i] <= 0.0)
                .map(|i| x[i] / (x[i] - z[i]))
                .fold(f64::INFINITY, f64::min);
            for i in 0..m {
                x[i] += alpha * (z[i] - x[i]);
                if passive[i] && x[i] <= 1e-15 * scale.sqrt() {
                    passive[i] = false;
                    x[i] = 0.0;
                }
            }
            if !passive.iter().any(|&p| p) {
                break;
            }
        }
    }
    x
}

/// G_PP z_P = g_P by Cholesky, zero outside the passive set P.
fn solve_passive(g: &[f64], rhs: &[f64], passive: &[bool], m: usize) -> Vec<f64> {
    let idx: Vec<usize> = (0..m).filter(|&i| passive[i]).collect();
    let n = idx.len();
    let g_pp: Vec<f64> = (0..n * n).map(|e| g[idx[e / n] * m + idx[e % n]]).collect();
    let l = cholesky_semidefinite(&g_pp, n, 1e-300);
    let mut z: Vec<f64> = idx.iter().map(|&i| rhs[i]).collect();
    forward_substitute(&l, n, &mut z);
    back_substitute_transposed(&l, n, &mut z);
    let mut out = vec![0.0; m];
    for (a, &i) in idx.iter().enumerate() {
        out[i] = z[a];
    }
    out
}

/// `lambda_max / lambda_min` of a symmetric k x k matrix; infinite when it is not positive
/// definite in floating point (or the eigenvalues cannot be computed).
pub(crate) fn condition_number(k: usize, g: &[f64]) -> f64 {
    let m = Mat::<f64>::from_fn(k, k, |i, j| g[i * k + j]);
    match vector_state::faer(|| m.self_adjoint_eigenvalues(Side::Lower)) {
        Ok(ev) if !ev.is_empty() => {
            let lo = ev.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = ev.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if lo > 0.0 && hi.is_finite() {
                hi / lo
            } else {
                f64::INFINITY
            }
        }
        _ => f64::INFINITY,
    }
}

pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

pub(crate) fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// A finite number as JSON; `null` for infinities and NaN (an infinite condition number is a
/// singular matrix).
pub(crate) fn json_number(x: f64) -> Json {
    if x.is_finite() {
        json!(x)
    } else {
        Json::Null
    }
}

/// `||A x - b|| / ||b||` (or `||A x||` when b = 0): how much of the photo the solution leaves
/// unexplained, whatever the solver's own stopping measure.
pub(crate) fn image_residual(a: &Matrix, b: &[f64], x: &[f64]) -> f64 {
    let r = (0..a.rows).map(|i| dot(a.row(i), x) - b[i]).map(|d| d * d).sum::<f64>().sqrt();
    let scale = norm(b);
    if scale > 0.0 {
        r / scale
    } else {
        r
    }
}

/// Everything a solver may need about one channel.
pub(crate) struct ChannelProblem<'a> {
    pub a: &'a Matrix,
    pub b: &'a [f64],
    pub columns: Columns,
    pub normal: NormalEquations,
}

/// What a solver found for one channel.
pub(crate) struct ChannelSolution {
    /// One weight per kept column, in the order of [`Columns::kept`].
    pub weights: Vec<f64>,
    pub iterations: usize,
    /// The solver's own measure of the relative residual of the normal equations (for an
    /// iterative solver, the one its stopping rule compared with the tolerance).
    pub residual: f64,
    /// The uniform (ambient) radiance solved with the profile, for a solver that has one:
    /// the model is then A x + ambient.
    pub ambient: Option<f64>,
}

/// Validate `system`, solve each channel with `solve` (channels in parallel) and build the
/// `profile` and `diagnostics` outputs. `header` holds the solver's fields of the record
/// (at least `"solver"`); `solve` returns an error message without the channel prefix. A
/// channel whose profile leaves more than [`UNEXPLAINED_WARNING`] of the photo unexplained
/// is a warning on `ctx`.
pub(crate) fn solve_system<F>(
    ctx: &RunContext,
    system: &LinearSystem,
    drop_tolerance: f64,
    header: impl IntoIterator<Item = (&'static str, Json)>,
    solve: F,
) -> Result<Outputs, NodeError>
where
    F: Fn(&ChannelProblem) -> Result<ChannelSolution, String> + Sync,
{
    validate(system)?;
    let results: Vec<Result<(Vec<f64>, Json), NodeError>> = system
        .channels
        .par_iter()
        .enumerate()
        .map(|(index, ch)| {
            let name = channel_name(index);
            let fail = |msg: String| NodeError::new(format!("channel {name}: {msg}"));
            let columns = Columns::select(&ch.a, drop_tolerance).map_err(fail)?;
            let normal = NormalEquations::form(&ch.a, &ch.b, &columns.kept);
            let problem = ChannelProblem { a: &ch.a, b: &ch.b, columns, normal };
            let solution = solve(&problem).map_err(fail)?;
            if solution.weights.len() != problem.columns.kept.len() {
                return Err(fail(format!(
                    "the solver returned {} weights for {} kept columns",
                    solution.weights.len(),
                    problem.columns.kept.len()
                )));
            }
            if let Some(j) = solution.weights.iter().position(|w| !w.is_finite()) {
                return Err(fail(format!(
                    "the solver produced a non-finite weight for basis function {}; the system is too \
                     ill-conditioned: try fewer basis functions (basis.count) or a larger drop_tolerance",
                    problem.columns.kept[j]
                )));
            }
            // With an ambient term the profile explains b minus it.
            let without_ambient: Vec<f64>;
            let (b, normal) = match solution.ambient {
                Some(ambient) => {
                    without_ambient = problem.b.iter().map(|v| v - ambient).collect();
                    (
                        &without_ambient[..],
                        Some(NormalEquations::form(problem.a, &without_ambient, &problem.columns.kept)),
                    )
                }
                None => (problem.b, None),
            };
            let true_residual = normal.as_ref().unwrap_or(&problem.normal).relative_residual(&solution.weights);
            let weights = problem.columns.expand(&solution.weights);
            let fit = image_residual(problem.a, b, &weights) * norm(b) / norm(problem.b).max(f64::MIN_POSITIVE);
            let cond = condition_number(problem.normal.k, &problem.normal.g);
            let cond_pre =
                problem.normal.jacobi_scaled().map_or(f64::INFINITY, |s| condition_number(problem.normal.k, &s));
            tracing::debug!(
                channel = %name,
                iterations = solution.iterations,
                residual = solution.residual,
                condition_number = cond,
                dropped = problem.columns.dropped.len(),
                "solved channel"
            );
            let mut report = json!({
                "channel": name,
                "iterations": solution.iterations,
                "residual": json_number(solution.residual),
                "true_residual": json_number(true_residual),
                "image_residual": json_number(fit),
                "condition_number": json_number(cond),
                "condition_number_preconditioned": json_number(cond_pre),
                "kept_columns": problem.columns.kept.len(),
                "dropped_columns": problem.columns.dropped,
            });
            if let Some(ambient) = solution.ambient {
                let mean = problem.b.iter().sum::<f64>() / problem.b.len() as f64;
                report["ambient"] = json_number(ambient);
                report["ambient_share"] = json_number(if mean > 0.0 { ambient / mean } else { 0.0 });
            }
            Ok((weights, report))
        })
        .collect();

    let mut channels = Vec::with_capacity(results.len());
    let mut reports = Vec::with_capacity(results.len());
    // In channel order, so that the reported error does not depend on scheduling.
    for result in results {
        let (weights, report) = result?;
        if let Some(unexplained) = report["image_residual"].as_f64().filter(|r| *r > UNEXPLAINED_WARNING) {
            ctx.warn(format!(
                "channel {}: the profile leaves {:.0} % of the photo unexplained (relative RMS of A x - b over the \
                 usable pixels; above {:.0} %): the shape, the light or an assumption (one homogeneous, optically \
                 thick material, no ambient light) does not fit this photo, so the profile is doubtful",
                report["channel"].as_str().unwrap_or("?"),
                100.0 * unexplained,
                100.0 * UNEXPLAINED_WARNING
            ));
        }
        if let Some(share) = report["ambient_share"].as_f64().filter(|s| *s > AMBIENT_WARNING) {
            ctx.warn(format!(
                "channel {}: a uniform radiance (`ambient`) explains {:.0} % of the photo's mean (above {:.0} %): \
                 ambient light in the scene, or light the model does not carry round the object; the profile \
                 leaves it out, so renders of the profile lack it",
                report["channel"].as_str().unwrap_or("?"),
                100.0 * share,
                100.0 * AMBIENT_WARNING
            ));
        }
        channels.push(ChannelProfile { raw: Some((system.basis, weights)), smooth: None, dipole: None });
        reports.push(report);
    }
    let mut record: Map<String, Json> = header.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    record.insert("channels".into(), Json::Array(reports));
    let mut out = Outputs::new();
    out.insert("profile".into(), Value::Profile(Profile { unit: system.unit, channels }));
    out.insert("diagnostics".into(), Value::Record(Record(Json::Object(record))));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::testing::{random_matrix, system};

    #[test]
    fn normal_equations_match_a_transpose_a() {
        let a = random_matrix(7, 3, 1);
        let b: Vec<f64> = (0..7).map(|i| i as f64 * 0.3 - 1.0).collect();
        let ne = NormalEquations::form(&a, &b, &[0, 2]);
        let cols = [0usize, 2];
        for (p, &i) in cols.iter().enumerate() {
            let ci: f64 = (0..7).map(|r| a.get(r, i) * b[r]).sum();
            assert!((ne.c[p] - ci).abs() < 1e-12);
            for (q, &j) in cols.iter().enumerate() {
                let gij: f64 = (0..7).map(|r| a.get(r, i) * a.get(r, j)).sum();
                assert!((ne.g[p * 2 + q] - gij).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn condition_number_of_diagonal_matrix() {
        let g = [4.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5];
        assert!((condition_number(3, &g) - 8.0).abs() < 1e-9);
        assert!(condition_number(2, &[1.0, 1.0, 1.0, 1.0]) >= 1e15);
    }

    #[test]
    fn validation_names_channel_and_port() {
        let mut s = system(vec![(random_matrix(5, 3, 2), vec![1.0; 5]), (random_matrix(5, 3, 3), vec![1.0; 4])]);
        let err = validate(&s).unwrap_err().message;
        assert!(err.contains("input `system`") && err.contains("channel g"), "{err}");
        s.channels[1].b.push(1.0);
        s.channels[0].a.data[4] = f64::NAN;
        let err = validate(&s).unwrap_err().message;
        assert!(err.contains("channel r") && err.contains("A[1, 1]"), "{err}");
        s.channels[0].a.data[4] = 1.0;
        s.basis.count = 4;
        assert!(validate(&s).unwrap_err().message.contains("4 functions"));
    }
}
