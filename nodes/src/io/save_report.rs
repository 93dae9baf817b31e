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
//!
//! The page's building blocks and sections are in [`super::report`]; here are the node, its
//! checked inputs and the page's outline.

use std::fmt::Write as _;

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Files, Grid, Image, ImageValue, Irradiance, LightSet, Mask, MaskValue, Node, NodeError, OutputFile, ParamSpec,
    Params, PortSpec, Profile, Record, RunContext, Surface, Value, ValueType, Warning,
};
use rayon::prelude::*;
use serde::Deserialize;
use serde_json::Value as Json;

use super::report::{
    esc, geometry_section, input_section, irradiance_section, light_section, profile_section, record_html,
    render_section, section, true_dipoles, truth_html, CSS, MAX_DISPLAY_SIDE,
};
use crate::assemble::irradiance_maps::{check_eta, light_directions};
use crate::pairs::check_surface;
use crate::render::render::check_profile;
use crate::render::sphere_radiosity;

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
pub(super) struct Spec {
    title: String,
    file: String,
    pub(super) sphere_mm: Vec<f64>,
    /// `None`: one object width is the rendered sphere's width.
    pub(super) mm_per_unit: Option<f64>,
    pub(super) resolution: usize,
    pub(super) eta: f64,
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
pub(super) struct Inputs<'a> {
    profile: &'a Profile,
    pub(super) image: Option<&'a Image>,
    pub(super) matte: Option<&'a Mask>,
    pub(super) usable: Option<&'a Mask>,
    pub(super) surface: Option<&'a Surface>,
    pub(super) irradiance: Option<&'a Irradiance>,
    pub(super) lights: Option<&'a LightSet>,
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
    pub(super) fn object(&self) -> Option<&'a Mask> {
        self.matte.or(self.surface.map(|s| &s.mask))
    }
}

/// This node's own code version; its key also carries the sphere renders' (see `version`).
/// 4: the warnings box. 6: the true profile and the fit's errors, when the dipole record
/// compares them with the capture's material.
const REPORT_VERSION: u32 = 6;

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
            "{}<h3>Dipole fit</h3>\n{}<h3>Exports</h3>\n{width}{}",
            truth_html(inp.dipole),
            record_html(inp.dipole, "dipole"),
            record_html(inp.exports, "exports")
        ))
    };
    let diagnostics = || Ok(record_html(inp.diagnostics, "diagnostics"));
    // Sections run in parallel; only the profile's reports warnings, so their order is fixed.
    let own = std::sync::Mutex::new(Vec::new());
    let profile = || {
        let truth = true_dipoles(inp.dipole, inp.profile.unit);
        let (html, warnings) = profile_section(inp.profile, truth.as_deref())?;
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
    use crate::io::report::decode_base64;
    use crate::optics::material;
    use crate::pairs::testing::{int, key_light, num as number, run, sphere, string};
    use crate::render::render::render_image;
    use bssrdf_api::{Basis, BasisKind, ChannelProfile, DistanceUnit, HermiteCurve, Light};
    use serde_json::json;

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
    fn a_known_truth_is_drawn_and_tabulated_beside_the_fit() {
        let with_truth = |dipole: serde_json::Value| {
            let mut inputs = all_inputs();
            inputs.retain(|(port, _)| *port != "dipole");
            inputs.push(("dipole", Value::Record(Record(dipole))));
            html(&fast(), inputs)
        };
        let page = with_truth(json!({
            "reduced_albedo": [0.9991, 0.9985, 0.9975], "reduced_extinction_per_mm": [2.3, 2.7, 3.1],
            "eta": 1.3, "distance_unit": "mm",
            "truth": {"material": "marble", "reduced_albedo": [0.99904, 0.99844, 0.99764],
                      "reduced_extinction_per_mm": [2.1921, 2.6241, 3.0071]},
            "error_percent": {"reduced_albedo": [0.006, 0.006, -0.014], "reduced_extinction": [4.92, 2.89, 3.09]},
        }));
        assert!(page.contains("Against the truth (marble)"), "no truth table");
        assert!(page.contains("0.99904") && page.contains("+4.92 %"), "truth values missing");
        assert!(page.contains("dashed: the dipole of the capture"), "no true curve on the plots");
        // Without a comparison in the record, neither appears.
        let plain = with_truth(json!({"reduced_albedo": [0.9, 0.9, 0.9], "eta": 1.3}));
        assert!(!plain.contains("Against the truth") && !plain.contains("dashed: the dipole"));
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
}
