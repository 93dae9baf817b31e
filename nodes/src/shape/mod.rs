//! Node kinds of the `shape` stage: depth and normals of the object from a single image
//! (Section 4, "Estimating shape"), as interchangeable kinds with the same ports
//! (`image` optional, `matte` required, `surface` out), so one can be swapped for another.
//!
//! - [`depth_layers`]: the paper's estimator, base and detail layers of the luminance by a
//!   bilateral filter, the base a smooth inflation of the silhouette ([`inflation`], which
//!   `detect_lights` shares for its normals).
//! - [`silhouette_depth`]: a dome from the distance to the contour alone, a baseline that
//!   ignores shading.
//! - [`depth_from_file`]: a known depth map, for controlled comparisons.
//!
//! Shared here: the checks of the inputs, the distance to the contour, the dome profile and
//! normals from a depth map. [`bilateral`] holds the fast bilateral filter. Every kind keeps
//! the paper's geometry conventions: an orthographic view, contour pixels on z = 0 (for the
//! estimators), and a back surface that mirrors the front through z = 0.

/// The version of the shared depth and normal helpers (gradients, normals from depth): composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
pub const VERSION: u32 = 1;

use bssrdf_api::{Grid, Image, Mask, NodeError, NormalMap, Params, Registry, ScalarMap};

pub mod bilateral;
pub mod depth_from_file;
pub mod depth_layers;
pub(crate) mod inflation;
pub mod silhouette_depth;

pub fn register(registry: &mut Registry) {
    registry.register(depth_layers::DepthLayers);
    registry.register(silhouette_depth::SilhouetteDepth);
    registry.register(depth_from_file::DepthFromFile);
}

/// Decode parameters outside a run, with the same message as [`bssrdf_api::RunContext::params`].
pub(crate) fn decode<T: serde::de::DeserializeOwned>(params: &Params) -> Result<T, NodeError> {
    params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))
}

/// An error unless `value` is finite and within `[lo, hi]`.
pub(crate) fn in_range(name: &str, value: f64, lo: f64, hi: f64) -> Result<(), NodeError> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(NodeError::param(name, format!("must be between {lo} and {hi}, got {value}")))
    }
}

/// An error unless `value` is finite and in `(0, hi]`.
pub(crate) fn positive_up_to(name: &str, value: f64, hi: f64) -> Result<(), NodeError> {
    if value.is_finite() && value > 0.0 && value <= hi {
        Ok(())
    } else {
        Err(NodeError::param(name, format!("must be > 0 and at most {hi}, got {value}")))
    }
}

/// Check the matte: consistent storage, at least one object pixel. Returns the object's
/// width in pixels (the larger side of its bounding box), the paper's unit of distance.
pub(crate) fn check_matte(matte: &Mask) -> Result<usize, NodeError> {
    if matte.data.len() != matte.width * matte.height {
        return Err(NodeError::input("matte", "mask data does not match its size"));
    }
    let width = crate::pairs::mask_width_px(matte);
    if width == 0 {
        return Err(NodeError::input(
            "matte",
            "the matte is empty: no object pixel to estimate a shape for; check the matte's channel and threshold",
        ));
    }
    Ok(width)
}

/// Check an image against its matte: same size, finite radiance on every object pixel
/// (pixels off the object are never read, so they may hold anything).
pub(crate) fn check_image(image: &Image, matte: &Mask) -> Result<(), NodeError> {
    if image.data.len() != image.width * image.height {
        return Err(NodeError::input("image", "image data does not match its size"));
    }
    if !image.same_size(matte) {
        return Err(NodeError::input(
            "image",
            format!(
                "the image is {}x{} but the matte is {}x{}; use the matte made for this image",
                image.width, image.height, matte.width, matte.height
            ),
        ));
    }
    let bad: Vec<usize> =
        (0..matte.len()).filter(|&p| matte.data[p] && !image.data[p].iter().all(|c| c.is_finite())).collect();
    if let Some(&p) = bad.first() {
        return Err(NodeError::input(
            "image",
            format!(
                "{} object pixel(s) are NaN or infinite, the first at (row {}, col {}); repair the image first",
                bad.len(),
                p / image.width,
                p % image.width
            ),
        ));
    }
    Ok(())
}

/// Object pixels with a 4-neighbour off the object or off the image: the contour O'.
pub(crate) fn contour(matte: &Mask) -> Vec<bool> {
    let (w, h) = (matte.width, matte.height);
    let on = |r: isize, c: isize| {
        r >= 0 && c >= 0 && (r as usize) < h && (c as usize) < w && matte.data[r as usize * w + c as usize]
    };
    (0..w * h)
        .map(|p| {
            let (r, c) = ((p / w) as isize, (p % w) as isize);
            matte.data[p] && !(on(r - 1, c) && on(r + 1, c) && on(r, c - 1) && on(r, c + 1))
        })
        .collect()
}

/// Exact squared Euclidean distance transform of one line (Felzenszwalb and Huttenlocher):
/// `f` holds 0 at seeds and a large value elsewhere, `out` the squared distance to the
/// nearest seed. `v` and `z` are scratch of lengths n and n + 1.
fn edt_line(f: &[f64], out: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    let s = |q: usize, p: usize| ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
    for q in 1..n {
        // z[0] is -infinity and s is finite, so k never underflows.
        let mut x = s(q, v[k]);
        while x <= z[k] {
            k -= 1;
            x = s(q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = x;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, o) in out.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let d = q as f64 - v[k] as f64;
        *o = d * d + f[v[k]];
    }
}

/// Distance in pixels from each object pixel's centre to the nearest contour pixel centre
/// (0 on the contour and off the object).
pub(crate) fn contour_distance(matte: &Mask) -> ScalarMap {
    let (w, h) = (matte.width, matte.height);
    let seeds = contour(matte);
    // Large but finite, so that the parabola intersections stay well defined.
    let far = ((w + h) as f64).powi(2) * 4.0 + 1.0;
    let mut sq: Vec<f64> = seeds.iter().map(|&s| if s { 0.0 } else { far }).collect();
    let n = w.max(h);
    let (mut f, mut out, mut v, mut z) = (vec![0.0; n], vec![0.0; n], vec![0usize; n], vec![0.0; n + 1]);
    for c in 0..w {
        for r in 0..h {
            f[r] = sq[r * w + c];
        }
        edt_line(&f[..h], &mut out[..h], &mut v, &mut z);
        for r in 0..h {
            sq[r * w + c] = out[r];
        }
    }
    for r in 0..h {
        f[..w].copy_from_slice(&sq[r * w..(r + 1) * w]);
        edt_line(&f[..w], &mut out[..w], &mut v, &mut z);
        sq[r * w..(r + 1) * w].copy_from_slice(&out[..w]);
    }
    let data = (0..w * h).map(|p| if matte.data[p] { sq[p].min(far).sqrt() as f32 } else { 0.0 }).collect();
    Grid::from_vec(w, h, data)
}

/// The circular profile of a dome over the distance `d` to the contour, with `radius` the
/// largest distance: sqrt(d (2R - d)) / R in [0, 1], so that the dome over a disc of radius
/// R is a hemisphere, its tangent vertical at the contour and horizontal at the top.
pub(crate) fn arc(d: f64, radius: f64) -> f64 {
    if radius <= 0.0 {
        return 0.0;
    }
    let t = (d / radius).clamp(0.0, 1.0);
    (t * (2.0 - t)).sqrt()
}

/// The gradient (d/dx, d/dy) of a field over the object pixels, y up, for pixels of side
/// `step`: central differences, one-sided where a neighbour is off the object, so the
/// background never enters. With `zero_outside`, background neighbours count as 0 instead
/// (a field with that boundary value there, as the Poisson inflation), so the differences
/// stay central everywhere. Zero off the object.
pub(crate) fn gradient(field: &[f64], matte: &Mask, step: f64, zero_outside: bool) -> Vec<[f64; 2]> {
    let (w, h) = (matte.width, matte.height);
    let value = |r: isize, c: isize| -> Option<f64> {
        if r < 0 || c < 0 || r as usize >= h || c as usize >= w {
            return zero_outside.then_some(0.0);
        }
        let i = r as usize * w + c as usize;
        if matte.data[i] {
            Some(field[i])
        } else {
            zero_outside.then_some(0.0)
        }
    };
    // The derivative along one axis from the neighbours before (`a`) and after (`b`).
    let slope = |a: Option<f64>, here: f64, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) => (b - a) / (2.0 * step),
        (Some(a), None) => (here - a) / step,
        (None, Some(b)) => (b - here) / step,
        (None, None) => 0.0,
    };
    (0..w * h)
        .map(|i| {
            if !matte.data[i] {
                return [0.0; 2];
            }
            let (r, c) = ((i / w) as isize, (i % w) as isize);
            let here = field[i];
            // Row 0 is the top: +y is the row above.
            [slope(value(r, c - 1), here, value(r, c + 1)), slope(value(r + 1, c), here, value(r - 1, c))]
        })
        .collect()
}

/// The unit normal of a surface z(x, y) with gradient `grad`: (-dz/dx, -dz/dy, 1), normalised.
pub(crate) fn normal_of_gradient(grad: [f64; 2]) -> [f64; 3] {
    let len = (grad[0] * grad[0] + grad[1] * grad[1] + 1.0).sqrt();
    [-grad[0] / len, -grad[1] / len, 1.0 / len]
}

/// Unit normals of a depth map over the matte, from central differences of z over the
/// pixel side `pixel_size` (in the depth's unit); one-sided where a neighbour is off the
/// object, so the background never enters. z >= 0 by construction: the camera sees the front.
pub(crate) fn normals_from_depth(depth: &ScalarMap, matte: &Mask, pixel_size: f64) -> NormalMap {
    let z: Vec<f64> = depth.data.iter().map(|&v| v as f64).collect();
    let data = gradient(&z, matte, pixel_size, false)
        .into_iter()
        .zip(&matte.data)
        .map(|(g, &on)| if on { normal_of_gradient(g).map(|v| v as f32) } else { [0.0; 3] })
        .collect();
    NormalMap(Grid::from_vec(matte.width, matte.height, data))
}

#[cfg(test)]
pub(crate) mod testing {
    //! Helpers of the shape tests: ground-truth captures and statistics over a matte.

    pub use crate::testing::{groundtruth, num, params, run, string};

    use std::path::PathBuf;

    use bssrdf_api::{Grid, Image, Mask, ScalarMap, Surface, Value};

    use crate::imageio::{self, MatteChannel};

    /// A ground-truth sphere capture: image, matte and true depth (mm), or `None` with a
    /// message when the shared folder is absent.
    pub fn capture(case: &str) -> Option<(Image, Mask, ScalarMap, PathBuf)> {
        let dir = groundtruth(case)?;
        let image = imageio::read_rgb(&dir.join("image.exr")).unwrap();
        let matte = imageio::read_mask(&dir.join("matte.png"), MatteChannel::Auto, 0.5).unwrap();
        let depth = imageio::read_single_channel_exr(&dir.join("depth.exr")).unwrap();
        Some((image, matte, depth, dir))
    }

    pub const SPHERES: [&str; 3] = ["apple-sphere-key", "marble-sphere-key", "skimmilk-sphere-key"];

    /// Pearson correlation of two maps over the matte.
    pub fn pearson(a: &ScalarMap, b: &ScalarMap, matte: &Mask) -> f64 {
        let idx: Vec<usize> = (0..matte.len()).filter(|&p| matte.data[p]).collect();
        let n = idx.len() as f64;
        let ma = idx.iter().map(|&p| a.data[p] as f64).sum::<f64>() / n;
        let mb = idx.iter().map(|&p| b.data[p] as f64).sum::<f64>() / n;
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for &p in &idx {
            let (x, y) = (a.data[p] as f64 - ma, b.data[p] as f64 - mb);
            sab += x * y;
            saa += x * x;
            sbb += y * y;
        }
        sab / (saa * sbb).sqrt()
    }

    /// A sphere of radius `radius` centred on the grid, in pixels of `ps`: matte, depth and
    /// normals, with the lambertian shading of a light from `light` (unit) as an image.
    pub fn sphere(n: usize, ps: f64, radius: f64, light: [f64; 3]) -> (Mask, ScalarMap, Grid<[f32; 3]>, Image) {
        let mut mask = Mask::filled(n, n, false);
        let mut depth = Grid::filled(n, n, 0f32);
        let mut normals = Grid::filled(n, n, [0f32; 3]);
        let mut image = Grid::filled(n, n, [0f32; 3]);
        for p in 0..n * n {
            let [x, y] = mask.pixel_center(p, ps);
            let s = radius * radius - x * x - y * y;
            if s > 0.0 {
                let z = s.sqrt();
                let nrm = [x / radius, y / radius, z / radius];
                mask.data[p] = true;
                depth.data[p] = z as f32;
                normals.data[p] = nrm.map(|v| v as f32);
                let shade = (nrm[0] * light[0] + nrm[1] * light[1] + nrm[2] * light[2]).max(0.0) as f32;
                image.data[p] = [shade; 3];
            }
        }
        (mask, depth, normals, image)
    }

    /// A disc matte of radius `radius` pixels centred in a `n` x `n` grid.
    pub fn disc(n: usize, radius: f64) -> Mask {
        let mut m = Mask::filled(n, n, false);
        for p in 0..n * n {
            let [x, y] = m.pixel_center(p, 1.0);
            m.data[p] = x * x + y * y < radius * radius;
        }
        m
    }

    pub fn surface_of(out: &bssrdf_api::Outputs) -> Surface {
        match &out["surface"] {
            Value::Surface(s) => s.clone(),
            other => panic!("not a surface: {:?}", other.value_type()),
        }
    }

    /// Every object normal is unit with z >= 0, every other pixel's is zero; the back
    /// mirrors the front.
    pub fn assert_surface_is_sound(s: &Surface) {
        for p in 0..s.mask.len() {
            let n = s.front_normals.data[p];
            if s.mask.data[p] {
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                assert!((len - 1.0).abs() < 1e-5 && n[2] >= 0.0, "pixel {p}: {n:?}");
                assert!(s.front_depth.data[p].is_finite());
            } else {
                assert_eq!(n, [0.0; 3]);
            }
            assert_eq!(s.back_depth.data[p], -s.front_depth.data[p]);
            assert_eq!(s.back_normals.data[p][2], -n[2]);
        }
    }

    /// An 8-bit gray PNG of the depth over the matte (black off it), for looking at.
    pub fn write_depth_png(depth: &ScalarMap, matte: &Mask, path: &std::path::Path) {
        let max = (0..matte.len()).filter(|&p| matte.data[p]).map(|p| depth.data[p]).fold(0f32, f32::max);
        let gray: Vec<u8> = (0..matte.len())
            .map(|p| if matte.data[p] && max > 0.0 { (255.0 * (depth.data[p] / max).clamp(0.0, 1.0)) as u8 } else { 0 })
            .collect();
        std::fs::write(path, imageio::encode_png_gray8(matte.width, matte.height, &gray).unwrap()).unwrap();
    }
}

#[cfg(test)]
mod tests {
    use super::testing::disc;
    use super::*;

    #[test]
    fn contour_distance_is_euclidean() {
        let m = disc(101, 40.0);
        let d = contour_distance(&m);
        let c = contour(&m);
        let seeds: Vec<usize> = (0..m.len()).filter(|&p| c[p]).collect();
        // Brute force over a sample of pixels.
        for p in (0..m.len()).step_by(37).filter(|&p| m.data[p]) {
            let (r, col) = ((p / 101) as f64, (p % 101) as f64);
            let best = seeds
                .iter()
                .map(|&s| (((s / 101) as f64 - r).powi(2) + ((s % 101) as f64 - col).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!((d.data[p] as f64 - best).abs() < 1e-4, "{p}: {} vs {best}", d.data[p]);
        }
        assert!(seeds.iter().all(|&s| d.data[s] == 0.0));
        let max = d.data.iter().cloned().fold(0f32, f32::max);
        assert!((max - 39.0).abs() < 1.0, "{max}");
    }

    #[test]
    fn matte_touching_the_border_has_its_contour_there() {
        let m = Mask::filled(5, 4, true);
        let c = contour(&m);
        assert_eq!(c.iter().filter(|&&x| x).count(), 5 * 4 - 3 * 2);
        let d = contour_distance(&m);
        assert_eq!(*d.at(1, 1), 1.0);
    }

    #[test]
    fn normals_of_a_plane_are_constant_and_unit() {
        let m = disc(40, 15.0);
        // z = 0.5 x - 0.25 y with x right and y up, pixel side 0.1.
        let data = (0..m.len())
            .map(|p| {
                let [x, y] = m.pixel_center(p, 0.1);
                (0.5 * x - 0.25 * y) as f32
            })
            .collect();
        let n = normals_from_depth(&Grid::from_vec(40, 40, data), &m, 0.1);
        let len = (1.0f64 + 0.25 + 0.0625).sqrt();
        let expect = [-0.5 / len, 0.25 / len, 1.0 / len];
        for p in (0..m.len()).filter(|&p| m.data[p]) {
            for (got, want) in n.data[p].iter().zip(expect) {
                assert!((*got as f64 - want).abs() < 1e-4, "{p}: {:?}", n.data[p]);
            }
        }
    }

    #[test]
    fn empty_matte_and_bad_images_are_errors() {
        let err = check_matte(&Mask::filled(3, 3, false)).unwrap_err().message;
        assert!(err.contains("input `matte`") && err.contains("empty"), "{err}");
        let m = disc(10, 4.0);
        let err = check_image(&Image::filled(9, 10, [1.0; 3]), &m).unwrap_err().message;
        assert!(err.contains("9x10") && err.contains("10x10"), "{err}");
        let mut img = Image::filled(10, 10, [1.0; 3]);
        img.data[55][1] = f32::NAN;
        let err = check_image(&img, &m).unwrap_err().message;
        assert!(err.contains("(row 5, col 5)"), "{err}");
        // Off the object a NaN is never read.
        img.data[55] = [1.0; 3];
        img.data[0] = [f32::NAN; 3];
        assert!(check_image(&img, &m).is_ok());
    }

    #[test]
    fn registry_holds_the_three_swappable_kinds() {
        let mut r = Registry::new();
        register(&mut r);
        let names: Vec<_> = r.names().collect();
        assert_eq!(names, ["depth_from_file", "depth_layers", "silhouette_depth"]);
        for node in r.kinds() {
            assert!(!node.doc().is_empty() && node.version() >= 1, "{}", node.kind());
            let specs = node.inputs();
            let inputs: Vec<_> = specs.iter().map(|p| (p.name.as_ref(), p.required)).collect();
            assert_eq!(inputs, [("image", false), ("matte", true)], "{}", node.kind());
            let params = testing::params(node.as_ref(), &[]);
            if let Err(e) = node.check_params(&params) {
                assert!(e.message.contains("no file given"), "{}: {e}", node.kind());
            }
        }
    }
}
