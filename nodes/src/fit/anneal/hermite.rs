//! The Hermite curve of `anneal_hermite`: where its knots go, and its basis at a point.

use crate::fit::anneal_hermite::Measure;

/// Knots inside the first cell when there are no more knots than cell edges.
const INNER_KNOTS: usize = 1;

/// Knot positions on [0, 1] for `knots` knots over a basis of `count` functions, whose cells
/// (bins) are b = 1 / count wide.
///
/// Radial: knots sit on cell edges, so that no segment ties a cell's average to its
/// neighbour's. The first cell's average is all the data says about distances below b, and a
/// profile whose mean free path is shorter than b rises steeply towards 0 inside it; a knot at
/// b/2 lets the curve do that, and knots beyond one per edge go to b/4, b/8, ... (one per
/// octave). More than one is not the default because the data would not constrain the
/// sub-cell peak they allow, and the image sees its tip through the pixel at distance 0. With
/// fewer knots than edges, the outer knots are spread evenly over the edges.
pub(in crate::fit) fn knot_positions(measure: Measure, knots: usize, count: usize) -> Vec<f64> {
    if measure == Measure::Uniform || knots < 3 {
        return (0..knots).map(|k| k as f64 / (knots - 1) as f64).collect();
    }
    let m = count.max(1);
    let b = 1.0 / m as f64;
    let inner = if knots - 1 > m { knots - 1 - m } else { INNER_KNOTS.min(knots - 3) };
    let outer = knots - 1 - inner;
    let mut t = Vec::with_capacity(knots);
    t.push(0.0);
    t.extend((1..=inner).rev().map(|j| b * 0.5f64.powi(j as i32)));
    if outer == 1 {
        t.push(1.0);
    } else {
        // Spacing >= one cell, so rounding to edges keeps them distinct.
        let step = (m - 1) as f64 / (outer - 1) as f64;
        t.extend((0..outer).map(|j| (1.0 + (j as f64 * step).round()) / m as f64));
    }
    debug_assert!(t.windows(2).all(|w| w[0] < w[1]) && t.len() == knots, "{t:?}");
    t
}

/// The Hermite basis at t in segment `seg` of `knots`: the 4 coefficient indices (v_k, v_k+1,
/// d_k, d_k+1 in a 2K vector) and the weights of the value and its first and second derivatives.
pub(super) fn hermite_stencil(t: f64, seg: usize, knots: &[f64]) -> ([usize; 4], [f64; 4], [f64; 4], [f64; 4]) {
    let k = knots.len();
    let h = knots[seg + 1] - knots[seg];
    let u = (t - knots[seg]) / h;
    let (u2, u3) = (u * u, u * u * u);
    let idx = [seg, seg + 1, k + seg, k + seg + 1];
    let value = [2.0 * u3 - 3.0 * u2 + 1.0, -2.0 * u3 + 3.0 * u2, h * (u3 - 2.0 * u2 + u), h * (u3 - u2)];
    let first = [(6.0 * u2 - 6.0 * u) / h, (-6.0 * u2 + 6.0 * u) / h, 3.0 * u2 - 4.0 * u + 1.0, 3.0 * u2 - 2.0 * u];
    let second = [(12.0 * u - 6.0) / (h * h), (6.0 - 12.0 * u) / (h * h), (6.0 * u - 4.0) / h, (6.0 * u - 2.0) / h];
    (idx, value, first, second)
}
