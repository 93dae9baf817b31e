//! The driver shared by the five basis-assembly kinds: input checks, the pass over all
//! pairs, and the kernel projection. Not a node itself.
//!
//! Row i of channel c is a_ih = Ft_i/pi * sum_j (K_j B_h(r_ij) + Kb_j B_h(rb_ij)) (Eq. 7),
//! formed by [`pass`]; [`projection`] accumulates the kernel projection in the same pass.
//! Here: the parameters, ports and input checks the kinds share, and the rows packaged as a
//! [`LinearSystem`].

/// The version of basis assembly: rows, projection and the least-squares system: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result. 2: far tiles summarised by default.
pub const VERSION: u32 = 2;

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Basis, BasisKind, ChannelSystem, ImageValue, Irradiance, KernelProjection, LinearSystem, MaskValue, Matrix,
    NodeError, ParamSpec, Params, PortSpec, RunContext, Surface, Value, ValueType,
};
use rayon::prelude::*;
use serde::Deserialize;

use crate::pairs::{check_irradiance, check_surface, mask_width_px, Receivers, Sources};

mod far;
mod pass;
mod projection;

pub(crate) use pass::{assemble, basis_grid, Assembled};
pub use pass::{PROJECTION_BITS, PROJECTION_MIN_EXP};

/// Largest number of basis functions accepted.
pub const MAX_COUNT: i64 = 200;

#[derive(Deserialize)]
struct P {
    count: i64,
    radius: f64,
    projection: bool,
    exact: bool,
}

/// Decoded and checked parameters.
#[derive(Clone, Copy, Debug)]
pub(crate) struct AssemblyParams {
    pub count: usize,
    /// 0 = the object's width.
    pub radius: f64,
    pub projection: bool,
    /// Sum every pair instead of summarising far tiles.
    pub exact: bool,
}

pub(crate) fn decode(params: &Params) -> Result<AssemblyParams, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    if !(1..=MAX_COUNT).contains(&p.count) {
        return Err(NodeError::param("count", format!("must be between 1 and {MAX_COUNT}, got {}", p.count)));
    }
    if !(p.radius.is_finite() && p.radius >= 0.0) {
        return Err(NodeError::param("radius", format!("must be > 0 (or 0 for the object's width), got {}", p.radius)));
    }
    Ok(AssemblyParams { count: p.count as usize, radius: p.radius, projection: p.projection, exact: p.exact })
}

pub(crate) fn params() -> Vec<ParamSpec> {
    vec![
        ParamSpec::int("count", 20, "number m of basis functions (the paper uses 20 to 30)"),
        ParamSpec::float(
            "radius",
            0.0,
            "radius R of the basis support, in the surface's unit; 0 = the object's width (largest side of \
             the mask's bounding box)",
        ),
        ParamSpec::bool(
            "projection",
            true,
            "also project the exact pair kernel onto the basis (fine distance bins), for fitting analytic \
             profiles consistently",
        ),
        ParamSpec::bool(
            "exact",
            false,
            "sum every pair of pixels exactly (cost n^2) instead of summarising the tiles of sources far from \
             each square of receivers by their weight and moments (A x within 1e-3 relative RMS of the exact \
             sum for a smooth profile, dipole coefficients within 0.05 %; one entry of a piecewise-constant row \
             can differ by a few percent where a bin edge crosses a tile; 25 times faster at 1000 px)",
        ),
    ]
}

pub(crate) fn inputs() -> Vec<PortSpec> {
    vec![
        PortSpec::input("image", ValueType::Image, "radiance L, after highlight and indirect-light removal"),
        PortSpec::input("usable", ValueType::Mask, "the usable pixels I (a subset of the object mask O)"),
        PortSpec::input("surface", ValueType::Surface, "the object's front and back geometry"),
        PortSpec::input("irradiance", ValueType::Irradiance, "irradiance maps E, E_b and the exit Ft"),
    ]
}

pub(crate) fn outputs() -> Vec<PortSpec> {
    vec![PortSpec::output("system", ValueType::System, "A (n x m) and b (n) per channel, with the projection")]
}

/// The [`Node`](bssrdf_api::Node) methods every basis kind shares: its ports and
/// parameters are the driver's, and it runs the driver with its kind. Used inside
/// `impl Node`.
macro_rules! assembly_node_methods {
    ($kind:expr) => {
        fn inputs(&self) -> Vec<bssrdf_api::PortSpec> {
            $crate::assemble::system::inputs()
        }

        fn outputs(&self) -> Vec<bssrdf_api::PortSpec> {
            $crate::assemble::system::outputs()
        }

        fn params(&self) -> Vec<bssrdf_api::ParamSpec> {
            $crate::assemble::system::params()
        }

        fn check_params(&self, params: &bssrdf_api::Params) -> Result<(), bssrdf_api::NodeError> {
            $crate::assemble::system::decode(params).map(|_| ())
        }

        fn run(&self, ctx: &bssrdf_api::RunContext) -> Result<bssrdf_api::node::Outputs, bssrdf_api::NodeError> {
            $crate::assemble::system::run(ctx, $kind)
        }
    };
}
pub(crate) use assembly_node_methods;

/// The checked inputs of an assembly.
pub(crate) struct Problem<'a> {
    pub surface: &'a Surface,
    pub irradiance: &'a Irradiance,
    pub image: &'a ImageValue,
    pub receivers: Vec<u32>,
}

/// Fetch and check the inputs.
pub(crate) fn problem<'a>(ctx: &'a RunContext) -> Result<Problem<'a>, NodeError> {
    let surface: &Surface = ctx.input("surface")?;
    let irradiance: &Irradiance = ctx.input("irradiance")?;
    let image: &ImageValue = ctx.input("image")?;
    let usable: &MaskValue = ctx.input("usable")?;
    check_surface(surface, "surface")?;
    check_irradiance(irradiance, surface, "irradiance")?;
    let (w, h) = (surface.width(), surface.height());
    if !image.same_size(&surface.mask) || image.len() != w * h {
        return Err(NodeError::input(
            "image",
            format!("is {}x{} but the surface is {w}x{h}; use the same capture", image.width, image.height),
        ));
    }
    if !usable.same_size(&surface.mask) || usable.len() != w * h {
        return Err(NodeError::input(
            "usable",
            format!("is {}x{} but the surface is {w}x{h}; use the same capture", usable.width, usable.height),
        ));
    }
    let receivers: Vec<u32> = (0..w * h).filter(|&p| usable.data[p]).map(|p| p as u32).collect();
    if receivers.is_empty() {
        return Err(NodeError::input("usable", "no usable pixel; check the highlight threshold and the matte"));
    }
    let outside = receivers.iter().filter(|&&p| !surface.mask.data[p as usize]).count();
    if outside > 0 {
        return Err(NodeError::input(
            "usable",
            format!("{outside} usable pixels lie outside the surface's object mask; I must be a subset of O"),
        ));
    }
    if let Some(&p) = receivers.iter().find(|&&p| !image.data[p as usize].iter().all(|v| v.is_finite())) {
        let p = p as usize;
        return Err(NodeError::input("image", format!("pixel (row {}, col {}) is not a finite number", p / w, p % w)));
    }
    Ok(Problem { surface, irradiance, image, receivers })
}

/// The basis radius in the surface's unit: the parameter, or the object's width.
pub(crate) fn basis_radius(surface: &Surface, radius: f64) -> Result<f64, NodeError> {
    if radius > 0.0 {
        return Ok(radius);
    }
    let r = mask_width_px(&surface.mask) as f64 * surface.pixel_size;
    if r > 0.0 {
        Ok(r)
    } else {
        Err(NodeError::param("radius", "is 0 (the object's width) but the object mask is empty"))
    }
}

/// Run an assembly node of basis `kind`.
pub(crate) fn run(ctx: &RunContext, kind: BasisKind) -> Result<Outputs, NodeError> {
    let p = decode(ctx.params)?;
    let prob = problem(ctx)?;
    let radius = basis_radius(prob.surface, p.radius)?;
    let basis = Basis { kind, count: p.count, radius };
    let rec = Receivers::new(prob.surface, prob.irradiance, prob.receivers.clone());
    let src = Sources::new(prob.surface, prob.irradiance);
    let progress = ctx.progress(rec.len() as u64);
    let out = assemble(prob.surface, &src, &rec, basis, p.projection, p.exact, &progress);
    Ok(Outputs::from([("system".to_string(), Value::System(system(&prob, basis, out)))]))
}

/// Package rows, right-hand sides and projections.
pub(crate) fn system(prob: &Problem, basis: Basis, out: Assembled) -> LinearSystem {
    let n = prob.receivers.len();
    let m = basis.count;
    let projections: [Option<KernelProjection>; 3] = match out.projection {
        Some(p) => p.map(Some),
        None => [None, None, None],
    };
    let channels = projections
        .into_par_iter()
        .enumerate()
        .map(|(c, projection)| {
            let mut a = Matrix::zeros(n, m);
            for i in 0..n {
                a.row_mut(i).copy_from_slice(&out.rows[(i * 3 + c) * m..][..m]);
            }
            let b = prob.receivers.iter().map(|&p| prob.image.data[p as usize][c] as f64).collect();
            ChannelSystem { a, b, projection }
        })
        .collect();
    LinearSystem {
        basis,
        unit: prob.surface.unit,
        receivers: prob.receivers.clone(),
        width: prob.surface.width(),
        height: prob.surface.height(),
        channels,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::assemble::irradiance_maps;
    use crate::pairs::testing::key_light;

    /// Relative agreement of histogram sums (added in f32) with f64 references.
    pub const F32_SUMS: f64 = 2e-6;

    /// Agreement of a smooth basis's rows, from each function's tangent on every fine bin,
    /// with the sum of the function over the bin's pairs, relative to the row's size.
    pub const SMOOTH_ROWS: f64 = 1e-5;

    /// Rows by brute force in f64 with `Basis::eval_all`, for a small surface.
    pub fn brute_rows(
        surface: &Surface,
        irr: &Irradiance,
        receivers: &[u32],
        basis: &Basis,
        f32_distances: bool,
    ) -> Vec<f64> {
        let src = Sources::new(surface, irr);
        let rec = Receivers::new(surface, irr, receivers.to_vec());
        let m = basis.count;
        let ps = surface.pixel_size;
        let mut out = vec![0.0; receivers.len() * 3 * m];
        let mut vals = vec![0.0; m];
        for (i, &p) in receivers.iter().enumerate() {
            let p = p as usize;
            let [xi, yi] = surface.mask.pixel_center(p, ps);
            let zi = surface.front_depth.data[p] as f64;
            for j in 0..src.len {
                let q = src.pixel[j] as usize;
                let [xj, yj] = surface.mask.pixel_center(q, ps);
                let sides = [
                    (surface.front_depth.data[q] as f64, src.zf[j], src.kf[j]),
                    (surface.back_depth.data[q] as f64, src.zb[j], src.kb[j]),
                ];
                for (zj, zj_px, k) in sides {
                    let r = if f32_distances {
                        (crate::pairs::pair_u(rec.x[i], rec.y[i], rec.z[i], src.x[j], src.y[j], zj_px).sqrt() as f64)
                            * ps
                    } else {
                        ((xi - xj).powi(2) + (yi - yj).powi(2) + (zi - zj).powi(2)).sqrt()
                    };
                    basis.eval_all(r, &mut vals);
                    for c in 0..3 {
                        for h in 0..m {
                            out[(i * 3 + c) * m + h] += k[c] * vals[h];
                        }
                    }
                }
            }
            for v in &mut out[i * 3 * m..(i + 1) * 3 * m] {
                *v *= rec.ft_over_pi[i];
            }
        }
        out
    }

    pub fn small_problem(n: usize) -> (Surface, Irradiance, Vec<u32>) {
        let s = crate::pairs::testing::bumpy(n, 0.31);
        let lights = irradiance_maps::light_directions(&key_light(), "lights").unwrap();
        let irr = irradiance_maps::compute(&s, &lights, 1.3);
        let receivers: Vec<u32> =
            (0..s.mask.len()).filter(|&p| s.mask.data[p] && p % 3 != 1).map(|p| p as u32).collect();
        (s, irr, receivers)
    }

    /// Compare fast rows with the brute-force reference, relative to the row's size.
    pub fn assert_rows_match(fast: &[f64], brute: &[f64], m: usize, tol: f64) {
        assert_eq!(fast.len(), brute.len());
        for (i, (f, b)) in fast.chunks(m).zip(brute.chunks(m)).enumerate() {
            let scale = b.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-300);
            for h in 0..m {
                assert!(
                    (f[h] - b[h]).abs() <= tol * scale,
                    "row {} channel {} h {h}: {} vs {}",
                    i / 3,
                    i % 3,
                    f[h],
                    b[h]
                );
            }
        }
    }

    /// Rows assembled with and without the projection match the brute-force rows on an
    /// `n`-pixel bumpy patch, for each (m, R) of `cases`: to `tol_same` with the kernel's f32
    /// distances, and, where R > 20 (no pair near the support's edge), to `tol_f64` with f64
    /// distances.
    pub fn assert_rows_match_brute(kind: BasisKind, n: usize, cases: &[(usize, f64)], tol_same: f64, tol_f64: f64) {
        let (s, irr, receivers) = small_problem(n);
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, receivers.clone());
        for &(m, radius) in cases {
            let basis = Basis { kind, count: m, radius };
            let same = brute_rows(&s, &irr, &receivers, &basis, true);
            let exact = (radius > 20.0).then(|| brute_rows(&s, &irr, &receivers, &basis, false));
            for projection in [false, true] {
                let out = assemble(&s, &src, &rec, basis, projection, true, &bssrdf_api::Progress::silent());
                assert_eq!(out.projection.is_some(), projection);
                assert_rows_match(&out.rows, &same, m, tol_same);
                if let Some(exact) = &exact {
                    assert_rows_match(&out.rows, exact, m, tol_f64);
                }
            }
        }
    }

    /// The smooth bases at their largest size in Table 1 (30 functions over the object's
    /// width) agree with the brute-force sums to [`SMOOTH_ROWS`].
    #[test]
    fn smooth_rows_of_thirty_functions_match_the_pair_sums() {
        let (s, irr, receivers) = small_problem(48);
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, receivers.clone());
        for kind in [BasisKind::Gaussian, BasisKind::Hermite, BasisKind::Legendre] {
            let basis = Basis { kind, count: 30, radius: 48.0 * s.pixel_size };
            let brute = brute_rows(&s, &irr, &receivers, &basis, true);
            assert_rows_match(
                &assemble(&s, &src, &rec, basis, false, true, &bssrdf_api::Progress::silent()).rows,
                &brute,
                30,
                SMOOTH_ROWS,
            );
        }
    }
}
