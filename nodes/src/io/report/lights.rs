//! The Light section: the lights drawn as arrows in an inline SVG over the photo (sharp at
//! any zoom, and no font of ours), with a table of their directions.

use std::fmt::Write as _;

use bssrdf_api::{Mask, NodeError};

use super::html::{deg, missing, num};
use super::picture::Picture;
use crate::assemble::irradiance_maps::{light_directions, DirectedLight};
use crate::io::save_image::display_scale;
use crate::io::save_report::Inputs;
use crate::io::save_surface::depth_gray;

/// Colours of the light arrows: bright, told apart on dark and light photos (each is
/// drawn over a black outline).
const LIGHT_COLORS: [&str; 6] = ["#ffd400", "#00e5ff", "#ff4dd2", "#7cfc00", "#ff8c00", "#ffffff"];

/// Centroid of a mask in pixel coordinates (x right, y down), if it has pixels.
fn centroid(mask: &Mask) -> Option<(f64, f64)> {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for p in (0..mask.len()).filter(|&p| mask.data[p]) {
        sx += (p % mask.width) as f64 + 0.5;
        sy += (p / mask.width) as f64 + 0.5;
        n += 1;
    }
    (n > 0).then(|| (sx / n as f64, sy / n as f64))
}

/// The lights over `base` as an SVG: from the object's centre one arrow per light towards
/// its azimuth atan2(y, x), of length cos(elevation) of a fixed radius, so a light straight
/// in front (or behind) is a ring at the centre; lights behind the image plane are dashed.
fn light_overlay(base: &Picture, centre: (f64, f64), lights: &[DirectedLight]) -> Result<String, NodeError> {
    let (w, h) = (base.width as f64, base.height as f64);
    let radius = 0.36 * w.min(h);
    let s = w.max(h) / 110.0;
    let font = w.max(h) / 20.0;
    let (cx, cy) = centre;
    let mut svg = format!(
        "<svg viewBox=\"0 0 {w} {h}\" width=\"{w}\" height=\"{h}\" role=\"img\" aria-label=\"light directions\">\
         <image href=\"{}\" x=\"0\" y=\"0\" width=\"{w}\" height=\"{h}\"/>\n",
        base.uri()?
    );
    let line = |svg: &mut String, a: (f64, f64), b: (f64, f64), color: &str, width: f64, dash: &str| {
        let _ = writeln!(
            svg,
            "<line x1=\"{:.2}\" y1=\"{:.2}\" x2=\"{:.2}\" y2=\"{:.2}\" stroke=\"{color}\" stroke-width=\"{:.2}\" \
             stroke-linecap=\"round\"{dash}/>",
            a.0, a.1, b.0, b.1, width
        );
    };
    for (k, (d, _)) in lights.iter().enumerate() {
        let color = LIGHT_COLORS[k % LIGHT_COLORS.len()];
        let planar = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let elevation = d[2].clamp(-1.0, 1.0).asin();
        let dash =
            if d[2] < 0.0 { format!(" stroke-dasharray=\"{:.2} {:.2}\"", 3.0 * s, 2.0 * s) } else { String::new() };
        let (label_at, anchor);
        if planar * radius < 6.0 * s {
            // Along the view axis: a ring, with a dot (towards the camera) or a cross (behind).
            let r = 3.0 * s;
            for (stroke, width) in [("#000", 2.2 * s), (color, 1.2 * s)] {
                let _ = writeln!(
                    svg,
                    "<circle cx=\"{cx:.2}\" cy=\"{cy:.2}\" r=\"{r:.2}\" fill=\"none\" stroke=\"{stroke}\" \
                     stroke-width=\"{width:.2}\"/>"
                );
            }
            if d[2] >= 0.0 {
                let _ = writeln!(svg, "<circle cx=\"{cx:.2}\" cy=\"{cy:.2}\" r=\"{:.2}\" fill=\"{color}\"/>", 0.9 * s);
            } else {
                let q = 0.7 * r;
                line(&mut svg, (cx - q, cy - q), (cx + q, cy + q), color, 1.2 * s, "");
                line(&mut svg, (cx - q, cy + q), (cx + q, cy - q), color, 1.2 * s, "");
            }
            label_at = (cx, cy + r + 1.1 * font);
            anchor = "middle";
        } else {
            let (ux, uy) = (d[0] / planar, -d[1] / planar);
            let tip = (cx + d[0] * radius, cy - d[1] * radius);
            let back = (tip.0 - 3.5 * s * ux, tip.1 - 3.5 * s * uy);
            line(&mut svg, (cx, cy), back, "#000", 2.6 * s, "");
            line(&mut svg, (cx, cy), back, color, 1.4 * s, &dash);
            let (vx, vy) = (-uy, ux);
            let (hl, hw) = (5.0 * s, 2.6 * s);
            let _ = writeln!(
                svg,
                "<polygon points=\"{:.2},{:.2} {:.2},{:.2} {:.2},{:.2}\" fill=\"{color}\" stroke=\"#000\" \
                 stroke-width=\"{:.2}\"/>",
                tip.0,
                tip.1,
                tip.0 - hl * ux + hw * vx,
                tip.1 - hl * uy + hw * vy,
                tip.0 - hl * ux - hw * vx,
                tip.1 - hl * uy - hw * vy,
                0.5 * s
            );
            anchor = if ux > 0.35 {
                "start"
            } else if ux < -0.35 {
                "end"
            } else {
                "middle"
            };
            let y_shift = if uy > 0.35 {
                font
            } else if uy < -0.35 {
                0.0
            } else {
                0.35 * font
            };
            label_at = (tip.0 + 1.5 * s * ux, tip.1 + 1.5 * s * uy + y_shift);
        }
        let (lx, ly) = (label_at.0.clamp(font * 0.2, w - font * 0.2), label_at.1.clamp(font, h - font * 0.25));
        let _ = writeln!(
            svg,
            "<text x=\"{lx:.2}\" y=\"{ly:.2}\" text-anchor=\"{anchor}\" font-family=\"sans-serif\" \
             font-size=\"{font:.2}\" font-weight=\"bold\" fill=\"{color}\" stroke=\"#000\" stroke-width=\"{:.2}\" \
             paint-order=\"stroke\">L{} el {}</text>",
            0.5 * s,
            k + 1,
            deg(elevation)
        );
    }
    svg.push_str("</svg>");
    Ok(svg)
}

pub(in crate::io) fn light_section(inp: &Inputs, k: usize) -> Result<String, NodeError> {
    let Some(set) = inp.lights else { return Ok(missing("lights")) };
    let lights = light_directions(set, "lights")?;
    if lights.is_empty() {
        return Ok("<p class=\"missing\">the light set is empty</p>\n".to_string());
    }
    // The photo if there is one, else whatever shows the object.
    let base = if let Some(image) = inp.image {
        Picture::tone_mapped(image, display_scale(image, 0.0, true))
    } else if let Some(irr) = inp.irradiance {
        Picture::tone_mapped(&irr.front, display_scale(&irr.front, 0.0, true))
    } else if let Some(s) = inp.surface {
        Picture::gray(s.width(), s.height(), &depth_gray(s))
    } else if let Some(m) = inp.matte.or(inp.usable) {
        Picture::mask(m)
    } else {
        Picture::gray(256, 256, &[90; 256 * 256])
    };
    let (full_w, full_h) = (base.width as f64, base.height as f64);
    let centre = inp.object().and_then(centroid).unwrap_or((full_w / 2.0, full_h / 2.0));
    let base = base.shrunk(k);
    let scale = base.width as f64 / full_w;
    let svg = light_overlay(&base, (centre.0 * scale, centre.1 * scale), &lights)?;
    let mut out = format!(
        "<div class=\"grid\">\n<figure class=\"lights\">{svg}<figcaption>arrows from the object's centre towards \
         each light: azimuth in the image plane, length cos(elevation); dashed: behind the object; a ring: along \
         the view axis</figcaption></figure>\n<div class=\"side\">\n"
    );
    out.push_str(
        "<table><tr><th>light</th><th>direction (x, y, z)</th><th>azimuth</th><th>elevation</th>\
         <th>RGB irradiance</th></tr>\n",
    );
    for (i, (d, rgb)) in lights.iter().enumerate() {
        let _ = writeln!(
            out,
            "<tr><td><span class=\"swatch\" style=\"background:{}\"></span>L{}</td><td>{}, {}, {}</td><td>{}</td>\
             <td>{}</td><td>{}, {}, {}</td></tr>",
            LIGHT_COLORS[i % LIGHT_COLORS.len()],
            i + 1,
            num(d[0]),
            num(d[1]),
            num(d[2]),
            deg(d[1].atan2(d[0])),
            deg(d[2].clamp(-1.0, 1.0).asin()),
            num(rgb[0]),
            num(rgb[1]),
            num(rgb[2])
        );
    }
    out.push_str(
        "</table>\n<p>Azimuth counter-clockwise from +x (right), y up; elevation above the image plane \
         (90° towards the camera, negative behind the object).</p>\n</div>\n</div>\n",
    );
    Ok(out)
}
