//! `export_material`: a profile's fitted dipoles as materials for pbrt-v4, Mitsuba 3 and
//! Blender, and the profile itself as a CSV table.
//!
//! Every renderer here takes the same physics, a homogeneous medium behind a smooth
//! dielectric boundary, but asks for it differently:
//!
//! - pbrt-v4's `subsurface` material takes sigma_a and sigma_s with a phase function
//!   asymmetry g. The dipole only knows the reduced scattering sigma_s' = (1 - g) sigma_s, so
//!   we write sigma_s = sigma_s' with g = 0, which is the same diffusion.
//! - Mitsuba 3's `homogeneous` medium takes the single-scattering albedo and the extinction
//!   sigma_t; with an isotropic phase function these are sigma_s' / (sigma_s' + sigma_a) and
//!   sigma_s' + sigma_a. The boundary is a separate `dielectric` BSDF.
//! - Blender's Principled BSDF takes an artist's parameterisation: a colour (we give the
//!   dipole's total diffuse reflectance, which Cycles' random walk inverts back into an
//!   albedo) and a radius per channel (we give the diffuse mean free path 1/sigma_tr).
//!
//! The coefficients are written in 1/mm and each renderer's own scale factor converts them
//! to the scene's unit, so the numbers in the files can be compared with the profile and
//! with Jensen et al.'s table as they are: pbrt multiplies sigma_a and sigma_s by `scale`,
//! Mitsuba multiplies sigma_t by `scale` (both are `scene_unit_mm`, the mm in one scene
//! unit), and Blender multiplies the radius by Subsurface Scale = 1 / `scene_unit_mm`.
//!
//! The CSV is the profile as [`ChannelProfile::eval`] sees it (the smoothed curve where
//! there is one, else the dipole), for renderers or plots that take a tabulated profile.
//!
//! # Worked example: skim milk in a scene modelled in metres
//!
//! Jensen et al. measured skim milk at sigma_s' = (0.70, 1.22, 1.90) 1/mm and
//! sigma_a = (0.0014, 0.0025, 0.0142) 1/mm; take eta = 1.3. One scene unit is a metre, so
//! `scene_unit_mm` = 1000.
//!
//! - pbrt: `"rgb sigma_s" [ 0.7 1.22 1.9 ]`, `"rgb sigma_a" [ 0.0014 0.0025 0.0142 ]`,
//!   `"float scale" [ 1000.0 ]`; pbrt sees sigma_s = (700, 1220, 1900) 1/m and
//!   sigma_a = (1.4, 2.5, 14.2) 1/m, a mean free path in red of 1/701.4 m = 1.43 mm.
//! - Mitsuba: sigma_t = (0.7014, 1.2225, 1.9142) 1/mm, albedo = (0.99800, 0.99796, 0.99258),
//!   scale 1000, so the medium's extinction is 701.4 1/m in red.
//! - Blender: sigma_tr = sqrt(3 sigma_a sigma_t') = (0.0543, 0.0958, 0.2856) 1/mm, so the
//!   Subsurface Radius is (18.42, 10.44, 3.50) mm and Subsurface Scale 0.001 makes it
//!   (0.0184, 0.0104, 0.0035) m; Fdr(1.3) = 0.445, A = 2.603, and the Base Color, the
//!   total diffuse reflectance, is (0.815, 0.813, 0.682), linear.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    ChannelProfile, DipoleParams, DistanceUnit, Files, Node, NodeError, OutputFile, ParamSpec, Params, PortSpec,
    Profile, Record, RunContext, Scalar, Value, ValueType,
};
use serde::Deserialize;
use serde_json::json;

use super::formats::{blender_py, csv, mitsuba_py, mitsuba_xml, pbrt, size_note, with_note};
use crate::fit::channel_name;
use crate::io::save_profile::rd_source;

pub struct ExportMaterial;

#[derive(Deserialize)]
struct P {
    name: String,
    scene_unit_mm: f64,
    csv_samples: i64,
    csv_max_mm: f64,
}

const MAX_CSV_SAMPLES: i64 = 1_000_000;

/// An automatic CSV range ends where every dipole-only channel has fallen to this fraction
/// of its value at r = 0: a dipole's support is infinite, and beyond this the table would
/// only hold the tail a renderer cannot see.
const CSV_FALLOFF: f64 = 1e-4;

/// Checked parameters.
pub(super) struct Settings {
    /// The output file prefix, relative to the output folder; may hold folders.
    pub(super) path: String,
    /// The material's name inside the files: the last component of `path`.
    pub(super) material: String,
    pub(super) scene_unit_mm: f64,
    pub(super) csv_samples: usize,
    /// `None` chooses the range from the profile.
    pub(super) csv_max_mm: Option<f64>,
}

impl P {
    fn check(&self) -> Result<Settings, NodeError> {
        let path = crate::io::output_name("name", &self.name)?;
        // The name is written unescaped inside pbrt, XML and Python string literals.
        if let Some(c) = path.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/'))) {
            return Err(NodeError::param(
                "name",
                format!(
                    "{:?} holds {c:?}; the name goes into pbrt, XML and Python strings, so use ASCII letters, \
                     digits, `_`, `-` and `.` (and `/` for folders)",
                    self.name
                ),
            ));
        }
        let material = path.rsplit('/').next().unwrap_or(&path).to_string();
        if !(self.scene_unit_mm.is_finite() && self.scene_unit_mm > 0.0) {
            return Err(NodeError::param(
                "scene_unit_mm",
                format!(
                    "must be a finite number > 0, the mm in one scene unit (1 for a scene in mm, 1000 in metres), \
                     got {}",
                    self.scene_unit_mm
                ),
            ));
        }
        if !(2..=MAX_CSV_SAMPLES).contains(&self.csv_samples) {
            return Err(NodeError::param(
                "csv_samples",
                format!("{} is outside [2, {MAX_CSV_SAMPLES}]", self.csv_samples),
            ));
        }
        if !(self.csv_max_mm.is_finite() && self.csv_max_mm >= 0.0) {
            return Err(NodeError::param(
                "csv_max_mm",
                format!("must be a finite number >= 0 (0 chooses the range from the profile), got {}", self.csv_max_mm),
            ));
        }
        Ok(Settings {
            path,
            material,
            scene_unit_mm: self.scene_unit_mm,
            csv_samples: self.csv_samples as usize,
            csv_max_mm: (self.csv_max_mm > 0.0).then_some(self.csv_max_mm),
        })
    }
}

/// Total diffuse reflectance of the classical dipole, the integral of Rd(r) over the plane:
/// (alpha'/2) (1 + exp(-(4/3) A sqrt(3 (1 - alpha')))) exp(-sqrt(3 (1 - alpha'))), with
/// alpha' the reduced albedo and A = (1 + Fdr) / (1 - Fdr).
pub(crate) fn total_diffuse_reflectance(d: &DipoleParams) -> f64 {
    let fdr = DipoleParams::fdr(d.eta);
    let a = (1.0 + fdr) / (1.0 - fdr);
    // sigma_tr z_r = sqrt(3 (1 - alpha')); 1 - alpha' as sigma_a / sigma_t' keeps its digits
    // for the nearly white materials where 1 - alpha' would cancel.
    let s = (3.0 * d.sigma_a / d.sigma_t_prime()).sqrt();
    d.reduced_albedo() / 2.0 * (1.0 + (-4.0 / 3.0 * a * s).exp()) * (-s).exp()
}

/// The numbers every export is made of, per channel in 1/mm (radius in mm).
pub(super) struct Material {
    pub(super) sigma_a: [f64; 3],
    /// The reduced scattering coefficient sigma_s', exported with g = 0.
    pub(super) sigma_s: [f64; 3],
    pub(super) sigma_t: [f64; 3],
    pub(super) albedo: [f64; 3],
    pub(super) diffuse_reflectance: [f64; 3],
    pub(super) radius_mm: [f64; 3],
    pub(super) eta: f64,
}

impl Material {
    fn new(dipoles: &[DipoleParams; 3]) -> Self {
        let each = |f: fn(&DipoleParams) -> f64| std::array::from_fn(|c| f(&dipoles[c]));
        Material {
            sigma_a: each(|d| d.sigma_a),
            sigma_s: each(|d| d.sigma_s_prime),
            sigma_t: each(DipoleParams::sigma_t_prime),
            albedo: each(DipoleParams::reduced_albedo),
            diffuse_reflectance: each(total_diffuse_reflectance),
            radius_mm: each(|d| 1.0 / d.sigma_tr()),
            eta: dipoles[0].eta,
        }
    }
}

/// The three channels' dipoles with the eta to export, or an error naming the port.
fn export_dipoles(profile: &Profile, eta_input: Option<f64>) -> Result<[DipoleParams; 3], NodeError> {
    let bad = |m: String| NodeError::input("profile", m);
    if profile.unit != DistanceUnit::Mm {
        return Err(bad(format!(
            "distances are in {}, but the renderers need coefficients in 1/mm; express the profile in mm \
             first, e.g. with `profile_to_mm` given the object's width in mm",
            profile.unit.as_str()
        )));
    }
    if profile.channels.len() != 3 {
        return Err(bad(format!(
            "has {} channels; the renderers take RGB, so export needs exactly 3",
            profile.channels.len()
        )));
    }
    let mut dipoles = [DipoleParams { sigma_s_prime: 0.0, sigma_a: 0.0, eta: 0.0 }; 3];
    for (c, channel) in profile.channels.iter().enumerate() {
        let name = channel_name(c);
        let Some(d) = channel.dipole else {
            return Err(bad(format!(
                "channel {name} has no dipole; fit one with `dipole_fit` (or make the profile with \
                 `dipole_profile`) before exporting"
            )));
        };
        if !(d.sigma_s_prime.is_finite() && d.sigma_s_prime > 0.0) {
            return Err(bad(format!("channel {name}: sigma_s' must be a finite number > 0, got {}", d.sigma_s_prime)));
        }
        if !(d.sigma_a.is_finite() && d.sigma_a > 0.0) {
            return Err(bad(format!(
                "channel {name}: sigma_a must be a finite number > 0, got {}; a medium that does not absorb has \
                 an infinite diffuse mean free path",
                d.sigma_a
            )));
        }
        if eta_input.is_none() {
            if let Some(m) = crate::optics::eta_problem(d.eta) {
                return Err(bad(format!("channel {name}: {m}; connect an `eta` input to override it")));
            }
        }
        dipoles[c] = DipoleParams { eta: eta_input.unwrap_or(d.eta), ..d };
    }
    if dipoles.iter().any(|d| d.eta != dipoles[0].eta) {
        let etas: Vec<String> = dipoles.iter().map(|d| d.eta.to_string()).collect();
        return Err(bad(format!(
            "the channels' dipoles have different eta ({}); the renderers take one index of refraction, so \
             connect an `eta` input to choose it",
            etas.join(", ")
        )));
    }
    Ok(dipoles)
}

/// The profile as exported: the `eta` input, when given, applies to the dipoles it holds.
/// How many object widths a channel's diffuse mean free path may reach before the export
/// warns: beyond it light would even out over the whole object, which no photo of a
/// translucent object with a visible shading gradient shows.
pub(crate) const SPREAD_WARNING: f64 = 10.0;

/// The object's width in mm: the `object_width_mm` input, or else the support of the raw
/// basis (the object's width unless the assembly was given another radius).
fn object_width(width_mm: Option<f64>, profile: &Profile) -> Option<f64> {
    width_mm.or_else(|| {
        profile.channels.iter().find_map(|c| c.raw.as_ref().map(|(basis, _)| basis.radius)).filter(|r| *r > 0.0)
    })
}

/// A warning for every channel whose exported radius exceeds [`SPREAD_WARNING`] object widths.
fn spread_warnings(material: &Material, width_mm: Option<f64>, csv: &str) -> Vec<String> {
    let Some(width) = width_mm else { return Vec::new() };
    (0..3)
        .filter(|&c| material.radius_mm[c] > SPREAD_WARNING * width)
        .map(|c| {
            format!(
                "channel {}: the exported diffuse mean free path 1/sigma_tr (Blender's Subsurface Radius) is {:.3e} mm, \
                 {:.0} times the object's width ({width:.1} mm): a renderer would spread the light evenly through \
                 the whole object. The dipole's coefficients are doubtful (see dipole_fit's warnings); the \
                 tabulated profile ({csv}) is the estimate's own curve where one is given",
                channel_name(c),
                material.radius_mm[c],
                material.radius_mm[c] / width
            )
        })
        .collect()
}

fn exported_profile(profile: &Profile, dipoles: &[DipoleParams; 3]) -> Profile {
    let channels = profile
        .channels
        .iter()
        .zip(dipoles)
        .map(|(channel, d)| ChannelProfile { dipole: Some(*d), ..channel.clone() })
        .collect();
    Profile { unit: profile.unit, channels }
}

/// The smallest r (to bisection precision) with Rd(r) <= [`CSV_FALLOFF`] Rd(0); the dipole
/// decreases monotonically, and sigma_a > 0 makes it fall exponentially.
fn dipole_falloff_radius(d: &DipoleParams) -> f64 {
    let threshold = CSV_FALLOFF * d.rd(0.0);
    let mut hi = 1.0 / d.sigma_t_prime();
    for _ in 0..200 {
        if d.rd(hi) <= threshold {
            break;
        }
        hi *= 2.0;
    }
    let mut lo = 0.0;
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if d.rd(mid) > threshold {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

/// The automatic CSV range: the widest channel, each channel reaching to its support where
/// that is finite (a smoothed curve or basis ends there) and to its dipole's falloff radius
/// where [`ChannelProfile::eval`] uses the dipole.
fn automatic_csv_max(profile: &Profile) -> f64 {
    profile
        .channels
        .iter()
        .map(|channel| match (channel.support(), channel.dipole) {
            (s, _) if s.is_finite() && s > 0.0 => s,
            (_, Some(d)) => dipole_falloff_radius(&d),
            _ => 0.0,
        })
        .fold(0.0, f64::max)
}

/// pbrt, Mitsuba XML, Mitsuba Python, Blender, CSV.
pub(super) fn file_names(s: &Settings) -> [String; 5] {
    let p = &s.path;
    [
        format!("{p}.pbrt"),
        format!("{p}-mitsuba.xml"),
        format!("{p}-mitsuba.py"),
        format!("{p}-blender.py"),
        format!("{p}.csv"),
    ]
}

impl Node for ExportMaterial {
    fn kind(&self) -> &'static str {
        "export_material"
    }

    fn doc(&self) -> &'static str {
        "Export a profile's fitted dipoles (distances in mm, one dipole per RGB channel, e.g. from `dipole_fit`) \
         as renderer materials: `{name}.pbrt`, a pbrt-v4 `subsurface` MakeNamedMaterial with sigma_a and \
         sigma_s = sigma_s' (g = 0) in 1/mm; `{name}-mitsuba.xml` and `{name}-mitsuba.py`, a Mitsuba 3 \
         `homogeneous` medium (albedo = sigma_s'/sigma_t, sigma_t = sigma_s' + sigma_a in 1/mm, isotropic \
         phase) with a `dielectric` boundary, as XML and as mi.load_dict dictionaries; `{name}-blender.py`, a \
         bpy script making a Principled BSDF with Random Walk subsurface, Base Color = the dipole's total \
         diffuse reflectance (linear), Subsurface Radius = 1/sigma_tr in mm and IOR = eta; and `{name}.csv`, \
         Rd(r) per channel in 1/mm^2 as the profile evaluates it (smoothed curve, else dipole). The \
         renderers' scale factors (pbrt and Mitsuba `scale` = scene_unit_mm, Blender Subsurface Scale = \
         1/scene_unit_mm) convert 1/mm to the scene's unit. The optional `eta` input overrides the dipoles' \
         index of refraction, which must otherwise agree across channels; eta must lie in [1, 3], where the \
         diffuse Fresnel fit holds. With `object_width_mm` connected (a single-image estimate), every file \
         begins with a comment stating the object width it was sized for (the CSV's first line is a `#` \
         comment then)."
    }

    fn version(&self) -> u32 {
        // 4: a radius beyond SPREAD_WARNING object widths is a warning.
        bssrdf_api::compose_version(4, &[crate::optics::VERSION, crate::pairs::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("profile", ValueType::Profile, "a profile in mm with a dipole in each RGB channel"),
            PortSpec::optional("eta", ValueType::Scalar, "relative index of refraction; overrides the dipoles' eta"),
            PortSpec::optional(
                "object_width_mm",
                ValueType::Scalar,
                "for a single-image estimate, the object width in mm it was sized for (profile_to_mm's \
                 `mm_per_unit`): every file and the record state it",
            ),
        ]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::output(
                "files",
                ValueType::Files,
                "{name}.pbrt, {name}-mitsuba.xml, {name}-mitsuba.py, {name}-blender.py, {name}.csv",
            ),
            PortSpec::output(
                "record",
                ValueType::Record,
                "the exported numbers: sigma_a_per_mm, sigma_s_per_mm, sigma_t_per_mm, albedo, \
                 diffuse_reflectance, radius_mm (per channel), eta, scene_unit_mm, csv_max_mm, files",
            ),
        ]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::string(
                "name",
                "material",
                "file name prefix relative to the output folder; its last component names the material",
            ),
            ParamSpec::float(
                "scene_unit_mm",
                1.0,
                "how many mm one scene unit is (1 for a scene in mm, 1000 for a scene in metres)",
            ),
            ParamSpec::int("csv_samples", 256, "rows of the CSV profile table (at least 2)"),
            ParamSpec::float(
                "csv_max_mm",
                0.0,
                "largest r of the CSV in mm; 0 = automatic (the profile's support, or where a dipole has fallen \
                 to 1e-4 of its peak)",
            ),
        ]
    }

    fn output_files(&self, params: &Params) -> Vec<String> {
        crate::io::declared_files(params, |p: P| p.check().map(|s| file_names(&s).to_vec()))
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        crate::io::decode::<P>(params)?.check().map(|_| ())
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let settings = ctx.params::<P>()?.check()?;
        let profile = ctx.input::<Profile>("profile")?;
        let eta_input = match ctx.optional_input::<Scalar>("eta")? {
            Some(eta) => Some(crate::optics::check_eta(eta.0, "eta", true)?),
            None => None,
        };
        let dipoles = export_dipoles(profile, eta_input)?;
        let material = Material::new(&dipoles);
        let exported = exported_profile(profile, &dipoles);
        let csv_max = settings.csv_max_mm.unwrap_or_else(|| automatic_csv_max(&exported));

        let width_mm = match ctx.optional_input::<Scalar>("object_width_mm")? {
            Some(w) if w.0.is_finite() && w.0 > 0.0 => Some(w.0),
            Some(w) => return Err(NodeError::input("object_width_mm", format!("must be > 0 mm, got {}", w.0))),
            None => None,
        };
        let names = file_names(&settings);
        for warning in spread_warnings(&material, object_width(width_mm, profile), &names[4]) {
            ctx.warn(warning);
        }
        let note = size_note(width_mm);
        let xml = mitsuba_xml(&settings, &material);
        let xml = match &note {
            // Inside the document: nothing may precede the XML declaration.
            Some(n) => xml.replacen("-->\n<scene", &format!("\n     {n} -->\n<scene"), 1),
            None => xml,
        };
        let texts = [
            with_note(&note, "# ", pbrt(&settings, &material)),
            xml,
            with_note(&note, "# ", mitsuba_py(&settings, &material)),
            with_note(&note, "# ", blender_py(&settings, &material)),
            with_note(&note, "# ", csv(&exported, csv_max, settings.csv_samples)),
        ];
        let record = json!({
            "material": settings.material,
            "distance_unit": "mm",
            "scene_unit_mm": settings.scene_unit_mm,
            "eta": material.eta,
            "sigma_a_per_mm": material.sigma_a,
            "sigma_s_per_mm": material.sigma_s,
            "sigma_t_per_mm": material.sigma_t,
            "albedo": material.albedo,
            "diffuse_reflectance": material.diffuse_reflectance,
            "radius_mm": material.radius_mm,
            "csv_max_mm": csv_max,
            "csv_samples": settings.csv_samples,
            "csv_rd_source": exported.channels.iter().map(rd_source).collect::<Vec<_>>(),
            "object_width_mm": width_mm,
            "files": names,
        });
        let files =
            names.into_iter().zip(texts).map(|(name, text)| OutputFile { name, bytes: text.into_bytes() }).collect();
        Ok(Outputs::from([
            ("files".to_string(), Value::from(Files(files))),
            ("record".to_string(), Value::from(Record(record))),
        ]))
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::export::readers::{
        csv_rows, json_numbers, parse_numbers, pbrt_material, python_assignments, xml_elements,
    };
    use crate::optics::material;
    use crate::pairs::testing::{int, num, run, string};
    use bssrdf_api::HermiteCurve;

    fn dipole_profile(name: &str, eta: f64) -> Profile {
        let channels = material(name)
            .unwrap()
            .dipoles(eta)
            .iter()
            .map(|d| ChannelProfile { dipole: Some(*d), ..Default::default() })
            .collect();
        Profile { unit: DistanceUnit::Mm, channels }
    }

    #[derive(Debug)]
    struct Exported {
        files: BTreeMap<String, String>,
        record: serde_json::Value,
    }

    impl Exported {
        fn file(&self, name: &str) -> &str {
            self.files.get(name).unwrap_or_else(|| panic!("{name} not in {:?}", self.files.keys()))
        }
    }

    fn export(profile: Profile, eta: Option<f64>, set: &[(&str, ron::Value)]) -> Result<Exported, NodeError> {
        let mut inputs = vec![("profile", Value::Profile(profile))];
        if let Some(eta) = eta {
            inputs.push(("eta", Value::Scalar(Scalar(eta))));
        }
        let out = run(&ExportMaterial, set, inputs)?;
        let (Value::Files(files), Value::Record(record)) = (&out["files"], &out["record"]) else { panic!() };
        let files = files.0.iter().map(|f| (f.name.clone(), String::from_utf8(f.bytes.clone()).unwrap())).collect();
        Ok(Exported { files, record: record.0.clone() })
    }

    fn close(got: f64, want: f64, rel: f64) -> bool {
        (got - want).abs() <= rel * want.abs().max(1e-300)
    }

    #[track_caller]
    fn assert_close(got: &[f64], want: &[f64], rel: f64, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: {got:?} vs {want:?}");
        for (g, w) in got.iter().zip(want) {
            assert!(close(*g, *w, rel), "{what}: got {got:?}, want {want:?}");
        }
    }

    /// 2 pi int_0^inf r Rd(r) dr by Simpson's rule in u = ln r, which resolves both the peak
    /// (width ~ 1/sigma_t') and the tail (length ~ 1/sigma_tr).
    fn plane_integral(d: &DipoleParams) -> f64 {
        let (u0, u1) = ((1e-7 / d.sigma_t_prime()).ln(), (60.0 / d.sigma_tr()).ln());
        let n = 40_000;
        let h = (u1 - u0) / n as f64;
        let f = |i: usize| {
            let r = (u0 + i as f64 * h).exp();
            r * r * d.rd(r)
        };
        let inner: f64 = (1..n).map(|i| if i % 2 == 1 { 4.0 * f(i) } else { 2.0 * f(i) }).sum();
        // Below r0 Rd is flat: int_0^r0 r Rd dr = Rd(0) r0^2 / 2.
        let head = d.rd(0.0) * (2.0 * u0).exp() / 2.0;
        2.0 * std::f64::consts::PI * (head + h / 3.0 * (f(0) + inner + f(n)))
    }

    #[test]
    fn skim_milk_exports_its_coefficients_to_every_renderer() {
        let milk = material("skimmilk").unwrap();
        let dipoles = milk.dipoles(1.3);
        let sigma_t: Vec<f64> = dipoles.iter().map(|d| d.sigma_s_prime + d.sigma_a).collect();
        let albedo: Vec<f64> = dipoles.iter().map(|d| d.sigma_s_prime / (d.sigma_s_prime + d.sigma_a)).collect();
        let radius: Vec<f64> = dipoles.iter().map(|d| 1.0 / (3.0 * d.sigma_a * d.sigma_t_prime()).sqrt()).collect();
        let set = [("name", string("out/skimmilk")), ("scene_unit_mm", num(1000.0)), ("csv_samples", int(101))];
        let out = export(dipole_profile("skimmilk", 1.3), None, &set).unwrap();
        let names =
            ["skimmilk.pbrt", "skimmilk-mitsuba.xml", "skimmilk-mitsuba.py", "skimmilk-blender.py", "skimmilk.csv"]
                .map(|f| format!("out/{f}"));
        assert_eq!(out.files.keys().cloned().collect::<Vec<_>>(), {
            let mut sorted = names.to_vec();
            sorted.sort();
            sorted
        });

        // pbrt: the coefficients in 1/mm as given, g = 0 so sigma_s is sigma_s', scale = mm per unit.
        let (name, p) = pbrt_material(out.file(&names[0]));
        assert_eq!(name, "skimmilk");
        assert_eq!(p["string type"], ["subsurface"]);
        assert_close(&parse_numbers(p["rgb sigma_a"].iter().map(String::as_str)), &milk.sigma_a, 1e-6, "sigma_a");
        assert_close(&parse_numbers(p["rgb sigma_s"].iter().map(String::as_str)), &milk.sigma_s_prime, 1e-6, "sigma_s");
        assert_close(&parse_numbers(p["float scale"].iter().map(String::as_str)), &[1000.0], 1e-6, "scale");
        assert_close(&parse_numbers(p["float eta"].iter().map(String::as_str)), &[1.3], 1e-6, "eta");
        assert_eq!(parse_numbers(p["float g"].iter().map(String::as_str)), [0.0]);
        assert_eq!(p.len(), 6, "{p:?}");
        assert!(out.file(&names[0]).contains("1/mm"));

        // Mitsuba XML: the medium with albedo, sigma_t, scale and an isotropic phase inside it.
        let elements = xml_elements(out.file(&names[1]));
        let find = |tag: &str, ty: &str| elements.iter().position(|e| e.tag == tag && e.attrs["type"] == ty).unwrap();
        let (medium, boundary) = (find("medium", "homogeneous"), find("bsdf", "dielectric"));
        assert_eq!(elements[medium].attrs["id"], "skimmilk");
        let child = |parent: usize, tag: &str, name: &str| {
            let e = elements
                .iter()
                .find(|e| {
                    e.parent == Some(parent) && e.tag == tag && e.attrs.get("name").map(String::as_str) == Some(name)
                })
                .unwrap_or_else(|| panic!("no <{tag} name=\"{name}\">"));
            parse_numbers(e.attrs["value"].split(", "))
        };
        assert_close(&child(medium, "rgb", "albedo"), &albedo, 1e-6, "xml albedo");
        assert_close(&child(medium, "rgb", "sigma_t"), &sigma_t, 1e-6, "xml sigma_t");
        assert_close(&child(medium, "float", "scale"), &[1000.0], 1e-6, "xml scale");
        assert!(elements
            .iter()
            .any(|e| e.tag == "phase" && e.attrs["type"] == "isotropic" && e.parent == Some(medium)));
        assert_close(&child(boundary, "float", "int_ior"), &[1.3], 1e-6, "int_ior");
        assert_close(&child(boundary, "float", "ext_ior"), &[1.0], 1e-6, "ext_ior");

        // Mitsuba dicts: the same numbers.
        let py = python_assignments(out.file(&names[2]));
        let medium = &py["medium"];
        assert_eq!(medium["type"], "homogeneous");
        assert_eq!(medium["albedo"]["type"], "rgb");
        assert_close(&json_numbers(&medium["albedo"]["value"]), &albedo, 1e-6, "py albedo");
        assert_close(&json_numbers(&medium["sigma_t"]["value"]), &sigma_t, 1e-6, "py sigma_t");
        assert_close(&json_numbers(&medium["scale"]), &[1000.0], 1e-6, "py scale");
        assert_eq!(medium["phase"], json!({"type": "isotropic"}));
        assert_eq!(py["bsdf"]["type"], "dielectric");
        assert_close(&json_numbers(&py["bsdf"]["int_ior"]), &[1.3], 1e-6, "py int_ior");
        assert_close(&json_numbers(&py["bsdf"]["ext_ior"]), &[1.0], 1e-6, "py ext_ior");

        // Blender: reflectance matches the dipole integrated over the plane, radius 1/sigma_tr.
        let text = out.file(&names[3]);
        assert!(text.contains("linear") && text.contains("import bpy"), "{text}");
        let b = python_assignments(text);
        let input = |n: &str| json_numbers(&b[&format!("bsdf.inputs[\"{n}\"].default_value")]);
        assert_eq!(b["bsdf.subsurface_method"], "RANDOM_WALK");
        assert_eq!(b["mat.use_nodes"], true);
        let color = input("Base Color");
        assert_eq!(color.len(), 4);
        assert_eq!(color[3], 1.0);
        for (c, d) in dipoles.iter().enumerate() {
            let integral = plane_integral(d);
            assert!(close(color[c], integral, 0.01), "channel {c}: {} vs integral {integral}", color[c]);
            assert!(color[c] > 0.5 && color[c] < 1.0, "{color:?}");
        }
        assert_close(&color[..3], &[0.8149265140052752, 0.812964603958651, 0.6822681212191198], 1e-9, "base colour");
        assert_close(&input("Subsurface Radius"), &radius, 1e-6, "radius");
        assert_close(
            &input("Subsurface Radius"),
            &[18.424362679384213, 10.443472666506098, 3.501882294855019],
            1e-9,
            "radius",
        );
        assert_close(&input("Subsurface Scale"), &[0.001], 1e-6, "subsurface scale");
        assert_close(&input("Subsurface Weight"), &[1.0], 0.0, "weight");
        assert_close(&input("IOR"), &[1.3], 1e-6, "ior");

        // CSV: Rd at the sampled radii; the automatic range ends where the widest channel falls to 1e-4.
        let rows = csv_rows(out.file(&names[4]));
        assert_eq!(rows.len(), 101);
        let profile = dipole_profile("skimmilk", 1.3);
        let csv_max = out.record["csv_max_mm"].as_f64().unwrap();
        for i in [0, 50, 100] {
            let r = csv_max * i as f64 / 100.0;
            assert_close(&rows[i][..1], &[r], 1e-12, "r");
            let want: Vec<f64> = profile.channels.iter().map(|c| c.eval(rows[i][0])).collect();
            assert_close(&rows[i][1..], &want, 1e-6, &format!("row {i}"));
        }
        assert_eq!(rows[0][0], 0.0);
        let fall: Vec<f64> = (0..3).map(|c| rows[100][c + 1] / rows[0][c + 1]).collect();
        let widest = fall.iter().cloned().fold(0.0, f64::max);
        assert!(close(widest, CSV_FALLOFF, 1e-6), "{fall:?}");
        // Red falls most slowly in skim milk (least absorbing).
        assert_eq!(fall.iter().position(|&f| f == widest), Some(0));

        // The record holds the same numbers and names the files.
        let r = &out.record;
        assert_close(&json_numbers(&r["sigma_a_per_mm"]), &milk.sigma_a, 0.0, "record sigma_a");
        assert_close(&json_numbers(&r["sigma_s_per_mm"]), &milk.sigma_s_prime, 0.0, "record sigma_s");
        assert_close(&json_numbers(&r["sigma_t_per_mm"]), &sigma_t, 1e-12, "record sigma_t");
        assert_close(&json_numbers(&r["albedo"]), &albedo, 1e-12, "record albedo");
        assert_close(&json_numbers(&r["radius_mm"]), &radius, 1e-12, "record radius");
        assert_close(&json_numbers(&r["diffuse_reflectance"]), &color[..3], 1e-12, "record reflectance");
        assert_eq!((r["eta"].as_f64(), r["scene_unit_mm"].as_f64()), (Some(1.3), Some(1000.0)));
        assert_eq!(r["files"], json!(names));
        assert_eq!(r["csv_rd_source"], json!(["dipole", "dipole", "dipole"]));
        assert_eq!(r["material"], "skimmilk");
    }

    #[test]
    fn a_radius_of_many_object_widths_is_a_warning_naming_the_channel() {
        let warnings = |profile: Profile, width_mm: f64| {
            let inputs =
                vec![("profile", Value::Profile(profile)), ("object_width_mm", Value::Scalar(Scalar(width_mm)))];
            crate::testing::run_warned(&ExportMaterial, &[], inputs).unwrap().1
        };
        // Skim milk's radii are 3.5-18.4 mm: nothing to say for an object 20 mm wide, a warning
        // for red and green on one 1 mm wide.
        assert!(warnings(dipole_profile("skimmilk", 1.3), 20.0).is_empty());
        let narrow = warnings(dipole_profile("skimmilk", 1.3), 1.0);
        assert_eq!(narrow.len(), 2, "{narrow:?}");
        assert!(narrow[0].contains("channel 0 (R)") && narrow[0].contains("18 times"), "{}", narrow[0]);
        // An albedo on the fit's upper bound: a radius of metres.
        let mut profile = dipole_profile("skimmilk", 1.3);
        profile.channels[2].dipole.as_mut().unwrap().sigma_a = 1e-9;
        let pinned = warnings(profile, 20.0);
        assert!(
            pinned.len() == 1 && pinned[0].contains("channel 2 (B)") && pinned[0].contains("material.csv"),
            "{pinned:?}"
        );
    }

    #[test]
    fn diffuse_reflectance_is_the_dipole_integrated_over_the_plane() {
        for name in ["skimmilk", "ketchup", "marble", "skin1", "cream", "chicken1"] {
            for eta in [1.0, 1.3, 1.5, 2.0] {
                for d in material(name).unwrap().dipoles(eta) {
                    let (closed, numeric) = (total_diffuse_reflectance(&d), plane_integral(&d));
                    assert!(close(closed, numeric, 1e-4), "{name} eta {eta}: {closed} vs {numeric}");
                    assert!(closed > 0.0 && closed < d.reduced_albedo());
                }
            }
        }
    }

    #[test]
    fn the_eta_input_overrides_the_dipoles_everywhere() {
        let out = export(dipole_profile("marble", 1.3), Some(1.5), &[]).unwrap();
        let (_, p) = pbrt_material(out.file("material.pbrt"));
        assert_eq!(p["float eta"], ["1.5"]);
        let py = python_assignments(out.file("material-mitsuba.py"));
        assert_eq!(py["bsdf"]["int_ior"], 1.5);
        let b = python_assignments(out.file("material-blender.py"));
        assert_eq!(b["bsdf.inputs[\"IOR\"].default_value"], 1.5);
        // The reflectance uses the overriding eta's Fresnel term too, as does the CSV's dipole.
        let at_15 = material("marble").unwrap().dipoles(1.5);
        let color = json_numbers(&b["bsdf.inputs[\"Base Color\"].default_value"]);
        assert_close(&color[..3], &at_15.map(|d| total_diffuse_reflectance(&d)), 1e-12, "reflectance");
        let rows = csv_rows(out.file("material.csv"));
        assert_close(&rows[0][1..], &at_15.map(|d| d.rd(0.0)), 1e-12, "csv at eta 1.5");
        // Without the input, the dipoles must agree on one eta.
        let mut mixed = dipole_profile("marble", 1.3);
        mixed.channels[2].dipole.as_mut().unwrap().eta = 1.4;
        let err = export(mixed.clone(), None, &[]).unwrap_err().message;
        assert!(
            err.contains("input `profile`") && err.contains("different eta") && err.contains("`eta` input"),
            "{err}"
        );
        assert!(export(mixed, Some(1.33), &[]).is_ok());
        let err = export(dipole_profile("marble", 1.3), Some(0.5), &[]).unwrap_err().message;
        assert!(err.contains("input `eta`") && err.contains("[1, 3]"), "{err}");
    }

    #[test]
    fn the_csv_follows_the_smoothed_curve_and_an_explicit_range() {
        // A smoothed curve (ending at 18 mm) is what eval uses, and it bounds the automatic range.
        let mut profile = dipole_profile("potato", 1.3);
        for channel in &mut profile.channels {
            let d = channel.dipole.unwrap();
            let knots: Vec<f64> = (0..=20).map(|k| k as f64 * 0.9).collect();
            let values = knots.iter().map(|&r| 1.1 * d.rd(r)).collect();
            let slopes = knots.iter().map(|&r| 1.1 * (d.rd(r + 1e-6) - d.rd((r - 1e-6).max(0.0))) / 2e-6).collect();
            channel.smooth = Some(HermiteCurve { knots, values, slopes });
        }
        let out = export(profile.clone(), None, &[("csv_samples", int(7))]).unwrap();
        assert_eq!(out.record["csv_max_mm"], 18.0);
        assert_eq!(out.record["csv_rd_source"], json!(["smooth", "smooth", "smooth"]));
        let rows = csv_rows(out.file("material.csv"));
        assert_eq!(rows.iter().map(|r| r[0]).collect::<Vec<_>>(), [0.0, 3.0, 6.0, 9.0, 12.0, 15.0, 18.0]);
        for row in &rows {
            let want: Vec<f64> = profile.channels.iter().map(|c| c.eval(row[0])).collect();
            assert_close(&row[1..], &want, 1e-12, "smooth row");
        }
        // The material files still carry the dipole.
        let (_, p) = pbrt_material(out.file("material.pbrt"));
        assert_close(
            &parse_numbers(p["rgb sigma_a"].iter().map(String::as_str)),
            &material("potato").unwrap().sigma_a,
            1e-12,
            "sigma_a",
        );
        let out =
            export(dipole_profile("potato", 1.3), None, &[("csv_max_mm", num(10.0)), ("csv_samples", int(2))]).unwrap();
        let rows = csv_rows(out.file("material.csv"));
        assert_eq!(rows.iter().map(|r| r[0]).collect::<Vec<_>>(), [0.0, 10.0]);
    }

    #[test]
    fn bad_inputs_and_parameters_are_errors_naming_them() {
        let milk = || dipole_profile("skimmilk", 1.3);
        let err = |profile: Profile, set: &[(&str, ron::Value)]| export(profile, None, set).unwrap_err().message;

        let mut widths = milk();
        widths.unit = DistanceUnit::ObjectWidth;
        let e = err(widths, &[]);
        assert!(e.contains("input `profile`") && e.contains("object_width") && e.contains("in mm"), "{e}");

        let mut missing = milk();
        missing.channels[1].dipole = None;
        let e = err(missing, &[]);
        assert!(e.contains("input `profile`") && e.contains("channel 1 (G)") && e.contains("dipole_fit"), "{e}");

        let mut clear = milk();
        clear.channels[2].dipole.as_mut().unwrap().sigma_a = 0.0;
        let e = err(clear, &[]);
        assert!(e.contains("input `profile`") && e.contains("channel 2 (B)") && e.contains("sigma_a"), "{e}");

        let mut two = milk();
        two.channels.pop();
        assert!(err(two, &[]).contains("exactly 3"));

        for bad in [0.0, -1.0, f64::INFINITY] {
            let e = err(milk(), &[("scene_unit_mm", num(bad))]);
            assert!(e.contains("parameter `scene_unit_mm`"), "{bad}: {e}");
        }
        assert!(err(milk(), &[("csv_samples", int(1))]).contains("parameter `csv_samples`"));
        assert!(err(milk(), &[("csv_max_mm", num(-2.0))]).contains("parameter `csv_max_mm`"));
        for bad in ["../up", "", "a\"b", "my material", "x<y"] {
            let e = err(milk(), &[("name", string(bad))]);
            assert!(e.contains("parameter `name`"), "{bad:?}: {e}");
        }
        let e = run(&ExportMaterial, &[], vec![]).unwrap_err().message;
        assert!(e.contains("input `profile`") && e.contains("not connected"), "{e}");
    }
}
