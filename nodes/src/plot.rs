//! Plots of diffusion profiles (plotters, with an embedded font).
//!
//! plotters is built without its PNG encoder, so charts are drawn into an RGB byte buffer
//! and encoded with [`crate::imageio::encode_png_rgb8`]. The font is embedded so that plots
//! look the same on every machine and need no system font.

/// The version of profile plots: composed into the version of every kind that runs this code;
/// bump it when a change here changes any result.
pub const VERSION: u32 = 1;

use std::ops::Range;
use std::sync::OnceLock;

use bssrdf_api::{BasisKind, NodeError, Profile};
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::coord::Shift;
use plotters::prelude::*;

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// Default plot size in pixels.
pub const WIDTH: u32 = 900;
pub const HEIGHT: u32 = 600;

/// Colours of the R, G, B channels.
pub const CHANNEL_COLORS: [[u8; 3]; 3] = [[200, 30, 30], [20, 140, 40], [30, 60, 210]];
pub const CHANNEL_NAMES: [&str; 3] = ["r", "g", "b"];

fn register_font() -> Result<(), NodeError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err(NodeError::new("plot: the embedded font could not be loaded"))
    }
}

/// How one series is drawn.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    /// A polyline through (x, y).
    Line(Vec<(f64, f64)>),
    /// Horizontal segments (x_from, x_to, y), e.g. piecewise-constant bins.
    Steps(Vec<(f64, f64, f64)>),
    /// Filled circles at (x, y).
    Markers(Vec<(f64, f64)>),
    /// A dashed polyline: a reference curve (the true profile) under the estimate.
    Dashed(Vec<(f64, f64)>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub label: String,
    pub color: [u8; 3],
    pub shape: Shape,
}

/// A 2-D chart of several series over a shared x range starting at 0.
#[derive(Clone, Debug, PartialEq)]
pub struct Plot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Logarithmic y axis; non-positive values are left out.
    pub log_y: bool,
    pub series: Vec<Series>,
}

impl Shape {
    fn ys(&self) -> Vec<f64> {
        match self {
            Shape::Line(p) | Shape::Markers(p) | Shape::Dashed(p) => p.iter().map(|p| p.1).collect(),
            Shape::Steps(s) => s.iter().map(|s| s.2).collect(),
        }
    }
    fn xs(&self) -> Vec<f64> {
        match self {
            Shape::Line(p) | Shape::Markers(p) | Shape::Dashed(p) => p.iter().map(|p| p.0).collect(),
            Shape::Steps(s) => s.iter().flat_map(|s| [s.0, s.1]).collect(),
        }
    }
}

/// The y range of the chart: linear includes 0, logarithmic spans the positive values but at
/// most `LOG_DECADES` decades, because dipole tails reach 1e-30 and would flatten the rest.
fn y_range(plot: &Plot) -> Option<Range<f64>> {
    const LOG_DECADES: f64 = 8.0;
    let ys: Vec<f64> = plot.series.iter().flat_map(|s| s.shape.ys()).filter(|y| y.is_finite()).collect();
    if plot.log_y {
        let pos: Vec<f64> = ys.into_iter().filter(|y| *y > 0.0).collect();
        let hi = pos.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        if !hi.is_finite() {
            return None;
        }
        let lo = pos.iter().cloned().fold(f64::INFINITY, f64::min).max(hi * 10f64.powf(-LOG_DECADES));
        let (lo, hi) = if lo >= hi { (hi / 10.0, hi * 10.0) } else { (lo / 1.5, hi * 1.5) };
        Some(lo..hi)
    } else {
        let lo = ys.iter().cloned().fold(0.0, f64::min);
        let hi = ys.iter().cloned().fold(0.0, f64::max);
        let span = if hi > lo { hi - lo } else { 1.0 };
        Some(lo - if lo < 0.0 { 0.05 * span } else { 0.0 }..hi + 0.05 * span)
    }
}

/// Split a polyline into the runs that can be drawn in `y`, so a log plot breaks at zeros.
fn drawable_runs(points: &[(f64, f64)], y: &Range<f64>, log: bool) -> Vec<Vec<(f64, f64)>> {
    let mut runs = vec![];
    let mut run = vec![];
    for &(px, py) in points {
        let ok = px.is_finite() && py.is_finite() && (!log || py >= y.start);
        if ok {
            run.push((px, py.min(y.end)));
        } else if !run.is_empty() {
            runs.push(std::mem::take(&mut run));
        }
    }
    if !run.is_empty() {
        runs.push(run);
    }
    runs
}

/// Draw `plot` and encode it as PNG. With it, the warning a node should report when the
/// plot cannot be drawn as asked (a log axis without a positive value is drawn linear).
pub fn render_png(plot: &Plot, width: u32, height: u32) -> Result<(Vec<u8>, Option<String>), NodeError> {
    register_font()?;
    let xs: Vec<f64> = plot.series.iter().flat_map(|s| s.shape.xs()).filter(|x| x.is_finite()).collect();
    let x_hi = xs.iter().cloned().fold(0.0, f64::max);
    let x = 0.0..if x_hi > 0.0 { x_hi } else { 1.0 };
    let mut plot = plot.clone();
    let mut warning = None;
    let y = match y_range(&plot) {
        Some(y) => y,
        None => {
            warning = Some(format!(
                "the plot `{}` is drawn on a linear axis, not the log axis asked for: none of its values is \
                 positive, which no diffusion profile is. Check the profile it shows (and the solver's \
                 diagnostics).",
                plot.title
            ));
            plot.log_y = false;
            y_range(&plot).unwrap_or(0.0..1.0)
        }
    };
    let mut buffer = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (width, height)).into_drawing_area();
        let drawn = if plot.log_y {
            draw(&root, &plot, x, y.clone(), y.log_scale())
        } else {
            draw(&root, &plot, x, y.clone(), y)
        };
        drawn.map_err(|e| NodeError::new(format!("plot `{}`: {e}", plot.title)))?;
        root.present().map_err(|e| NodeError::new(format!("plot `{}`: {e}", plot.title)))?;
    }
    Ok((crate::imageio::encode_png_rgb8(width as usize, height as usize, &buffer)?, warning))
}

/// A tick value with at most three significant digits, in exponent form when tiny or huge
/// (log axes otherwise print `9.999999999e-5`).
fn tick_label(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if !(1e-3..1e4).contains(&a) {
        let s = format!("{v:.2e}");
        let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
        let mantissa = mantissa.trim_end_matches('0').trim_end_matches('.');
        format!("{mantissa}e{exp}")
    } else {
        let digits = (2 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.digits$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    }
}

fn text(e: impl std::fmt::Display) -> String {
    e.to_string()
}

fn draw<Y>(
    root: &DrawingArea<BitMapBackend, Shift>,
    plot: &Plot,
    x: Range<f64>,
    y_bounds: Range<f64>,
    y: Y,
) -> Result<(), String>
where
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: ValueFormatter<f64>,
{
    root.fill(&WHITE).map_err(text)?;
    let mut chart = ChartBuilder::on(root)
        .caption(&plot.title, (FAMILY, 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(84)
        .build_cartesian_2d(x, y)
        .map_err(text)?;
    chart
        .configure_mesh()
        .x_desc(&plot.x_label)
        .y_desc(&plot.y_label)
        .y_label_formatter(&|v: &f64| tick_label(*v))
        .x_label_formatter(&|v: &f64| tick_label(*v))
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 16))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(text)?;
    for series in &plot.series {
        let [r, g, b] = series.color;
        let color = RGBColor(r, g, b);
        let legend_color = color;
        let annotation = match &series.shape {
            Shape::Line(points) => chart
                .draw_series(
                    drawable_runs(points, &y_bounds, plot.log_y)
                        .into_iter()
                        .map(|run| PathElement::new(run, color.stroke_width(2))),
                )
                .map_err(text)?,
            Shape::Dashed(points) => chart
                .draw_series(
                    drawable_runs(points, &y_bounds, plot.log_y)
                        .into_iter()
                        .map(|run| plotters::element::DashedPathElement::new(run, 6, 4, color.stroke_width(2))),
                )
                .map_err(text)?,
            Shape::Steps(steps) => chart
                .draw_series(steps.iter().filter(|s| s.2.is_finite() && (!plot.log_y || s.2 >= y_bounds.start)).map(
                    |&(a, b, v)| {
                        PathElement::new(
                            vec![(a, v.min(y_bounds.end)), (b, v.min(y_bounds.end))],
                            color.mix(0.6).stroke_width(3),
                        )
                    },
                ))
                .map_err(text)?,
            Shape::Markers(points) => chart
                .draw_series(
                    drawable_runs(points, &y_bounds, plot.log_y)
                        .into_iter()
                        .flatten()
                        .map(|p| Circle::new(p, 4, color.mix(0.7).filled())),
                )
                .map_err(text)?,
        };
        let is_line = matches!(series.shape, Shape::Line(_) | Shape::Dashed(_));
        annotation.label(&series.label).legend(move |(lx, ly)| {
            let style = if is_line { legend_color.stroke_width(2) } else { legend_color.mix(0.6).stroke_width(4) };
            PathElement::new(vec![(lx, ly), (lx + 20, ly)], style)
        });
    }
    chart
        .configure_series_labels()
        .label_font((FAMILY, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(text)?;
    Ok(())
}

/// The chart of a profile: per channel the raw expansion (steps over piecewise-constant
/// bins, markers at the bin centres for other bases) and the sampled curve `samples[c]`
/// (r, Rd(r)) as a line.
pub fn profile_plot(profile: &Profile, samples: &[(Vec<f64>, Vec<f64>)], log_y: bool, title: &str) -> Plot {
    let unit = profile.unit.as_str();
    let mut series = vec![];
    for (c, channel) in profile.channels.iter().enumerate() {
        let color = CHANNEL_COLORS[c % 3];
        let name = CHANNEL_NAMES.get(c).copied().unwrap_or("?");
        if let Some((basis, weights)) = &channel.raw {
            let shape = if basis.kind == BasisKind::PiecewiseConstant {
                let width = basis.radius / basis.count.max(1) as f64;
                Shape::Steps(
                    weights.iter().enumerate().map(|(h, w)| (h as f64 * width, (h + 1) as f64 * width, *w)).collect(),
                )
            } else {
                Shape::Markers(
                    (0..basis.count)
                        .map(|h| (basis.bin_center(h), basis.expand(weights, basis.bin_center(h))))
                        .collect(),
                )
            };
            series.push(Series { label: format!("{name}: raw ({})", basis.kind.name()), color, shape });
        }
        if let Some((r, rd)) = samples.get(c) {
            let source = if channel.smooth.is_some() {
                "smoothed"
            } else if channel.dipole.is_some() {
                "dipole"
            } else {
                "raw expansion"
            };
            if channel.smooth.is_some() || channel.dipole.is_some() || channel.raw.is_some() {
                let points = r.iter().cloned().zip(rd.iter().cloned()).collect();
                series.push(Series { label: format!("{name}: {source}"), color, shape: Shape::Line(points) });
            }
        }
    }
    Plot {
        title: title.to_string(),
        x_label: format!("distance r [{unit}]"),
        y_label: format!("Rd(r) [1/{unit}^2]"),
        log_y,
        series,
    }
}

/// `plot` with one dashed reference curve per channel, in the channel's colour: the true
/// profile a capture was made with, under the estimate.
pub fn add_reference(plot: &mut Plot, label: &str, curves: &[(Vec<f64>, Vec<f64>)]) {
    for (c, (r, rd)) in curves.iter().enumerate() {
        let name = CHANNEL_NAMES.get(c).copied().unwrap_or("?");
        plot.series.push(Series {
            label: format!("{name}: {label}"),
            color: CHANNEL_COLORS[c % 3],
            shape: Shape::Dashed(r.iter().copied().zip(rd.iter().copied()).collect()),
        });
    }
}

/// Distinct colours for the variants of a sweep, cycled.
const VARIANT_COLORS: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
];

/// A sweep's variants' profiles on one chart: per variant, the luminance of the curve its
/// `profile.json` samples (0.2126 R, 0.7152 G and 0.0722 B), so that the shapes of a dozen
/// variants stay readable. `profiles` pairs a variant's name with its profile.json; a
/// document without three sampled channels on one r grid is left out. `None` without any.
pub fn sweep_plot(profiles: &[(String, serde_json::Value)], log_y: bool) -> Option<Plot> {
    let numbers = |v: &serde_json::Value| -> Option<Vec<f64>> { v.as_array()?.iter().map(|x| x.as_f64()).collect() };
    let curve = |doc: &serde_json::Value| -> Option<(String, Vec<(f64, f64)>)> {
        let channels = doc["channels"].as_array().filter(|c| c.len() == 3)?;
        let r = numbers(&channels[0]["r"])?;
        let rd: Vec<Vec<f64>> = channels.iter().map(|c| numbers(&c["rd"])).collect::<Option<_>>()?;
        if rd.iter().any(|v| v.len() != r.len()) || channels.iter().any(|c| numbers(&c["r"]).as_ref() != Some(&r)) {
            return None;
        }
        let luminance = (0..r.len()).map(|i| (r[i], 0.2126 * rd[0][i] + 0.7152 * rd[1][i] + 0.0722 * rd[2][i]));
        Some((doc["distance_unit"].as_str()?.to_string(), luminance.collect()))
    };
    let mut unit = None;
    let mut series = vec![];
    for (variant, doc) in profiles {
        let Some((u, points)) = curve(doc) else { continue };
        // One axis: a variant in other units than the first would mislead.
        if *unit.get_or_insert_with(|| u.clone()) != u {
            continue;
        }
        series.push(Series {
            label: variant.clone(),
            color: VARIANT_COLORS[series.len() % VARIANT_COLORS.len()],
            shape: Shape::Line(points),
        });
    }
    let unit = unit?;
    Some(Plot {
        title: format!("the variants' profiles (luminance), {} axis", if log_y { "log" } else { "linear" }),
        x_label: format!("distance r [{unit}]"),
        y_label: format!("Rd(r) [1/{unit}^2]"),
        log_y,
        series,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use bssrdf_api::{Basis, ChannelProfile, DipoleParams, DistanceUnit};

    fn decode(png: &[u8]) -> image::RgbImage {
        image::load_from_memory_with_format(png, image::ImageFormat::Png).unwrap().to_rgb8()
    }

    type Samples = Vec<(Vec<f64>, Vec<f64>)>;

    fn test_profile() -> (Profile, Samples) {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 10, radius: 5.0 };
        let channels: Vec<ChannelProfile> = (0..3)
            .map(|c| {
                let d = DipoleParams { sigma_s_prime: 1.0 + c as f64, sigma_a: 0.01, eta: 1.3 };
                let w = (0..10).map(|h| d.rd(basis.bin_center(h))).collect();
                ChannelProfile { raw: Some((basis, w)), smooth: None, dipole: Some(d) }
            })
            .collect();
        let samples = channels
            .iter()
            .map(|ch| {
                let r: Vec<f64> = (0..100).map(|i| 5.0 * i as f64 / 99.0).collect();
                let rd = r.iter().map(|&r| ch.eval(r)).collect();
                (r, rd)
            })
            .collect();
        (Profile { unit: DistanceUnit::Mm, channels }, samples)
    }

    #[test]
    fn profile_plot_is_not_blank_and_uses_channel_colours() {
        let (profile, samples) = test_profile();
        for log in [false, true] {
            let plot = profile_plot(&profile, &samples, log, "test");
            assert_eq!(plot.series.len(), 6);
            assert!(plot.x_label.contains("mm"));
            let (png, warning) = render_png(&plot, WIDTH, HEIGHT).unwrap();
            assert_eq!(warning, None);
            let img = decode(&png);
            assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
            let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
            assert!(non_white > 5000, "only {non_white} drawn pixels");
            for [r, g, b] in CHANNEL_COLORS {
                let near =
                    img.pixels().filter(|p| p.0.iter().zip([r, g, b]).all(|(a, b)| (*a as i32 - b as i32).abs() < 8));
                assert!(near.count() > 100, "colour {r},{g},{b} missing (log {log})");
            }
        }
    }

    #[test]
    fn log_plot_without_positive_values_falls_back() {
        let plot = Plot {
            title: "zeros".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            log_y: true,
            series: vec![Series {
                label: "z".into(),
                color: [0, 0, 0],
                shape: Shape::Line(vec![(0.0, 0.0), (1.0, -1.0)]),
            }],
        };
        let (png, warning) = render_png(&plot, 300, 200).unwrap();
        assert_eq!(decode(&png).dimensions(), (300, 200));
        let warning = warning.expect("the fallback is a warning");
        assert!(warning.contains("`zeros`") && warning.contains("linear axis"), "{warning}");
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick_label(9.999999999e-5), "1e-4");
        assert_eq!(tick_label(2.5e-7), "2.5e-7");
        assert_eq!(tick_label(0.0), "0");
        assert_eq!(tick_label(0.1), "0.1");
        assert_eq!(tick_label(12.0), "12");
        assert_eq!(tick_label(0.125), "0.125");
        assert_eq!(tick_label(0.30000000000000004), "0.3");
    }

    #[test]
    fn runs_break_at_non_positive_values_on_log_scale() {
        let pts = [(0.0, 1.0), (1.0, 0.5), (2.0, 0.0), (3.0, 0.2), (4.0, f64::NAN)];
        let runs = drawable_runs(&pts, &(0.01..10.0), true);
        assert_eq!(runs, vec![vec![(0.0, 1.0), (1.0, 0.5)], vec![(3.0, 0.2)]]);
        assert_eq!(drawable_runs(&pts, &(-1.0..10.0), false).len(), 1);
    }
}
