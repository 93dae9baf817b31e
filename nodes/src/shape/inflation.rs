//! A smooth inflation of a matte: the solution h of the Poisson equation -lap h = 1 over
//! the object pixels, h = 0 on the background (the five-point Laplacian with unit pixels),
//! and the surface z = sqrt(k h) over it.
//!
//! Why Poisson and not the distance to the contour: the distance transform has ridges along
//! the medial axis, so a dome built on it is creased there (a horizontal seam across an
//! ellipse, a tent with creases from the corners of a rounded rectangle) and its normals
//! show radial streaks. The Poisson solution is smooth inside the object, and it is exact
//! for the shapes it should be exact for:
//!
//! - a disc of radius R: h = (R^2 - r^2) / 4, so z = sqrt(4 h) is the hemisphere;
//! - an ellipse of semi-axes a >= b: h = (1 - x^2/a^2 - y^2/b^2) / (2 (1/a^2 + 1/b^2)), so
//!   z = sqrt(2 (1 + b^2/a^2) h) is the ellipsoid whose depth semi-axis is b (a prolate
//!   ellipsoid seen side on, the commonest elongated object);
//! - a long strip of half-width b: h = (b^2 - y^2) / 2, so z = sqrt(2 h) is the cylinder.
//!
//! So `k = 2 (1 + rho^2)`, with rho the minor-to-major axis ratio of the matte's second
//! moments (b / a for an ellipse), makes the object as deep as its outline is narrow,
//! exactly for every ellipse and close to it for other outlines.
//!
//! The equation is solved by conjugate gradients preconditioned with one multigrid V-cycle:
//! the matte is halved level by level down to a few hundred pixels (a coarse pixel is on the
//! object when most of its fine pixels are), red-black Gauss-Seidel sweeps remove the
//! high-frequency error on each level and the coarser levels the smooth error, so a few
//! iterations reach the tolerance at any size. Because the coarse mattes only approximate
//! the fine one near the outline, the V-cycle is not an exact symmetric operator; the
//! flexible (Polak-Ribiere) form of conjugate gradients tolerates that.

/// The version of the Poisson inflation of a matte and its normals: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
pub const VERSION: u32 = 1;

use bssrdf_api::Mask;

/// The coarsest level has at most about this many object pixels; it is solved by plain
/// conjugate gradients.
const COARSEST_PIXELS: usize = 400;
/// Relative residual (RMS residual against the unit right-hand side) at which the solve stops.
const TOLERANCE: f64 = 1e-7;
/// Gauss-Seidel sweeps before and after each coarse correction.
const SMOOTHING_SWEEPS: usize = 2;
/// Outer iterations allowed; a V-cycle gains about a digit each, so this is never reached
/// unless the matte is degenerate.
const MAX_ITERATIONS: usize = 100;

/// Marks the background in neighbour lists.
const NONE: u32 = u32::MAX;

/// The solution of -lap h = 1 on the matte's pixels (h = 0 off the object and outside the
/// image), in squared pixels, row-major; 0 off the object.
pub(crate) fn poisson(matte: &Mask) -> Vec<f64> {
    let levels = Level::hierarchy(&matte.data, matte.width, matte.height);
    let fine = &levels[0];
    let mut out = vec![0.0; matte.width * matte.height];
    if fine.obj.is_empty() {
        return out;
    }
    let rhs = vec![1.0; fine.len()];
    let (h, _) = preconditioned_cg(&levels, &rhs);
    for (k, &p) in fine.obj.iter().enumerate() {
        out[p as usize] = h[k];
    }
    out
}

/// One grid of the hierarchy: its object pixels and their four neighbours.
struct Level {
    w: usize,
    h: usize,
    /// Row-major pixel index of each object pixel, in row-major order.
    obj: Vec<u32>,
    /// Per object pixel: left, right, up, down neighbour in `obj` order, or [`NONE`].
    neighbours: Vec<[u32; 4]>,
    /// Per object pixel: whether (row + column) is even (the red set of Gauss-Seidel).
    red: Vec<bool>,
}

impl Level {
    fn new(mask: &[bool], w: usize, h: usize) -> Level {
        let obj: Vec<u32> = (0..w * h).filter(|&p| mask[p]).map(|p| p as u32).collect();
        let mut index = vec![NONE; w * h];
        for (k, &p) in obj.iter().enumerate() {
            index[p as usize] = k as u32;
        }
        let neighbours = obj
            .iter()
            .map(|&p| {
                let p = p as usize;
                let (r, c) = (p / w, p % w);
                [
                    if c > 0 { index[p - 1] } else { NONE },
                    if c + 1 < w { index[p + 1] } else { NONE },
                    if r > 0 { index[p - w] } else { NONE },
                    if r + 1 < h { index[p + w] } else { NONE },
                ]
            })
            .collect();
        let red = obj.iter().map(|&p| (p as usize / w + p as usize % w).is_multiple_of(2)).collect();
        Level { w, h, obj, neighbours, red }
    }

    /// The matte and its halvings, finest first, down to [`COARSEST_PIXELS`].
    fn hierarchy(mask: &[bool], w: usize, h: usize) -> Vec<Level> {
        let mut levels = vec![Level::new(mask, w, h)];
        let mut mask = mask.to_vec();
        let (mut w, mut h) = (w, h);
        while levels.last().is_some_and(|l| l.len() > COARSEST_PIXELS) && w >= 8 && h >= 8 {
            let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
            let coarse: Vec<bool> = (0..cw * ch)
                .map(|p| {
                    let (r, c) = (p / cw, p % cw);
                    let on = [(0, 0), (0, 1), (1, 0), (1, 1)]
                        .iter()
                        .filter(|(dr, dc)| {
                            let (rr, cc) = (2 * r + dr, 2 * c + dc);
                            rr < h && cc < w && mask[rr * w + cc]
                        })
                        .count();
                    on >= 2
                })
                .collect();
            if !coarse.iter().any(|&m| m) {
                break;
            }
            levels.push(Level::new(&coarse, cw, ch));
            (mask, w, h) = (coarse, cw, ch);
        }
        levels
    }

    fn len(&self) -> usize {
        self.obj.len()
    }

    /// out = L v, the five-point operator 4 v - sum of the neighbours (background 0).
    fn apply(&self, v: &[f64], out: &mut [f64]) {
        for (k, nb) in self.neighbours.iter().enumerate() {
            let mut s = 4.0 * v[k];
            for &j in nb {
                if j != NONE {
                    s -= v[j as usize];
                }
            }
            out[k] = s;
        }
    }

    /// One Gauss-Seidel pass over the red (`red` true) or the black pixels.
    fn relax(&self, b: &[f64], x: &mut [f64], red: bool) {
        for (k, nb) in self.neighbours.iter().enumerate() {
            if self.red[k] != red {
                continue;
            }
            let mut s = b[k];
            for &j in nb {
                if j != NONE {
                    s += x[j as usize];
                }
            }
            x[k] = 0.25 * s;
        }
    }

    /// The coarse right-hand side of a fine residual: the sum over each coarse pixel's four
    /// fine pixels, since a coarse pixel is twice as wide and the operator scales with the
    /// square of the pixel size (4 times the mean).
    fn restrict(&self, fine: &Level, r: &[f64]) -> Vec<f64> {
        let mut index = vec![NONE; self.w * self.h];
        for (k, &p) in self.obj.iter().enumerate() {
            index[p as usize] = k as u32;
        }
        let mut out = vec![0.0; self.len()];
        for (k, &p) in fine.obj.iter().enumerate() {
            let p = p as usize;
            let (row, col) = (p / fine.w, p % fine.w);
            let q = index[(row / 2) * self.w + col / 2];
            if q != NONE {
                out[q as usize] += r[k];
            }
        }
        out
    }

    /// Bilinear interpolation of a coarse correction onto the fine object pixels (coarse
    /// background holds 0, the boundary value), added to `x`.
    fn prolong_add(&self, fine: &Level, e: &[f64], x: &mut [f64]) {
        let mut grid = vec![0.0; self.w * self.h];
        for (k, &p) in self.obj.iter().enumerate() {
            grid[p as usize] = e[k];
        }
        let at = |r: isize, c: isize| -> f64 {
            if r >= 0 && c >= 0 && (r as usize) < self.h && (c as usize) < self.w {
                grid[r as usize * self.w + c as usize]
            } else {
                0.0
            }
        };
        for (k, &p) in fine.obj.iter().enumerate() {
            let p = p as usize;
            let (r, c) = (p / fine.w, p % fine.w);
            // Fine pixel centre in coarse pixel coordinates (coarse centres at integers).
            let (y, xc) = ((r as f64 + 0.5) / 2.0 - 0.5, (c as f64 + 0.5) / 2.0 - 0.5);
            let (r0, c0) = (y.floor(), xc.floor());
            let (fy, fx) = (y - r0, xc - c0);
            let (r0, c0) = (r0 as isize, c0 as isize);
            x[k] += (1.0 - fy) * ((1.0 - fx) * at(r0, c0) + fx * at(r0, c0 + 1))
                + fy * ((1.0 - fx) * at(r0 + 1, c0) + fx * at(r0 + 1, c0 + 1));
        }
    }
}

/// One V-cycle from zero for L x = b on `levels[0]`: an approximate inverse of L.
fn v_cycle(levels: &[Level], b: &[f64]) -> Vec<f64> {
    let level = &levels[0];
    if levels.len() == 1 {
        return plain_cg(level, b);
    }
    let mut x = vec![0.0; level.len()];
    for _ in 0..SMOOTHING_SWEEPS {
        level.relax(b, &mut x, true);
        level.relax(b, &mut x, false);
    }
    let mut lx = vec![0.0; level.len()];
    level.apply(&x, &mut lx);
    let r: Vec<f64> = b.iter().zip(&lx).map(|(b, l)| b - l).collect();
    let coarse = &levels[1];
    let e = v_cycle(&levels[1..], &coarse.restrict(level, &r));
    coarse.prolong_add(level, &e, &mut x);
    // The reverse order keeps the cycle close to symmetric.
    for _ in 0..SMOOTHING_SWEEPS {
        level.relax(b, &mut x, false);
        level.relax(b, &mut x, true);
    }
    x
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(a, b)| a * b).sum()
}

/// Flexible conjugate gradients for L h = b on the finest level, each residual
/// preconditioned by a V-cycle; returns the solution and the iterations taken.
fn preconditioned_cg(levels: &[Level], b: &[f64]) -> (Vec<f64>, usize) {
    let level = &levels[0];
    let n = level.len();
    let target = TOLERANCE * TOLERANCE * dot(b, b);
    let mut x = vec![0.0; n];
    let mut r = b.to_vec();
    let mut z = v_cycle(levels, &r);
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let mut q = vec![0.0; n];
    let mut iterations = 0;
    while iterations < MAX_ITERATIONS && dot(&r, &r) > target {
        iterations += 1;
        level.apply(&p, &mut q);
        let pq = dot(&p, &q);
        if pq <= 0.0 || rz <= 0.0 {
            break;
        }
        let alpha = rz / pq;
        for k in 0..n {
            x[k] += alpha * p[k];
            r[k] -= alpha * q[k];
        }
        let z_next = v_cycle(levels, &r);
        let rz_next = dot(&r, &z_next);
        let beta = ((rz_next - dot(&r, &z)) / rz).max(0.0);
        rz = rz_next;
        z = z_next;
        for k in 0..n {
            p[k] = z[k] + beta * p[k];
        }
    }
    (x, iterations)
}

/// Plain conjugate gradients for L x = b from zero, for the coarsest level.
fn plain_cg(level: &Level, b: &[f64]) -> Vec<f64> {
    let n = level.len();
    let mut x = vec![0.0; n];
    let mut r = b.to_vec();
    let mut p = r.clone();
    let mut rr = dot(&r, &r);
    let target = 1e-24 * rr;
    let mut q = vec![0.0; n];
    for _ in 0..4 * n + 10 {
        if rr <= target {
            break;
        }
        level.apply(&p, &mut q);
        let pq = dot(&p, &q);
        if pq <= 0.0 {
            break;
        }
        let alpha = rr / pq;
        for k in 0..n {
            x[k] += alpha * p[k];
            r[k] -= alpha * q[k];
        }
        let next = dot(&r, &r);
        let beta = next / rr;
        rr = next;
        for k in 0..n {
            p[k] = r[k] + beta * p[k];
        }
    }
    x
}

/// The minor-to-major axis ratio of the matte's second moments, in (0, 1]: b / a for an
/// ellipse of semi-axes a >= b.
pub(crate) fn aspect_ratio(matte: &Mask) -> f64 {
    let (mut n, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for p in (0..matte.len()).filter(|&p| matte.data[p]) {
        let [x, y] = matte.pixel_center(p, 1.0);
        n += 1.0;
        sx += x;
        sy += y;
    }
    if n == 0.0 {
        return 1.0;
    }
    let (mx, my) = (sx / n, sy / n);
    let (mut xx, mut yy, mut xy) = (0.0, 0.0, 0.0);
    for p in (0..matte.len()).filter(|&p| matte.data[p]) {
        let [x, y] = matte.pixel_center(p, 1.0);
        xx += (x - mx) * (x - mx);
        yy += (y - my) * (y - my);
        xy += (x - mx) * (y - my);
    }
    // A pixel is a unit square, not a point: its own variance is 1/12 along each axis.
    let (xx, yy, xy) = (xx / n + 1.0 / 12.0, yy / n + 1.0 / 12.0, xy / n);
    let mean = 0.5 * (xx + yy);
    let spread = (0.25 * (xx - yy).powi(2) + xy * xy).sqrt();
    let (major, minor) = (mean + spread, (mean - spread).max(0.0));
    if major > 0.0 {
        (minor / major).sqrt().clamp(1e-3, 1.0)
    } else {
        1.0
    }
}

/// The depth factor k of z = sqrt(k h) that makes an ellipse of this axis ratio the
/// ellipsoid as deep as its minor axis (see the module doc).
pub(crate) fn depth_factor(aspect: f64) -> f64 {
    2.0 * (1.0 + aspect * aspect)
}

/// The matte's smooth inflation h, solved once, whose normals (from central differences of
/// h, 0 on the background) can be read for several swellings: the light detection's shapes.
/// Swelling 1 is z = sqrt(k h), k from [`depth_factor`] of the matte's aspect.
pub(crate) struct Silhouette<'a> {
    matte: &'a Mask,
    field: Vec<f64>,
    gradient: Vec<[f64; 2]>,
    /// z = sqrt(k h) is the ellipsoid as deep as the outline is narrow.
    k: f64,
}

impl<'a> Silhouette<'a> {
    pub(crate) fn new(matte: &'a Mask) -> Self {
        let field = poisson(matte);
        let gradient = super::gradient(&field, matte, 1.0, true);
        Silhouette { matte, field, gradient, k: depth_factor(aspect_ratio(matte)) }
    }

    /// Unit normals of the inflation swollen by `swell` as `depth_layers`' `inflation` does:
    /// z = Z (h / h_max)^(1 / (2 swell)), Z the depth of z = sqrt(k h) at its deepest, so 1
    /// is the ellipsoid (z = sqrt(k h) exactly), more a flatter top with steeper sides (a
    /// soap bar), less a cone. `None` off the object.
    pub(crate) fn normals(&self, swell: f64) -> Vec<Option<[f64; 3]>> {
        let h_max = self.field.iter().cloned().fold(0.0, f64::max).max(1e-300);
        let depth = (self.k * h_max).sqrt();
        let a = 1.0 / (2.0 * swell);
        self.gradient
            .iter()
            .enumerate()
            .map(|(i, g)| {
                // z = Z t^a with t = h / h_max: grad z = Z a t^(a - 1) grad h / h_max.
                let t = (self.field[i] / h_max).max(1e-300);
                let scale = depth * a * t.powf(a - 1.0) / h_max;
                self.matte.data[i].then(|| super::normal_of_gradient(g.map(|d| scale * d)))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ellipse(w: usize, h: usize, a: f64, b: f64, turn_deg: f64) -> Mask {
        let mut m = Mask::filled(w, h, false);
        let (c, s) = (turn_deg.to_radians().cos(), turn_deg.to_radians().sin());
        for p in 0..w * h {
            let [x, y] = m.pixel_center(p, 1.0);
            let (u, v) = (c * x + s * y, -s * x + c * y);
            m.data[p] = (u / a).powi(2) + (v / b).powi(2) < 1.0;
        }
        m
    }

    #[test]
    fn a_disc_inflates_to_the_hemisphere() {
        let m = ellipse(121, 121, 50.0, 50.0, 0.0);
        let h = poisson(&m);
        let k = depth_factor(aspect_ratio(&m));
        assert!((k - 4.0).abs() < 0.01, "{k}");
        let (mut worst, mut sum, mut n) = (0f64, 0.0, 0.0);
        for p in (0..m.len()).filter(|&p| m.data[p]) {
            let [x, y] = m.pixel_center(p, 1.0);
            // The discrete boundary lies at the first background centres, about half a
            // pixel beyond the silhouette.
            let truth = (50.5f64.powi(2) - x * x - y * y).max(0.0).sqrt();
            let err = ((k * h[p]).sqrt() - truth).abs();
            sum += err * err;
            n += 1.0;
            // At the rim z rises like a square root, so the staircase outline (0.5 to 1 pixel
            // beyond the last centre) moves it most.
            if truth > 15.0 {
                worst = worst.max(err);
            }
        }
        let rms = (sum / n).sqrt();
        println!("disc: depth error {rms:.3} px RMS, worst {worst:.3} px away from the rim, of 50");
        assert!(rms < 0.5 && worst < 1.5, "{rms} {worst}");
    }

    #[test]
    fn a_turned_ellipse_inflates_to_the_ellipsoid_as_deep_as_it_is_narrow() {
        let (a, b) = (70.0, 35.0);
        let m = ellipse(200, 200, a, b, 30.0);
        let rho = aspect_ratio(&m);
        assert!((rho - 0.5).abs() < 0.01, "{rho}");
        let h = poisson(&m);
        let top = h.iter().cloned().fold(0.0, f64::max);
        let depth = (depth_factor(rho) * top).sqrt();
        println!("ellipse {a} x {b}: aspect {rho:.4}, depth {depth:.2} px");
        assert!((depth - b).abs() < 1.0, "{depth}");
        // Smooth: no ridge along the major axis, so the second differences across it stay
        // those of the ellipsoid (a distance-transform dome has a kink there).
        let (w, c) = (200usize, 100usize);
        let z = |r: usize| (depth_factor(rho) * h[r * w + c]).sqrt();
        let kink = (z(99) - 2.0 * z(100) + z(101)).abs();
        let curve = (z(89) - 2.0 * z(90) + z(91)).abs();
        assert!(kink < 3.0 * curve + 0.05, "{kink} {curve}");
    }

    #[test]
    fn the_solve_takes_a_few_iterations_at_any_size_and_meets_its_residual() {
        for (w, a, b) in [(64, 25.0, 18.0), (240, 100.0, 60.0), (700, 330.0, 140.0)] {
            let m = ellipse(w, w, a, b, 20.0);
            let levels = Level::hierarchy(&m.data, w, w);
            let (h, iterations) = preconditioned_cg(&levels, &vec![1.0; levels[0].len()]);
            let mut lh = vec![0.0; h.len()];
            levels[0].apply(&h, &mut lh);
            let rms = (lh.iter().map(|v| (v - 1.0).powi(2)).sum::<f64>() / h.len() as f64).sqrt();
            println!("{w} px: {} levels, {iterations} iterations, residual {rms:.1e}", levels.len());
            assert!(iterations <= 20 && rms <= TOLERANCE, "{iterations} {rms}");
        }
    }

    #[test]
    fn a_strip_inflates_to_the_cylinder_and_a_big_matte_converges() {
        let (w, hgt) = (900, 61);
        let mut m = Mask::filled(w, hgt, false);
        for r in 1..hgt - 1 {
            for c in 1..w - 1 {
                m.data[r * w + c] = true;
            }
        }
        let h = poisson(&m);
        // Far from the ends, h = (b^2 - y^2) / 2 with b = 30 (the background rows are the
        // boundary): check the residual of the discrete equation and the cylinder.
        let c = w / 2;
        for r in 1..hgt - 1 {
            let y = r as f64 - 30.0;
            let truth = (900.0 - y * y) / 2.0;
            assert!((h[r * w + c] - truth).abs() < 1e-3 * 450.0, "row {r}: {} vs {truth}", h[r * w + c]);
        }
    }
}
