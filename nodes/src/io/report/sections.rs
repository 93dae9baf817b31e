//! The report's sections on the inputs: the photo, matte and usable set, the geometry, the
//! irradiance maps and the profile.

use std::fmt::Write as _;

use bssrdf_api::{DipoleParams, NodeError, Profile};

use super::html::{esc, figure, missing, num, png_uri};
use super::picture::{shared_scale, tinted, Picture};
use crate::io::save_image::display_scale;
use crate::io::save_profile::{channel_name, rd_source, sample_channel, sample_support};
use crate::io::save_report::Inputs;
use crate::io::save_surface::{depth_gray, normal_rgb};
use crate::pairs::mask_width_px;
use crate::plot;

fn count(mask: &[bool]) -> usize {
    mask.iter().filter(|m| **m).count()
}

pub(in crate::io) fn input_section(inp: &Inputs, k: usize) -> Result<String, NodeError> {
    if inp.image.is_none() && inp.matte.is_none() && inp.usable.is_none() {
        return Ok(missing("image, matte and usable"));
    }
    let mut grid = String::from("<div class=\"grid\">\n");
    let mut notes = String::new();
    let photo = inp.image.map(|image| Picture::tone_mapped(image, display_scale(image, 0.0, true)));
    match (&photo, inp.image) {
        (Some(pic), Some(image)) => grid.push_str(&figure(
            &pic.clone().shrunk(k).uri()?,
            "input photo",
            &format!(
                "photo, {}x{} (linear radiance, auto-exposed: 99th luminance percentile at 0.9)",
                image.width, image.height
            ),
            "",
        )),
        _ => notes.push_str(&missing("image")),
    }
    match inp.matte {
        Some(m) => grid.push_str(&figure(
            &Picture::mask(m).shrunk(k).uri()?,
            "matte",
            &format!("matte O: {} object pixels of {}", count(&m.data), m.len()),
            "",
        )),
        None => notes.push_str(&missing("matte")),
    }
    match inp.usable {
        Some(u) => {
            let object = inp.object();
            let removed: Vec<bool> = match object {
                Some(o) => o.data.iter().zip(&u.data).map(|(o, u)| *o && !u).collect(),
                None => u.data.iter().map(|u| !u).collect(),
            };
            let base = match &photo {
                Some(p) => p.clone(),
                None => Picture::gray(
                    u.width,
                    u.height,
                    &u.data.iter().map(|&m| if m { 200 } else { 0 }).collect::<Vec<_>>(),
                ),
            };
            let of = match object {
                Some(o) => {
                    let n = count(&o.data).max(1);
                    format!(
                        "{} removed, {:.1}% of the object",
                        count(&removed),
                        100.0 * count(&removed) as f64 / n as f64
                    )
                }
                None => format!("{} pixels outside I (no matte or surface to tell the object)", count(&removed)),
            };
            grid.push_str(&figure(
                &tinted(&base, &removed).shrunk(k).uri()?,
                "usable pixels with removed highlights tinted",
                &format!("usable set I: {} pixels; highlights tinted magenta: {of}", count(&u.data)),
                "",
            ));
        }
        None => notes.push_str(&missing("usable (highlights)")),
    }
    grid.push_str("</div>\n");
    Ok(grid + &notes)
}

pub(in crate::io) fn geometry_section(inp: &Inputs, k: usize) -> Result<String, NodeError> {
    let Some(s) = inp.surface else { return Ok(missing("surface")) };
    let (w, h) = (s.width(), s.height());
    let on = || s.front_depth.data.iter().zip(&s.mask.data).filter(|(_, m)| **m).map(|(z, _)| *z as f64);
    let (lo, hi) = (on().fold(f64::INFINITY, f64::min), on().fold(f64::NEG_INFINITY, f64::max));
    let unit = s.unit.as_str();
    let mirrored = s.back_depth.data.iter().zip(&s.front_depth.data).all(|(b, f)| *b == -*f);
    let mut out = String::from("<div class=\"grid\">\n");
    out.push_str(&figure(
        &Picture::gray(w, h, &depth_gray(s)).shrunk(k).uri()?,
        "front depth",
        &format!("front depth, nearest white: z from {} to {} {unit}", num(lo), num(hi)),
        "",
    ));
    out.push_str(&figure(
        &Picture { width: w, height: h, rgb: normal_rgb(s) }.shrunk(k).uri()?,
        "front normals",
        "front normals as RGB = n/2 + 1/2 (x right, y up, z towards the camera)",
        "",
    ));
    out.push_str("</div>\n");
    let _ = writeln!(
        out,
        "<p>{}x{} pixels of {} {unit}; object width {} {unit}; back {}.</p>",
        w,
        h,
        num(s.pixel_size),
        num(mask_width_px(&s.mask) as f64 * s.pixel_size),
        if mirrored { "mirrored from the front through z = 0" } else { "given separately" }
    );
    Ok(out)
}

pub(in crate::io) fn irradiance_section(inp: &Inputs, k: usize) -> Result<String, NodeError> {
    let Some(irr) = inp.irradiance else { return Ok(missing("irradiance")) };
    let scale = shared_scale(&[&irr.front, &irr.back]);
    let mut out = String::from("<div class=\"grid\">\n");
    for (map, name) in [(&irr.front, "front"), (&irr.back, "back")] {
        out.push_str(&figure(
            &Picture::tone_mapped(map, scale).shrunk(k).uri()?,
            &format!("{name} irradiance"),
            &format!("{name} irradiance E{} (entry Fresnel included)", if name == "back" { "_b" } else { "" }),
            "",
        ));
    }
    out.push_str("</div>\n");
    let _ = writeln!(out, "<p>Both maps share one exposure; eta = {}.</p>", num(irr.eta));
    Ok(out)
}

/// Rows of the sample table.
const TABLE_ROWS: usize = 9;
/// Samples per channel of the plotted curve (as save_profile's default).
const PLOT_SAMPLES: usize = 256;

/// The profile section, and the warnings of drawing its plots.
/// The profile's plots (with the true profile dashed, when `truth` gives one dipole per
/// channel in the profile's unit), its representations and sample values.
pub(in crate::io) fn profile_section(
    profile: &Profile,
    truth: Option<&[DipoleParams]>,
) -> Result<(String, Vec<String>), NodeError> {
    let unit = profile.unit.as_str();
    let n = profile.channels.len();
    let samples: Vec<_> = (0..n).map(|c| sample_channel(profile, c, PLOT_SAMPLES)).collect();
    let truth = truth.filter(|t| t.len() == n);
    let true_curves: Option<Vec<(Vec<f64>, Vec<f64>)>> = truth
        .map(|t| samples.iter().zip(t).map(|((r, _), d)| (r.clone(), r.iter().map(|&r| d.rd(r)).collect())).collect());
    let mut out = String::from("<div class=\"grid\">\n");
    let mut warnings = Vec::new();
    for (log, name) in [(false, "linear"), (true, "log")] {
        let mut chart = plot::profile_plot(profile, &samples, log, &format!("Rd(r), {name} axis"));
        if let Some(curves) = &true_curves {
            plot::add_reference(&mut chart, "truth (dipole)", curves);
        }
        let (png, warning) = plot::render_png(&chart, plot::WIDTH, plot::HEIGHT)?;
        warnings.extend(warning.map(|w| format!("report section Profile: {w}")));
        out.push_str(&figure(
            &png_uri(&png),
            &format!("profile plot, {name} axis"),
            &format!(
                "Rd(r) per channel, {name} axis: the solver's raw expansion (steps or markers) and the curve \
                 used (smoothed, else dipole, else raw){}",
                if true_curves.is_some() { "; dashed: the dipole of the capture's true material" } else { "" }
            ),
            "wide",
        ));
    }
    out.push_str("</div>\n");

    // Representations per channel.
    out.push_str(
        "<table><tr><th>channel</th><th>shown</th><th>raw basis</th><th>smoothed</th><th>dipole</th>\
         <th>support</th><th>∫ 2πr Rd(r) dr</th></tr>\n",
    );
    for (c, ch) in profile.channels.iter().enumerate() {
        let raw = ch
            .raw
            .as_ref()
            .map_or("—".to_string(), |(b, _)| format!("{} × {} to {} {unit}", b.count, b.kind.name(), num(b.radius)));
        let smooth = ch.smooth.as_ref().map_or("—".to_string(), |s| {
            format!("{} knots to {} {unit}", s.knots.len(), num(*s.knots.last().unwrap_or(&0.0)))
        });
        let dipole = ch.dipole.map_or("—".to_string(), |d| {
            format!("σs′ {}, σa {} per {unit}, η {}", num(d.sigma_s_prime), num(d.sigma_a), num(d.eta))
        });
        let (r, rd) = &samples[c];
        let total: f64 = r
            .windows(2)
            .zip(rd.windows(2))
            .map(|(r, v)| std::f64::consts::PI * (r[1] - r[0]) * (r[0] * v[0] + r[1] * v[1]))
            .sum();
        let _ = writeln!(
            out,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{} {unit}</td><td>{}</td></tr>",
            channel_name(c),
            rd_source(ch),
            esc(&raw),
            esc(&smooth),
            esc(&dipole),
            num(sample_support(profile, c)),
            num(total)
        );
    }
    out.push_str("</table>\n");

    // Sample values on one shared axis.
    let support = (0..n).map(|c| sample_support(profile, c)).fold(0.0, f64::max);
    let with_raw: Vec<bool> =
        profile.channels.iter().map(|ch| ch.raw.is_some() && (ch.smooth.is_some() || ch.dipole.is_some())).collect();
    out.push_str("<h3>Sample values</h3>\n<table class=\"numbers\"><tr><th>r [");
    out.push_str(unit);
    out.push_str("]</th>");
    for (c, raw) in with_raw.iter().enumerate() {
        let _ = write!(out, "<th>Rd {}</th>", channel_name(c));
        if *raw {
            let _ = write!(out, "<th>raw {}</th>", channel_name(c));
        }
    }
    out.push_str("</tr>\n");
    for i in 0..TABLE_ROWS {
        let r = support * i as f64 / (TABLE_ROWS - 1) as f64;
        let _ = write!(out, "<tr><td>{}</td>", num(r));
        for (c, ch) in profile.channels.iter().enumerate() {
            let _ = write!(out, "<td>{}</td>", num(ch.eval(r)));
            if with_raw[c] {
                let (basis, w) = ch.raw.as_ref().expect("with_raw implies raw");
                let _ = write!(out, "<td>{}</td>", num(basis.expand(w, r)));
            }
        }
        out.push_str("</tr>\n");
    }
    let _ = writeln!(out, "</table>\n<p>Rd in 1/{unit}²; distances in {unit}.</p>");
    Ok((out, warnings))
}
