//! The annealing of `anneal_hermite`: its state, which is a monotone curve whatever the
//! moves do, the start, and the moves.
//!
//! Parametrisation. With r normalised to t = r / R and the profile divided by its largest raw
//! value, the state is a non-increasing, non-negative sequence of knot values v_k and one
//! number tau_k in [0, 1] per knot; the slope is d_k = -3 tau_k min(|Delta_{k-1}|, |Delta_k|),
//! Delta the secant slopes of the adjacent segments. Every segment then has d_k / Delta_k and
//! d_{k+1} / Delta_k in [0, 3], the square inside the Fritsch–Carlson monotonicity region
//! (which holds for any knot spacing), so every state is a monotone curve and the annealing
//! never has to reject or repair one.

use rand::Rng;
use rand_xoshiro::Xoshiro256PlusPlus;

use super::objective::{Problem, Quadratic};

/// The nonzeros of Q by row: coefficients interact only through shared segments (and shared
/// cells), so a row has a handful of entries and a move costs a few multiplications.
struct Sparse {
    start: Vec<usize>,
    entries: Vec<(usize, f64)>,
}

impl Sparse {
    fn new(quad: &Quadratic) -> Self {
        let (mut start, mut entries) = (vec![0], Vec::new());
        for a in 0..quad.dim {
            for b in 0..quad.dim {
                let q = quad.q[a * quad.dim + b];
                if q != 0.0 {
                    entries.push((b, q));
                }
            }
            start.push(entries.len());
        }
        Sparse { start, entries }
    }

    fn row(&self, a: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        self.entries[self.start[a]..self.start[a + 1]].iter().copied()
    }
}

/// The annealing state: knot values, slope fractions, and the derived slopes.
#[derive(Clone, Debug)]
pub(in crate::fit) struct State {
    pub(in crate::fit) v: Vec<f64>,
    tau: Vec<f64>,
    pub(in crate::fit) d: Vec<f64>,
}

/// Fritsch–Carlson bound: slopes at most 3 times the adjacent secant slopes.
const FC_LIMIT: f64 = 3.0;

/// The largest |slope| allowed at knot k by the secants of its segments (1 / lengths `inv_seg`).
fn slope_bound(v: &[f64], inv_seg: &[f64], k: usize) -> f64 {
    let n = v.len();
    let secant = |i: usize| (v[i] - v[i + 1]) * inv_seg[i];
    let left = if k > 0 { secant(k - 1) } else { f64::INFINITY };
    let right = if k + 1 < n { secant(k) } else { f64::INFINITY };
    FC_LIMIT * left.min(right).max(0.0)
}

impl State {
    /// An isotonic (non-increasing, non-negative) weighted least-squares fit of the raw cells,
    /// read at the knots, with slopes a third of the bound.
    pub(in crate::fit) fn initial(problem: &Problem) -> Self {
        let iso = isotonic_non_increasing(&problem.cells, &problem.cell_weights);
        let n = iso.len();
        let knots = problem.knots.len();
        let mut v: Vec<f64> = problem
            .knots
            .iter()
            .map(|&t| {
                if n == 1 {
                    return iso[0].max(0.0);
                }
                let pos = (t * n as f64 - 0.5).clamp(0.0, (n - 1) as f64);
                let i = (pos as usize).min(n - 2);
                let f = pos - i as f64;
                (iso[i] * (1.0 - f) + iso[i + 1] * f).max(0.0)
            })
            .collect();
        // Interpolating inside a flat block can round either way; the annealing relies on
        // the order being exact.
        for k in 1..knots {
            v[k] = v[k].min(v[k - 1]);
        }
        let mut tau = vec![1.0 / 3.0; knots];
        if problem.flat_origin {
            tau[0] = 0.0;
        }
        let d = (0..knots).map(|k| -tau[k] * slope_bound(&v, &problem.inv_seg, k)).collect();
        State { v, tau, d }
    }

    fn coefficients(&self) -> Vec<f64> {
        self.v.iter().chain(&self.d).copied().collect()
    }
}

/// Pool-adjacent-violators for the best weighted non-increasing fit, then clipped at 0 (which
/// keeps it the best non-increasing non-negative fit).
fn isotonic_non_increasing(y: &[f64], weights: &[f64]) -> Vec<f64> {
    // (mean, weight, count)
    let mut blocks: Vec<(f64, f64, usize)> = Vec::with_capacity(y.len());
    for (&x, &w) in y.iter().zip(weights) {
        blocks.push((x, w, 1));
        while blocks.len() > 1 {
            let (m1, w1, n1) = blocks[blocks.len() - 1];
            let (m0, w0, n0) = blocks[blocks.len() - 2];
            if m1 <= m0 {
                break;
            }
            blocks.pop();
            let w = w0 + w1;
            let m = if w > 0.0 { (m0 * w0 + m1 * w1) / w } else { 0.5 * (m0 + m1) };
            *blocks.last_mut().unwrap() = (m, w, n0 + n1);
        }
    }
    blocks.iter().flat_map(|&(m, _, n)| std::iter::repeat_n(m.max(0.0), n)).collect()
}

/// Simulated annealing over (v, tau) with single-coordinate moves. A value move stays inside
/// [v_k+1, v_k-1] (clamping puts mass on the bounds, so flat runs and a zero tail are
/// reachable); a slope move stays inside [0, 1]. Proposal widths follow the thermal width
/// sqrt(2T / curvature) of each coordinate, so the walk refines as the temperature drops.
/// Returns the best state seen.
pub(in crate::fit) fn anneal(
    mut state: State,
    quad: &Quadratic,
    problem: &Problem,
    iterations: u64,
    rng: &mut Xoshiro256PlusPlus,
) -> State {
    if iterations == 0 {
        return state;
    }
    let k = state.v.len();
    let dim = quad.dim;
    let mut x = state.coefficients();
    let mut grad = quad.half_gradient(&x);
    let mut energy = quad.energy(&x);
    let mut best_energy = energy;
    let mut best = state.clone();
    let t0 = (0.05 * energy).max(1e-12);
    let t_end = t0 * 1e-9;
    let cooling = (t_end / t0).powf(1.0 / iterations as f64);
    let mut temp = t0;
    let v_max = problem.v_max;
    let inv_seg = &problem.inv_seg;
    // Thermal widths sqrt(2T / curvature) as sqrt(T) times a per-coordinate factor.
    let width = |q: f64| (2.0 / q.max(1e-300)).sqrt();
    let value_width: Vec<f64> = (0..k).map(|i| width(quad.q[i * dim + i])).collect();
    let slope_width: Vec<f64> = (k..2 * k).map(|i| width(quad.q[i * dim + i])).collect();
    let root_cooling = cooling.sqrt();
    let mut root_temp = temp.sqrt();
    // (coefficient index, change, new value); set exactly on acceptance so that the derived
    // slopes never drift from -tau * bound.
    let mut changed: Vec<(usize, f64, f64)> = Vec::with_capacity(k + 2);
    let mut dx = vec![0.0; dim];
    let sparse = Sparse::new(quad);
    // Column sums of Q over v_0..v_p, dense and as nonzeros, and their sums over v_0..v_p:
    // a prefix shift moves p + 1 values at the cost of one.
    let mut prefix_column = vec![0.0; k * dim];
    for p in 0..k {
        for j in 0..dim {
            let previous = if p > 0 { prefix_column[(p - 1) * dim + j] } else { 0.0 };
            prefix_column[p * dim + j] = previous + quad.q[j * dim + p];
        }
    }
    let prefix_nonzeros: Vec<Vec<(usize, f64)>> = (0..k)
        .map(|p| (0..dim).map(|j| (j, prefix_column[p * dim + j])).filter(|&(_, q)| q != 0.0).collect())
        .collect();
    let prefix_curvature: Vec<f64> = (0..k).map(|p| (0..=p).map(|a| prefix_column[p * dim + a]).sum()).collect();
    let prefix_width: Vec<f64> = prefix_curvature.iter().map(|&q| width(q)).collect();
    for it in 0..iterations {
        temp *= cooling;
        root_temp *= root_cooling;
        let i = rng.random_range(0..3 * k);
        let u: f64 = rng.random::<f64>() * 2.0 - 1.0;
        changed.clear();
        let mut new_tau = 0.0;
        // (p, shift) of a prefix move, whose value changes are not in `changed`.
        let mut prefix = None;
        if i >= 2 * k {
            // Shift v_0..v_p together: only the secant after p changes, so this moves along
            // the soft, smooth directions that single-value moves explore slowly.
            let p = i - 2 * k;
            let step = (root_temp * prefix_width[p]).min(0.5) * u;
            let floor = if p + 1 < k { state.v[p + 1] } else { 0.0 };
            let shift = step.clamp((floor - state.v[p]).min(0.0), (v_max - state.v[0]).max(0.0));
            if shift == 0.0 {
                continue;
            }
            // Adding the same number keeps the order of v_0..v_p (rounding is monotone) and the
            // max keeps them above v_p+1, so only the slopes at p and p+1 see a new secant.
            let value = |a: usize| if a <= p { (state.v[a] + shift).max(floor) } else { state.v[a] };
            let secant = |a: usize| (value(a) - value(a + 1)) * inv_seg[a];
            for j in p..=(p + 1).min(k - 1) {
                let left = if j > 0 { secant(j - 1) } else { f64::INFINITY };
                let right = if j + 1 < k { secant(j) } else { f64::INFINITY };
                let dj = -state.tau[j] * FC_LIMIT * left.min(right).max(0.0);
                if dj != state.d[j] {
                    changed.push((k + j, dj - state.d[j], dj));
                }
            }
            prefix = Some((p, shift));
        } else if i < k {
            let step = (root_temp * value_width[i]).min(0.5) * u;
            let lo = if i + 1 < k { state.v[i + 1] } else { 0.0 };
            let hi = if i > 0 { state.v[i - 1] } else { v_max.max(state.v[0]) };
            let old = state.v[i];
            let new = (old + step).max(lo).min(hi);
            if new == old {
                continue;
            }
            state.v[i] = new;
            changed.push((i, new - old, new));
            for j in i.saturating_sub(1)..=(i + 1).min(k - 1) {
                let dj = -state.tau[j] * slope_bound(&state.v, inv_seg, j);
                if dj != state.d[j] {
                    changed.push((k + j, dj - state.d[j], dj));
                }
            }
            state.v[i] = old;
        } else {
            let j = i - k;
            if j == 0 && problem.flat_origin {
                continue;
            }
            let bound = slope_bound(&state.v, inv_seg, j);
            if bound == 0.0 {
                continue;
            }
            let step = (root_temp * slope_width[j] / bound).min(1.0) * u;
            new_tau = (state.tau[j] + step).clamp(0.0, 1.0);
            if new_tau == state.tau[j] {
                continue;
            }
            let dj = -new_tau * bound;
            changed.push((i, dj - state.d[j], dj));
        }
        for &(a, da, _) in &changed {
            dx[a] = da;
        }
        let mut delta = 0.0;
        for &(a, da, _) in &changed {
            let coupled: f64 = sparse.row(a).map(|(b, q)| q * dx[b]).sum();
            delta += da * (2.0 * grad[a] + coupled);
        }
        for &(a, _, _) in &changed {
            dx[a] = 0.0;
        }
        if let Some((p, shift)) = prefix {
            let column = &prefix_column[p * dim..(p + 1) * dim];
            let g: f64 = grad[..=p].iter().sum::<f64>() + changed.iter().map(|&(a, da, _)| da * column[a]).sum::<f64>();
            delta += shift * (2.0 * g + shift * prefix_curvature[p]);
        }
        if delta > 0.0 && rng.random::<f64>() >= (-delta / temp).exp() {
            continue;
        }
        if let Some((p, shift)) = prefix {
            let floor = if p + 1 < k { state.v[p + 1] } else { 0.0 };
            for (v, xa) in state.v[..=p].iter_mut().zip(&mut x[..=p]) {
                *v = (*v + shift).max(floor);
                *xa = *v;
            }
            for &(j, q) in &prefix_nonzeros[p] {
                grad[j] += q * shift;
            }
        }
        for &(a, da, value) in &changed {
            x[a] = value;
            for (b, q) in sparse.row(a) {
                grad[b] += q * da;
            }
            if a < k {
                state.v[a] = value;
            } else {
                state.d[a - k] = value;
            }
        }
        if (k..2 * k).contains(&i) {
            state.tau[i - k] = new_tau;
        }
        energy += delta;
        // Incremental updates drift; resynchronise now and then.
        if it % 4096 == 4095 {
            grad = quad.half_gradient(&x);
            energy = quad.energy(&x);
        }
        if energy < best_energy {
            best_energy = energy;
            best.clone_from(&state);
        }
    }
    best
}
