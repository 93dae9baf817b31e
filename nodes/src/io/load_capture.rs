//! `load_capture`: a controlled capture folder (image, matte, depth, normals, case.json).

use std::path::{Path, PathBuf};

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    DistanceUnit, Image, Light, LightSet, Mask, Node, NodeError, NormalMap, ParamSpec, Params, PortSpec, Record,
    RunContext, Scalar, Surface, Value, ValueType,
};
use serde::Deserialize;
use serde_json::Value as Json;

use crate::imageio::{self, MatteChannel};

pub struct LoadCapture;

#[derive(Deserialize)]
struct P {
    dir: String,
    max_megapixels: f64,
}

impl P {
    fn check(&self) -> Result<PathBuf, NodeError> {
        super::required_path(
            "dir",
            &self.dir,
            "a capture folder (image.exr, matte.png, depth.exr, normal.exr, case.json)",
        )
    }
}

/// Image files tried in order: the first present is the photograph.
pub(crate) const IMAGE_FILES: [&str; 3] = ["image.exr", "image.hdr", "image.png"];

/// Every file of a capture folder this node may read: only these enter its key, so other
/// files in the folder (notes, raw renders) do not rerun anything.
const CAPTURE_FILES: [&str; 7] =
    ["case.json", IMAGE_FILES[0], IMAGE_FILES[1], IMAGE_FILES[2], "matte.png", "depth.exr", "normal.exr"];

const CASE_FIELDS: &str = "light_direction_towards_light, light_irradiance, mm_per_pixel, eta";

/// Everything a capture folder holds, checked for consistency.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Capture {
    pub image: Image,
    pub matte: Mask,
    pub surface: Surface,
    pub lights: LightSet,
    pub eta: f64,
    pub truth: Option<Truth>,
}

/// The material a capture was made of, when its case.json says (a rendered or path-traced
/// capture): what an estimate can be compared with.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Truth {
    pub material: Option<String>,
    pub sigma_s_prime_per_mm: [f64; 3],
    pub sigma_a_per_mm: [f64; 3],
}

impl Truth {
    /// The `truth` output: `known` false when case.json gives no coefficients.
    pub fn record(truth: Option<&Truth>) -> Record {
        let Some(t) = truth else { return Record(serde_json::json!({ "known": false })) };
        let extinction: Vec<f64> = (0..3).map(|c| t.sigma_s_prime_per_mm[c] + t.sigma_a_per_mm[c]).collect();
        let albedo: Vec<f64> = (0..3).map(|c| t.sigma_s_prime_per_mm[c] / extinction[c]).collect();
        Record(serde_json::json!({
            "known": true,
            "material": t.material,
            "sigma_s_prime_per_mm": t.sigma_s_prime_per_mm,
            "sigma_a_per_mm": t.sigma_a_per_mm,
            "reduced_extinction_per_mm": extinction,
            "reduced_albedo": albedo,
        }))
    }
}

/// The fields of case.json a capture needs.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Case {
    pub direction: [f64; 3],
    pub irradiance: [f64; 3],
    pub mm_per_pixel: f64,
    pub eta: f64,
    pub truth: Option<Truth>,
}

/// The pixel sizes a capture may have, in mm: far outside them the distances of Eq. 3 are
/// a unit mistake, and their squares leave the range the estimator sums in.
const MM_PER_PIXEL_RANGE: std::ops::RangeInclusive<f64> = 1e-4..=100.0;

/// The largest light irradiance accepted: beyond it the radiance the model predicts leaves
/// the estimator's single-precision range.
const MAX_IRRADIANCE: f64 = 1e6;

fn field<'a>(path: &Path, json: &'a Json, name: &str) -> Result<&'a Json, NodeError> {
    json.get(name).filter(|v| !v.is_null()).ok_or_else(|| {
        NodeError::file(path, format!("field `{name}` is missing; a controlled capture needs {CASE_FIELDS}"))
    })
}

fn invalid(path: &Path, name: &str, expected: &str, found: &Json) -> NodeError {
    NodeError::file(path, format!("field `{name}` must be {expected}, found {found}"))
}

fn positive(path: &Path, json: &Json, name: &str) -> Result<f64, NodeError> {
    let v = field(path, json, name)?;
    v.as_f64().filter(|x| x.is_finite() && *x > 0.0).ok_or_else(|| invalid(path, name, "a positive number", v))
}

fn numbers<const N: usize>(v: &Json) -> Option<[f64; N]> {
    let items = v.as_array().filter(|a| a.len() == N)?;
    let mut out = [0.0; N];
    for (o, item) in out.iter_mut().zip(items) {
        *o = item.as_f64().filter(|x| x.is_finite())?;
    }
    Some(out)
}

/// The true coefficients, if case.json gives them: both `sigma_s_prime_per_mm` (positive) and
/// `sigma_a_per_mm` (non-negative), three numbers each, or neither.
fn parse_truth(path: &Path, json: &Json) -> Result<Option<Truth>, NodeError> {
    let present = |name: &str| json.get(name).is_some_and(|v| !v.is_null());
    let (scattering, absorption) = ("sigma_s_prime_per_mm", "sigma_a_per_mm");
    match (present(scattering), present(absorption)) {
        (false, false) => return Ok(None),
        (true, true) => {}
        _ => {
            return Err(NodeError::file(
                path,
                format!(
                    "gives only one of `{scattering}` and `{absorption}`: give both (the true material) or neither"
                ),
            ))
        }
    }
    let read = |name: &str, ok: fn(f64) -> bool, expected: &str| {
        let v = &json[name];
        numbers::<3>(v).filter(|x| x.iter().all(|&x| ok(x))).ok_or_else(|| invalid(path, name, expected, v))
    };
    Ok(Some(Truth {
        material: json.get("material").and_then(Json::as_str).map(str::to_string),
        sigma_s_prime_per_mm: read(scattering, |x| x > 0.0, "three positive numbers [r, g, b] per mm")?,
        sigma_a_per_mm: read(absorption, |x| x >= 0.0, "three non-negative numbers [r, g, b] per mm")?,
    }))
}

/// Parse case.json text; `path` is only for messages.
pub(crate) fn parse_case(path: &Path, text: &str) -> Result<Case, NodeError> {
    let json = serde_json::from_str::<serde_json::Value>(text)
        .map_err(|e| NodeError::file(path, format!("not valid JSON: {e}")))?;
    if !json.is_object() {
        return Err(NodeError::file(path, format!("expected a JSON object with {CASE_FIELDS}")));
    }
    let name = "light_direction_towards_light";
    let v = field(path, &json, name)?;
    let d = numbers::<3>(v).ok_or_else(|| invalid(path, name, "three numbers [x, y, z]", v))?;
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if len.is_nan() || len <= 1e-12 {
        return Err(invalid(path, name, "a non-zero vector from the object towards the light", v));
    }
    let name = "light_irradiance";
    let v = field(path, &json, name)?;
    let irradiance = match v.as_f64() {
        Some(x) => Some([x; 3]),
        None => numbers::<3>(v),
    }
    .filter(|e| e.iter().all(|x| x.is_finite() && (0.0..=MAX_IRRADIANCE).contains(x)) && e.iter().any(|x| *x > 0.0))
    .ok_or_else(|| {
        invalid(
            path,
            name,
            &format!("a positive number or [r, g, b] of non-negative numbers, at most {MAX_IRRADIANCE:.0e}"),
            v,
        )
    })?;
    let mm_per_pixel = positive(path, &json, "mm_per_pixel")?;
    if !(MM_PER_PIXEL_RANGE.contains(&mm_per_pixel)) {
        return Err(invalid(
            path,
            "mm_per_pixel",
            &format!(
                "the size of a pixel on the object in mm, between {} (a tenth of a micrometre) and {} (ten \
                 centimetres)",
                MM_PER_PIXEL_RANGE.start(),
                MM_PER_PIXEL_RANGE.end()
            ),
            &json["mm_per_pixel"],
        ));
    }
    let eta = positive(path, &json, "eta")?;
    if let Some(problem) = crate::optics::eta_problem(eta) {
        return Err(NodeError::file(path, format!("field `eta`: {problem}")));
    }
    Ok(Case {
        // A unit vector is kept as written, so a saved capture reads back bit-identically.
        direction: if (len - 1.0).abs() < 1e-12 { d } else { d.map(|x| x / len) },
        irradiance,
        mm_per_pixel,
        eta,
        truth: parse_truth(path, &json)?,
    })
}

/// Read and check a capture folder.
#[cfg(test)]
pub(crate) fn read_capture(dir: &Path) -> Result<Capture, NodeError> {
    read_capture_warned(dir, imageio::Budget::default()).map(|(capture, _)| capture)
}

/// Read and check a capture folder; with the warnings about what was read.
pub(crate) fn read_capture_warned(dir: &Path, budget: imageio::Budget) -> Result<(Capture, Vec<String>), NodeError> {
    if !dir.is_dir() {
        return Err(NodeError::file(dir, "is not a capture folder (no such directory)"));
    }
    let case_path = dir.join("case.json");
    if !case_path.is_file() {
        return Err(NodeError::new(format!(
            "capture dir {} has no case.json; a controlled capture needs {CASE_FIELDS}",
            dir.display()
        )));
    }
    imageio::check_regular_file(&case_path)?;
    let text =
        std::fs::read_to_string(&case_path).map_err(|e| NodeError::file(&case_path, format!("cannot read: {e}")))?;
    let case = parse_case(&case_path, &text)?;

    let image_path = IMAGE_FILES.iter().map(|f| dir.join(f)).find(|p| p.is_file()).ok_or_else(|| {
        NodeError::new(format!(
            "capture dir {} has no image: expected one of {}",
            dir.display(),
            IMAGE_FILES.join(", ")
        ))
    })?;
    let (image, negative) = imageio::read_radiance(&image_path, budget)?;
    let warnings: Vec<String> = imageio::eight_bit_warning(&image_path, "parameter `dir`: the capture's image")
        .into_iter()
        .chain(negative)
        .collect();
    let size = (image.width, image.height);
    let reference = format!("the image {}", image_path.display());

    let matte_path = dir.join("matte.png");
    require(&matte_path, "the object matte (white on black)")?;
    let matte = super::read_checked_matte(&matte_path, MatteChannel::Auto, 0.5, Some((&reference, size)), budget)?;

    let depth_path = dir.join("depth.exr");
    require(&depth_path, "the front depth in mm (one channel)")?;
    let depth = imageio::read_single_channel_exr_within(&depth_path, budget)?;
    super::check_size(&depth_path, "depth map", (depth.width, depth.height), &reference, size)?;

    let normal_path = dir.join("normal.exr");
    require(&normal_path, "the unit normals (R, G, B = x, y, z)")?;
    let normals = imageio::read_rgb_within(&normal_path, budget)?;
    super::check_size(&normal_path, "normal map", (normals.width, normals.height), &reference, size)?;
    check_normals_on_matte(&normal_path, &normals, &matte)?;

    let surface = Surface::mirrored(DistanceUnit::Mm, case.mm_per_pixel, matte.clone(), depth, NormalMap(normals));
    let lights = LightSet { lights: vec![Light { direction: case.direction, intensity: case.irradiance }] };
    Ok((Capture { image, matte, surface, lights, eta: case.eta, truth: case.truth }, warnings))
}

fn require(path: &Path, what: &str) -> Result<(), NodeError> {
    if path.is_file() {
        Ok(())
    } else {
        Err(NodeError::file(path, format!("missing; a capture folder needs it: {what}")))
    }
}

/// A matte pixel without a normal means matte and normal map disagree; the irradiance and
/// area terms of Eq. 3 would silently vanish there.
fn check_normals_on_matte(path: &Path, normals: &Image, matte: &Mask) -> Result<(), NodeError> {
    let bad: Vec<usize> = (0..matte.len())
        .filter(|&i| {
            matte.data[i] && {
                let n = normals.data[i];
                (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() < 0.5
            }
        })
        .collect();
    match bad.first() {
        None => Ok(()),
        Some(&i) => Err(NodeError::file(
            path,
            format!(
                "{} pixels of the matte have no unit normal (the first at (row {}, col {})); \
                 the normal map and matte.png must describe the same object",
                bad.len(),
                i / matte.width,
                i % matte.width
            ),
        )),
    }
}

impl Node for LoadCapture {
    fn kind(&self) -> &'static str {
        "load_capture"
    }
    fn doc(&self) -> &'static str {
        "Load a controlled capture folder in the ground-truth layout: image.exr (else image.hdr, \
         else image.png), matte.png, depth.exr (one channel, z in mm), normal.exr and case.json \
         (light_direction_towards_light, light_irradiance as a number or [r, g, b], mm_per_pixel, \
         eta). The surface is in mm with the back mirrored through z = 0 (the paper's \
         assumption); the single directional light is normalised. All files must have the \
         image's size, the matte must be neither empty nor everything, and every matte pixel \
         needs a normal. An 8-bit image.png is decoded from sRGB, with a warning. When case.json also \
         gives the material (sigma_s_prime_per_mm and sigma_a_per_mm, as rendered and path-traced \
         captures do), the `truth` output carries it, for comparison with the estimate."
    }
    fn version(&self) -> u32 {
        // 2: an 8-bit image is a warning of the result. 3: negative radiance is read as 0
        // with a warning; case.json's pixel size, irradiance and eta are held to physical ranges.
        // 4: the `truth` output.
        bssrdf_api::compose_version(4, &[crate::imageio::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::output("image", ValueType::Image, "linear RGB radiance"),
            PortSpec::output("matte", ValueType::Mask, "the object's pixels O"),
            PortSpec::output("surface", ValueType::Surface, "front depth and normals in mm, back mirrored"),
            PortSpec::output("lights", ValueType::LightSet, "the one directional light"),
            PortSpec::output("eta", ValueType::Scalar, "relative index of refraction"),
            PortSpec::output(
                "truth",
                ValueType::Record,
                "the material the capture was made of, when case.json gives sigma_s_prime_per_mm and \
                 sigma_a_per_mm (known: true, with those, reduced_albedo and reduced_extinction_per_mm), else \
                 known: false",
            ),
        ]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::folder("dir", &CAPTURE_FILES, "the capture folder"), imageio::Budget::param()]
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        let p = super::decode::<P>(params)?;
        imageio::Budget::megapixels(p.max_megapixels)?;
        p.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p = ctx.params::<P>()?;
        let dir = p.check()?;
        let (c, warnings) = read_capture_warned(&dir, imageio::Budget::megapixels(p.max_megapixels)?)?;
        for warning in warnings {
            ctx.warn(warning);
        }
        Ok(Outputs::from([
            ("image".to_string(), Value::from(c.image)),
            ("matte".to_string(), Value::from(c.matte)),
            ("surface".to_string(), Value::from(c.surface)),
            ("lights".to_string(), Value::from(c.lights)),
            ("eta".to_string(), Value::from(Scalar(c.eta))),
            ("truth".to_string(), Value::Record(Truth::record(c.truth.as_ref()))),
        ]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::testutil::{disc, groundtruth, run, s};
    use bssrdf_api::Grid;

    /// A small synthetic capture of a flat-ish disc, written file by file.
    fn write_capture(dir: &Path, w: usize, h: usize) {
        let m = disc(w, h);
        let image = Grid::from_vec(
            w,
            h,
            (0..w * h).map(|i| [i as f32 * 0.01, 0.5, if m.data[i] { 1.0 } else { 0.0 }]).collect(),
        );
        let depth = Grid::from_vec(w, h, m.data.iter().map(|&b| if b { 1.0 } else { 0.0 }).collect());
        let normals =
            Grid::from_vec(w, h, m.data.iter().map(|&b| if b { [0.0, 0.6, 0.8] } else { [0.0; 3] }).collect());
        std::fs::write(dir.join("image.exr"), imageio::encode_rgb_exr(&image).unwrap()).unwrap();
        std::fs::write(dir.join("matte.png"), imageio::encode_mask_png(&m).unwrap()).unwrap();
        std::fs::write(dir.join("depth.exr"), imageio::encode_scalar_exr(&depth, "Y").unwrap()).unwrap();
        std::fs::write(dir.join("normal.exr"), imageio::encode_rgb_exr(&normals).unwrap()).unwrap();
        std::fs::write(
            dir.join("case.json"),
            r#"{"light_direction_towards_light": [0, 0, 2], "light_irradiance": [1, 2, 3], "mm_per_pixel": 0.5, "eta": 1.3}"#,
        )
        .unwrap();
    }

    fn load(dir: &Path) -> Result<Outputs, NodeError> {
        run(&LoadCapture, &[("dir", s(dir.to_str().unwrap()))], vec![])
    }

    #[test]
    fn synthetic_capture_loads() {
        let tmp = tempfile::tempdir().unwrap();
        write_capture(tmp.path(), 12, 10);
        let out = load(tmp.path()).unwrap();
        let Value::Surface(surface) = &out["surface"] else { panic!() };
        assert_eq!(surface.unit, DistanceUnit::Mm);
        assert_eq!(surface.pixel_size, 0.5);
        assert_eq!(surface.mask, disc(12, 10));
        assert_eq!(surface.back_normals.data[5 * 12 + 6], [0.0, 0.6, -0.8]);
        let Value::LightSet(lights) = &out["lights"] else { panic!() };
        assert_eq!(lights.lights, vec![Light { direction: [0.0, 0.0, 1.0], intensity: [1.0, 2.0, 3.0] }]);
        assert_eq!(out["eta"], Value::Scalar(Scalar(1.3)));
        assert_eq!(out["matte"], Value::from(disc(12, 10)));
    }

    #[test]
    fn an_8_bit_image_png_is_a_warning_and_an_exr_is_not() {
        let tmp = tempfile::tempdir().unwrap();
        write_capture(tmp.path(), 12, 10);
        let (_, none) =
            crate::io::testutil::run_warned(&LoadCapture, &[("dir", s(tmp.path().to_str().unwrap()))], vec![]).unwrap();
        assert!(none.is_empty(), "{none:?}");
        std::fs::remove_file(tmp.path().join("image.exr")).unwrap();
        std::fs::write(tmp.path().join("image.png"), imageio::encode_png_rgb8(12, 10, &[128; 360]).unwrap()).unwrap();
        let (_, warnings) =
            crate::io::testutil::run_warned(&LoadCapture, &[("dir", s(tmp.path().to_str().unwrap()))], vec![]).unwrap();
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].starts_with("parameter `dir`: the capture's image ") && warnings[0].contains("image.png"));
        assert!(warnings[0].contains("8-bit PNG"), "{warnings:?}");
    }

    #[test]
    fn missing_case_json_says_what_it_needs() {
        let tmp = tempfile::tempdir().unwrap();
        write_capture(tmp.path(), 8, 8);
        std::fs::remove_file(tmp.path().join("case.json")).unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("has no case.json") && err.contains("mm_per_pixel") && err.contains("eta"), "{err}");
    }

    #[test]
    fn values_outside_physical_ranges_are_errors_at_case_json() {
        let p = Path::new("x/case.json");
        for (irradiance, mm, eta, says) in [
            ("1", "1e300", "1.3", "`mm_per_pixel` must be the size of a pixel"),
            ("1", "1e-9", "1.3", "`mm_per_pixel` must be the size of a pixel"),
            (
                "1e300",
                "0.1",
                "1.3",
                "`light_irradiance` must be a positive number or [r, g, b] of non-negative numbers, at most 1e6",
            ),
            ("1", "0.1", "0.5", "field `eta`: the relative index of refraction must be in [1, 3]"),
        ] {
            let text = format!(
                r#"{{"light_direction_towards_light":[0,0,1],"light_irradiance":{irradiance},"mm_per_pixel":{mm},"eta":{eta}}}"#
            );
            let err = parse_case(p, &text).unwrap_err().message;
            assert!(err.contains("case.json") && err.contains(says), "{text}: {err}");
        }
    }

    #[test]
    fn missing_and_invalid_fields_name_the_field() {
        let p = Path::new("x/case.json");
        let err = parse_case(p, r#"{"light_direction_towards_light":[0,0,1],"light_irradiance":1,"eta":1.3}"#)
            .unwrap_err()
            .message;
        assert!(err.contains("case.json") && err.contains("`mm_per_pixel` is missing"), "{err}");
        let err =
            parse_case(p, r#"{"light_direction_towards_light":[0,0],"light_irradiance":1,"mm_per_pixel":1,"eta":1}"#)
                .unwrap_err()
                .message;
        assert!(err.contains("`light_direction_towards_light` must be three numbers"), "{err}");
        let err = parse_case(
            p,
            r#"{"light_direction_towards_light":[0,0,1],"light_irradiance":"a","mm_per_pixel":1,"eta":1}"#,
        )
        .unwrap_err()
        .message;
        assert!(err.contains("`light_irradiance`"), "{err}");
        let err = parse_case(
            p,
            r#"{"light_direction_towards_light":[0,0,1],"light_irradiance":1,"mm_per_pixel":-1,"eta":1}"#,
        )
        .unwrap_err()
        .message;
        assert!(err.contains("`mm_per_pixel` must be a positive number, found -1"), "{err}");
        let err = parse_case(p, "{not json").unwrap_err().message;
        assert!(err.contains("case.json") && err.contains("not valid JSON"), "{err}");
        let ok =
            parse_case(p, r#"{"light_direction_towards_light":[3,0,4],"light_irradiance":2,"mm_per_pixel":1,"eta":1}"#)
                .unwrap();
        assert_eq!(ok.direction, [0.6, 0.0, 0.8]);
        assert_eq!(ok.irradiance, [2.0; 3]);
    }

    #[test]
    fn size_mismatches_name_both_files() {
        let tmp = tempfile::tempdir().unwrap();
        write_capture(tmp.path(), 8, 8);
        std::fs::write(
            tmp.path().join("depth.exr"),
            imageio::encode_scalar_exr(&Grid::filled(8, 6, 0.0), "Y").unwrap(),
        )
        .unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("depth.exr is 8x6 but the image") && err.contains("image.exr is 8x8"), "{err}");

        write_capture(tmp.path(), 8, 8);
        std::fs::write(tmp.path().join("matte.png"), imageio::encode_mask_png(&disc(4, 4)).unwrap()).unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("matte") && err.contains("matte.png is 4x4 but the image"), "{err}");

        write_capture(tmp.path(), 8, 8);
        std::fs::write(tmp.path().join("normal.exr"), imageio::encode_rgb_exr(&Grid::filled(9, 8, [0.0; 3])).unwrap())
            .unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("normal.exr is 9x8"), "{err}");
    }

    #[test]
    fn empty_matte_nan_pixels_and_missing_files() {
        let tmp = tempfile::tempdir().unwrap();
        write_capture(tmp.path(), 8, 8);
        std::fs::write(tmp.path().join("matte.png"), imageio::encode_mask_png(&Grid::filled(8, 8, false)).unwrap())
            .unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("matte.png") && err.contains("empty"), "{err}");

        write_capture(tmp.path(), 8, 8);
        let mut img = Grid::filled(8, 8, [1.0f32; 3]);
        img.data[9] = [f32::NAN; 3];
        std::fs::write(tmp.path().join("image.exr"), imageio::encode_rgb_exr(&img).unwrap()).unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("image.exr") && err.contains("(row 1, col 1)"), "{err}");

        write_capture(tmp.path(), 8, 8);
        std::fs::write(tmp.path().join("normal.exr"), imageio::encode_rgb_exr(&Grid::filled(8, 8, [0.0; 3])).unwrap())
            .unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("normal.exr") && err.contains("no unit normal"), "{err}");

        write_capture(tmp.path(), 8, 8);
        std::fs::remove_file(tmp.path().join("depth.exr")).unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("depth.exr") && err.contains("missing"), "{err}");

        std::fs::remove_file(tmp.path().join("image.exr")).unwrap();
        let err = load(tmp.path()).unwrap_err().message;
        assert!(err.contains("has no image") && err.contains("image.hdr"), "{err}");

        let err = load(&tmp.path().join("nope")).unwrap_err().message;
        assert!(err.contains("nope") && err.contains("no such directory"), "{err}");
    }

    #[test]
    fn every_groundtruth_capture_loads() {
        let Some(apple) = groundtruth("apple-sphere-key") else { return };
        let root = apple.parent().unwrap();
        for entry in std::fs::read_dir(root).unwrap() {
            let dir = entry.unwrap().path();
            if !dir.is_dir() {
                continue;
            }
            let c = read_capture(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
            assert_eq!((c.image.width, c.image.height), (200, 200));
            assert_eq!(c.surface.pixel_size, 0.14);
            let l = c.lights.lights[0].direction;
            assert!(((l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt() - 1.0).abs() < 1e-12);
            let expected_eta = if dir.file_name().unwrap().to_str().unwrap().starts_with("dipole") { 1.3 } else { 1.0 };
            assert_eq!(c.eta, expected_eta);
            // Every shared capture says what it was made of.
            let truth = c.truth.unwrap_or_else(|| panic!("{}: no truth", dir.display()));
            assert!(truth.sigma_s_prime_per_mm.iter().all(|&s| s > 0.0), "{truth:?}");
        }
    }

    #[test]
    fn the_true_material_is_an_output_when_case_json_gives_it() {
        let p = Path::new("x/case.json");
        let base =
            r#""light_direction_towards_light": [0, 0, 1], "light_irradiance": 1, "mm_per_pixel": 0.1, "eta": 1.3"#;
        assert_eq!(parse_case(p, &format!("{{{base}}}")).unwrap().truth, None);
        assert_eq!(Truth::record(None).0, serde_json::json!({ "known": false }));
        let with = format!(
            r#"{{{base}, "material": "marble", "sigma_s_prime_per_mm": [2.0, 3.0, 4.0], "sigma_a_per_mm": [0.0, 1.0, 4.0]}}"#
        );
        let truth = parse_case(p, &with).unwrap().truth.unwrap();
        let record = Truth::record(Some(&truth)).0;
        assert_eq!(record["known"], true);
        assert_eq!(record["material"], "marble");
        assert_eq!(record["reduced_extinction_per_mm"], serde_json::json!([2.0, 4.0, 8.0]));
        assert_eq!(record["reduced_albedo"], serde_json::json!([1.0, 0.75, 0.5]));
        for (text, says) in [
            (format!(r#"{{{base}, "sigma_a_per_mm": [0, 0, 0]}}"#), "give both"),
            (format!(r#"{{{base}, "sigma_s_prime_per_mm": [1, 0, 1], "sigma_a_per_mm": [0, 0, 0]}}"#), "positive"),
            (format!(r#"{{{base}, "sigma_s_prime_per_mm": [1, 1, 1], "sigma_a_per_mm": [0, -1, 0]}}"#), "non-negative"),
            (format!(r#"{{{base}, "sigma_s_prime_per_mm": [1, 1], "sigma_a_per_mm": [0, 0, 0]}}"#), "three"),
        ] {
            let err = parse_case(p, &text).unwrap_err().message;
            assert!(err.contains("case.json") && err.contains(says), "{text}: {err}");
        }
    }
}
