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
//! The equation is solved by cascadic conjugate gradients: the matte is halved down to a
//! few thousand pixels, solved there, and each finer level starts from the coarser
//! solution (h grows with the square of the scale), so the fine levels only remove the
//! high-frequency error, which conjugate gradients do in few iterations.

use bssrdf_api::Mask;

/// The coarsest level has at most about this many object pixels.
const COARSEST_PIXELS: usize = 4096;
/// Relative residual at which each level stops.
const TOLERANCE: f64 = 1e-7;

/// The solution of -lap h = 1 on the matte's pixels (h = 0 off the object and outside the
/// image), in squared pixels, row-major; 0 off the object.
pub(crate) fn poisson(matte: &Mask) -> Vec<f64> {
    solve_level(&matte.data, matte.width, matte.height)
}

fn solve_level(mask: &[bool], w: usize, h: usize) -> Vec<f64> {
    let count = mask.iter().filter(|&&m| m).count();
    let start = if count > COARSEST_PIXELS && w >= 8 && h >= 8 {
        let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
        // A coarse pixel is on the object when most of its fine pixels are.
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
        let hc = solve_level(&coarse, cw, ch);
        prolong(&hc, &coarse, cw, ch, mask, w, h)
    } else {
        vec![0.0; w * h]
    };
    conjugate_gradients(mask, w, h, start)
}

/// Bilinear interpolation of a coarse solution onto the fine grid, times 4 (h scales with
/// the square of length), over the fine object pixels.
fn prolong(hc: &[f64], coarse: &[bool], cw: usize, ch: usize, mask: &[bool], w: usize, h: usize) -> Vec<f64> {
    let at = |r: isize, c: isize| -> Option<f64> {
        (r >= 0 && c >= 0 && (r as usize) < ch && (c as usize) < cw && coarse[r as usize * cw + c as usize])
            .then(|| hc[r as usize * cw + c as usize])
    };
    (0..w * h)
        .map(|p| {
            if !mask[p] {
                return 0.0;
            }
            let (r, c) = (p / w, p % w);
            // Fine pixel centre in coarse pixel coordinates (coarse centres at integers).
            let (y, x) = ((r as f64 + 0.5) / 2.0 - 0.5, (c as f64 + 0.5) / 2.0 - 0.5);
            let (r0, c0) = (y.floor(), x.floor());
            let (fy, fx) = (y - r0, x - c0);
            let (mut s, mut wsum) = (0.0, 0.0);
            for (dr, wr) in [(0, 1.0 - fy), (1, fy)] {
                for (dc, wc) in [(0, 1.0 - fx), (1, fx)] {
                    // Off-object coarse pixels hold h = 0, the boundary value.
                    let v = at(r0 as isize + dr, c0 as isize + dc).unwrap_or(0.0);
                    s += wr * wc * v;
                    wsum += wr * wc;
                }
            }
            4.0 * s / wsum
        })
        .collect()
}

/// Conjugate gradients on the five-point Laplacian over the object pixels from `x`.
fn conjugate_gradients(mask: &[bool], w: usize, h: usize, mut x: Vec<f64>) -> Vec<f64> {
    let obj: Vec<usize> = (0..w * h).filter(|&p| mask[p]).collect();
    if obj.is_empty() {
        return x;
    }
    // Neighbour indices into `obj` order, usize::MAX for the background (h = 0).
    let mut index = vec![usize::MAX; w * h];
    for (k, &p) in obj.iter().enumerate() {
        index[p] = k;
    }
    let neighbours: Vec<[usize; 4]> = obj
        .iter()
        .map(|&p| {
            let (r, c) = (p / w, p % w);
            [
                if c > 0 { index[p - 1] } else { usize::MAX },
                if c + 1 < w { index[p + 1] } else { usize::MAX },
                if r > 0 { index[p - w] } else { usize::MAX },
                if r + 1 < h { index[p + w] } else { usize::MAX },
            ]
        })
        .collect();
    let apply = |v: &[f64], out: &mut [f64]| {
        for (k, nb) in neighbours.iter().enumerate() {
            let mut s = 4.0 * v[k];
            for &j in nb {
                if j != usize::MAX {
                    s -= v[j];
                }
            }
            out[k] = s;
        }
    };
    let n = obj.len();
    let mut u: Vec<f64> = obj.iter().map(|&p| x[p]).collect();
    let mut ax = vec![0.0; n];
    apply(&u, &mut ax);
    let mut res: Vec<f64> = ax.iter().map(|a| 1.0 - a).collect();
    let mut dir = res.clone();
    let mut rr: f64 = res.iter().map(|v| v * v).sum();
    let target = TOLERANCE * TOLERANCE * n as f64;
    let mut ad = vec![0.0; n];
    // Conjugate gradients converge in at most n steps in exact arithmetic; a few times the
    // object's diameter is plenty from a cascadic start.
    let max_iterations = 20 * (w + h) + 100;
    for _ in 0..max_iterations {
        if rr <= target {
            break;
        }
        apply(&dir, &mut ad);
        let dad: f64 = dir.iter().zip(&ad).map(|(a, b)| a * b).sum();
        if dad <= 0.0 {
            break;
        }
        let alpha = rr / dad;
        for k in 0..n {
            u[k] += alpha * dir[k];
            res[k] -= alpha * ad[k];
        }
        let next: f64 = res.iter().map(|v| v * v).sum();
        let beta = next / rr;
        rr = next;
        for k in 0..n {
            dir[k] = res[k] + beta * dir[k];
        }
    }
    for (k, &p) in obj.iter().enumerate() {
        x[p] = u[k];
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

/// Unit normals of the silhouette's inflation z = sqrt(k h) (k from [`depth_factor`] of
/// the matte's aspect), from central differences of the smooth h (0 on the background):
/// `None` off the object.
pub(crate) fn silhouette_normals(matte: &Mask) -> Vec<Option<[f64; 3]>> {
    let field = poisson(matte);
    let k = depth_factor(aspect_ratio(matte));
    super::gradient(&field, matte, 1.0, true)
        .into_iter()
        .enumerate()
        .map(|(i, g)| {
            // z = sqrt(k h): grad z = k grad h / (2 z).
            let z = (k * field[i]).max(1e-300).sqrt();
            matte.data[i].then(|| super::normal_of_gradient(g.map(|d| k * d / (2.0 * z))))
        })
        .collect()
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
