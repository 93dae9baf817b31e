//! `dipole_fit`: the validation fit of Section 3 ("Validation", Table 2): the classical
//! dipole of Jensen et al. 2001 fitted to an estimated profile, per channel, giving reduced
//! albedo and reduced extinction.
//!
//! Two routes. With the linear system (a controlled capture) the fit compares like with like:
//! the kernel projection turns any radial profile into the normal-equation right-hand side
//! g(theta) ~= A^T b(Rd_theta) that the solver would have seen, and the fit minimises
//! (g - G w*)^T G^-1 (g - G w*) with G = A^T A over the kept columns, i.e. the distance, in the
//! system's own metric, between the estimate w* and the basis projection of the dipole. Bias
//! from the coarse basis then cancels: a dipole's own data give back that dipole. Without a
//! system the dipole is fitted to the profile's curve by least squares in r Rd(r).
//!
//! The unknowns are theta = (ln sigma_t', logit alpha'); a coarse grid over both gives the
//! starts of a Levenberg–Marquardt descent on the residual vector. To make one evaluation
//! cheap, the projection is rewritten as a fixed linear map from Rd on a log-spaced grid of
//! distances (cubic interpolation of Rd at every centroid), premultiplied by L^-1, G = L L^T.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    ChannelProfile, ChannelSystem, DipoleParams, DistanceUnit, LinearSystem, Node, NodeError, ParamSpec, Params,
    PortSpec, Profile, Record, RunContext, Scalar, Value, ValueType,
};
use rayon::prelude::*;
use serde::Deserialize;

use super::channel_name;
use crate::solve::normal::{cholesky, forward_substitute, gram};

pub struct DipoleFit;

#[derive(Deserialize)]
struct P {
    eta: f64,
    free_scale: bool,
}

/// Checked parameters.
struct Settings {
    eta: f64,
    free_scale: bool,
}

fn decode(params: &Params) -> Result<Settings, NodeError> {
    let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
    Ok(Settings { eta: crate::optics::check_eta(p.eta, "eta", false)?, free_scale: p.free_scale })
}

impl Node for DipoleFit {
    fn kind(&self) -> &'static str {
        "dipole_fit"
    }

    fn doc(&self) -> &'static str {
        "Fits the classical dipole (Jensen et al. 2001) to each channel of an estimated profile and reports \
         reduced albedo, reduced extinction, sigma_s' and sigma_a, as in the paper's validation (Table 2). \
         With the linear system connected and carrying a kernel projection, the fit uses the estimator's own \
         discretisation: the dipole whose basis projection, in the metric A^T A of the kept columns, is closest \
         to the solver's raw weights (columns with weight exactly 0 count as dropped), so that the coarse basis \
         biases estimate and model alike. Otherwise the dipole is fitted by least squares in r Rd(r) to the \
         profile's smoothed curve, or to its raw expansion, over its support. Coefficients are per unit of the \
         profile's distances (mm for a controlled capture, object widths otherwise; the record says which). \
         Assumes a multiple-scattering diffusion profile of an optically thick medium (the dipole's \
         semi-infinite slab) and a known index of refraction eta (the `eta` input wins over the parameter)."
    }

    fn version(&self) -> u32 {
        // 8: a system without projection and a coefficient on its search bound are warnings;
        // 9: a poor fit is one too; 10: a fit that explains nothing is an error; 11: an albedo
        // on its bound names the depth scale; 12: the `truth` input.
        bssrdf_api::compose_version(12, &[crate::optics::VERSION, crate::solve::normal::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("profile", ValueType::Profile, "the estimated profile"),
            PortSpec::optional(
                "system",
                ValueType::System,
                "the linear system the profile was solved from; with its kernel projection the fit is consistent \
                 with the estimator",
            ),
            PortSpec::optional("eta", ValueType::Scalar, "relative index of refraction; wins over the parameter"),
            PortSpec::optional(
                "truth",
                ValueType::Record,
                "the true material (load_capture's `truth`); when known, the record compares the fit with it",
            ),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::output(
                "dipole",
                ValueType::Record,
                "reduced_albedo, reduced_extinction_per_U, sigma_s_prime_per_U, sigma_a_per_U (per channel, U the \
                 distance_unit: mm, or object_width for a single-image profile), eta, distance_unit, fit_residual \
                 (relative, per channel), amplitude (per channel), method; with a known `truth`, also `truth` \
                 (its reduced_albedo and reduced_extinction_per_mm) and `error_percent` (100 (fit - truth) / truth \
                 per channel: reduced_albedo, and reduced_extinction for a profile in mm)",
            ),
            PortSpec::output("profile", ValueType::Profile, "the input profile with `dipole` set per channel"),
        ]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::float("eta", 1.3, "relative index of refraction, used when the `eta` input is unconnected"),
            ParamSpec::bool(
                "free_scale",
                false,
                "fit the dipole's shape with a free amplitude per channel (reported as `amplitude`): for a single \
                 photo, whose light power is unknown, so that the profile's scale is arbitrary; the albedo then \
                 comes from the shape alone",
            ),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        decode(params).map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let settings = decode(ctx.params)?;
        let mut eta = settings.eta;
        if let Some(Scalar(e)) = ctx.optional_input::<Scalar>("eta")? {
            eta = crate::optics::check_eta(*e, "eta", true)?;
        }
        let profile: &Profile = ctx.input("profile")?;
        if profile.channels.is_empty() {
            return Err(NodeError::input("profile", "has no channels"));
        }
        let system: Option<&LinearSystem> = ctx.optional_input("system")?;
        let projection = match system {
            Some(sys) => {
                check_system(sys, profile)?;
                if sys.channels.iter().all(|c| c.projection.is_some()) {
                    check_raw_basis(sys, profile)?;
                    Some(sys)
                } else {
                    ctx.warn(
                        "the input `system` carries no kernel projection, so the dipole is fitted to the \
                         profile's curve (method \"curve\") instead of in the estimator's own discretisation, \
                         and the coarse basis biases the estimate but not the model. Assemble the system with \
                         `projection: true`, or leave `system` unconnected to fit the curve on purpose.",
                    );
                    None
                }
            }
            None => None,
        };
        let fits: Vec<Fit> = profile
            .channels
            .par_iter()
            .enumerate()
            .map(|(c, ch)| {
                let mut objective = match projection {
                    Some(sys) => Objective::projection(&sys.channels[c], ch, c)?,
                    None => Objective::curve(ch)
                        .map_err(|e| NodeError::input("profile", format!("channel {}: {e}", channel_name(c))))?,
                };
                objective.free_scale = settings.free_scale;
                fit(&objective, eta).map_err(|e| {
                    NodeError::new(format!("channel {}: {e}; check the profile and system", channel_name(c)))
                })
            })
            .collect::<Result<_, NodeError>>()?;

        if let Some((c, f)) = fits.iter().enumerate().find(|(_, f)| f.residual.is_nan() || f.residual > NO_FIT) {
            return Err(NodeError::input(
                "profile",
                format!(
                    "channel {}: the best dipole explains almost none of the profile (relative RMS of the fit {:.0} \
                     %), so it is not a diffusion profile: check the image (its radiance, its exposure) and the \
                     solve's diagnostics before trusting anything made from it",
                    channel_name(c),
                    100.0 * f.residual
                ),
            ));
        }
        for (c, f) in fits.iter().enumerate() {
            for warning in bound_warnings(c, f, profile.unit.as_str()) {
                ctx.warn(warning);
            }
            if f.residual > POOR_FIT {
                ctx.warn(format!(
                    "channel {}: the best dipole misses the estimated profile by {:.0} % (relative RMS of the \
                     fit, above the {:.0} % this node trusts), so the dipole coefficients describe it poorly; \
                     the profile itself (profile.json) is the better description of the material",
                    channel_name(c),
                    100.0 * f.residual,
                    100.0 * POOR_FIT
                ));
            }
        }
        let method = if projection.is_some() { "projection" } else { "curve" };
        let per = |f: fn(&Fit) -> f64| serde_json::json!(fits.iter().map(f).collect::<Vec<_>>());
        // Coefficients are per unit of the profile's distances, and their keys say which: a
        // single-image profile is in object widths, not millimetres.
        let unit = profile.unit.as_str();
        let record = serde_json::Value::Object(serde_json::Map::from_iter([
            ("reduced_albedo".to_string(), per(|f| f.dipole.reduced_albedo())),
            (format!("reduced_extinction_per_{unit}"), per(|f| f.dipole.sigma_t_prime())),
            (format!("sigma_s_prime_per_{unit}"), per(|f| f.dipole.sigma_s_prime)),
            (format!("sigma_a_per_{unit}"), per(|f| f.dipole.sigma_a)),
            ("eta".to_string(), serde_json::json!(eta)),
            ("distance_unit".to_string(), serde_json::json!(unit)),
            ("fit_residual".to_string(), per(|f| f.residual)),
            ("amplitude".to_string(), per(|f| f.amplitude)),
            ("method".to_string(), serde_json::json!(method)),
        ]));
        let record = match ctx.optional_input::<Record>("truth")? {
            Some(Record(truth)) => compare_with_truth(record, truth, &fits, profile.unit)?,
            None => record,
        };
        let mut out = profile.clone();
        for (ch, f) in out.channels.iter_mut().zip(&fits) {
            ch.dipole = Some(f.dipole);
        }
        Ok(Outputs::from([
            ("dipole".to_string(), Value::Record(Record(record))),
            ("profile".to_string(), Value::Profile(out)),
        ]))
    }
}

/// The system must describe the same channels, in the same unit, as the profile.
fn check_system(sys: &LinearSystem, profile: &Profile) -> Result<(), NodeError> {
    if sys.channels.len() != profile.channels.len() {
        return Err(NodeError::input(
            "system",
            format!(
                "has {} channels but the profile has {}; connect the system the profile was solved from",
                sys.channels.len(),
                profile.channels.len()
            ),
        ));
    }
    if sys.unit != profile.unit {
        return Err(NodeError::input(
            "system",
            format!(
                "distances are in {} but the profile's are in {}; connect the system the profile was solved from",
                sys.unit.as_str(),
                profile.unit.as_str()
            ),
        ));
    }
    Ok(())
}

/// The projection route fits the solver's own weights, on the system's basis.
fn check_raw_basis(sys: &LinearSystem, profile: &Profile) -> Result<(), NodeError> {
    for (c, ch) in profile.channels.iter().enumerate() {
        let Some((basis, _)) = &ch.raw else {
            return Err(NodeError::input(
                "profile",
                format!(
                    "channel {} has no raw basis weights, which the projection fit needs; connect the solver's \
                     profile, or leave `system` unconnected to fit the curve",
                    channel_name(c)
                ),
            ));
        };
        if *basis != sys.basis {
            return Err(NodeError::input(
                "profile",
                format!(
                    "channel {}: the raw basis ({} {}, radius {}) is not the system's ({} {}, radius {}); fit the \
                     solver's profile before scaling it, or leave `system` unconnected",
                    channel_name(c),
                    basis.count,
                    basis.kind.name(),
                    basis.radius,
                    sys.basis.count,
                    sys.basis.kind.name(),
                    sys.basis.radius
                ),
            ));
        }
    }
    Ok(())
}

/// A fitted channel.
#[derive(Clone, Copy, Debug)]
struct Fit {
    dipole: DipoleParams,
    /// ||residual|| / ||target||.
    residual: f64,
    /// The factor the dipole was multiplied by (1 unless `free_scale`).
    amplitude: f64,
    /// Per coefficient (reduced extinction, reduced albedo): the range the fit searches,
    /// and which end of it the fit rests on, if any.
    limits: [(f64, f64); 2],
    ends: [Option<End>; 2],
}

/// An end of a coefficient's search range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum End {
    Lower,
    Upper,
}

/// A fit whose relative residual exceeds this is reported as poor.
const POOR_FIT: f64 = 0.1;

/// A fit whose relative residual exceeds this explains nothing: an error, so that nothing
/// (no export) is made from it.
const NO_FIT: f64 = 0.9;

/// `record` with the true coefficients and the fit's percentage errors added, when `truth`
/// (load_capture's record) is known. An extinction per object width has no true value to meet
/// (the capture's is per mm), so only the albedo is compared then.
fn compare_with_truth(
    mut record: serde_json::Value,
    truth: &serde_json::Value,
    fits: &[Fit],
    unit: DistanceUnit,
) -> Result<serde_json::Value, NodeError> {
    if truth["known"] != true {
        return Ok(record);
    }
    let numbers = |name: &str| -> Result<Vec<f64>, NodeError> {
        truth[name]
            .as_array()
            .filter(|a| a.len() == fits.len())
            .and_then(|a| a.iter().map(serde_json::Value::as_f64).collect::<Option<Vec<f64>>>())
            .filter(|v| v.iter().all(|x| x.is_finite() && *x > 0.0))
            .ok_or_else(|| {
                NodeError::input("truth", format!("`{name}` must be {} positive numbers, one per channel", fits.len()))
            })
    };
    let percent = |fit: Vec<f64>, truth: &[f64]| -> Vec<f64> {
        fit.iter().zip(truth).map(|(f, t)| 100.0 * (f - t) / t).collect()
    };
    let albedo = numbers("reduced_albedo")?;
    let extinction = numbers("reduced_extinction_per_mm")?;
    let mut errors = serde_json::Map::new();
    errors.insert(
        "reduced_albedo".into(),
        serde_json::json!(percent(fits.iter().map(|f| f.dipole.reduced_albedo()).collect(), &albedo)),
    );
    if unit == DistanceUnit::Mm {
        errors.insert(
            "reduced_extinction".into(),
            serde_json::json!(percent(fits.iter().map(|f| f.dipole.sigma_t_prime()).collect(), &extinction)),
        );
    }
    record["truth"] = serde_json::json!({
        "material": truth["material"],
        "reduced_albedo": albedo,
        "reduced_extinction_per_mm": extinction,
    });
    record["error_percent"] = serde_json::Value::Object(errors);
    Ok(record)
}

/// What the user is told about channel `c` of a fit whose coefficient rests on the end of
/// its search range: the data do not determine it.
fn bound_warnings(c: usize, f: &Fit, unit: &str) -> Vec<String> {
    let values = [f.dipole.sigma_t_prime(), f.dipole.reduced_albedo()];
    let what = [format!("reduced extinction (per {unit})"), "reduced albedo".to_string()];
    let advice = [
        format!(
            "Check that the profile's distances are in {unit}, as it says, and that its support covers \
             the decay"
        ),
        "Check the profile's tail. For a single image, the estimated shape moves the albedo most, above all \
         its depth, which a matte does not give: if the object is flatter or deeper than it is narrow, set \
         `depth_scale` of `depth_layers` to its depth over its narrowest width"
            .to_string(),
    ];
    // Extinctions span decades; albedos near the ends differ in the ninth digit.
    let show = |p: usize, x: f64| if p == 0 { format!("{x:.4e}") } else { format!("{x:.9}") };
    (0..2)
        .filter_map(|p| {
            let end = f.ends[p]?;
            Some(format!(
                "channel {}: the fitted {} is {}, at the {} end of the range the fit searches ({} to {}), \
                 so the profile does not determine it and this channel's dipole coefficients (sigma_s', \
                 sigma_a) are doubtful. {}.",
                channel_name(c),
                what[p],
                show(p, values[p]),
                if end == End::Upper { "upper" } else { "lower" },
                show(p, f.limits[p].0),
                show(p, f.limits[p].1),
                advice[p]
            ))
        })
        .collect()
}

/// The residual vector of a fit: `map * (scale .* Rd(nodes)) - target`, `map` dense row-major
/// (rows = target.len()) or the identity.
struct Objective {
    nodes: Vec<f64>,
    scale: Vec<f64>,
    map: Option<Vec<f64>>,
    target: Vec<f64>,
    /// The length scale the grid of extinctions is placed by.
    length: f64,
    /// The model is a * dipole with the best amplitude a for each dipole (variable projection).
    free_scale: bool,
}

/// The ridge added to A^T A, relative to its largest diagonal entry, for the projection
/// metric: far above the rounding of a Gram matrix (about k * 1e-16), far below the
/// spread a usable basis has (the piecewise-constant one: about 1e-6).
const GRAM_RIDGE: f64 = 1e-12;

/// Log-spaced interpolation nodes for the projection route.
const PROJECTION_NODES: usize = 256;
/// Sample points of the curve route.
const CURVE_SAMPLES: usize = 256;

impl Objective {
    fn projection(sys: &ChannelSystem, ch: &ChannelProfile, c: usize) -> Result<Self, NodeError> {
        let system_error = |m: String| NodeError::input("system", format!("channel {}: {m}", channel_name(c)));
        let profile_error = |m: String| NodeError::input("profile", format!("channel {}: {m}", channel_name(c)));
        let proj = sys.projection.as_ref().ok_or_else(|| system_error("has no kernel projection".into()))?;
        let (basis, w) = ch.raw.as_ref().ok_or_else(|| profile_error("has no raw basis weights".into()))?;
        let m = basis.count;
        let a = &sys.a;
        if w.len() != m || a.cols != m || a.data.len() != a.rows * a.cols {
            return Err(system_error(format!(
                "{} raw weights, a system matrix of {} x {} ({} numbers) for a basis of {m} functions; the system \
                 and profile do not belong together",
                w.len(),
                a.rows,
                a.cols,
                a.data.len()
            )));
        }
        let (pw, pc) = (&proj.weight, &proj.centroid);
        if pw.rows != m || pc.rows != m || pw.cols != pc.cols || pw.data.len() != m * pw.cols {
            return Err(system_error(format!(
                "the kernel projection is {} x {} / {} x {}, expected {m} rows of equal length",
                pw.rows, pw.cols, pc.rows, pc.cols
            )));
        }
        if pc.data.len() != pw.data.len() {
            return Err(system_error("the kernel projection's weight and centroid sizes differ".into()));
        }
        if let Some(h) = w.iter().position(|x| !x.is_finite()) {
            return Err(profile_error(format!(
                "raw weight {h} is {}; the solve did not converge, fix it upstream",
                w[h]
            )));
        }
        if a.data.iter().chain(&pw.data).chain(&pc.data).any(|x| !x.is_finite()) {
            return Err(system_error("holds NaN or infinite numbers; fix the assembly".into()));
        }
        let kept: Vec<usize> = (0..m).filter(|&h| w[h] != 0.0).collect();
        let mk = kept.len();
        if mk == 0 {
            return Err(profile_error("all raw weights are 0: the solver kept no basis function".into()));
        }
        let (g, _) = gram(a, &kept, None);
        // The metric is (G + ridge I)^-1: the smooth bases give a G that is singular to
        // rounding (condition numbers of 1e12 and more, Table 1), and the ridge keeps its
        // Cholesky factor defined while capping the weight of the directions only rounding
        // fills; next to G's own error it changes nothing for a well-posed basis.
        let ridge = GRAM_RIDGE * (0..mk).map(|p| g[p * mk + p]).fold(0.0, f64::max);
        let mut g_ridge = g.clone();
        (0..mk).for_each(|p| g_ridge[p * mk + p] += ridge);
        let l = cholesky(&g_ridge, mk, 0.0).ok_or_else(|| {
            system_error(
                "A^T A over the columns with non-zero weights is zero or not finite (no basis function with a \
                 weight sees any pair); the solver should have dropped them"
                    .into(),
            )
        })?;
        // L^-1 (G w*).
        let mut target: Vec<f64> = (0..mk).map(|p| (0..mk).map(|q| g[p * mk + q] * w[kept[q]]).sum()).collect();
        forward_substitute(&l, mk, &mut target);

        let r_max = kept
            .iter()
            .flat_map(|&h| pw.row(h).iter().zip(pc.row(h)).filter(|(w, _)| **w != 0.0).map(|(_, c)| *c))
            .fold(0.0f64, f64::max);
        if r_max <= 0.0 {
            return Err(system_error("the kernel projection has no pairs at positive distance".into()));
        }
        // Nodes uniform in ln(r + eps): dense near 0, where the dipole varies on the scale of
        // a mean free path, and still fine enough in the tail.
        let eps = r_max * 1e-3;
        let n = PROJECTION_NODES;
        let (x0, x1) = (eps.ln(), (r_max + eps).ln());
        let dx = (x1 - x0) / (n - 1) as f64;
        let nodes: Vec<f64> =
            (0..n).map(|i| if i + 1 == n { r_max } else { ((x0 + i as f64 * dx).exp() - eps).max(0.0) }).collect();
        let mut map = vec![0.0; mk * n];
        for (p, &h) in kept.iter().enumerate() {
            let row = &mut map[p * n..(p + 1) * n];
            for (&weight, &c) in pw.row(h).iter().zip(pc.row(h)) {
                if weight == 0.0 {
                    continue;
                }
                let u = (((c.max(0.0) + eps).ln() - x0) / dx).clamp(0.0, (n - 1) as f64);
                let j0 = (u.floor() as usize).saturating_sub(1).min(n - 4);
                let t = u - j0 as f64;
                for (q, lq) in lagrange4(t).iter().enumerate() {
                    row[j0 + q] += weight * lq;
                }
            }
        }
        // Premultiply by L^-1 column by column.
        let mut col = vec![0.0; mk];
        for j in 0..n {
            (0..mk).for_each(|p| col[p] = map[p * n + j]);
            forward_substitute(&l, mk, &mut col);
            (0..mk).for_each(|p| map[p * n + j] = col[p]);
        }
        Ok(Objective { nodes, scale: vec![1.0; n], map: Some(map), target, length: basis.radius, free_scale: false })
    }

    fn curve(ch: &ChannelProfile) -> Result<Self, String> {
        // The dipole must not fit itself: evaluate the smooth curve, else the raw expansion.
        let curve = ChannelProfile { dipole: None, ..ch.clone() };
        if curve.smooth.is_none() && curve.raw.is_none() {
            return Err("has neither a smoothed curve nor raw basis weights to fit".into());
        }
        let support = curve.support();
        if !(support.is_finite() && support > 0.0) {
            return Err(format!("the curve's support {support} is not a positive distance"));
        }
        let n = CURVE_SAMPLES;
        let nodes: Vec<f64> = (0..n).map(|j| (j as f64 + 0.5) / n as f64 * support).collect();
        let target: Vec<f64> = nodes.iter().map(|&r| r * curve.eval(r)).collect();
        if target.iter().any(|x| !x.is_finite()) {
            return Err("the curve holds NaN or infinite values; fix the node that produced it".into());
        }
        if !target.iter().any(|&x| x > 0.0) {
            return Err("the curve is nowhere positive; there is nothing to fit".into());
        }
        Ok(Objective { scale: nodes.clone(), nodes, map: None, target, length: support, free_scale: false })
    }

    fn residuals(&self, d: &DipoleParams, rd: &mut Vec<f64>, out: &mut Vec<f64>) {
        self.model(d, rd, out);
        let a = self.amplitude(out);
        for (o, t) in out.iter_mut().zip(&self.target) {
            *o = a * *o - t;
        }
    }

    /// The dipole's values as the targets see them, before any amplitude.
    fn model(&self, d: &DipoleParams, rd: &mut Vec<f64>, out: &mut Vec<f64>) {
        let eval = DipoleEval::new(d);
        rd.clear();
        rd.extend(self.nodes.iter().zip(&self.scale).map(|(&r, s)| s * eval.rd(r)));
        out.clear();
        match &self.map {
            None => out.extend(rd.iter().copied()),
            Some(map) => {
                let n = rd.len();
                out.extend(
                    (0..self.target.len())
                        .map(|p| map[p * n..(p + 1) * n].iter().zip(rd.iter()).map(|(m, g)| m * g).sum::<f64>()),
                );
            }
        }
    }

    /// The amplitude of the model values `model`: 1, or the least-squares best one.
    fn amplitude(&self, model: &[f64]) -> f64 {
        if !self.free_scale {
            return 1.0;
        }
        let mm: f64 = model.iter().map(|m| m * m).sum();
        let mt: f64 = model.iter().zip(&self.target).map(|(m, t)| m * t).sum();
        if mm > 0.0 {
            mt / mm
        } else {
            1.0
        }
    }
}

/// Cubic Lagrange weights of nodes 0..3 at position t (in node spacings from node 0).
fn lagrange4(t: f64) -> [f64; 4] {
    let (a, b, c, d) = (t, t - 1.0, t - 2.0, t - 3.0);
    [-b * c * d / 6.0, a * c * d / 2.0, -a * b * d / 2.0, a * b * c / 6.0]
}

/// DipoleParams::rd with the per-dipole constants hoisted out of the loop over distances.
struct DipoleEval {
    c: f64,
    zr: f64,
    zv: f64,
    str_: f64,
}

impl DipoleEval {
    fn new(d: &DipoleParams) -> Self {
        let st = d.sigma_t_prime();
        let fdr = DipoleParams::fdr(d.eta);
        let a = (1.0 + fdr) / (1.0 - fdr);
        let zr = 1.0 / st;
        DipoleEval {
            c: d.reduced_albedo() / (4.0 * std::f64::consts::PI),
            zr,
            zv: zr * (1.0 + 4.0 * a / 3.0),
            str_: d.sigma_tr(),
        }
    }

    fn rd(&self, r: f64) -> f64 {
        let r2 = r * r;
        let dr = (r2 + self.zr * self.zr).sqrt();
        let dv = (r2 + self.zv * self.zv).sqrt();
        self.c
            * (self.zr * (self.str_ * dr + 1.0) * (-self.str_ * dr).exp() / (dr * dr * dr)
                + self.zv * (self.str_ * dv + 1.0) * (-self.str_ * dv).exp() / (dv * dv * dv))
    }
}

/// theta = (ln sigma_t', logit alpha') to the dipole.
fn dipole(theta: [f64; 2], eta: f64) -> DipoleParams {
    let st = theta[0].exp();
    let albedo = 1.0 / (1.0 + (-theta[1]).exp());
    DipoleParams { sigma_s_prime: albedo * st, sigma_a: (1.0 - albedo) * st, eta }
}

/// Where theta may go, for a length scale `length` of the data.
fn bounds(length: f64) -> [(f64, f64); 2] {
    [((1e-3 / length).ln(), (1e5 / length).ln()), (-15.0, 20.0)]
}

/// A relative residual below which no further start is tried. Far below what a wrong valley
/// leaves: on a sphere lit along the view axis the extinction is told apart only by the dim
/// rim, and a wrong minimum fits to 1e-3 where the right one reaches 1e-4.
const GOOD_FIT: f64 = 1e-5;

/// Grid search, then Levenberg–Marquardt from the best few grid minima, each as found and
/// refined on a finer local grid.
fn fit(obj: &Objective, eta: f64) -> Result<Fit, String> {
    let mut work = Work::default();
    let norm2: f64 = obj.target.iter().map(|t| t * t).sum();
    let (n_ext, n_alb) = (13, 12);
    let (ext0, ext1) = ((0.3 / obj.length).ln(), (3000.0 / obj.length).ln());
    let (alb0, alb1) = (-4.0, 11.5);
    let theta_at = |i: usize, j: usize| {
        [ext0 + (ext1 - ext0) * i as f64 / (n_ext - 1) as f64, alb0 + (alb1 - alb0) * j as f64 / (n_alb - 1) as f64]
    };
    // The grid's costs are independent: in parallel, one scratch per rayon job.
    let grid: Vec<f64> = (0..n_ext * n_alb)
        .into_par_iter()
        .map_init(Work::default, |work, e| work.cost(obj, theta_at(e / n_alb, e % n_alb), eta))
        .collect();
    let at = |i: usize, j: usize| grid[i * n_alb + j];
    let mut minima: Vec<(f64, [f64; 2])> = Vec::new();
    for i in 0..n_ext {
        for j in 0..n_alb {
            let c = at(i, j);
            let lower_neighbour = (i.saturating_sub(1)..=(i + 1).min(n_ext - 1))
                .flat_map(|a| (j.saturating_sub(1)..=(j + 1).min(n_alb - 1)).map(move |b| (a, b)))
                .any(|(a, b)| at(a, b) < c);
            if c.is_finite() && !lower_neighbour {
                minima.push((c, theta_at(i, j)));
            }
        }
    }
    minima.sort_by(|a, b| a.0.total_cmp(&b.0));
    if minima.is_empty() {
        minima.push((f64::INFINITY, theta_at(n_ext / 2, n_alb / 2)));
    }
    let bounds = bounds(obj.length);
    let spacing = [(ext1 - ext0) / (n_ext - 1) as f64, (alb1 - alb0) / (n_alb - 1) as f64];
    let mut result = (f64::INFINITY, minima[0].1);
    for &(c, start) in minima.iter().take(3) {
        // Halve the grid around the start a few times: the valleys of the dipole family are
        // narrow and curved, and a closer start saves many damped steps.
        let (mut best, mut theta, mut h) = (c, start, spacing);
        for _ in 0..3 {
            h = [h[0] / 2.0, h[1] / 2.0];
            let centre = theta;
            for a in [-1.0, 0.0, 1.0] {
                for b in [-1.0, 0.0, 1.0] {
                    if a == 0.0 && b == 0.0 {
                        continue;
                    }
                    let t = [centre[0] + a * h[0], centre[1] + b * h[1]];
                    let c = work.cost(obj, t, eta);
                    if c < best {
                        (best, theta) = (c, t);
                    }
                }
            }
        }
        // The refined point can sit across a ridge from the grid point, in a neighbouring
        // valley: descend from both.
        for from in [start, theta] {
            let fitted = levenberg_marquardt(obj, from, eta, &bounds, &mut work);
            if fitted.0 < result.0 {
                result = fitted;
            }
        }
        // A close fit is the global one; other grid minima are only worth a descent when
        // the data are far from any dipole.
        if result.0 <= GOOD_FIT * GOOD_FIT * norm2 {
            break;
        }
    }
    let (cost, theta) = result;
    if !cost.is_finite() {
        return Err("no dipole gives a finite misfit (the data hold NaN or infinite numbers)".into());
    }
    let fitted = dipole(theta, eta);
    let (mut rd, mut model) = (Vec::new(), Vec::new());
    obj.model(&fitted, &mut rd, &mut model);
    let amplitude = obj.amplitude(&model);
    // A descent that leaves the box is clamped onto its side.
    let end = |p: usize| {
        let (lo, hi) = bounds[p];
        if theta[p] <= lo + 1e-6 {
            Some(End::Lower)
        } else if theta[p] >= hi - 1e-6 {
            Some(End::Upper)
        } else {
            None
        }
    };
    let logistic = |x: f64| 1.0 / (1.0 + (-x).exp());
    let limits = [(bounds[0].0.exp(), bounds[0].1.exp()), (logistic(bounds[1].0), logistic(bounds[1].1))];
    Ok(Fit { dipole: fitted, residual: (cost / norm2).sqrt(), amplitude, limits, ends: [end(0), end(1)] })
}

#[derive(Default)]
struct Work {
    rd: Vec<f64>,
    res: Vec<f64>,
}

impl Work {
    fn residuals(&mut self, obj: &Objective, theta: [f64; 2], eta: f64) -> &[f64] {
        obj.residuals(&dipole(theta, eta), &mut self.rd, &mut self.res);
        &self.res
    }

    fn cost(&mut self, obj: &Objective, theta: [f64; 2], eta: f64) -> f64 {
        let c: f64 = self.residuals(obj, theta, eta).iter().map(|r| r * r).sum();
        if c.is_finite() {
            c
        } else {
            f64::INFINITY
        }
    }
}

/// The largest change of ln sigma_t' or logit alpha' in one step.
const MAX_STEP: f64 = 1.0;

/// Minimise ||residuals(theta)||^2 from `start`; central-difference Jacobian. Returns (cost, theta).
fn levenberg_marquardt(
    obj: &Objective,
    start: [f64; 2],
    eta: f64,
    bounds: &[(f64, f64); 2],
    work: &mut Work,
) -> (f64, [f64; 2]) {
    let clamp = |t: [f64; 2]| [t[0].clamp(bounds[0].0, bounds[0].1), t[1].clamp(bounds[1].0, bounds[1].1)];
    let mut theta = clamp(start);
    let mut r = work.residuals(obj, theta, eta).to_vec();
    let mut cost: f64 = r.iter().map(|x| x * x).sum();
    if !cost.is_finite() {
        return (f64::INFINITY, theta);
    }
    let mut lambda = 1e-3;
    let h = 1e-5;
    let mut jac = vec![[0.0; 2]; r.len()];
    for _ in 0..100 {
        for p in 0..2 {
            let mut tp = theta;
            tp[p] += h;
            let rp = work.residuals(obj, tp, eta).to_vec();
            let mut tm = theta;
            tm[p] -= h;
            let rm = work.residuals(obj, tm, eta);
            for (k, jk) in jac.iter_mut().enumerate() {
                jk[p] = (rp[k] - rm[k]) / (2.0 * h);
            }
        }
        let mut jtj = [[0.0; 2]; 2];
        let mut jtr = [0.0; 2];
        for (jk, rk) in jac.iter().zip(&r) {
            for a in 0..2 {
                jtr[a] += jk[a] * rk;
                for b in 0..2 {
                    jtj[a][b] += jk[a] * jk[b];
                }
            }
        }
        if !jtj.iter().flatten().chain(&jtr).all(|x| x.is_finite()) {
            break;
        }
        let floor = 1e-15 * (jtj[0][0] + jtj[1][1]).max(1e-300);
        // A parameter on its bound whose descent points out of the box is held there. On
        // the albedo -> 1 plateau its column is nearly zero, so a joint step would be almost
        // all albedo, clamped away, and the extinction would never move.
        let held: [bool; 2] = std::array::from_fn(|p| {
            (theta[p] <= bounds[p].0 && jtr[p] > 0.0) || (theta[p] >= bounds[p].1 && jtr[p] < 0.0)
        });
        if held[0] && held[1] {
            break;
        }
        let mut improved = false;
        let mut step = [0.0; 2];
        while lambda < 1e15 {
            let a = jtj[0][0] + lambda * jtj[0][0].max(floor);
            let d = jtj[1][1] + lambda * jtj[1][1].max(floor);
            let b = jtj[0][1];
            let det = a * d - b * b;
            if held[0] || held[1] {
                let (q, diag) = if held[0] { (1, d) } else { (0, a) };
                if diag.is_nan() || diag <= 0.0 {
                    lambda *= 4.0;
                    continue;
                }
                step = [0.0; 2];
                step[q] = -jtr[q] / diag;
            } else if det.is_nan() || det <= 0.0 {
                lambda *= 4.0;
                continue;
            } else {
                step = [-(d * jtr[0] - b * jtr[1]) / det, -(a * jtr[1] - b * jtr[0]) / det];
            }
            // A trust region in theta: far steps land on the flat plateaus of the family
            // (albedo -> 1, no decay) and take many damped steps to come back.
            let longest = step[0].abs().max(step[1].abs());
            if longest > MAX_STEP {
                step = [step[0] * MAX_STEP / longest, step[1] * MAX_STEP / longest];
            }
            let candidate = clamp([theta[0] + step[0], theta[1] + step[1]]);
            let c = work.cost(obj, candidate, eta);
            if c < cost {
                theta = candidate;
                r.copy_from_slice(&work.res);
                let relative_gain = (cost - c) / cost;
                cost = c;
                lambda = (lambda / 3.0).max(1e-12);
                improved = relative_gain > 1e-14;
                break;
            }
            lambda *= 4.0;
        }
        if !improved || step[0].abs().max(step[1].abs()) < 1e-12 {
            break;
        }
    }
    (cost, theta)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::test_util::{float, run};
    use crate::optics::material;
    use bssrdf_api::{Basis, BasisKind, DistanceUnit, HermiteCurve, KernelProjection, Matrix};
    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    const RADIUS: f64 = 16.0;
    const BINS: usize = 20;

    /// Pairs of one receiver: (distance, kernel weight).
    fn pairs(rng: &mut Xoshiro256PlusPlus) -> Vec<(f64, f64)> {
        (0..300)
            .map(|j| {
                let u: f64 = rng.random();
                // Half the pairs crowd near 0, as on a surface seen at pixel scale, half spread
                // out past the basis radius.
                let r = if j % 2 == 0 { 1.5 * RADIUS * u * u } else { 1.5 * RADIUS * u };
                (r, 0.2 + rng.random::<f64>())
            })
            .collect()
    }

    /// Least squares by the normal equations (the shared Cholesky), over the columns not in
    /// `dropped` (their weights are exactly 0).
    fn least_squares(a: &Matrix, b: &[f64], dropped: &[usize]) -> Vec<f64> {
        use crate::solve::normal::{back_substitute_transposed, cholesky, forward_substitute};
        let cols: Vec<usize> = (0..a.cols).filter(|h| !dropped.contains(h)).collect();
        let n = cols.len();
        let mut m = vec![vec![0.0; n + 1]; n];
        for (i, bi) in b.iter().enumerate() {
            for (p, &hp) in cols.iter().enumerate() {
                for (q, &hq) in cols.iter().enumerate() {
                    m[p][q] += a.get(i, hp) * a.get(i, hq);
                }
                m[p][n] += a.get(i, hp) * bi;
            }
        }
        let gram: Vec<f64> = (0..n * n).map(|e| m[e / n][e % n]).collect();
        let l = cholesky(&gram, n, 0.0).expect("the kept columns are independent");
        let mut x: Vec<f64> = (0..n).map(|p| m[p][n]).collect();
        forward_substitute(&l, n, &mut x);
        back_substitute_transposed(&l, n, &mut x);
        let mut w = vec![0.0; a.cols];
        for (p, &h) in cols.iter().enumerate() {
            w[h] = x[p];
        }
        w
    }

    /// A synthetic capture of a material: the same pair geometry for every channel, the
    /// radiances of each channel's dipole, the exact least-squares weights.
    fn synthetic(dipoles: &[DipoleParams], dropped: &[usize], with_projection: bool) -> (LinearSystem, Profile) {
        synthetic_with(dipoles, dropped, with_projection, false)
    }

    /// With `tie`, the last column of A is half the one before it (a singular A^T A), and the
    /// raw weights share that pair's weight between both columns, which leaves A w unchanged.
    fn synthetic_with(
        dipoles: &[DipoleParams],
        dropped: &[usize],
        with_projection: bool,
        tie: bool,
    ) -> (LinearSystem, Profile) {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: BINS, radius: RADIUS };
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(42);
        let receivers: Vec<Vec<(f64, f64)>> = (0..300).map(|_| pairs(&mut rng)).collect();
        let n = receivers.len();
        // Fine bins: [0, r_lo) then log-spaced up to the largest distance.
        let fine = 300;
        let (r_lo, r_hi) = (0.01, 1.5 * RADIUS);
        let fine_bin = |r: f64| {
            if r < r_lo {
                0
            } else {
                (1 + ((r / r_lo).ln() / (r_hi / r_lo).ln() * (fine - 1) as f64) as usize).min(fine - 1)
            }
        };
        let mut a = Matrix::zeros(n, BINS);
        for (i, ps) in receivers.iter().enumerate() {
            for &(r, k) in ps {
                let h = (r / RADIUS * BINS as f64) as usize;
                if h < BINS {
                    a.row_mut(i)[h] += k;
                }
            }
            if tie {
                let row = a.row_mut(i);
                row[BINS - 1] = 0.5 * row[BINS - 2];
            }
        }
        let mut weight = Matrix::zeros(BINS, fine);
        let mut moment = Matrix::zeros(BINS, fine);
        for (i, ps) in receivers.iter().enumerate() {
            let mut sum = vec![0.0; fine];
            let mut sum_r = vec![0.0; fine];
            for &(r, k) in ps {
                sum[fine_bin(r)] += k;
                sum_r[fine_bin(r)] += k * r;
            }
            for h in 0..BINS {
                let aih = a.get(i, h);
                for f in 0..fine {
                    weight.row_mut(h)[f] += aih * sum[f];
                    moment.row_mut(h)[f] += aih * sum_r[f];
                }
            }
        }
        let centroid = Matrix {
            rows: BINS,
            cols: fine,
            data: weight.data.iter().zip(&moment.data).map(|(w, m)| if *w > 0.0 { m / w } else { 0.0 }).collect(),
        };
        let projection = KernelProjection { weight, centroid };
        let mut channels = Vec::new();
        let mut profile_channels = Vec::new();
        for d in dipoles {
            let b: Vec<f64> = receivers.iter().map(|ps| ps.iter().map(|&(r, k)| k * d.rd(r)).sum()).collect();
            let w = if tie {
                let mut solve_without: Vec<usize> = dropped.to_vec();
                solve_without.push(BINS - 1);
                let mut w = least_squares(&a, &b, &solve_without);
                // Moving t from column BINS - 2 to BINS - 1 as 2t keeps A w.
                let t = 0.2 * w[BINS - 2];
                w[BINS - 2] -= t;
                w[BINS - 1] = 2.0 * t;
                w
            } else {
                least_squares(&a, &b, dropped)
            };
            profile_channels.push(ChannelProfile { raw: Some((basis, w)), ..Default::default() });
            channels.push(ChannelSystem { a: a.clone(), b, projection: with_projection.then(|| projection.clone()) });
        }
        let system = LinearSystem {
            basis,
            unit: DistanceUnit::Mm,
            receivers: (0..n as u32).collect(),
            width: n,
            height: 1,
            channels,
        };
        (system, Profile { unit: DistanceUnit::Mm, channels: profile_channels })
    }

    fn fit_node(inputs: Vec<(&str, Value)>) -> (serde_json::Value, Profile) {
        let out = run(&DipoleFit, &[], inputs).unwrap();
        let record = match &out["dipole"] {
            Value::Record(Record(r)) => r.clone(),
            v => panic!("unexpected {:?}", v.value_type()),
        };
        let profile = match &out["profile"] {
            Value::Profile(p) => p.clone(),
            v => panic!("unexpected {:?}", v.value_type()),
        };
        (record, profile)
    }

    /// Relative errors of albedo and extinction per channel, after checking the record.
    fn errors(record: &serde_json::Value, truth: &[DipoleParams]) -> Vec<(f64, f64)> {
        let get = |key: &str| -> Vec<f64> {
            record[key].as_array().unwrap_or_else(|| panic!("{key}")).iter().map(|x| x.as_f64().unwrap()).collect()
        };
        let (albedo, ext, ss, sa) = (
            get("reduced_albedo"),
            get("reduced_extinction_per_mm"),
            get("sigma_s_prime_per_mm"),
            get("sigma_a_per_mm"),
        );
        assert_eq!(get("fit_residual").len(), truth.len());
        (0..truth.len())
            .map(|c| {
                assert!((ss[c] + sa[c] - ext[c]).abs() <= 1e-12 * ext[c]);
                assert!((ss[c] / ext[c] - albedo[c]).abs() <= 1e-12);
                let t = &truth[c];
                (
                    (albedo[c] - t.reduced_albedo()).abs() / t.reduced_albedo(),
                    (ext[c] - t.sigma_t_prime()).abs() / t.sigma_t_prime(),
                )
            })
            .collect()
    }

    #[test]
    fn fast_dipole_matches_the_api() {
        for d in material("ketchup").unwrap().dipoles(1.3).iter().chain(&material("cream").unwrap().dipoles(1.5)) {
            let e = DipoleEval::new(d);
            for r in [0.0, 1e-3, 0.1, 1.0, 7.0, 30.0] {
                assert!((e.rd(r) - d.rd(r)).abs() <= 1e-13 * d.rd(r), "{r}");
            }
        }
    }

    #[test]
    fn interpolated_projection_matches_the_direct_sum() {
        let dipoles = material("potato").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&dipoles, &[], true);
        let obj = Objective::projection(&system.channels[2], &profile.channels[2], 2).unwrap();
        let proj = system.channels[2].projection.as_ref().unwrap();
        let (basis, w) = profile.channels[2].raw.as_ref().unwrap();
        for d in [dipoles[2], dipoles[0].scaled(0.7), DipoleParams { sigma_s_prime: 3.0, sigma_a: 0.4, eta: 1.3 }] {
            // Direct: L^-1 (g - G w) = L^-1 g - L^T w.
            let g: Vec<f64> = (0..basis.count)
                .map(|h| proj.weight.row(h).iter().zip(proj.centroid.row(h)).map(|(k, c)| k * d.rd(*c)).sum())
                .collect();
            let mut gram = vec![0.0; BINS * BINS];
            for i in 0..system.channels[2].a.rows {
                let row = system.channels[2].a.row(i);
                for p in 0..BINS {
                    for q in 0..BINS {
                        gram[p * BINS + q] += row[p] * row[q];
                    }
                }
            }
            let l = cholesky(&gram, BINS, 0.0).unwrap();
            let mut y = [0.0; BINS];
            for p in 0..BINS {
                y[p] = (g[p] - (0..p).map(|q| l[p * BINS + q] * y[q]).sum::<f64>()) / l[p * BINS + p];
            }
            let direct: Vec<f64> =
                (0..BINS).map(|p| y[p] - (p..BINS).map(|q| l[q * BINS + p] * w[q]).sum::<f64>()).collect();
            let (mut rd, mut res) = (Vec::new(), Vec::new());
            obj.residuals(&d, &mut rd, &mut res);
            let scale = y.iter().map(|x| x * x).sum::<f64>().sqrt();
            let err = direct.iter().zip(&res).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt() / scale;
            println!("interpolation error {err:.2e} relative to |L^-1 g|");
            assert!(err < 1e-6, "{err}");
        }
    }

    #[test]
    fn projection_route_recovers_apple_and_potato() {
        for name in ["apple", "potato"] {
            let truth = material(name).unwrap().dipoles(1.3);
            let (system, profile) = synthetic(&truth, &[], true);
            let (record, out) =
                fit_node(vec![("profile", Value::Profile(profile.clone())), ("system", Value::System(system))]);
            assert_eq!(record["method"], "projection");
            assert_eq!(record["distance_unit"], "mm");
            assert_eq!(record["eta"], 1.3);
            for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
                println!(
                    "{name} channel {c}: albedo error {:.2e}, extinction error {:.2e}, residual {:.2e}",
                    ea,
                    ee,
                    record["fit_residual"][c].as_f64().unwrap()
                );
                assert!(ea < 0.005 && ee < 0.02, "{name} channel {c}: {ea} {ee}");
            }
            for (ch, ch_in) in out.channels.iter().zip(&profile.channels) {
                assert_eq!(ch.raw, ch_in.raw);
                assert!(ch.dipole.is_some());
            }
        }
    }

    #[test]
    fn a_known_truth_adds_the_percentage_errors_to_the_record() {
        let truth = material("apple").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&truth, &[], true);
        let truth_record = serde_json::json!({
            "known": true,
            "material": "apple",
            "reduced_albedo": truth.iter().map(|d| d.reduced_albedo()).collect::<Vec<_>>(),
            "reduced_extinction_per_mm": truth.iter().map(|d| d.sigma_t_prime()).collect::<Vec<_>>(),
        });
        let inputs = |truth: serde_json::Value| {
            vec![
                ("profile", Value::Profile(profile.clone())),
                ("system", Value::System(system.clone())),
                ("truth", Value::Record(Record(truth))),
            ]
        };
        let (record, _) = fit_node(inputs(truth_record.clone()));
        assert_eq!(record["truth"]["material"], "apple");
        for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
            let percent = |key: &str| record["error_percent"][key][c].as_f64().unwrap();
            assert!((percent("reduced_albedo").abs() - 100.0 * ea).abs() < 1e-9, "{record}");
            assert!((percent("reduced_extinction").abs() - 100.0 * ee).abs() < 1e-9, "{record}");
        }
        // Unknown truth: the record is the plain fit.
        let (plain, _) = fit_node(inputs(serde_json::json!({ "known": false })));
        assert!(plain.get("truth").is_none() && plain.get("error_percent").is_none(), "{plain}");
        // A malformed truth names the port.
        let mut bad = truth_record;
        bad["reduced_albedo"] = serde_json::json!([1.0]);
        let err = run(&DipoleFit, &[], inputs(bad)).unwrap_err().message;
        assert!(err.contains("truth") && err.contains("reduced_albedo"), "{err}");
    }

    #[test]
    fn projection_route_fits_a_system_whose_gram_matrix_is_singular() {
        // Two proportional columns, as a smooth basis's near-duplicate functions give: A^T A
        // is singular, and the fit must still recover the material from the other columns.
        let truth = material("apple").unwrap().dipoles(1.3);
        let (system, profile) = synthetic_with(&truth, &[], true, true);
        let (record, _) = fit_node(vec![("profile", Value::Profile(profile)), ("system", Value::System(system))]);
        for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
            println!("channel {c}: albedo error {ea:.2e}, extinction error {ee:.2e}");
            assert!(ea < 0.005 && ee < 0.02, "channel {c}: {ea} {ee}");
        }
    }

    #[test]
    fn projection_route_honours_dropped_columns() {
        let truth = material("apple").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&truth, &[BINS - 1, BINS - 2], true);
        let (record, _) = fit_node(vec![("profile", Value::Profile(profile)), ("system", Value::System(system))]);
        for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
            println!("apple, two columns dropped, channel {c}: albedo error {ea:.2e}, extinction error {ee:.2e}");
            assert!(ea < 0.005 && ee < 0.02, "channel {c}: {ea} {ee}");
        }
    }

    /// A profile holding only a dense Hermite sampling of each dipole.
    fn sampled_curve(dipoles: &[DipoleParams], radius: f64) -> Profile {
        let channels = dipoles
            .iter()
            .map(|d| {
                let n = 96;
                let knots: Vec<f64> = (0..n).map(|k| radius * (k as f64 / (n - 1) as f64).powi(2)).collect();
                let values = knots.iter().map(|&r| d.rd(r)).collect();
                let h = 1e-6;
                let slopes =
                    knots.iter().map(|&r| (d.rd(r + h) - d.rd((r - h).abs())) / (r + h - (r - h).abs())).collect();
                ChannelProfile { smooth: Some(HermiteCurve { knots, values, slopes }), ..Default::default() }
            })
            .collect();
        Profile { unit: DistanceUnit::Mm, channels }
    }

    #[test]
    fn curve_route_recovers_a_dipole_from_its_own_curve() {
        for name in ["apple", "potato", "ketchup"] {
            let truth = material(name).unwrap().dipoles(1.3);
            let (record, _) = fit_node(vec![("profile", Value::Profile(sampled_curve(&truth, 30.0)))]);
            assert_eq!(record["method"], "curve");
            for (c, (ea, ee)) in errors(&record, &truth).into_iter().enumerate() {
                println!("{name} curve channel {c}: albedo error {ea:.2e}, extinction error {ee:.2e}");
                assert!(ea < 1e-3 && ee < 1e-2, "{name} channel {c}: {ea} {ee}");
            }
        }
    }

    #[test]
    fn a_fit_pressed_against_the_albedo_bound_still_finds_the_best_extinction() {
        // Data with a longer tail than any dipole of their decay: the best fit wants an
        // albedo above 1 and rests on its bound, where the extinction must still be refined,
        // not left where the start grid put it (steps of about 10 %).
        let d = DipoleParams { sigma_s_prime: 1.7, sigma_a: 1e-4, eta: 1.3 };
        let support = 30.0;
        for free_scale in [false, true] {
            let n = 256;
            let nodes: Vec<f64> = (0..n).map(|j| (j as f64 + 0.5) / n as f64 * support).collect();
            let target = nodes.iter().map(|&r| r * d.rd(r) * (1.0 + r / 3.0)).collect();
            let obj = Objective { scale: nodes.clone(), nodes, map: None, target, length: support, free_scale };
            let f = fit(&obj, 1.3).unwrap();
            let theta =
                [f.dipole.sigma_t_prime().ln(), (f.dipole.reduced_albedo() / (1.0 - f.dipole.reduced_albedo())).ln()];
            assert!(theta[1] > bounds(support)[1].1 - 1e-6, "the albedo should rest on its bound: {theta:?}");
            assert_eq!(f.ends, [None, Some(End::Upper)], "{theta:?}");
            let warnings = bound_warnings(2, &f, "mm");
            assert_eq!(warnings.len(), 1, "{warnings:?}");
            assert!(
                warnings[0].starts_with("channel 2 (B): the fitted reduced albedo is 0.999999998, at the upper end")
                    && warnings[0].contains("doubtful"),
                "{warnings:?}"
            );
            let mut work = Work::default();
            let best = work.cost(&obj, theta, 1.3);
            for step in [1e-3, 1e-2, 3e-2] {
                for sign in [-1.0, 1.0] {
                    let c = work.cost(&obj, [theta[0] + sign * step, theta[1]], 1.3);
                    assert!(
                        c >= best * (1.0 - 1e-9),
                        "free scale {free_scale}: ln sigma_t' {sign} * {step} lowers the misfit {best} to {c}"
                    );
                }
            }
        }
    }

    #[test]
    fn free_scale_recovers_a_dipole_from_its_shape_whatever_the_lights_power() {
        for name in ["apple", "marble"] {
            let truth = material(name).unwrap().dipoles(1.3);
            // A single photo's profile is known up to the light's power: here 1/300 of the truth.
            let dim = sampled_curve(&truth, 30.0).scaled(1.0);
            let dim = Profile {
                channels: dim
                    .channels
                    .into_iter()
                    .map(|mut ch| {
                        let curve = ch.smooth.as_mut().unwrap();
                        curve.values.iter_mut().chain(curve.slopes.iter_mut()).for_each(|v| *v /= 300.0);
                        ch
                    })
                    .collect(),
                ..dim
            };
            let out = run(
                &DipoleFit,
                &[("free_scale", ron::Value::Bool(true))],
                vec![("profile", Value::Profile(dim.clone()))],
            )
            .unwrap();
            let Value::Record(Record(record)) = &out["dipole"] else { panic!() };
            for (c, (ea, ee)) in errors(record, &truth).into_iter().enumerate() {
                let amplitude = record["amplitude"][c].as_f64().unwrap();
                println!("{name} free-scale channel {c}: albedo error {ea:.2e}, extinction error {ee:.2e}, amplitude {amplitude:.4e}");
                assert!(ea < 1e-3 && ee < 1e-2, "{name} channel {c}: {ea} {ee}");
                assert!((amplitude * 300.0 - 1.0).abs() < 1e-2, "{name} channel {c}: amplitude {amplitude}");
            }
            // Without the free amplitude the dim profile is a different material.
            let (fixed, _) = fit_node(vec![("profile", Value::Profile(dim))]);
            assert!(errors(&fixed, &truth).iter().any(|(ea, _)| *ea > 1e-2));
        }
    }

    #[test]
    fn coefficient_keys_name_the_profiles_distance_unit() {
        let truth = material("apple").unwrap().dipoles(1.3);
        let widths = Profile { unit: DistanceUnit::ObjectWidth, ..sampled_curve(&truth, 30.0) };
        let (record, _) = fit_node(vec![("profile", Value::Profile(widths))]);
        assert_eq!(record["distance_unit"], "object_width");
        for key in ["reduced_extinction", "sigma_s_prime", "sigma_a"] {
            assert!(record[format!("{key}_per_object_width")].is_array(), "{key} per object width: {record}");
            assert!(record.get(format!("{key}_per_mm")).is_none(), "{key} is not per mm: {record}");
        }
        let (record, _) = fit_node(vec![("profile", Value::Profile(sampled_curve(&truth, 30.0)))]);
        assert!(record["reduced_extinction_per_mm"].is_array());
    }

    #[test]
    fn a_system_without_projection_falls_back_to_the_curve() {
        let truth = material("potato").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&truth, &[], false);
        let inputs = vec![("profile", Value::Profile(profile.clone())), ("system", Value::System(system))];
        let (out, warnings) = crate::fit::test_util::run_warned(&DipoleFit, &[], inputs).unwrap();
        let Value::Record(Record(record)) = &out["dipole"] else { panic!() };
        assert_eq!(record["method"], "curve");
        // The raw bins' steps fit a smooth dipole poorly, and the fit says so too.
        let (system_warnings, others): (Vec<&String>, Vec<&String>) =
            warnings.iter().partition(|w| w.contains("input `system`"));
        assert_eq!(system_warnings.len(), 1, "{warnings:?}");
        assert!(system_warnings[0].contains("projection: true"), "{warnings:?}");
        assert!(others.iter().all(|w| w.contains("misses the estimated profile")), "{warnings:?}");
        // Without a system, fitting the curve is what was asked for: no warning about it.
        let (_, none) =
            crate::fit::test_util::run_warned(&DipoleFit, &[], vec![("profile", Value::Profile(profile))]).unwrap();
        assert!(none.iter().all(|w| !w.contains("input `system`")), "{none:?}");
    }

    #[test]
    fn a_profile_no_dipole_explains_is_an_error_not_a_result() {
        // All the energy far out, none near: a ring, not a diffusion profile (what an image of
        // negative or absurd radiance solves to).
        let n = 96;
        let knots: Vec<f64> = (0..n).map(|k| 30.0 * k as f64 / (n - 1) as f64).collect();
        let values: Vec<f64> = knots.iter().map(|&r| if (24.0..26.0).contains(&r) { 1.0 } else { 0.0 }).collect();
        let slopes = vec![0.0; n];
        let curve = HermiteCurve { knots, values, slopes };
        let channels = (0..3).map(|_| ChannelProfile { smooth: Some(curve.clone()), ..Default::default() }).collect();
        let profile = Profile { unit: DistanceUnit::Mm, channels };
        let err = crate::fit::test_util::run_warned(&DipoleFit, &[], vec![("profile", Value::Profile(profile))])
            .unwrap_err()
            .message;
        assert!(err.contains("explains almost none of the profile"), "{err}");
    }

    #[test]
    fn eta_input_wins_over_the_parameter() {
        let truth = material("apple").unwrap().dipoles(1.5);
        let (record, out) = fit_node(vec![
            ("profile", Value::Profile(sampled_curve(&truth, 30.0))),
            ("eta", Value::Scalar(Scalar(1.5))),
        ]);
        assert_eq!(record["eta"], 1.5);
        assert!(out.channels.iter().all(|c| c.dipole.unwrap().eta == 1.5));
        for (ea, ee) in errors(&record, &truth) {
            assert!(ea < 1e-3 && ee < 1e-2);
        }
    }

    #[test]
    fn bad_inputs_are_clear_errors() {
        let truth = material("apple").unwrap().dipoles(1.3);
        let (system, profile) = synthetic(&truth, &[], true);

        let mut two = profile.clone();
        two.channels.pop();
        let e = run(&DipoleFit, &[], vec![("profile", Value::Profile(two)), ("system", Value::System(system.clone()))])
            .unwrap_err();
        assert!(e.message.contains("system") && e.message.contains("3 channels"), "{e}");

        let mut nan = profile.clone();
        nan.channels[1].raw.as_mut().unwrap().1[2] = f64::NAN;
        let e = run(&DipoleFit, &[], vec![("profile", Value::Profile(nan)), ("system", Value::System(system.clone()))])
            .unwrap_err();
        assert!(e.message.contains("channel 1") && e.message.contains("NaN"), "{e}");

        let scaled = profile.scaled(2.0);
        let e = run(&DipoleFit, &[], vec![("profile", Value::Profile(scaled)), ("system", Value::System(system))])
            .unwrap_err();
        assert!(e.message.contains("basis"), "{e}");

        let empty = Profile { unit: DistanceUnit::Mm, channels: vec![ChannelProfile::default()] };
        let e = run(&DipoleFit, &[], vec![("profile", Value::Profile(empty))]).unwrap_err();
        assert!(e.message.contains("channel 0"), "{e}");

        let e = run(
            &DipoleFit,
            &[],
            vec![("profile", Value::Profile(profile.clone())), ("eta", Value::Scalar(Scalar(0.5)))],
        )
        .unwrap_err();
        assert!(e.message.contains("eta"), "{e}");
        let params = crate::fit::test_util::params(&DipoleFit, &[("eta", float(f64::NAN))]);
        assert!(DipoleFit.check_params(&params).unwrap_err().message.contains("eta"));
    }
}
