//! `save_capture`: an image with its geometry and light as a capture folder that
//! `load_capture` reads back.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    DistanceUnit, Files, ImageValue, LightSet, Node, NodeError, OutputFile, ParamSpec, Params, PortSpec, Record,
    RunContext, Scalar, Surface, Value, ValueType,
};
use serde::Deserialize;
use serde_json::{json, Map, Value as Json};

use crate::imageio;

pub struct SaveCapture;

#[derive(Deserialize)]
struct P {
    name: String,
}

impl P {
    fn check(&self) -> Result<String, NodeError> {
        super::output_name("name", &self.name)
    }
}

/// The files of a saved capture, inside its folder `name`.
const CAPTURE_FILES: [&str; 5] = ["image.exr", "matte.png", "depth.exr", "normal.exr", "case.json"];

/// The paper's standard index of refraction (Section 3.1), for captures saved without one.
const DEFAULT_ETA: f64 = 1.3;

/// case.json: `info`'s fields, then the fields load_capture reads, which win over `info`.
/// What the user should know about the choices made is added to `warnings`.
fn case_json(
    width: usize,
    height: usize,
    surface: &Surface,
    lights: &LightSet,
    eta: Option<f64>,
    info: Option<&Record>,
    warnings: &mut Vec<String>,
) -> Result<Json, NodeError> {
    let mut case: Map<String, Json> = match info.map(|r| &r.0) {
        None => Map::new(),
        Some(Json::Object(m)) => m.clone(),
        Some(other) => {
            return Err(NodeError::input(
                "info",
                format!("must be a JSON object of extra case.json fields, found {other}"),
            ))
        }
    };
    let eta = match (eta, case.get("eta").and_then(Json::as_f64)) {
        (Some(e), _) => e,
        (None, Some(e)) => e,
        (None, None) => {
            warnings.push(format!(
                "case.json gets eta = {DEFAULT_ETA}, the paper's standard: neither the input `eta` nor an \
                 `eta` field of the input `info` gives the material's index of refraction. Connect `eta` \
                 if the material's is known."
            ));
            DEFAULT_ETA
        }
    };
    if !(eta.is_finite() && eta > 0.0) {
        return Err(NodeError::input("eta", format!("must be a positive index of refraction, found {eta}")));
    }
    let light = match lights.lights.as_slice() {
        [one] => one,
        other => {
            return Err(NodeError::input(
                "lights",
                format!("a capture holds exactly one directional light, found {}", other.len()),
            ))
        }
    };
    let e = light.intensity;
    let irradiance = if e[0] == e[1] && e[1] == e[2] { json!(e[0]) } else { json!(e) };
    let fields = [
        ("light_direction_towards_light", json!(light.direction)),
        ("light_irradiance", irradiance),
        ("mm_per_pixel", json!(surface.pixel_size)),
        ("eta", json!(eta)),
        ("camera", json!("orthographic, looking down -z; image row 0 is +y (top)")),
        ("resolution", if width == height { json!(width) } else { json!([width, height]) }),
    ];
    for (key, value) in fields {
        if let Some(old) = case.insert(key.to_string(), value.clone()) {
            if old != value {
                warnings.push(format!(
                    "case.json field `{key}` is {value}, from the inputs, not {old} as the input `info` \
                     says; load_capture reads the inputs' value. Remove `{key}` from `info`, or fix the \
                     input it disagrees with."
                ));
            }
        }
    }
    Ok(Json::Object(case))
}

impl Node for SaveCapture {
    fn kind(&self) -> &'static str {
        "save_capture"
    }
    fn doc(&self) -> &'static str {
        "Save an image with its surface and light as a capture folder `{name}/` in the \
         ground-truth layout: image.exr (linear RGB float), matte.png (the surface mask, 255 on \
         the object), depth.exr (front depth, one channel Y), normal.exr (front normals) and \
         case.json (light_direction_towards_light, light_irradiance, mm_per_pixel, eta, plus the \
         fields of `info`, e.g. material or sigma_s_prime_per_mm). load_capture reads it back \
         identically, back surface mirrored. The surface must be in mm and there must be exactly \
         one light; without `eta` (or an eta in `info`) the paper's 1.3 is written."
    }
    fn version(&self) -> u32 {
        // 2: what it replaces or assumes is a warning of the result.
        bssrdf_api::compose_version(2, &[crate::imageio::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![
            PortSpec::input("image", ValueType::Image, "linear RGB radiance"),
            PortSpec::input("surface", ValueType::Surface, "the object's front surface, in mm"),
            PortSpec::input("lights", ValueType::LightSet, "one directional light"),
            PortSpec::optional("eta", ValueType::Scalar, "relative index of refraction"),
            PortSpec::optional("info", ValueType::Record, "extra case.json fields (a JSON object)"),
        ]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("files", ValueType::Files, "the five files of the capture folder")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::string("name", "capture", "folder name, relative to the output folder")]
    }
    fn output_files(&self, params: &Params) -> Vec<String> {
        super::declared_files(params, |p: P| {
            p.check().map(|name| CAPTURE_FILES.map(|f| format!("{name}/{f}")).to_vec())
        })
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let name = ctx.params::<P>()?.check()?;
        let image = &ctx.input::<ImageValue>("image")?.0;
        let surface = ctx.input::<Surface>("surface")?;
        let lights = ctx.input::<LightSet>("lights")?;
        let eta = ctx.optional_input::<Scalar>("eta")?.map(|s| s.0);
        let info = ctx.optional_input::<Record>("info")?;
        if surface.unit != DistanceUnit::Mm {
            return Err(NodeError::input(
                "surface",
                format!(
                    "is in {} units but a capture stores depth and mm_per_pixel in mm; save a controlled-capture surface",
                    surface.unit.as_str()
                ),
            ));
        }
        if (surface.width(), surface.height()) != (image.width, image.height) {
            return Err(NodeError::input(
                "surface",
                format!(
                    "is {}x{} but the image is {}x{}; connect the surface the image was rendered from",
                    surface.width(),
                    surface.height(),
                    image.width,
                    image.height
                ),
            ));
        }
        let mirrored = surface.back_depth.data.iter().zip(&surface.front_depth.data).all(|(b, f)| *b == -*f)
            && surface
                .back_normals
                .data
                .iter()
                .zip(&surface.front_normals.data)
                .all(|(b, f)| *b == [f[0], f[1], -f[2]]);
        let mut warnings = Vec::new();
        if !mirrored {
            warnings.push(
                "the input `surface` has a back that is not its front mirrored through z = 0, but the \
                 capture layout keeps only the front: load_capture will read the mirrored front back, \
                 not this surface. Save the back depth separately if it matters."
                    .to_string(),
            );
        }
        let case = case_json(image.width, image.height, surface, lights, eta, info, &mut warnings)?;
        for warning in warnings {
            ctx.warn(warning);
        }
        let case_bytes = super::json_bytes("case.json", &case)?;
        let file = |f: &str, bytes| OutputFile { name: format!("{name}/{f}"), bytes };
        let [image_file, matte_file, depth_file, normal_file, case_file] = CAPTURE_FILES;
        let files = vec![
            file(image_file, imageio::encode_rgb_exr(image)?),
            file(matte_file, imageio::encode_mask_png(&surface.mask)?),
            file(depth_file, imageio::encode_scalar_exr(&surface.front_depth, "Y")?),
            file(normal_file, imageio::encode_rgb_exr(&surface.front_normals.0)?),
            file(case_file, case_bytes),
        ];
        Ok(Outputs::from([("files".to_string(), Value::from(Files(files)))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::load_capture::read_capture;
    use crate::io::testutil::{disc, groundtruth, run, run_warned, s};
    use bssrdf_api::{Grid, Light, NormalMap};

    fn write(files: &Files, root: &std::path::Path) {
        for f in &files.0 {
            let path = root.join(&f.name);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, &f.bytes).unwrap();
        }
    }

    fn save(inputs: Vec<(&str, Value)>, name: &str) -> Result<Files, NodeError> {
        let out = run(&SaveCapture, &[("name", s(name))], inputs)?;
        let Value::Files(f) = &out["files"] else { panic!() };
        Ok(f.clone())
    }

    #[test]
    fn synthetic_round_trip_is_identical() {
        let (w, h) = (14, 9);
        let mask = disc(w, h);
        let depth = Grid::from_vec(w, h, (0..w * h).map(|i| if mask.data[i] { 0.1 * i as f32 } else { 0.0 }).collect());
        let normals = NormalMap(Grid::from_vec(
            w,
            h,
            (0..w * h).map(|i| if mask.data[i] { [0.28, -0.96, 0.0] } else { [0.0; 3] }).collect(),
        ));
        // serde_json's own parser reads this pixel size back one ulp off; the capture must not.
        let surface = Surface::mirrored(DistanceUnit::Mm, 0.9099928428872227, mask.clone(), depth, normals);
        let image = Grid::from_vec(w, h, (0..w * h).map(|i| [i as f32 * 1e-3, 0.5, 7.25]).collect());
        let lights = LightSet {
            lights: vec![Light {
                direction: [-0.45047324549222567, 0.45047324549222567, 0.7708097756200306],
                intensity: [1.0, 0.5, 2.0],
            }],
        };
        let info = Record(json!({
            "material": "apple",
            "sigma_s_prime_per_mm": [2.29, 2.39, 1.97],
            "sigma_a_per_mm": [0.003, 0.0034, 0.046],
            "eta": 9.0
        }));
        let files = save(
            vec![
                ("image", Value::from(image.clone())),
                ("surface", Value::from(surface.clone())),
                ("lights", Value::from(lights.clone())),
                ("eta", Value::from(Scalar(1.3))),
                ("info", Value::from(info)),
            ],
            "caps/apple",
        )
        .unwrap();
        let names: Vec<&str> = files.0.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "caps/apple/image.exr",
                "caps/apple/matte.png",
                "caps/apple/depth.exr",
                "caps/apple/normal.exr",
                "caps/apple/case.json"
            ]
        );
        let tmp = tempfile::tempdir().unwrap();
        write(&files, tmp.path());
        let dir = tmp.path().join("caps/apple");
        assert_eq!(imageio::exr_channel_names(&dir.join("depth.exr")).unwrap(), ["Y"]);
        let c = read_capture(&dir).unwrap();
        assert_eq!(c.image, image);
        assert_eq!(c.matte, mask);
        assert_eq!(c.surface, surface);
        assert_eq!(c.lights, lights);
        assert_eq!(c.eta, 1.3);
        assert_eq!(c.truth.as_ref().map(|t| t.sigma_a_per_mm), Some([0.003, 0.0034, 0.046]));
        let case: Json = serde_json::from_slice(&std::fs::read(dir.join("case.json")).unwrap()).unwrap();
        assert_eq!(case["material"], "apple");
        assert_eq!(case["sigma_s_prime_per_mm"], json!([2.29, 2.39, 1.97]));
        assert_eq!(case["light_irradiance"], json!([1.0, 0.5, 2.0]));
    }

    #[test]
    fn groundtruth_capture_round_trips() {
        let Some(src) = groundtruth("dipole-potato-sphere-key") else { return };
        let c = read_capture(&src).unwrap();
        let truth = c.truth.as_ref().expect("the shared captures say what they are made of");
        let info = json!({
            "material": truth.material,
            "sigma_s_prime_per_mm": truth.sigma_s_prime_per_mm,
            "sigma_a_per_mm": truth.sigma_a_per_mm,
        });
        let files = save(
            vec![
                ("image", Value::from(c.image.clone())),
                ("surface", Value::from(c.surface.clone())),
                ("lights", Value::from(c.lights.clone())),
                ("eta", Value::from(Scalar(c.eta))),
                ("info", Value::Record(Record(info))),
            ],
            "capture",
        )
        .unwrap();
        let tmp = tempfile::tempdir().unwrap();
        write(&files, tmp.path());
        assert_eq!(read_capture(&tmp.path().join("capture")).unwrap(), c);
    }

    #[test]
    fn bad_inputs_name_the_port() {
        let mask = disc(6, 6);
        let surface = Surface::mirrored(
            DistanceUnit::ObjectWidth,
            0.1,
            mask.clone(),
            Grid::filled(6, 6, 0.0),
            NormalMap(Grid::filled(6, 6, [0.0, 0.0, 1.0])),
        );
        let one = LightSet { lights: vec![Light { direction: [0.0, 0.0, 1.0], intensity: [1.0; 3] }] };
        let inputs = |surface: &Surface, image: (usize, usize), lights: &LightSet| {
            vec![
                ("image", Value::from(Grid::filled(image.0, image.1, [0.0f32; 3]))),
                ("surface", Value::from(surface.clone())),
                ("lights", Value::from(lights.clone())),
            ]
        };
        let err = save(inputs(&surface, (6, 6), &one), "c").unwrap_err().message;
        assert!(err.contains("input `surface`") && err.contains("object_width"), "{err}");
        let mm = Surface { unit: DistanceUnit::Mm, ..surface };
        let err = save(inputs(&mm, (5, 6), &one), "c").unwrap_err().message;
        assert!(err.contains("input `surface`") && err.contains("6x6 but the image is 5x6"), "{err}");
        let err = save(inputs(&mm, (6, 6), &LightSet { lights: vec![] }), "c").unwrap_err().message;
        assert!(err.contains("input `lights`") && err.contains("exactly one"), "{err}");
        let mut with_info = inputs(&mm, (6, 6), &one);
        with_info.push(("info", Value::from(Record(json!([1, 2])))));
        let err = save(with_info, "c").unwrap_err().message;
        assert!(err.contains("input `info`"), "{err}");
        // No eta anywhere: the paper's standard value is written, with a warning.
        let (out, warnings) = run_warned(&SaveCapture, &[("name", s("c"))], inputs(&mm, (6, 6), &one)).unwrap();
        let Value::Files(files) = &out["files"] else { panic!() };
        let case: Json = serde_json::from_slice(&files.0[4].bytes).unwrap();
        assert_eq!(case["eta"], 1.3);
        assert_eq!(case["light_irradiance"], 1.0);
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].contains("eta = 1.3") && warnings[0].contains("input `eta`"), "{warnings:?}");
    }

    #[test]
    fn a_replaced_info_field_and_a_back_that_is_not_mirrored_are_warnings() {
        let mask = disc(6, 6);
        let mut surface = Surface::mirrored(
            DistanceUnit::Mm,
            0.1,
            mask.clone(),
            Grid::filled(6, 6, 1.0),
            NormalMap(Grid::filled(6, 6, [0.0, 0.0, 1.0])),
        );
        let one = LightSet { lights: vec![Light { direction: [0.0, 0.0, 1.0], intensity: [1.0; 3] }] };
        let inputs = |surface: &Surface, info: Json| {
            vec![
                ("image", Value::from(Grid::filled(6, 6, [0.0f32; 3]))),
                ("surface", Value::from(surface.clone())),
                ("lights", Value::from(one.clone())),
                ("eta", Value::from(Scalar(1.4))),
                ("info", Value::from(Record(info))),
            ]
        };
        let (_, none) = run_warned(&SaveCapture, &[], inputs(&surface, json!({"eta": 1.4, "material": "x"}))).unwrap();
        assert!(none.is_empty(), "{none:?}");
        surface.back_depth = Grid::filled(6, 6, 0.0);
        let (_, warnings) = run_warned(&SaveCapture, &[], inputs(&surface, json!({"eta": 1.5}))).unwrap();
        assert_eq!(warnings.len(), 2, "{warnings:?}");
        assert!(warnings[0].contains("input `surface`") && warnings[0].contains("mirrored"), "{warnings:?}");
        assert!(warnings[1].contains("field `eta` is 1.4") && warnings[1].contains("not 1.5"), "{warnings:?}");
    }
}
