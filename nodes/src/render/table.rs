//! The profile table of `render`: Rd tabulated per channel as a [`ProfileTable`], which the
//! all-pairs sum and the far field's near pixels read alike.
//!
//! One cubic in u = r^2 per bin of a [`Binner`] with 32 bins per octave of u. A dipole is
//! an analytic function of u (r enters through sqrt(r^2 + z^2)), so the cubics reproduce it
//! to about 1e-7 relative; the test below proves 1e-6 for every measured material. Profiles
//! with breaks (basis cells, a curve's knots on a uniform grid, the end of the support) get
//! the break positions as bin edges, so each cubic only sees a smooth piece; a raw
//! piecewise-constant profile renders to exactly A w of its assembly, as both use the same
//! bins.

use bssrdf_api::ChannelProfile;

use crate::assemble::system::basis_grid;
use crate::pairs::{Binner, ProfileTable, TableRow};

/// Quantum 0 of the table is u < 2^-12 px^2 (r < 1/64 pixel, where only a pixel's own pair
/// and back points at the silhouette fall); then 2^5 bins per octave of u.
pub const TABLE_MIN_EXP: i32 = -12;
pub const TABLE_BITS: u32 = 5;

/// Breaks of a channel's profile as a coarse grid (scale per pixel, cap, cut in px^2), if
/// they lie on one.
fn channel_grid(ch: &ChannelProfile, ps: f64) -> Option<(f64, usize, f64)> {
    if let Some(curve) = &ch.smooth {
        let k = &curve.knots;
        let n = k.len();
        if n < 2 {
            return (n == 1 && k[0] > 0.0).then(|| (ps / k[0], 1, f64::INFINITY));
        }
        let d = (k[n - 1] - k[0]) / (n - 1) as f64;
        let tol = 1e-9 * k[n - 1].abs().max(d);
        let uniform = d > 0.0 && k.iter().enumerate().all(|(i, &x)| (x - (k[0] + i as f64 * d)).abs() <= tol);
        let first = k[0] / d;
        let cells = (k[n - 1] / d).round();
        if uniform && first >= -1e-9 && (first - first.round()).abs() <= 1e-6 && cells <= MAX_GRID_CELLS as f64 {
            return Some((ps / d, cells as usize, f64::INFINITY));
        }
        return None;
    }
    if ch.dipole.is_some() {
        return None;
    }
    // A grid too fine to tabulate is left to the cubics, which then straddle its breaks.
    ch.raw.as_ref().map(|(basis, _)| basis_grid(basis, ps)).filter(|g| g.1 <= MAX_GRID_CELLS)
}

/// Upper bound on the cells of a profile's break grid, to bound the table.
const MAX_GRID_CELLS: usize = 4096;

/// Chebyshev nodes on [a, b].
fn nodes(a: f64, b: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| 0.5 * (a + b) + 0.5 * (b - a) * ((2 * k + 1) as f64 * std::f64::consts::PI / (2 * n) as f64).cos())
        .collect()
}

/// Coefficients in t of the polynomial of degree n-1 through (t_k, f_k): Newton's divided
/// differences, then expansion into monomials.
fn interpolate(t: &[f64], f: &[f64]) -> [f64; 4] {
    let n = t.len();
    let mut dd = f.to_vec();
    for j in 1..n {
        for i in (j..n).rev() {
            dd[i] = (dd[i] - dd[i - 1]) / (t[i] - t[i - j]);
        }
    }
    // Horner on the Newton form, in monomial coefficients.
    let mut c = [0f64; 4];
    c[0] = dd[n - 1];
    for i in (0..n - 1).rev() {
        // c <- c * (x - t_i) + dd_i
        let mut next = [0f64; 4];
        for k in 0..4 {
            if k + 1 < 4 {
                next[k + 1] += c[k];
            }
            next[k] -= c[k] * t[i];
        }
        next[0] += dd[i];
        c = next;
    }
    c
}

/// A uniform grid in r for channels rendered as dipoles, so that no bin spans more than
/// 0.08 / sigma_tr: the exponential tail then varies little across one cubic.
fn dipole_grid(channels: &[ChannelProfile], ps: f64, max_u: f64) -> Option<(f64, usize, f64)> {
    let sigma_tr = channels
        .iter()
        .filter(|c| c.smooth.is_none())
        .filter_map(|c| c.dipole.map(|d| d.sigma_tr()))
        .fold(0.0, f64::max);
    if sigma_tr * ps <= 0.0 {
        return None;
    }
    let r_max = max_u.sqrt().max(1.0);
    let step = (0.08 / (sigma_tr * ps)).max(r_max / MAX_GRID_CELLS as f64);
    Some((1.0 / step, (r_max / step).ceil() as usize, f64::INFINITY))
}

/// The range of r (pixel units) of coarse cell `c` of a grid, as f64 sees it: nodes placed
/// strictly inside evaluate a broken profile on the same side of each break as the f32
/// binning puts the pairs.
fn cell_range(scale: f32, cap: usize, cut: f32, c: usize) -> (f64, f64) {
    let scale = scale as f64;
    let cut_r = (cut as f64).sqrt();
    let floor_part = c.min(cap);
    let (mut lo, mut hi) = if scale > 0.0 {
        let lo = floor_part as f64 / scale;
        let hi = if floor_part < cap { (floor_part + 1) as f64 / scale } else { f64::INFINITY };
        (lo, hi)
    } else {
        (0.0, f64::INFINITY)
    };
    if c > cap {
        lo = lo.max(cut_r);
    } else {
        hi = hi.min(cut_r);
    }
    (lo, hi)
}

/// Tabulate three channel profiles (distances in the surface's unit) for a surface of pixel
/// size `ps` whose pair distances stay below sqrt(max_u) pixels.
pub(crate) fn profile_table(channels: &[ChannelProfile], ps: f64, max_u: f64) -> ProfileTable {
    let (scale, cap, cut) = channels
        .iter()
        .find_map(|c| channel_grid(c, ps))
        .or_else(|| dipole_grid(channels, ps, max_u))
        .unwrap_or((0.0, 0, f64::INFINITY));
    let binner = Binner::fine(TABLE_MIN_EXP, TABLE_BITS, max_u, scale, cap, cut);
    let info = binner.bin_info();
    let mut coef = vec![TableRow::default(); binner.bins()];
    for (row, bi) in coef.iter_mut().zip(&info) {
        let Some(bi) = bi else { continue };
        let (u0, u1) = binner.quantum_span(bi.quantum);
        let to_t = |u: f64| ((u - u0) / (u1 - u0)).clamp(0.0, 1.0);
        let ta = to_t(bi.r_lo * bi.r_lo);
        let tb = if bi.r_hi.is_finite() { to_t(bi.r_hi * bi.r_hi) } else { 1.0 };
        // Narrow slices of a quantum get a line: a cubic's coefficients in t would amplify
        // rounding by (1 / width)^3.
        let degree = if tb - ta >= 0.01 { 4 } else { 2 };
        let mut t = nodes(ta, tb.max(ta), degree);
        if bi.quantum == 0 {
            // A pixel's pair with itself sits at u = 0 exactly: make it a node, since a
            // profile with a slope at r = 0 is not smooth in u there.
            t[degree - 1] = 0.0;
        }
        let (lo, hi) = cell_range(scale as f32, cap, cut as f32, bi.coarse);
        let (lo, hi) = (lo * (1.0 + 1e-6), hi * (1.0 - 1e-6));
        for (c, ch) in channels.iter().enumerate().take(3) {
            let f: Vec<f64> = t.iter().map(|&t| ch.eval((u0 + t * (u1 - u0)).sqrt().max(lo).min(hi) * ps)).collect();
            let p = if tb > ta { interpolate(&t, &f) } else { [f[0], 0.0, 0.0, 0.0] };
            for (k, v) in p.iter().enumerate() {
                row.0[4 * k + c] = *v as f32;
            }
        }
    }
    ProfileTable::new(binner, coef)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::MATERIALS;
    use crate::render::render::{dipole_profile, raw_profile};
    use bssrdf_api::{Basis, BasisKind, HermiteCurve};

    /// Relative error of the table against the profile over u in [0, max_u].
    fn table_error(channels: &[ChannelProfile], ps: f64, max_u: f64) -> f64 {
        let table = profile_table(channels, ps, max_u);
        let mut worst = 0f64;
        // u = 0 (a pixel with itself), then from r = 1/64 pixel on: in between only back points
        // at the silhouette fall, and a profile with a slope at 0 is not smooth in u there.
        let mut u = 0f32;
        let mut step = 2f32.powi(TABLE_MIN_EXP);
        while (u as f64) <= max_u {
            let got = table.eval(u);
            for (c, ch) in channels.iter().enumerate() {
                let want = ch.eval((u as f64).sqrt() * ps);
                if want.abs() > 1e-30 {
                    worst = worst.max((got[c] as f64 - want).abs() / want.abs());
                }
            }
            u += step;
            step *= 1.013;
        }
        worst
    }

    #[test]
    fn dipole_table_is_accurate_to_1e6_for_every_material_and_scale() {
        for m in MATERIALS {
            for (ps, scale) in [(0.14, 1.0), (0.02, 1.0), (1.0 / 200.0, 1.0 / 28.0), (0.5, 3.0)] {
                let profile = dipole_profile(m.dipoles(1.3)).scaled(scale);
                let max_u = (40.0 * scale / ps).powi(2);
                let err = table_error(&profile.channels, ps, max_u);
                assert!(err < 1e-6, "{} at ps {ps}, scale {scale}: {err}", m.name);
            }
        }
    }

    #[test]
    fn profiles_with_breaks_are_tabulated_piece_by_piece() {
        let ps = 0.14;
        // A piecewise-constant expansion: the table holds each bin's value exactly.
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 20, radius: 9.0 };
        let w: Vec<f64> = (0..20).map(|h| 1.0 / (1.0 + h as f64)).collect();
        let raw = raw_profile(basis, [w.clone(), w.clone(), w]);
        let table = profile_table(&raw.channels, ps, (30.0f64 / ps).powi(2));
        for k in 0..5000 {
            let r = k as f64 * 0.002 + 1e-4;
            let u = (r / ps).powi(2) as f32;
            let want = raw.channels[0].eval((u as f64).sqrt() * ps);
            let got = table.eval(u)[0] as f64;
            assert!((got - want).abs() <= 1e-6 * want.abs().max(1e-3), "r {r}: {got} vs {want}");
        }
        // A monotone Hermite curve on uniform knots.
        let knots: Vec<f64> = (0..12).map(|k| k as f64 * 0.8).collect();
        let values: Vec<f64> = knots.iter().map(|r| (-r * 0.7f64).exp()).collect();
        let slopes: Vec<f64> = knots.iter().map(|r| -0.7 * (-r * 0.7f64).exp()).collect();
        let ch = ChannelProfile { smooth: Some(HermiteCurve { knots, values, slopes }), ..Default::default() };
        let err = table_error(&[ch.clone(), ch.clone(), ch], ps, (12.0f64 / ps).powi(2));
        assert!(err < 1e-5, "hermite curve: {err}");
    }
}
