//! `save_report`: one self-contained HTML page that shows a run at a glance: the inputs,
//! geometry, lights, irradiance, the estimated profile (plots and sample values), the
//! solver's and the dipole fit's records, exported parameters, and renders of the profile
//! on analytic spheres.
//!
//! Everything is inlined (PNGs as base64 `data:` URIs, the CSS in a `<style>` element) and the
//! page has no script, so it opens offline, can be mailed or archived alone, and cannot log
//! errors. The light overlay is an inline SVG over the photo rather than pixels drawn into
//! it, so its labels stay sharp at any zoom and need no font of ours. The layout is one
//! centred column of at most 1000 px whose image rows wrap, so a 1024-px window never
//! scrolls sideways (`nodes/tests/report_in_browser.rs` checks this in Chromium).
//!
//! The warnings of the run's nodes upstream of the report (each stored with its node's
//! result, so cached nodes warn as loudly as fresh ones) and the report's own top the page
//! in one box, each naming its node; without warnings there is no box.

use std::fmt::Write as _;

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    DistanceUnit, Files, Grid, Image, ImageValue, Irradiance, LightSet, Mask, MaskValue, Node, NodeError, OutputFile,
    ParamSpec, Params, PortSpec, Profile, Record, RunContext, Surface, Value, ValueType, Warning,
};
use rayon::prelude::*;
use serde::Deserialize;
use serde_json::Value as Json;

use super::save_image::display_scale;
use super::save_profile::{channel_name, rd_source, sample_channel, sample_support};
use super::save_surface::{depth_gray, normal_rgb};
use crate::assemble::irradiance_maps::{check_eta, light_directions, DirectedLight};
use crate::imageio;
use crate::pairs::{check_surface, mask_width_px};
use crate::plot;
use crate::render::render::{check_profile, profile_in_surface_unit};
use crate::render::{analytic_surface, sphere_radiosity};

pub struct SaveReport;

#[derive(Deserialize)]
struct P {
    title: String,
    file: String,
    sphere_mm: Vec<f64>,
    mm_per_unit: f64,
    resolution: i64,
    eta: f64,
}

/// Checked parameters.
struct Spec {
    title: String,
    file: String,
    sphere_mm: Vec<f64>,
    /// `None`: one object width is the rendered sphere's width.
    mm_per_unit: Option<f64>,
    resolution: usize,
    eta: f64,
}

/// Bounds of the render parameters: past 512 px the page grows for nothing, and more than
/// three sizes crowd the section.
const MAX_SPHERES: usize = 3;
const RESOLUTION: std::ops::RangeInclusive<i64> = 16..=512;
const MAX_SPHERE_MM: f64 = 10_000.0;

impl P {
    fn check(self) -> Result<Spec, NodeError> {
        let file = super::output_name("file", &self.file)?;
        if self.sphere_mm.is_empty() || self.sphere_mm.len() > MAX_SPHERES {
            return Err(NodeError::param(
                "sphere_mm",
                format!("needs 1 to {MAX_SPHERES} diameters in mm, got {}", self.sphere_mm.len()),
            ));
        }
        if let Some(d) = self.sphere_mm.iter().find(|d| !(d.is_finite() && **d > 0.0 && **d <= MAX_SPHERE_MM)) {
            return Err(NodeError::param("sphere_mm", format!("diameter {d} is outside (0, {MAX_SPHERE_MM}] mm")));
        }
        if !(self.mm_per_unit.is_finite() && self.mm_per_unit >= 0.0) {
            return Err(NodeError::param(
                "mm_per_unit",
                format!("must be >= 0 (0: one object width is the sphere's width), got {}", self.mm_per_unit),
            ));
        }
        if !RESOLUTION.contains(&self.resolution) {
            return Err(NodeError::param(
                "resolution",
                format!("{} px is outside [{}, {}]", self.resolution, RESOLUTION.start(), RESOLUTION.end()),
            ));
        }
        Ok(Spec {
            title: self.title,
            file,
            sphere_mm: self.sphere_mm,
            mm_per_unit: (self.mm_per_unit > 0.0).then_some(self.mm_per_unit),
            resolution: self.resolution as usize,
            eta: check_eta(self.eta, "eta", false)?,
        })
    }
}

/// The size of a grid whose data matches it.
fn whole<T>(g: &Grid<T>, port: &str, what: &str) -> Result<(usize, usize), NodeError> {
    if g.data.len() != g.width * g.height {
        return Err(NodeError::input(
            port,
            format!("{what} holds {} values for {}x{}", g.data.len(), g.width, g.height),
        ));
    }
    Ok((g.width, g.height))
}

/// The connected inputs.
struct Inputs<'a> {
    profile: &'a Profile,
    image: Option<&'a Image>,
    matte: Option<&'a Mask>,
    usable: Option<&'a Mask>,
    surface: Option<&'a Surface>,
    irradiance: Option<&'a Irradiance>,
    lights: Option<&'a LightSet>,
    diagnostics: Option<&'a Json>,
    dipole: Option<&'a Json>,
    exports: Option<&'a Json>,
}

impl<'a> Inputs<'a> {
    fn from_ctx(ctx: &'a RunContext) -> Result<Self, NodeError> {
        let record = |port: &str| ctx.optional_input::<Record>(port).map(|r| r.map(|r| &r.0));
        Ok(Inputs {
            profile: ctx.input::<Profile>("profile")?,
            image: ctx.optional_input::<ImageValue>("image")?.map(|v| &v.0),
            matte: ctx.optional_input::<MaskValue>("matte")?.map(|v| &v.0),
            usable: ctx.optional_input::<MaskValue>("usable")?.map(|v| &v.0),
            surface: ctx.optional_input::<Surface>("surface")?,
            irradiance: ctx.optional_input::<Irradiance>("irradiance")?,
            lights: ctx.optional_input::<LightSet>("lights")?,
            diagnostics: record("diagnostics")?,
            dipole: record("dipole")?,
            exports: record("exports")?,
        })
    }

    /// Every grid is consistent and all image-like inputs share one size (that of the
    /// first connected one); the lights have directions; the profile can be rendered.
    fn check(&self) -> Result<Option<(usize, usize)>, NodeError> {
        if self.profile.channels.is_empty() {
            return Err(NodeError::input("profile", "has no channels; connect the output of a solve or fit node"));
        }
        check_profile(self.profile, "profile")?;
        let mut sized: Vec<(&str, (usize, usize))> = vec![];
        if let Some(g) = self.image {
            sized.push(("image", whole(g, "image", "the image")?));
        }
        if let Some(g) = self.matte {
            sized.push(("matte", whole(g, "matte", "the matte")?));
        }
        if let Some(g) = self.usable {
            sized.push(("usable", whole(g, "usable", "the mask")?));
        }
        if let Some(s) = self.surface {
            check_surface(s, "surface")?;
            sized.push(("surface", (s.width(), s.height())));
        }
        if let Some(irr) = self.irradiance {
            let front = whole(&irr.front, "irradiance", "the front map")?;
            let others = [
                ("back map", whole(&irr.back, "irradiance", "the back map")?),
                ("exit transmittance", whole(&irr.exit_transmittance, "irradiance", "the exit transmittance")?),
            ];
            for (what, size) in others {
                if size != front {
                    return Err(NodeError::input(
                        "irradiance",
                        format!("its {what} is {}x{} but its front map is {}x{}", size.0, size.1, front.0, front.1),
                    ));
                }
            }
            sized.push(("irradiance", front));
        }
        if let Some(&(first, size)) = sized.first() {
            for &(port, other) in &sized[1..] {
                if other != size {
                    return Err(NodeError::input(
                        port,
                        format!(
                            "is {}x{} but input `{first}` is {}x{}; connect the {port} made for the same image",
                            other.0, other.1, size.0, size.1
                        ),
                    ));
                }
            }
        }
        if let Some(l) = self.lights {
            light_directions(l, "lights")?;
        }
        Ok(sized.first().map(|s| s.1))
    }

    /// The object's pixels: the matte, else the surface's mask.
    fn object(&self) -> Option<&'a Mask> {
        self.matte.or(self.surface.map(|s| &s.mask))
    }
}

// ---------------------------------------------------------------------------------------
// Text helpers

/// Standard base64 with padding (RFC 4648), for the `data:` URIs.
pub(crate) fn base64(bytes: &[u8]) -> String {
    const TABLE: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = |i: usize| chunk.get(i).copied().unwrap_or(0) as u32;
        let n = (b(0) << 16) | (b(1) << 8) | b(2);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(TABLE[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// Escape text for HTML element content and quoted attribute values.
fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A number for people: integers as such, else four significant digits, in exponent form
/// when tiny or huge (solver residuals are 1e-12, condition numbers 1e9).
fn num(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if v.fract() == 0.0 && a < 1e6 {
        return format!("{}", v as i64);
    }
    if (1e-3..1e5).contains(&a) {
        let digits = (3 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.digits$}");
        return if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s };
    }
    let s = format!("{v:.3e}");
    let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
    format!("{}e{exp}", mantissa.trim_end_matches('0').trim_end_matches('.'))
}

/// A record key for a table heading: escaped, with a break opportunity after each `_` and
/// at least every [`KEY_RUN`] characters, so `condition_number_preconditioned` wraps at its
/// words instead of letter by letter or widening the table.
fn key_html(key: &str) -> String {
    let mut out = String::with_capacity(key.len() + 8);
    let mut run = 0;
    for c in key.chars() {
        out.push_str(&esc(c.encode_utf8(&mut [0; 4])));
        run += 1;
        if c == '_' || c == '-' || c == '.' || run >= KEY_RUN {
            out.push_str("<wbr>");
            run = 0;
        }
    }
    out
}

/// Longest run of a record key without a break opportunity.
const KEY_RUN: usize = 16;

fn deg(radians: f64) -> String {
    format!("{:.0}°", radians.to_degrees())
}

fn missing(what: &str) -> String {
    format!("<p class=\"missing\">{}: not connected</p>\n", esc(what))
}

// ---------------------------------------------------------------------------------------
// Pictures

/// An 8-bit sRGB picture on its way into the page.
#[derive(Clone)]
struct Picture {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
}

/// Pictures larger than this on their longest side are box-filtered down by an integer
/// factor: the column is 1000 px wide, and a full-size photo would only bloat the file.
const MAX_DISPLAY_SIDE: usize = 768;

impl Picture {
    fn gray(width: usize, height: usize, gray: &[u8]) -> Self {
        Picture { width, height, rgb: gray.iter().flat_map(|g| [*g; 3]).collect() }
    }
    fn tone_mapped(image: &Image, scale: f64) -> Self {
        let rgb =
            image.data.iter().flat_map(|p| p.map(|c| imageio::linear_to_srgb8((c as f64 * scale) as f32))).collect();
        Picture { width: image.width, height: image.height, rgb }
    }
    fn mask(mask: &Mask) -> Self {
        Picture::gray(mask.width, mask.height, &mask.data.iter().map(|&m| if m { 255 } else { 0 }).collect::<Vec<_>>())
    }
    /// Box-filtered by `k` (1 is the identity), the last partial blocks averaged as well.
    fn shrunk(self, k: usize) -> Self {
        if k <= 1 {
            return self;
        }
        let (w, h) = (self.width.div_ceil(k), self.height.div_ceil(k));
        let mut rgb = vec![0u8; w * h * 3];
        for r in 0..h {
            for c in 0..w {
                let mut sum = [0u32; 3];
                let mut n = 0;
                for y in r * k..((r + 1) * k).min(self.height) {
                    for x in c * k..((c + 1) * k).min(self.width) {
                        let p = (y * self.width + x) * 3;
                        for (s, v) in sum.iter_mut().zip(&self.rgb[p..p + 3]) {
                            *s += *v as u32;
                        }
                        n += 1;
                    }
                }
                for ch in 0..3 {
                    rgb[(r * w + c) * 3 + ch] = ((sum[ch] + n / 2) / n) as u8;
                }
            }
        }
        Picture { width: w, height: h, rgb }
    }
    fn uri(&self) -> Result<String, NodeError> {
        Ok(png_uri(&imageio::encode_png_rgb8(self.width, self.height, &self.rgb)?))
    }
}

fn png_uri(png: &[u8]) -> String {
    format!("data:image/png;base64,{}", base64(png))
}

/// A figure of one picture; `class` sets its width in the grid (see the CSS).
fn figure(uri: &str, alt: &str, caption: &str, class: &str) -> String {
    format!(
        "<figure class=\"{class}\"><img src=\"{uri}\" alt=\"{}\"><figcaption>{}</figcaption></figure>\n",
        esc(alt),
        esc(caption)
    )
}

/// The one display scale of several linear images, so they are exposed alike.
fn shared_scale(images: &[&Image]) -> f64 {
    let data: Vec<[f32; 3]> = images.iter().flat_map(|i| i.data.iter().copied()).collect();
    display_scale(&Grid::from_vec(data.len(), 1, data), 0.0, true)
}

/// Colour of highlight pixels removed from the usable set.
const REMOVED_TINT: [u8; 3] = [255, 0, 200];

fn tinted(base: &Picture, removed: &[bool]) -> Picture {
    let mut out = base.clone();
    for (pixel, _) in out.rgb.chunks_exact_mut(3).zip(removed).filter(|(_, r)| **r) {
        for (v, t) in pixel.iter_mut().zip(REMOVED_TINT) {
            *v = ((*v as u32 + t as u32 * 4) / 5) as u8;
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// Sections

fn section(body: &mut String, id: &str, title: &str, intro: &str, content: &str) {
    let _ = write!(body, "<section id=\"{id}\">\n<h2>{}</h2>\n", esc(title));
    if !intro.is_empty() {
        let _ = writeln!(body, "<p class=\"intro\">{}</p>", esc(intro));
    }
    body.push_str(content);
    body.push_str("</section>\n");
}

fn count(mask: &[bool]) -> usize {
    mask.iter().filter(|m| **m).count()
}

fn input_section(inp: &Inputs, k: usize) -> Result<String, NodeError> {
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

fn geometry_section(inp: &Inputs, k: usize) -> Result<String, NodeError> {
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

fn light_section(inp: &Inputs, k: usize) -> Result<String, NodeError> {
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

fn irradiance_section(inp: &Inputs, k: usize) -> Result<String, NodeError> {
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
fn profile_section(profile: &Profile) -> Result<(String, Vec<String>), NodeError> {
    let unit = profile.unit.as_str();
    let n = profile.channels.len();
    let samples: Vec<_> = (0..n).map(|c| sample_channel(profile, c, PLOT_SAMPLES)).collect();
    let mut out = String::from("<div class=\"grid\">\n");
    let mut warnings = Vec::new();
    for (log, name) in [(false, "linear"), (true, "log")] {
        let chart = plot::profile_plot(profile, &samples, log, &format!("Rd(r), {name} axis"));
        let (png, warning) = plot::render_png(&chart, plot::WIDTH, plot::HEIGHT)?;
        warnings.extend(warning.map(|w| format!("report section Profile: {w}")));
        out.push_str(&figure(
            &png_uri(&png),
            &format!("profile plot, {name} axis"),
            &format!(
                "Rd(r) per channel, {name} axis: the solver's raw expansion (steps or markers) and the curve \
                 used (smoothed, else dipole, else raw)"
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

/// Longest list of numbers shown in full; longer ones are cut with a count.
const MAX_LIST: usize = 24;
/// Most rows of an array-of-objects table.
const MAX_ROWS: usize = 64;

fn is_scalar(v: &Json) -> bool {
    !(v.is_array() || v.is_object())
}

fn scalar_html(v: &Json) -> String {
    match v {
        Json::Null => "<span class=\"missing\">null</span>".to_string(),
        Json::Bool(b) => b.to_string(),
        Json::Number(n) => n.as_f64().map(num).unwrap_or_else(|| n.to_string()),
        Json::String(s) => esc(s),
        _ => unreachable!("not a scalar"),
    }
}

/// A record as nested tables: objects as key/value rows (lists of three numbers, the usual
/// per-channel values, as three aligned cells), lists of objects as one table with a column
/// per key, lists of scalars inline.
fn json_html(v: &Json) -> String {
    match v {
        Json::Array(a) if a.is_empty() => "[ ]".to_string(),
        Json::Array(a) if a.iter().all(is_scalar) => {
            let mut s: Vec<String> = a.iter().take(MAX_LIST).map(scalar_html).collect();
            if a.len() > MAX_LIST {
                s.push(format!("… ({} values)", a.len()));
            }
            s.join(", ")
        }
        Json::Array(a) if a.iter().all(Json::is_object) => {
            let mut keys: Vec<&String> = vec![];
            for o in a.iter().filter_map(Json::as_object) {
                for k in o.keys() {
                    if !keys.contains(&k) {
                        keys.push(k);
                    }
                }
            }
            let mut out = String::from("<table><tr>");
            for k in &keys {
                let _ = write!(out, "<th>{}</th>", key_html(k));
            }
            out.push_str("</tr>\n");
            for o in a.iter().filter_map(Json::as_object).take(MAX_ROWS) {
                out.push_str("<tr>");
                for k in &keys {
                    let _ = write!(out, "<td>{}</td>", o.get(*k).map_or(String::new(), json_html));
                }
                out.push_str("</tr>\n");
            }
            if a.len() > MAX_ROWS {
                let _ = writeln!(out, "<tr><td colspan=\"{}\">… {} rows in all</td></tr>", keys.len(), a.len());
            }
            out + "</table>"
        }
        Json::Array(a) => {
            let items: String = a.iter().take(MAX_ROWS).map(|v| format!("<li>{}</li>", json_html(v))).collect();
            format!("<ol start=\"0\">{items}</ol>")
        }
        Json::Object(o) if o.is_empty() => "{ }".to_string(),
        Json::Object(o) => {
            let triple = |v: &Json| v.as_array().filter(|a| a.len() == 3 && a.iter().all(Json::is_number)).cloned();
            let wide = o.values().any(|v| triple(v).is_some());
            let mut out = String::from("<table>\n");
            for (k, v) in o {
                let _ = write!(out, "<tr><th>{}</th>", key_html(k));
                match triple(v) {
                    Some(a) => a.iter().for_each(|x| {
                        let _ = write!(out, "<td class=\"n\">{}</td>", scalar_html(x));
                    }),
                    None if wide => {
                        let _ = write!(out, "<td colspan=\"3\">{}</td>", json_html(v));
                    }
                    None => {
                        let _ = write!(out, "<td>{}</td>", json_html(v));
                    }
                }
                out.push_str("</tr>\n");
            }
            out + "</table>"
        }
        v => scalar_html(v),
    }
}

fn record_html(record: Option<&Json>, port: &str) -> String {
    let Some(v) = record else { return missing(port) };
    let pretty = serde_json::to_string_pretty(v).unwrap_or_else(|_| v.to_string());
    format!(
        "<div class=\"record\">{}</div>\n<details><summary>{} as JSON</summary><pre>{}</pre></details>\n",
        json_html(v),
        esc(port),
        esc(&pretty)
    )
}

// ---------------------------------------------------------------------------------------
// Renders

/// The render lights (unit directions towards the light, white): a key light from the
/// upper left in front, a grazing light from the right, and one behind the object, up and
/// to the right, whose light reaches the camera only through the material.
const RENDER_LIGHTS: [(&str, [f64; 3]); 3] = [
    ("front (upper left)", [-0.35, 0.35, 0.868]),
    ("side (right, grazing)", [0.995, 0.0, 0.1]),
    ("back-lit rim", [0.3, 0.4, -0.866]),
];

/// Share of the frame's side the rendered sphere spans, leaving a dark border around it.
const SPHERE_FILL: f64 = 0.9;

/// This node's own code version; its key also carries the sphere renders' (see `version`).
/// 4: the warnings box.
const REPORT_VERSION: u32 = 5;

/// A sphere of `diameter` mm filling SPHERE_FILL of an `n` x `n` grid.
fn sphere_surface(n: usize, diameter: f64) -> Surface {
    let radius = diameter / 2.0;
    let ps = diameter / (SPHERE_FILL * n as f64);
    analytic_surface::build(&analytic_surface::Spec { radii: [radius; 3], width: n, height: n, ps })
}

/// The profile in mm for a sphere, and how it was placed there.
fn profile_for_sphere(
    profile: &Profile,
    sphere: &Surface,
    mm_per_unit: Option<f64>,
) -> Result<(Profile, String), NodeError> {
    match (profile.unit, mm_per_unit) {
        (DistanceUnit::ObjectWidth, Some(mm)) => {
            let mut p = profile.scaled(mm);
            p.unit = DistanceUnit::Mm;
            Ok((p, format!("1 object width = {} mm (mm_per_unit)", num(mm))))
        }
        (DistanceUnit::ObjectWidth, None) => {
            let width = mask_width_px(&sphere.mask) as f64 * sphere.pixel_size;
            Ok((
                profile_in_surface_unit(profile, sphere, "profile")?,
                format!("1 object width = the sphere's width, {} mm", num(width)),
            ))
        }
        (DistanceUnit::Mm, _) => Ok((profile.clone(), "profile in mm".to_string())),
    }
}

fn render_section(profile: &Profile, spec: &Spec) -> Result<String, NodeError> {
    let n = spec.resolution;
    let lights: Vec<DirectedLight> = RENDER_LIGHTS
        .iter()
        .map(|(_, d)| {
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            ([d[0] / len, d[1] / len, d[2] / len], [1.0; 3])
        })
        .collect();
    // renders[size][light], and how the profile was scaled per size. The forward model on a
    // sphere is a Legendre series in n.l (see `sphere_radiosity`): one radiosity table per size,
    // shared by its lights; the sizes run in parallel.
    let mut scenes = vec![];
    let mut placement = vec![];
    for &d in &spec.sphere_mm {
        let sphere = sphere_surface(n, d);
        let (p, how) = profile_for_sphere(profile, &sphere, spec.mm_per_unit)?;
        placement.push(how);
        scenes.push((sphere, d / 2.0, p));
    }
    let degree = scenes.iter().map(|(s, r, _)| sphere_radiosity::degree(*r, s.pixel_size)).max().unwrap_or(1);
    let transmission = sphere_radiosity::Transmission::new(spec.eta, degree)?;
    let renders: Vec<Vec<Image>> = scenes
        .par_iter()
        .map(|(sphere, radius, p)| sphere_radiosity::render_sphere(sphere, *radius, p, &lights, &transmission))
        .collect::<Result<_, _>>()?;
    // One exposure per light over all sizes: the back-lit sphere is far darker than the
    // front-lit one, but whether a small sphere glows more than a large one should show.
    let scales: Vec<f64> =
        (0..lights.len()).map(|l| shared_scale(&renders.iter().map(|row| &row[l]).collect::<Vec<_>>())).collect();
    let uris: Vec<Vec<String>> = renders
        .par_iter()
        .map(|row| {
            row.par_iter().zip(&scales).map(|(image, &scale)| Picture::tone_mapped(image, scale).uri()).collect()
        })
        .collect::<Result<_, _>>()?;
    let mut out = String::new();
    for (s, row) in uris.iter().enumerate() {
        let _ = writeln!(out, "<h3>{} mm sphere</h3>\n<div class=\"grid\">", num(spec.sphere_mm[s]));
        for (l, uri) in row.iter().enumerate() {
            let d = lights[l].0;
            out.push_str(&figure(
                uri,
                &format!("{} mm sphere, {} light", num(spec.sphere_mm[s]), RENDER_LIGHTS[l].0),
                &format!("{}: light ({}, {}, {})", RENDER_LIGHTS[l].0, num(d[0]), num(d[1]), num(d[2])),
                "render",
            ));
        }
        let _ = writeln!(out, "</div>\n<p>{}.</p>", esc(&placement[s]));
    }
    let _ = writeln!(
        out,
        "<p>Eq. 3 on analytic spheres of {n}x{n} pixels (the sphere spans {}% of the frame), white distant \
         lights, eta = {}, computed exactly for a sphere: its front and mirrored back are the whole \
         sphere, so the radiosity B depends only on n·l and is a Legendre series in it (Funk–Hecke theorem, \
         degree {degree}) whose terms are the products of the profile's and the entry irradiance's \
         coefficients; each pixel is Ft(eta, n·c)/π B at its centre, with no pixel quadrature. Each light's \
         renders share one exposure (99th luminance percentile at 0.9).</p>",
        num(SPHERE_FILL * 100.0),
        num(spec.eta)
    );
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// The page

/// The page's style. Cells may break anywhere (`overflow-wrap: anywhere` lowers their
/// min-content width, so a table never widens the column), but headings keep whole words,
/// else the table layout shrinks every heading to one letter; under 760 px they may break
/// too, so narrow windows do not scroll sideways either.
const CSS: &str = "\
*{box-sizing:border-box}
html{background:#ecebe7}
body{margin:0;font-family:system-ui,-apple-system,'Segoe UI',Roboto,'DejaVu Sans',Arial,sans-serif;color:#222;\
line-height:1.45;font-size:15px}
main{max-width:1000px;margin:0 auto;padding:12px 20px 40px;background:#fff;min-height:100vh}
h1{font-size:1.6em;margin:.3em 0 .2em}
h2{font-size:1.3em;border-bottom:2px solid #d8d6d0;padding-bottom:.15em;margin:1.6em 0 .6em}
h3{font-size:1.05em;margin:1.1em 0 .4em}
nav{font-size:.9em;color:#555}
nav a{color:#2a5db0;margin-right:.8em;text-decoration:none}
p{margin:.5em 0}
.intro{color:#444}
.missing{color:#888;font-style:italic}
.grid{display:flex;flex-wrap:wrap;gap:14px;align-items:flex-start}
figure{margin:0;flex:0 1 300px;max-width:100%;min-width:0}
figure.wide{flex:1 1 100%}
figure.lights{flex:0 1 460px}
figure.render{flex:0 1 300px}
figure img,figure svg{display:block;width:100%;height:auto;max-width:100%;background:#000}
figure.wide img{background:#fff;width:auto;max-width:100%;margin:0 auto}
figcaption{font-size:.82em;color:#555;margin-top:.25em;overflow-wrap:anywhere}
.side{flex:1 1 300px;min-width:0}
table{border-collapse:collapse;font-size:.86em;margin:.4em 0;max-width:100%}
th,td{border:1px solid #dedcd6;padding:2px 6px;text-align:left;vertical-align:top;overflow-wrap:anywhere}
th{background:#f4f3ef;font-weight:600;overflow-wrap:normal}
@media (max-width:760px){th{overflow-wrap:anywhere}main{padding:8px}}
td.n,table.numbers td{font-variant-numeric:tabular-nums}
.swatch{display:inline-block;width:.9em;height:.9em;border:1px solid #000;margin-right:.35em;vertical-align:-.1em}
.warnings{border:2px solid #c97a00;background:#fff5df;border-radius:4px;padding:4px 14px 6px;margin:.7em 0}
.warnings h2{border:none;margin:.3em 0;color:#7a4300}
.warnings ul{margin:.3em 0;padding-left:1.2em}
.warnings li{margin:.3em 0;overflow-wrap:anywhere}
.warnings .node{font-family:ui-monospace,'DejaVu Sans Mono',monospace;font-weight:600}
details{margin:.4em 0}
summary{cursor:pointer;color:#2a5db0}
pre{white-space:pre-wrap;overflow-wrap:anywhere;background:#f6f6f3;padding:8px;font-size:.8em;margin:.3em 0}
";

/// The section ids and headings, in page order.
const SECTIONS: [(&str, &str); 8] = [
    ("input", "Input"),
    ("geometry", "Geometry"),
    ("light", "Light"),
    ("irradiance", "Irradiance"),
    ("profile", "Profile"),
    ("solver", "Solver"),
    ("fit", "Dipole fit and exports"),
    ("renders", "Renders"),
];

/// Builds one section's HTML.
type SectionBuilder<'a> = dyn Fn() -> Result<String, NodeError> + Sync + 'a;

/// The box at the top of the page: every warning, each naming its node; nothing when there
/// are none.
fn warnings_box(warnings: &[Warning]) -> String {
    if warnings.is_empty() {
        return String::new();
    }
    let mut out = String::from("<section id=\"warnings\" class=\"warnings\">\n<h2>Warnings</h2>\n");
    let n = warnings.len();
    let _ = writeln!(
        out,
        "<p>{n} warning{} from the nodes behind this report: each says which result is doubtful and what \
         to do.</p>\n<ul>",
        if n == 1 { "" } else { "s" },
    );
    for w in warnings {
        let _ = writeln!(out, "<li><span class=\"node\">[{}]</span> {}</li>", esc(&w.node), esc(&w.message));
    }
    out.push_str("</ul>\n</section>\n");
    out
}

/// The page, and this node's own warnings. `upstream` are the warnings of the nodes the
/// report's inputs come from; they and the report's own (as `node_id`) top the page.
fn report(inp: &Inputs, spec: &Spec, upstream: &[Warning], node_id: &str) -> Result<(String, Vec<String>), NodeError> {
    let size = inp.check()?;
    // One shrink factor for every picture at the input's resolution, so they line up.
    let k = size.map_or(1, |(w, h)| w.max(h).div_ceil(MAX_DISPLAY_SIDE));
    let fit = || {
        // A single-image estimate is in object widths: say which width the exports assume.
        let width =
            inp.exports.and_then(|e| e.get("object_width_mm")).and_then(|w| w.as_f64()).map_or(String::new(), |w| {
                format!(
                    "<p>The exports are sized for an object <b>{} mm</b> wide: a single photo does not give the \
                     object's size, so this width was assumed (set it with the size node's <code>mm_per_unit</code>).\
                     </p>\n",
                    esc(&format!("{w}"))
                )
            });
        Ok(format!(
            "<h3>Dipole fit</h3>\n{}<h3>Exports</h3>\n{width}{}",
            record_html(inp.dipole, "dipole"),
            record_html(inp.exports, "exports")
        ))
    };
    let diagnostics = || Ok(record_html(inp.diagnostics, "diagnostics"));
    // Sections run in parallel; only the profile's reports warnings, so their order is fixed.
    let own = std::sync::Mutex::new(Vec::new());
    let profile = || {
        let (html, warnings) = profile_section(inp.profile)?;
        own.lock().unwrap_or_else(|e| e.into_inner()).extend(warnings);
        Ok(html)
    };
    // The sections are independent (pictures to encode, plots to draw, spheres to render),
    // so they are built in parallel.
    let builders: [(&SectionBuilder, &str); 8] = [
        (
            &|| input_section(inp, k),
            "The photograph, the object's matte O and the usable set I after highlight removal.",
        ),
        (&|| geometry_section(inp, k), "The front surface the solver used."),
        (&|| light_section(inp, k), "Distant lights, as directions towards each light."),
        (&|| irradiance_section(inp, k), "Irradiance maps E and E_b of Eq. 2."),
        (&profile, "The estimated diffusion profile Rd(r)."),
        (&diagnostics, "The solver's diagnostics."),
        (&fit, "The dipole fitted to the profile and the parameters exported for renderers."),
        (&|| render_section(inp.profile, spec), "The profile rendered on spheres of known size."),
    ];
    let html: Vec<String> = builders.par_iter().map(|(build, _)| build()).collect::<Result<_, _>>()?;
    let content: Vec<(String, &str)> = html.into_iter().zip(builders.iter().map(|(_, intro)| *intro)).collect();
    let mut body = String::new();
    for ((id, title), (html, intro)) in SECTIONS.iter().zip(&content) {
        section(&mut body, id, title, intro, html);
    }
    let nav: String =
        SECTIONS.iter().map(|(id, title)| format!("<a href=\"#{id}\">{}</a>", esc(title))).collect::<Vec<_>>().join("");
    let connected: Vec<&str> = [
        ("image", inp.image.is_some()),
        ("matte", inp.matte.is_some()),
        ("usable", inp.usable.is_some()),
        ("surface", inp.surface.is_some()),
        ("irradiance", inp.irradiance.is_some()),
        ("lights", inp.lights.is_some()),
        ("diagnostics", inp.diagnostics.is_some()),
        ("dipole", inp.dipole.is_some()),
        ("exports", inp.exports.is_some()),
    ]
    .into_iter()
    .filter_map(|(n, on)| on.then_some(n))
    .collect();
    let own = own.into_inner().unwrap_or_else(|e| e.into_inner());
    let shown: Vec<Warning> = upstream
        .iter()
        .cloned()
        .chain(own.iter().map(|m| Warning { node: node_id.to_string(), message: m.clone() }))
        .collect();
    let page = format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{title}</title>\n\
         <style>\n{CSS}</style>\n</head>\n<body>\n<main>\n<h1>{title}</h1>\n{warnings}\
         <p class=\"intro\">Profile in {unit}, {channels} channels; connected: profile{more}.</p>\n\
         <nav>{nav}</nav>\n{body}</main>\n</body>\n</html>\n",
        title = esc(&spec.title),
        warnings = warnings_box(&shown),
        unit = inp.profile.unit.as_str(),
        channels = inp.profile.channels.len(),
        more = connected.iter().map(|c| format!(", {c}")).collect::<String>(),
    );
    Ok((page, own))
}

impl Node for SaveReport {
    fn kind(&self) -> &'static str {
        "save_report"
    }
    fn doc(&self) -> &'static str {
        "Write one self-contained HTML report `file` (default report.html): every picture inlined \
         as a base64 PNG, inline CSS, no script and no external reference. Sections: Input (the \
         photo auto-exposed, the matte, the usable set with removed highlights tinted magenta), \
         Geometry (front depth and normals), Light (an arrow per light over the photo: azimuth \
         atan2(y, x) in the image plane, length cos(elevation), dashed when behind; with a table of \
         directions, azimuths and elevations), Irradiance (front and back maps, one exposure), \
         Profile (linear and log plots of the raw expansion and the curve used, per-channel \
         representations, sample values), Solver (the diagnostics record as tables), Dipole fit \
         and exports (those records), and Renders: the profile by Eq. 3 on analytic spheres of \
         each diameter in `sphere_mm` at `resolution` pixels (the sphere spans 90% of the frame) \
         under three white lights (front key, grazing side, back-lit rim), exposed alike per \
         light, computed exactly for the sphere (a Legendre series in n.l). A profile in \
         object widths is placed at mm_per_unit mm per width, or with \
         mm_per_unit = 0 at the sphere's width (then all sizes look alike). Only `profile` is \
         required; a section without its input says \"not connected\". Image-like inputs must \
         share one size. Pictures over 768 px are box-filtered down."
    }
    fn version(&self) -> u32 {
        // The sphere renders are `sphere_radiosity`'s output: a new version of it is a new report.
        bssrdf_api::compose_version(
            REPORT_VERSION,
            &[sphere_radiosity::VERSION, crate::render::render::VERSION, crate::plot::VERSION, crate::imageio::VERSION],
        )
    }
    fn reads_upstream_warnings(&self) -> bool {
        true
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("profile", ValueType::Profile, "the estimated profile (3 channels)"),
            PortSpec::optional("image", ValueType::Image, "the input photo, linear RGB"),
            PortSpec::optional("matte", ValueType::Mask, "the object's pixels O"),
            PortSpec::optional("usable", ValueType::Mask, "the usable pixels I, highlights removed"),
            PortSpec::optional("surface", ValueType::Surface, "the geometry: depth and normals"),
            PortSpec::optional("irradiance", ValueType::Irradiance, "front and back irradiance maps"),
            PortSpec::optional("lights", ValueType::LightSet, "the distant lights"),
            PortSpec::optional("diagnostics", ValueType::Record, "the solver's diagnostics"),
            PortSpec::optional("dipole", ValueType::Record, "the dipole fit's record"),
            PortSpec::optional("exports", ValueType::Record, "parameters exported for renderers"),
        ]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("files", ValueType::Files, "the HTML report")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::string("title", "BSSRDF estimation report", "heading and window title of the page"),
            ParamSpec::string("file", "report.html", "file name relative to the output folder"),
            ParamSpec::float_list(
                "sphere_mm",
                &[10.0, 40.0],
                "diameters in mm of the rendered spheres (1 to 3); each is rendered under three lights",
            ),
            ParamSpec::float(
                "mm_per_unit",
                0.0,
                "mm per object width for a profile in object widths; 0: one width is the sphere's width",
            ),
            ParamSpec::int("resolution", 128, "side of each render in pixels (16 to 512)"),
            ParamSpec::float("eta", 1.3, "relative index of refraction of the renders' Fresnel terms"),
        ]
    }
    fn output_files(&self, params: &Params) -> Vec<String> {
        super::declared_files(params, |p: P| p.check().map(|spec| vec![spec.file]))
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let spec = ctx.params::<P>()?.check()?;
        let inputs = Inputs::from_ctx(ctx)?;
        let (html, warnings) = report(&inputs, &spec, ctx.upstream_warnings(), ctx.node_id)?;
        for warning in warnings {
            ctx.warn(warning);
        }
        Ok(Outputs::from([(
            "files".to_string(),
            Value::from(Files(vec![OutputFile { name: spec.file.clone(), bytes: html.into_bytes() }])),
        )]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::irradiance_maps::compute;
    use crate::optics::material;
    use crate::pairs::testing::{int, key_light, num as number, run, sphere, string};
    use crate::render::render::render_image;
    use bssrdf_api::{Basis, BasisKind, ChannelProfile, HermiteCurve, Light};
    use serde_json::json;

    fn decode_base64(s: &str) -> Vec<u8> {
        let value = |c: u8| match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("not base64: {c}"),
        };
        let mut out = vec![];
        for chunk in s.as_bytes().chunks(4) {
            let pad = chunk.iter().filter(|c| **c == b'=').count();
            let n =
                chunk.iter().take(4 - pad).enumerate().fold(0u32, |n, (i, c)| n | (value(*c) as u32) << (18 - 6 * i));
            out.extend_from_slice(&[(n >> 16) as u8, (n >> 8) as u8, n as u8][..3 - pad]);
        }
        out
    }

    /// Raw bins, a smoothed curve and a dipole, all from marble's dipole, in mm.
    fn profile() -> Profile {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 12, radius: 6.0 };
        let channels = material("marble")
            .unwrap()
            .dipoles(1.3)
            .iter()
            .map(|d| {
                let raw = (0..12).map(|h| d.rd(basis.bin_center(h)) * (1.0 + 0.1 * ((h % 3) as f64 - 1.0))).collect();
                let knots: Vec<f64> = (0..7).map(|k| k as f64).collect();
                let values = knots.iter().map(|r| d.rd(*r)).collect();
                let slopes = knots.iter().map(|r| (d.rd(r + 1e-4) - d.rd((r - 1e-4).max(0.0))) / 2e-4).collect();
                ChannelProfile {
                    raw: Some((basis, raw)),
                    smooth: Some(HermiteCurve { knots, values, slopes }),
                    dipole: Some(*d),
                }
            })
            .collect();
        Profile { unit: DistanceUnit::Mm, channels }
    }

    const N: usize = 40;

    /// Every input, from a 40-pixel sphere under the key light plus one behind it.
    fn all_inputs() -> Vec<(&'static str, Value)> {
        let s = sphere(N, 0.25, 4.5);
        let mut lights = key_light();
        lights.lights.push(Light { direction: [0.2, -0.1, -0.97], intensity: [0.5; 3] });
        lights.lights.push(Light { direction: [0.0, 0.0, 1.0], intensity: [0.2; 3] });
        let dirs = light_directions(&lights, "lights").unwrap();
        let irr = compute(&s, &dirs, 1.3);
        let mut image = render_image(&s, &irr, &profile());
        // A highlight the usable set leaves out.
        let mut usable = s.mask.clone();
        for p in 0..N * N {
            let (r, c) = (p / N, p % N);
            if s.mask.data[p] && (r as i32 - 12).pow(2) + (c as i32 - 14).pow(2) < 9 {
                image.data[p] = [5.0; 3];
                usable.data[p] = false;
            }
        }
        vec![
            ("profile", Value::Profile(profile())),
            ("image", Value::from(image)),
            ("matte", Value::from(s.mask.clone())),
            ("usable", Value::from(usable)),
            ("surface", Value::Surface(s)),
            ("irradiance", Value::Irradiance(irr)),
            ("lights", Value::LightSet(lights)),
            (
                "diagnostics",
                Value::Record(Record(json!({
                    "solver": "qmr", "tolerance": 1e-10,
                    "channels": [
                        {"channel": "r", "iterations": 31, "residual": 3.2e-11, "dropped_columns": []},
                        {"channel": "g", "iterations": 29, "residual": 8.1e-11, "dropped_columns": [11]},
                    ],
                }))),
            ),
            (
                "dipole",
                Value::Record(Record(json!({
                    "sigma_s_prime_per_mm": [2.19, 2.62, 3.0], "sigma_a_per_mm": [0.0021, 0.0041, 0.0071],
                    "eta": 1.3, "method": "curve <fit>",
                }))),
            ),
            ("exports", Value::Record(Record(json!({"mitsuba": {"sigma_t": [1, 2, 3], "note": "x".repeat(300)}})))),
        ]
    }

    /// Small renders keep the tests fast.
    fn fast() -> Vec<(&'static str, ron::Value)> {
        vec![("resolution", int(32))]
    }

    fn html(set: &[(&str, ron::Value)], inputs: Vec<(&str, Value)>) -> String {
        let out = run(&SaveReport, set, inputs).unwrap();
        let Value::Files(files) = &out["files"] else { panic!("not files") };
        assert_eq!(files.0.len(), 1, "one file");
        String::from_utf8(files.0[0].bytes.clone()).unwrap()
    }

    /// The payloads of every `data:` URI.
    fn data_uris(page: &str) -> Vec<Vec<u8>> {
        page.split("data:image/png;base64,")
            .skip(1)
            .map(|rest| decode_base64(&rest[..rest.find('"').unwrap()]))
            .collect()
    }

    fn assert_self_contained(page: &str) {
        assert!(!page.contains("http"), "an http reference");
        assert!(!page.to_lowercase().contains("<script"), "a script");
        assert!(!page.contains("url("), "a CSS url");
        for attr in ["src=\"", "href=\""] {
            for (i, _) in page.match_indices(attr) {
                let value = &page[i + attr.len()..];
                assert!(
                    value.starts_with("data:") || value.starts_with('#'),
                    "{attr}{}",
                    &value[..40.min(value.len())]
                );
            }
        }
        for (id, title) in SECTIONS {
            assert!(page.contains(&format!("<section id=\"{id}\">\n<h2>{}</h2>", esc(title))), "section {title}");
        }
    }

    #[test]
    fn base64_matches_rfc_4648() {
        for (plain, coded) in
            [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foob", "Zm9vYg=="), ("foobar", "Zm9vYmFy")]
        {
            assert_eq!(base64(plain.as_bytes()), coded);
            assert_eq!(decode_base64(coded), plain.as_bytes());
        }
        let bytes: Vec<u8> = (0..=255).collect();
        assert_eq!(decode_base64(&base64(&bytes)), bytes);
    }

    #[test]
    fn full_report_is_one_self_contained_file_with_every_section() {
        let out = run(&SaveReport, &fast(), all_inputs()).unwrap();
        let Value::Files(files) = &out["files"] else { panic!() };
        assert_eq!(files.0.len(), 1);
        assert_eq!(files.0[0].name, "report.html");
        let page = String::from_utf8(files.0[0].bytes.clone()).unwrap();
        assert_self_contained(&page);
        assert!(!page.contains("not connected"), "every input is connected");
        // Photo, matte, highlights, depth, normals, light overlay, 2 irradiance, 2 plots, 6 renders.
        let pngs = data_uris(&page);
        assert_eq!(pngs.len(), 16, "pictures");
        for png in &pngs {
            assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
            let img = image::load_from_memory_with_format(png, image::ImageFormat::Png).unwrap();
            assert!(img.width() > 0 && img.height() > 0);
        }
        // The highlight is tinted in the usable picture (the third).
        let usable = image::load_from_memory(&pngs[2]).unwrap().to_rgb8();
        let magenta = |p: &image::Rgb<u8>| p.0[0] as i32 - p.0[1] as i32 > 100 && p.0[2] as i32 - p.0[1] as i32 > 80;
        assert!(usable.pixels().filter(|p| magenta(p)).count() >= 20, "no magenta pixels");
        // Records are tables, escaped.
        assert!(page.contains("<th>iterations</th>") && page.contains("3.2e-11"));
        assert!(page.contains("curve &lt;fit&gt;") && !page.contains("curve <fit>"));
        assert!(page.contains("<td class=\"n\">2.62</td>"));
        // Lights: three labels with elevations, the frontal one as a ring, the back one dashed.
        assert!(page.contains(">L1 el 50°<") && page.contains(">L3 el 90°<"), "light labels");
        assert!(page.contains("stroke-dasharray"));
        assert!(page.contains("<h3>10 mm sphere</h3>") && page.contains("<h3>40 mm sphere</h3>"));
    }

    #[test]
    fn upstream_warnings_top_the_page_in_one_box_naming_their_nodes() {
        let params = crate::pairs::testing::params(&SaveReport, &fast());
        let inputs = [("profile".to_string(), std::sync::Arc::new(Value::Profile(profile())))].into();
        let upstream = [
            Warning { node: "clean".into(), message: "removed 1 stray part of the input `matte`".into() },
            Warning { node: "image".into(), message: "an 8-bit <PNG> & more".into() },
        ];
        let ctx = RunContext::new("report", &params, &inputs).with_upstream_warnings(&upstream);
        let out = SaveReport.run(&ctx).unwrap();
        assert!(ctx.warnings().is_empty(), "the report itself has nothing to warn of");
        let Value::Files(files) = &out["files"] else { panic!() };
        let page = String::from_utf8(files.0[0].bytes.clone()).unwrap();
        assert_self_contained(&page);
        let top = page.find("<section id=\"warnings\" class=\"warnings\">\n<h2>Warnings</h2>").expect("a box");
        assert!(top < page.find("<nav>").unwrap(), "the box is above everything but the title");
        assert!(page.contains("<li><span class=\"node\">[clean]</span> removed 1 stray part of the input `matte`</li>"));
        assert!(page.contains("<li><span class=\"node\">[image]</span> an 8-bit &lt;PNG&gt; &amp; more</li>"));
        // Without warnings there is no box.
        let quiet = html(&fast(), vec![("profile", Value::Profile(profile()))]);
        assert!(!quiet.contains("class=\"warnings\""), "no box without warnings");
    }

    #[test]
    fn renders_are_lit_and_a_small_sphere_glows_more() {
        let page = html(&fast(), vec![("profile", Value::Profile(profile()))]);
        let pngs = data_uris(&page);
        // Two plots, then 10 mm and 40 mm spheres under front, side and back light.
        assert_eq!(pngs.len(), 8);
        let renders: Vec<_> = pngs[2..].iter().map(|p| image::load_from_memory(p).unwrap().to_rgb8()).collect();
        let lit = |r: &image::RgbImage| r.pixels().filter(|p| p.0.iter().any(|c| *c > 20)).count();
        for (i, r) in renders.iter().enumerate() {
            assert_eq!(r.dimensions(), (32, 32));
            if i % 3 != 2 {
                assert!(lit(r) > 300, "render {i} is dark: {} lit pixels", lit(r));
            }
        }
        // Seen from the front, a back light shows through the thin sphere more than the thick
        // one (both share one exposure).
        assert!(lit(&renders[2]) > lit(&renders[5]) + 100, "{} vs {}", lit(&renders[2]), lit(&renders[5]));
        // The key light is at the upper left: brighter there than at the lower right.
        let front = &renders[0];
        let lum = |x: u32, y: u32| front.get_pixel(x, y).0.iter().map(|c| *c as u32).sum::<u32>();
        assert!(lum(10, 10) > lum(22, 22), "{} vs {}", lum(10, 10), lum(22, 22));
    }

    #[test]
    fn missing_optional_inputs_say_not_connected() {
        let page = html(&fast(), vec![("profile", Value::Profile(profile()))]);
        assert_self_contained(&page);
        for what in ["image, matte and usable", "surface", "lights", "irradiance", "diagnostics", "dipole", "exports"] {
            assert!(page.contains(&format!("{what}: not connected")), "{what}");
        }
        // The lights alone still get a picture to point on; a usable set alone is drawn as a map.
        let s = sphere(N, 0.25, 4.5);
        let page = html(
            &fast(),
            vec![
                ("profile", Value::Profile(profile())),
                ("lights", Value::LightSet(key_light())),
                ("usable", Value::from(s.mask.clone())),
            ],
        );
        assert!(page.contains("image: not connected") && page.contains("matte: not connected"));
        assert!(page.contains("<svg") && page.contains(">L1 el 50°<"));
    }

    #[test]
    fn object_width_profiles_are_placed_as_stated() {
        let mut p = profile().scaled(1.0 / 10.0);
        p.unit = DistanceUnit::ObjectWidth;
        let page = html(&fast(), vec![("profile", Value::Profile(p.clone()))]);
        assert!(page.contains("1 object width = the sphere&#39;s width"), "default placement");
        let page =
            html(&[("resolution", int(32)), ("mm_per_unit", number(12.5))], vec![("profile", Value::Profile(p))]);
        assert!(page.contains("1 object width = 12.5 mm (mm_per_unit)"));
        let page = html(&fast(), vec![("profile", Value::Profile(profile()))]);
        assert!(page.contains("profile in mm"));
    }

    #[test]
    fn bad_inputs_and_params_are_named() {
        let with = |port: &'static str, value: Value| {
            let mut inputs: Vec<_> = all_inputs().into_iter().filter(|(p, _)| *p != port).collect();
            inputs.push((port, value));
            run(&SaveReport, &fast(), inputs).unwrap_err().message
        };
        let e = with("matte", Value::from(Grid::filled(N + 1, N, true)));
        assert!(e.contains("input `matte`") && e.contains("41x40") && e.contains("input `image`"), "{e}");
        let e = with("surface", Value::Surface(sphere(N + 2, 0.25, 4.5)));
        assert!(e.contains("input `surface`"), "{e}");
        let dark = LightSet { lights: vec![Light { direction: [0.0; 3], intensity: [1.0; 3] }] };
        let e = with("lights", Value::LightSet(dark));
        assert!(e.contains("input `lights`") && e.contains("light 0"), "{e}");
        let mut two = profile();
        two.channels.pop();
        let e = with("profile", Value::Profile(two));
        assert!(e.contains("input `profile`"), "{e}");
        let e = run(&SaveReport, &fast(), vec![]).unwrap_err().message;
        assert!(e.contains("input `profile`") && e.contains("not connected"), "{e}");

        let list = |v: &[f64]| ron::Value::Seq(v.iter().map(|x| number(*x)).collect());
        for (name, value) in [
            ("resolution", int(8)),
            ("sphere_mm", list(&[])),
            ("sphere_mm", list(&[10.0, -1.0])),
            ("sphere_mm", list(&[1.0, 2.0, 3.0, 4.0])),
            ("mm_per_unit", number(-1.0)),
            ("file", string("../report.html")),
            ("eta", number(0.0)),
        ] {
            let e = SaveReport.check_params(&crate::pairs::testing::params(&SaveReport, &[(name, value)])).unwrap_err();
            assert!(e.message.contains(&format!("parameter `{name}`")), "{e}");
        }
    }

    #[test]
    fn records_become_tables_and_numbers_stay_short() {
        assert_eq!(num(0.30000000000000004), "0.3");
        assert_eq!(num(31.0), "31");
        assert_eq!(num(3.2e-11), "3.2e-11");
        assert_eq!(num(123456.7), "1.235e5");
        assert_eq!(num(-0.0123456), "-0.01235");
        let long: Vec<i32> = (0..100).collect();
        let h = json_html(&json!({"a": [{"x": 1}, {"y": "<b>"}], "n": long, "rgb": [1, 2, 3]}));
        assert!(h.contains("<th>x</th><th>y</th>") && h.contains("&lt;b&gt;"), "{h}");
        assert!(h.contains("… (100 values)"));
        assert!(h.contains("<td colspan=\"3\">"), "{h}");
    }
}
