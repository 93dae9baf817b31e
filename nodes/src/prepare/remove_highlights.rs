//! `remove_highlights`: the usable set I ⊆ O of Section 3.1. Following \[KRFB06\], the start
//! of the highlights is the minimum of the derivative of the (smoothed) luminance histogram
//! of the object; brighter pixels leave I.

use bssrdf_api::node::Outputs;
use bssrdf_api::{luminance, Grid, ImageValue, MaskValue, Node, NodeError, ParamSpec, Params, PortSpec, RunContext};
use bssrdf_api::{Value, ValueType};
use serde::Deserialize;

pub struct RemoveHighlights;

/// Removing more of the object than this is taken as a misread histogram (a shadowed
/// region forming the main mode, say) rather than highlights.
const MAX_REMOVED_SHARE: f64 = 0.2;

#[derive(Deserialize)]
struct P {
    enabled: bool,
    bins: i64,
    smoothing: f64,
}

impl P {
    fn validate(&self) -> Result<(), NodeError> {
        if !(4..=1 << 20).contains(&self.bins) {
            return Err(NodeError::param("bins", format!("must be in [4, 1048576], got {}", self.bins)));
        }
        if !(self.smoothing >= 0.0 && self.smoothing <= self.bins as f64) {
            return Err(NodeError::param(
                "smoothing",
                format!("must be in [0, bins] (a gaussian sigma in bins), got {}", self.smoothing),
            ));
        }
        Ok(())
    }
}

/// Gaussian blur of `h` with standard deviation `sigma` (in bins); `h` must be padded with
/// zeros by at least the kernel radius, ceil(4 sigma).
fn smooth(h: &[f64], sigma: f64) -> Vec<f64> {
    if sigma <= 0.0 {
        return h.to_vec();
    }
    let radius = (4.0 * sigma).ceil() as isize;
    let kernel: Vec<f64> = (-radius..=radius).map(|d| (-(d * d) as f64 / (2.0 * sigma * sigma)).exp()).collect();
    let total: f64 = kernel.iter().sum();
    (0..h.len() as isize)
        .map(|i| {
            (-radius..=radius)
                .filter_map(|d| {
                    let v = usize::try_from(i + d).ok().and_then(|j| h.get(j))?;
                    Some(v * kernel[(d + radius) as usize])
                })
                .sum::<f64>()
                / total
        })
        .collect()
}

/// The outcome of the histogram rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct HighlightSearch {
    /// Pixels brighter than this are highlights; `None` when the histogram shows none.
    pub threshold: Option<f64>,
    /// The share of pixels the steepest descent above the main mode would have removed,
    /// when that exceeded the plausible share and the search was confined to the brightest
    /// pixels instead.
    pub implausible_share: Option<f64>,
}

/// The \[KRFB06\] rule: the start of the highlights is the steepest descent (the minimum of
/// the derivative) of the smoothed luminance histogram.
///
/// The histogram spans [min, max] of `lums` in `bins` bins and is padded with empty bins on
/// both sides before smoothing, so that the fall to zero past the brightest pixel is a
/// descent like any other: in an image without highlights it is the steepest one, and the
/// threshold lands at the maximum (nothing is removed). Only descents above the main mode
/// count, so the rise of the dark side is never taken for a highlight. A descent that would
/// remove more than `max_share` of the pixels is not a highlight either (a large shadowed
/// region at one luminance forms the main mode, and its edge is the steepest descent of
/// all), so the search then keeps to the edges with at most `max_share` of the pixels above.
pub(crate) fn highlight_threshold(lums: &[f64], bins: usize, sigma: f64, max_share: f64) -> HighlightSearch {
    let none = HighlightSearch { threshold: None, implausible_share: None };
    let lo = lums.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = lums.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if hi <= lo || bins == 0 {
        return none;
    }
    let width = (hi - lo) / bins as f64;
    let pad = (4.0 * sigma).ceil() as usize + 1;
    let mut counts = vec![0usize; bins];
    for &l in lums {
        counts[(((l - lo) / width) as usize).min(bins - 1)] += 1;
    }
    // above[e]: pixels in bins e.. of the unpadded histogram, the ones an edge at the lower
    // side of bin e removes.
    let mut above = vec![0usize; bins + 1];
    for e in (0..bins).rev() {
        above[e] = above[e + 1] + counts[e];
    }
    let mut hist = vec![0.0; bins + 2 * pad];
    for (h, &c) in hist[pad..pad + bins].iter_mut().zip(&counts) {
        *h = c as f64;
    }
    let hist = smooth(&hist, sigma);
    let mode = (0..hist.len()).fold(0, |best, k| if hist[k] > hist[best] { k } else { best });
    // The descent between padded bins k and k + 1 is an edge at the lower side of bin
    // k + 1 - pad.
    let edge = |k: usize| (k + 1).saturating_sub(pad).min(bins);
    let share = |k: usize| above[edge(k)] as f64 / lums.len() as f64;
    let steepest = |allowed: &dyn Fn(usize) -> bool| {
        (mode..hist.len() - 1).filter(|&k| allowed(k)).fold(None, |best: Option<(usize, f64)>, k| {
            let d = hist[k + 1] - hist[k];
            match best {
                Some((_, bd)) if bd <= d => best,
                _ => Some((k, d)),
            }
        })
    };
    let Some((mut k, _)) = steepest(&|_| true) else { return none };
    let mut implausible_share = None;
    if share(k) > max_share {
        implausible_share = Some(share(k));
        match steepest(&|k| share(k) <= max_share) {
            Some((kk, _)) => k = kk,
            None => return HighlightSearch { threshold: None, implausible_share },
        }
    }
    let e = edge(k);
    let threshold = (e < bins).then_some(lo + e as f64 * width);
    HighlightSearch { threshold, implausible_share }
}

impl Node for RemoveHighlights {
    fn kind(&self) -> &'static str {
        "remove_highlights"
    }

    fn doc(&self) -> &'static str {
        "Finds the usable set I of object pixels by discarding highlights (Section 3.1, after [KRFB06]): the \
         luminance histogram of the matte, smoothed by a gaussian of `smoothing` bins, is searched above its main \
         mode for the minimum of its derivative, taken as the start of the highlights, and brighter pixels leave \
         I. Assumes highlights are the brightest, sparsely populated end of the histogram. Without highlights the \
         steepest descent is the histogram's own fall past its brightest pixels: nothing is lost when that fall \
         is sharp (plain shading), the brightest few percent when subsurface light makes it taper. A descent that \
         would remove more than 20% of the object is implausible as a highlight (a shadow at one luminance can \
         be the main mode): that is logged and only the brightest 20% are searched, keeping every pixel when \
         they show no highlight. Pixels with a non-finite value never enter I. Disabled, I is the matte."
    }

    fn version(&self) -> u32 {
        1
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("image", ValueType::Image, "Linear HDR photograph of the object."),
            PortSpec::input("matte", ValueType::Mask, "The object's pixels O."),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("usable", ValueType::Mask, "The usable pixels I ⊆ O, highlights removed.")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::bool("enabled", true, "Remove highlights; when false the usable set is the whole matte."),
            ParamSpec::int("bins", 128, "Number of bins of the luminance histogram over the matte."),
            ParamSpec::float("smoothing", 1.5, "Standard deviation, in bins, of the gaussian smoothing the histogram."),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        let p: P = params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))?;
        p.validate()
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        p.validate()?;
        let ImageValue(image) = ctx.input::<ImageValue>("image")?;
        let MaskValue(matte) = ctx.input::<MaskValue>("matte")?;
        if !image.same_size(matte) || image.data.len() != image.width * image.height || matte.data.len() != image.len()
        {
            return Err(NodeError::input(
                "matte",
                format!(
                    "is {}x{} ({} values) but the image is {}x{} ({} values)",
                    matte.width,
                    matte.height,
                    matte.data.len(),
                    image.width,
                    image.height,
                    image.data.len()
                ),
            ));
        }
        let object = matte.data.iter().filter(|&&m| m).count();
        if object == 0 {
            return Err(NodeError::input("matte", "is empty: the image has no object pixels"));
        }
        let mut out = Outputs::new();
        if !p.enabled {
            out.insert("usable".into(), Value::from(matte.clone()));
            return Ok(out);
        }

        let lum: Vec<Option<f64>> = image
            .data
            .iter()
            .zip(&matte.data)
            .map(|(rgb, &m)| {
                let l = luminance(*rgb) as f64;
                (m && rgb.iter().all(|c| c.is_finite()) && l.is_finite()).then_some(l)
            })
            .collect();
        let finite: Vec<f64> = lum.iter().flatten().copied().collect();
        if finite.is_empty() {
            return Err(NodeError::input("image", "no pixel of the matte has a finite value"));
        }
        if finite.len() < object {
            tracing::info!(pixels = object - finite.len(), "remove_highlights: non-finite object pixels left out of I");
        }

        let search = highlight_threshold(&finite, p.bins as usize, p.smoothing, MAX_REMOVED_SHARE);
        if let Some(share) = search.implausible_share {
            tracing::info!(
                share,
                threshold = search.threshold,
                "remove_highlights: the steepest descent above the histogram's main mode would remove {:.1}% of \
                 the object, more than the plausible {:.0}%, so it is not the start of a highlight (a shadowed \
                 region at one luminance, say); only the brightest {:.0}% were searched",
                100.0 * share,
                100.0 * MAX_REMOVED_SHARE,
                100.0 * MAX_REMOVED_SHARE
            );
        }
        let threshold = search.threshold;
        if let Some(t) = threshold {
            let removed = finite.iter().filter(|&&l| l > t).count();
            tracing::debug!(threshold = t, removed, object, "remove_highlights: highlight pixels removed");
        }
        let usable = lum.iter().map(|l| l.is_some_and(|l| threshold.is_none_or(|t| l <= t))).collect();
        out.insert("usable".into(), Value::from(Grid::from_vec(matte.width, matte.height, usable)));
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::testing::{float, run};
    use bssrdf_api::{Image, Mask};

    const N: usize = 96;

    fn disk() -> Mask {
        let c = N as f64 / 2.0;
        let data = (0..N * N)
            .map(|i| {
                let (r, col) = ((i / N) as f64 + 0.5 - c, (i % N) as f64 + 0.5 - c);
                r * r + col * col < 40.0 * 40.0
            })
            .collect();
        Grid::from_vec(N, N, data)
    }

    fn usable(image: &Image, matte: &Mask, overrides: &[(&str, ron::Value)]) -> Mask {
        let out = run(
            &RemoveHighlights,
            overrides,
            vec![("image", Value::from(image.clone())), ("matte", Value::from(matte.clone()))],
        )
        .unwrap();
        match &out["usable"] {
            Value::Mask(MaskValue(m)) => m.clone(),
            other => panic!("usable is {}", other.value_type()),
        }
    }

    fn removed_share(matte: &Mask, usable: &Mask) -> f64 {
        assert!(usable.data.iter().zip(&matte.data).all(|(u, m)| !u || *m), "I is not a subset of O");
        let object = matte.data.iter().filter(|m| **m).count();
        let kept = usable.data.iter().filter(|u| **u).count();
        (object - kept) as f64 / object as f64
    }

    /// A diffuse gradient across the disk, plus a gaussian specular blob.
    fn blob_image() -> (Image, Vec<f64>) {
        let mut blob = vec![0.0; N * N];
        let data = (0..N * N)
            .map(|i| {
                let (row, col) = ((i / N) as f64, (i % N) as f64);
                let v = 0.2 + 0.4 * col / (N - 1) as f64;
                let d2 = (row - 38.0).powi(2) + (col - 56.0).powi(2);
                blob[i] = 4.0 * (-d2 / (2.0 * 4.0 * 4.0)).exp();
                let s = blob[i] as f32;
                [v as f32 + s, 0.9 * v as f32 + s, 0.8 * v as f32 + s]
            })
            .collect();
        (Grid::from_vec(N, N, data), blob)
    }

    #[test]
    fn removes_a_specular_blob_on_a_diffuse_gradient() {
        let matte = disk();
        let (image, blob) = blob_image();
        let u = usable(&image, &matte, &[]);
        for (i, b) in blob.iter().enumerate() {
            assert!(!(matte.data[i] && *b > 0.5 && u.data[i]), "highlight pixel {i} (blob {b:.2}) kept");
        }
        let diffuse = (0..N * N).filter(|&i| matte.data[i] && blob[i] < 0.01).count();
        let diffuse_removed = (0..N * N).filter(|&i| matte.data[i] && blob[i] < 0.01 && !u.data[i]).count();
        assert!((diffuse_removed as f64) < 0.02 * diffuse as f64, "{diffuse_removed} of {diffuse} diffuse removed");
        let share = removed_share(&matte, &u);
        assert!(share > 0.005 && share < 0.1, "removed {share}");
    }

    #[test]
    fn keeps_a_smoothly_shaded_sphere_without_highlights() {
        let matte = disk();
        let l = [0.3f64, 0.4, (1.0f64 - 0.09 - 0.16).sqrt()];
        let data = (0..N * N)
            .map(|i| {
                let (y, x) =
                    (((N / 2) as f64 - (i / N) as f64 - 0.5) / 40.0, ((i % N) as f64 + 0.5 - (N / 2) as f64) / 40.0);
                let z = (1.0 - x * x - y * y).max(0.0).sqrt();
                let v = (0.05 + 0.8 * (x * l[0] + y * l[1] + z * l[2]).max(0.0)) as f32;
                [v, 0.7 * v, 0.5 * v]
            })
            .collect();
        let image = Grid::from_vec(N, N, data);
        let lums: Vec<f64> = (0..N * N).filter(|&i| matte.data[i]).map(|i| luminance(image.data[i]) as f64).collect();
        // The rule itself, not the 20% safeguard, must find nothing to remove.
        let search = highlight_threshold(&lums, 128, 1.5, MAX_REMOVED_SHARE);
        let by_rule = search.threshold.map_or(0, |t| lums.iter().filter(|&&l| l > t).count());
        assert!((by_rule as f64) < 0.02 * lums.len() as f64, "rule removes {by_rule} of {}", lums.len());
        // The shadowed part, all at the ambient level, is the main mode: its edge is the
        // steepest descent, and would take the lit side.
        assert!(search.implausible_share.is_some_and(|s| s > 0.5), "{search:?}");
        assert!(removed_share(&matte, &usable(&image, &matte, &[])) < 0.02);
    }

    #[test]
    fn a_dark_main_mode_does_not_take_the_lit_half() {
        let matte = disk();
        // Two flat halves: the steepest descent above the (dark) mode would take the lit half.
        let data = (0..N * N).map(|i| if i % N < N / 2 + 1 { [0.1f32; 3] } else { [1.0; 3] }).collect();
        let image = Grid::from_vec(N, N, data);
        let u = usable(&image, &matte, &[]);
        assert_eq!(u, matte);
    }

    #[test]
    fn finds_a_highlight_on_a_sphere_with_a_shadowed_side() {
        let matte = disk();
        let l = [-0.5f64, 0.0, 0.75f64.sqrt()];
        let mut specular = vec![0.0; N * N];
        let data = (0..N * N)
            .map(|i| {
                let (y, x) =
                    (((N / 2) as f64 - (i / N) as f64 - 0.5) / 40.0, ((i % N) as f64 + 0.5 - (N / 2) as f64) / 40.0);
                let z = (1.0 - x * x - y * y).max(0.0).sqrt();
                let ndotl = x * l[0] + y * l[1] + z * l[2];
                // Blinn-Phong about the half vector of the light and the view (0, 0, 1).
                let h = [l[0], l[1], l[2] + 1.0];
                let hn = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt();
                let ndoth = ((x * h[0] + y * h[1] + z * h[2]) / hn).max(0.0);
                specular[i] = 3.0 * ndoth.powi(200);
                let v = (0.02 + 0.5 * ndotl.max(0.0) + specular[i]) as f32;
                [v, v, v]
            })
            .collect();
        let image = Grid::from_vec(N, N, data);
        let u = usable(&image, &matte, &[]);
        let share = removed_share(&matte, &u);
        assert!(share > 0.0 && share < 0.05, "removed {share}");
        for (i, s) in specular.iter().enumerate() {
            assert!(!(matte.data[i] && *s > 0.5 && u.data[i]), "highlight pixel {i} (specular {s:.2}) kept");
        }
    }

    #[test]
    fn disabled_returns_the_matte_and_non_finite_pixels_leave_i() {
        let matte = disk();
        let (mut image, _) = blob_image();
        assert_eq!(usable(&image, &matte, &[("enabled", ron::Value::Bool(false))]), matte);
        let centre = (N / 2) * N + N / 2;
        image.data[centre] = [f32::NAN, 0.0, 0.0];
        let u = usable(&image, &matte, &[("smoothing", float(0.0))]);
        assert!(matte.data[centre] && !u.data[centre]);
    }

    #[test]
    fn uniform_image_keeps_everything() {
        let matte = disk();
        let image = Grid::filled(N, N, [0.5f32; 3]);
        assert_eq!(usable(&image, &matte, &[]), matte);
    }

    #[test]
    fn bad_inputs_are_errors_naming_the_port() {
        let image: Image = Grid::filled(4, 4, [0.5f32; 3]);
        let small: Mask = Grid::filled(3, 4, true);
        let err =
            run(&RemoveHighlights, &[], vec![("image", Value::from(image.clone())), ("matte", Value::from(small))])
                .unwrap_err();
        assert!(err.message.contains("input `matte`"), "{}", err.message);
        let empty: Mask = Grid::filled(4, 4, false);
        let err = run(&RemoveHighlights, &[], vec![("image", Value::from(image)), ("matte", Value::from(empty))])
            .unwrap_err();
        assert!(err.message.contains("empty"), "{}", err.message);
        let params = crate::solve::testing::params_for(&RemoveHighlights, &[("bins", crate::solve::testing::int(1))]);
        assert!(RemoveHighlights.check_params(&params).unwrap_err().message.contains("`bins`"));
        let params = crate::solve::testing::params_for(&RemoveHighlights, &[("smoothing", float(-1.0))]);
        assert!(RemoveHighlights.check_params(&params).unwrap_err().message.contains("`smoothing`"));
    }
}
