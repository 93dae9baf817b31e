//! Every value type as a file that any program can read and write: the `command` kind's
//! exchange formats. Grids are EXR (32-bit float) or PNG, everything else JSON; the table is
//! in `docs/command.md`, whose examples these functions follow.
//!
//! | type | file | contents |
//! | --- | --- | --- |
//! | `image` | `NAME.exr` | channels R, G, B: linear radiance |
//! | `scalar_map` | `NAME.exr` | channel Y |
//! | `mask` | `NAME.png` | 8-bit gray, 255 on the object, 0 off (read: above 127) |
//! | `normal_map` | `NAME.exr` | channels R, G, B: x (right), y (up), z (towards the camera) |
//! | `surface` | `NAME.exr` | channels `mask` (1 on the object), `front.Z`, `front.N.X/Y/Z`, `back.Z`, `back.N.X/Y/Z`; attributes `pixel_size` (a number) and `distance_unit` (`mm` or `object_width`). On reading, the normals may be left out (they follow from the depth) and so may the whole back (the front mirrored through z = 0) |
//! | `irradiance` | `NAME.exr` | channels `front.R/G/B`, `back.R/G/B`, `exit_transmittance`; attribute `eta` |
//! | `light_set` | `NAME.json` | `{"lights": [{"direction": [x, y, z], "intensity": [r, g, b]}]}` |
//! | `profile` | `NAME.json` | the profile.json of `save_profile`, with each smooth curve's own knots in `r` and `rd` and its `slopes` |
//! | `linear_system` | `NAME.json` | the system's fields: `basis`, `unit`, `receivers`, `width`, `height`, `channels` [{`a`: {rows, cols, data}, `b`, `projection`}] |
//! | `scalar` | `NAME.json` | a number |
//! | `record` | `NAME.json` | any JSON value |
//! | `files` | `NAME/` | a folder: every file in it, by its path inside the folder |

use std::path::{Path, PathBuf};

use bssrdf_api::{
    DistanceUnit, Files, Grid, Irradiance, LightSet, LinearSystem, NodeError, NormalMap, OutputFile, Profile, Record,
    Scalar, Surface, Value, ValueType,
};
use exr::meta::attribute::AttributeValue;

use crate::imageio::{self, Budget, ExrChannels};

/// The version of the exchange formats: composed into the `command` kind's version.
pub const VERSION: u32 = 1;

/// The file (or folder) name of a value of type `ty` for port `port`.
pub fn file_name(ty: ValueType, port: &str) -> String {
    let extension = match ty {
        ValueType::Image | ValueType::ScalarMap | ValueType::NormalMap | ValueType::Surface | ValueType::Irradiance => {
            ".exr"
        }
        ValueType::Mask => ".png",
        ValueType::Files => "",
        ValueType::LightSet | ValueType::System | ValueType::Profile | ValueType::Scalar | ValueType::Record => ".json",
    };
    format!("{port}{extension}")
}

fn io_error(path: &Path, e: impl std::fmt::Display) -> NodeError {
    NodeError::file(path, format!("cannot write: {e}"))
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), NodeError> {
    std::fs::write(path, bytes).map_err(|e| io_error(path, e))
}

fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<(), NodeError> {
    let text = serde_json::to_string(value).map_err(|e| io_error(path, e))?;
    write_bytes(path, text.as_bytes())
}

fn channel<T: Copy>(grid: &Grid<T>, f: impl Fn(T) -> f32) -> Vec<f32> {
    grid.data.iter().map(|&v| f(v)).collect()
}

/// Write `value` to `path` (as [`file_name`] names it) in its exchange format.
pub fn write_value(value: &Value, path: &Path) -> Result<(), NodeError> {
    let exr = |w: usize, h: usize, channels: Vec<(&str, Vec<f32>)>, attributes: Vec<(&str, AttributeValue)>| {
        imageio::encode_exr_with(w, h, channels, attributes).and_then(|bytes| write_bytes(path, &bytes))
    };
    match value {
        Value::Image(image) => write_bytes(path, &imageio::encode_rgb_exr(image)?),
        Value::ScalarMap(map) => write_bytes(path, &imageio::encode_scalar_exr(map, "Y")?),
        Value::Mask(mask) => write_bytes(path, &imageio::encode_mask_png(mask)?),
        Value::NormalMap(normals) => write_bytes(path, &imageio::encode_rgb_exr(&normals.0)?),
        Value::Surface(s) => {
            let n = |g: &NormalMap, c: usize| channel(&g.0, |v| v[c]);
            exr(
                s.width(),
                s.height(),
                vec![
                    ("mask", channel(&s.mask, |m| if m { 1.0 } else { 0.0 })),
                    ("front.Z", s.front_depth.data.clone()),
                    ("front.N.X", n(&s.front_normals, 0)),
                    ("front.N.Y", n(&s.front_normals, 1)),
                    ("front.N.Z", n(&s.front_normals, 2)),
                    ("back.Z", s.back_depth.data.clone()),
                    ("back.N.X", n(&s.back_normals, 0)),
                    ("back.N.Y", n(&s.back_normals, 1)),
                    ("back.N.Z", n(&s.back_normals, 2)),
                ],
                vec![
                    ("pixel_size", AttributeValue::F64(s.pixel_size)),
                    ("distance_unit", AttributeValue::Text(s.unit.as_str().into())),
                ],
            )
        }
        Value::Irradiance(irr) => {
            let (w, h) = (irr.front.width, irr.front.height);
            let rgb = |g: &Grid<[f32; 3]>, c: usize| channel(g, |v| v[c]);
            exr(
                w,
                h,
                vec![
                    ("front.R", rgb(&irr.front, 0)),
                    ("front.G", rgb(&irr.front, 1)),
                    ("front.B", rgb(&irr.front, 2)),
                    ("back.R", rgb(&irr.back, 0)),
                    ("back.G", rgb(&irr.back, 1)),
                    ("back.B", rgb(&irr.back, 2)),
                    ("exit_transmittance", irr.exit_transmittance.data.clone()),
                ],
                vec![("eta", AttributeValue::F64(irr.eta))],
            )
        }
        Value::LightSet(lights) => write_json(path, lights),
        Value::System(system) => write_json(path, system),
        Value::Profile(profile) => write_json(path, &profile_document(profile)),
        Value::Scalar(Scalar(x)) => write_json(path, x),
        Value::Record(Record(json)) => write_json(path, json),
        Value::Files(Files(files)) => {
            for file in files {
                let target = path.join(&file.name);
                if let Some(parent) = target.parent() {
                    std::fs::create_dir_all(parent).map_err(|e| io_error(parent, e))?;
                }
                write_bytes(&target, &file.bytes)?;
            }
            std::fs::create_dir_all(path).map_err(|e| io_error(path, e))
        }
    }
}

/// The profile.json document, with each smooth curve written through its own knots and
/// slopes, so that reading it back restores the same curve.
pub fn profile_document(profile: &Profile) -> serde_json::Value {
    let samples: Vec<(Vec<f64>, Vec<f64>)> = (0..profile.channels.len())
        .map(|c| match &profile.channels[c].smooth {
            Some(curve) => (curve.knots.clone(), curve.values.clone()),
            None => crate::io::save_profile::sample_channel(profile, c, 256),
        })
        .collect();
    let mut doc = crate::io::save_profile::profile_json(profile, &samples);
    for (c, channel) in profile.channels.iter().enumerate() {
        if let Some(curve) = &channel.smooth {
            doc["channels"][c]["slopes"] = serde_json::json!(curve.slopes);
        }
    }
    doc
}

/// A profile from the document [`profile_document`] writes (or `save_profile`'s); `source`
/// names where it came from in errors.
pub fn profile_from_json(source: &Path, text: &str) -> Result<Profile, NodeError> {
    crate::io::load_profile::parse_profile(source, text)
}

fn read_text(path: &Path) -> Result<String, NodeError> {
    imageio::check_regular_file(path)?;
    std::fs::read_to_string(path).map_err(|e| NodeError::file(path, format!("cannot read: {e}")))
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<T, NodeError> {
    let text = read_text(path)?;
    serde_json::from_str(&text).map_err(|e| NodeError::file(path, format!("is not {what}: {e}")))
}

/// The channels `names` of an EXR file, each required.
fn take(exr: &mut ExrChannels, path: &Path, names: &[&str]) -> Result<Vec<Vec<f32>>, NodeError> {
    names
        .iter()
        .map(|name| {
            exr.channels.remove(*name).ok_or_else(|| {
                let found: Vec<&str> = exr.channels.keys().map(String::as_str).collect();
                NodeError::file(path, format!("has no channel `{name}` (found: {})", found.join(", ")))
            })
        })
        .collect()
}

fn zip3(c: Vec<Vec<f32>>) -> Vec<[f32; 3]> {
    (0..c[0].len()).map(|i| [c[0][i], c[1][i], c[2][i]]).collect()
}

/// Read a value of type `ty` from `path` in its exchange format, checking what the engine's
/// nodes rely on (sizes agree, numbers are finite on the object).
pub fn read_value(ty: ValueType, path: &Path) -> Result<Value, NodeError> {
    let budget = Budget::default();
    let exr = || imageio::read_exr_channels_within(path, budget);
    Ok(match ty {
        ValueType::Image => Value::from(imageio::read_rgb_within(path, budget)?),
        ValueType::ScalarMap => Value::from(imageio::read_single_channel_exr_within(path, budget)?),
        ValueType::Mask => Value::from(imageio::read_mask_within(path, imageio::MatteChannel::Auto, 0.5, budget)?),
        ValueType::NormalMap => {
            let mut e = exr()?;
            let (w, h) = (e.width, e.height);
            let c = take(&mut e, path, &["R", "G", "B"])?;
            let data = zip3(c);
            imageio::check_finite(path, w, data.iter().map(|n| n.iter().all(|c| c.is_finite())))?;
            Value::NormalMap(NormalMap(Grid::from_vec(w, h, data)))
        }
        ValueType::Surface => Value::Surface(read_surface(path, exr()?)?),
        ValueType::Irradiance => {
            let mut e = exr()?;
            let (w, h) = (e.width, e.height);
            let eta = e
                .number("eta")
                .ok_or_else(|| NodeError::file(path, "has no number attribute `eta` (the index of refraction)"))?;
            let front = zip3(take(&mut e, path, &["front.R", "front.G", "front.B"])?);
            let back = zip3(take(&mut e, path, &["back.R", "back.G", "back.B"])?);
            let exit = take(&mut e, path, &["exit_transmittance"])?.remove(0);
            Value::Irradiance(Irradiance {
                eta,
                front: Grid::from_vec(w, h, front),
                back: Grid::from_vec(w, h, back),
                exit_transmittance: Grid::from_vec(w, h, exit),
            })
        }
        ValueType::LightSet => {
            let lights: LightSet = read_json(path, "a light set ({\"lights\": [{\"direction\", \"intensity\"}]})")?;
            for (k, l) in lights.lights.iter().enumerate() {
                let norm = l.direction.iter().map(|v| v * v).sum::<f64>().sqrt();
                let usable = norm.is_finite() && norm > 0.0 && l.intensity.iter().all(|v| v.is_finite() && *v >= 0.0);
                if !usable {
                    return Err(NodeError::file(
                        path,
                        format!(
                            "light {k}: the direction must be a non-zero vector and the intensities finite and >= 0"
                        ),
                    ));
                }
            }
            Value::LightSet(lights)
        }
        ValueType::System => {
            let system: LinearSystem = read_json(path, "a linear system")?;
            for (c, ch) in system.channels.iter().enumerate() {
                let rows = system.receivers.len();
                if ch.a.rows != rows || ch.a.data.len() != ch.a.rows * ch.a.cols || ch.b.len() != rows {
                    return Err(NodeError::file(
                        path,
                        format!("channel {c}: A must be receivers x basis functions and b one value per receiver"),
                    ));
                }
            }
            Value::System(system)
        }
        ValueType::Profile => Value::Profile(profile_from_json(path, &read_text(path)?)?),
        ValueType::Scalar => {
            let x: f64 = read_json(path, "a number")?;
            Value::Scalar(Scalar(x))
        }
        ValueType::Record => Value::Record(Record(read_json(path, "JSON")?)),
        ValueType::Files => Value::Files(Files(read_folder(path)?)),
    })
}

fn read_surface(path: &Path, mut e: ExrChannels) -> Result<Surface, NodeError> {
    let (w, h) = (e.width, e.height);
    let pixel_size = e.number("pixel_size").filter(|v| v.is_finite() && *v > 0.0).ok_or_else(|| {
        NodeError::file(path, "has no positive number attribute `pixel_size` (one pixel's side in `distance_unit`)")
    })?;
    let unit = match e.text("distance_unit").as_deref() {
        Some("mm") => DistanceUnit::Mm,
        Some("object_width") => DistanceUnit::ObjectWidth,
        other => {
            return Err(NodeError::file(
                path,
                format!("attribute `distance_unit` must be \"mm\" or \"object_width\", found {other:?}"),
            ))
        }
    };
    let mask = take(&mut e, path, &["mask"])?.remove(0);
    let front = take(&mut e, path, &["front.Z"])?.remove(0);
    let normals = |e: &mut ExrChannels, prefix: &str| -> Result<Option<Vec<[f32; 3]>>, NodeError> {
        let names: Vec<String> = ["X", "Y", "Z"].iter().map(|c| format!("{prefix}.N.{c}")).collect();
        if !names.iter().all(|n| e.channels.contains_key(n)) {
            return Ok(None);
        }
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        Ok(Some(zip3(take(e, path, &names)?)))
    };
    let front_normals = normals(&mut e, "front")?;
    let back = match e.channels.contains_key("back.Z") {
        true => Some(take(&mut e, path, &["back.Z"])?.remove(0)),
        false => None,
    };
    let back_normals = normals(&mut e, "back")?;
    let parts = SurfaceParts { width: w, height: h, mask, front, front_normals, back, back_normals, pixel_size, unit };
    surface_from_parts(parts).map_err(|e| NodeError::file(path, e))
}

/// A surface's grids as a program gives them: the mask as coverage (on above 0.5), the
/// normals and the back optional.
pub struct SurfaceParts {
    pub width: usize,
    pub height: usize,
    pub mask: Vec<f32>,
    pub front: Vec<f32>,
    pub front_normals: Option<Vec<[f32; 3]>>,
    pub back: Option<Vec<f32>>,
    pub back_normals: Option<Vec<[f32; 3]>>,
    pub pixel_size: f64,
    pub unit: DistanceUnit,
}

/// The surface of `parts`, with normals from the depth where they are missing (by central
/// differences, as `shape/` makes them) and the front mirrored where the back is. The error
/// says which grid is wrong.
pub fn surface_from_parts(parts: SurfaceParts) -> Result<Surface, String> {
    let SurfaceParts { width: w, height: h, pixel_size, unit, .. } = parts;
    let n = w * h;
    let sizes = [("mask", parts.mask.len()), ("front depth", parts.front.len())]
        .into_iter()
        .chain(parts.back.as_ref().map(|b| ("back depth", b.len())))
        .chain(parts.front_normals.as_ref().map(|b| ("front normals", b.len())))
        .chain(parts.back_normals.as_ref().map(|b| ("back normals", b.len())));
    for (what, len) in sizes {
        if len != n {
            return Err(format!("the {what} has {len} pixels, not {w} x {h}"));
        }
    }
    if !(pixel_size.is_finite() && pixel_size > 0.0) {
        return Err(format!("the pixel size must be a positive number, got {pixel_size}"));
    }
    let mask = Grid::from_vec(w, h, parts.mask.iter().map(|&m| m > 0.5).collect::<Vec<bool>>());
    if !mask.data.iter().any(|&m| m) {
        return Err("the mask is empty: no pixel is above 0.5".into());
    }
    let finite = |what: &str, values: &mut dyn Iterator<Item = bool>| match values
        .zip(&mask.data)
        .position(|(ok, &on)| on && !ok)
    {
        None => Ok(()),
        Some(i) => Err(format!("the {what} at pixel (row {}, col {}) is not a finite number", i / w, i % w)),
    };
    let normals_or_derived = |given: Option<Vec<[f32; 3]>>, depth: &Grid<f32>, sign: f32, what: &str| match given {
        Some(data) => {
            finite(what, &mut data.iter().map(|v| v.iter().all(|c| c.is_finite())))?;
            Ok::<_, String>(NormalMap(Grid::from_vec(w, h, data)))
        }
        None => {
            let derived = crate::shape::normals_from_depth(depth, &mask, pixel_size);
            Ok(NormalMap(Grid::from_vec(w, h, derived.0.data.iter().map(|v| v.map(|c| sign * c)).collect())))
        }
    };
    finite("front depth", &mut parts.front.iter().map(|v| v.is_finite()))?;
    let front_depth = Grid::from_vec(w, h, parts.front);
    let front_normals = normals_or_derived(parts.front_normals, &front_depth, 1.0, "front normal")?;
    let Some(back) = parts.back else {
        return Ok(Surface::mirrored(unit, pixel_size, mask, front_depth, front_normals));
    };
    finite("back depth", &mut back.iter().map(|v| v.is_finite()))?;
    let back_depth = Grid::from_vec(w, h, back);
    // The back faces away from the camera: the depth's normals turned round.
    let back_normals = normals_or_derived(parts.back_normals, &back_depth, -1.0, "back normal")?;
    Ok(Surface { unit, pixel_size, mask, front_depth, front_normals, back_depth, back_normals })
}

/// Every regular file under `dir`, by its `/`-separated path inside it, sorted.
fn read_folder(dir: &Path) -> Result<Vec<OutputFile>, NodeError> {
    if !dir.is_dir() {
        return Err(NodeError::file(dir, "is not a folder"));
    }
    let mut files = Vec::new();
    let mut stack: Vec<PathBuf> = vec![dir.to_path_buf()];
    while let Some(folder) = stack.pop() {
        let entries = std::fs::read_dir(&folder).map_err(|e| NodeError::file(&folder, format!("cannot list: {e}")))?;
        for entry in entries {
            let entry = entry.map_err(|e| NodeError::file(&folder, format!("cannot list: {e}")))?;
            let path = entry.path();
            if path.is_dir() {
                stack.push(path);
            } else if path.is_file() {
                let name = path
                    .strip_prefix(dir)
                    .expect("under the folder")
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().into_owned())
                    .collect::<Vec<_>>()
                    .join("/");
                let bytes = std::fs::read(&path).map_err(|e| NodeError::file(&path, format!("cannot read: {e}")))?;
                files.push(OutputFile { name, bytes });
            }
        }
    }
    files.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;
    use bssrdf_api::{Basis, BasisKind, ChannelProfile, ChannelSystem, DipoleParams, HermiteCurve, Light, Matrix};

    fn surface() -> Surface {
        crate::pairs::testing::bumpy(9, 0.3)
    }

    /// One value of every type, with values that f32 files keep exactly where they are grids.
    fn every_value() -> Vec<Value> {
        let s = surface();
        let (w, h) = (s.width(), s.height());
        let image: Grid<[f32; 3]> = Grid::from_vec(w, h, (0..w * h).map(|i| [i as f32, 0.5, 2.0]).collect());
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 2, radius: 1.5 };
        let curve =
            HermiteCurve { knots: vec![0.0, 0.7, 1.5], values: vec![3.0, 1.0, 0.0], slopes: vec![-4.0, -1.1, 0.0] };
        let dipole = DipoleParams { sigma_s_prime: 2.0, sigma_a: 0.01, eta: 1.3 };
        let profile = Profile {
            unit: DistanceUnit::Mm,
            channels: vec![
                ChannelProfile { raw: Some((basis, vec![2.0, 1.0])), smooth: Some(curve), dipole: Some(dipole) },
                ChannelProfile { raw: Some((basis, vec![1.0, 0.25])), smooth: None, dipole: None },
                ChannelProfile { raw: None, smooth: None, dipole: Some(dipole) },
            ],
        };
        let system = LinearSystem {
            basis,
            unit: DistanceUnit::Mm,
            receivers: vec![3, 4],
            width: w,
            height: h,
            channels: vec![
                ChannelSystem {
                    a: Matrix { rows: 2, cols: 2, data: vec![1.0, 0.1, 0.2, 3.0] },
                    b: vec![0.5, 0.25],
                    projection: None
                };
                3
            ],
        };
        vec![
            Value::from(image.clone()),
            Value::from(s.front_depth.clone()),
            Value::from(s.mask.clone()),
            Value::NormalMap(s.front_normals.clone()),
            Value::Surface(s.clone()),
            Value::LightSet(LightSet {
                lights: vec![Light { direction: [0.0, 0.6, 0.8], intensity: [1.0, 0.5, 0.25] }],
            }),
            Value::Irradiance(Irradiance {
                eta: 1.3,
                front: image.clone(),
                back: image,
                exit_transmittance: s.front_depth.clone(),
            }),
            Value::System(system),
            Value::Profile(profile),
            Value::Scalar(Scalar(0.1 + 0.2)),
            Value::Record(Record(serde_json::json!({"a": [1, 2.5, "x"], "b": null}))),
            Value::Files(Files(vec![
                OutputFile { name: "a.txt".into(), bytes: b"one".to_vec() },
                OutputFile { name: "sub/b.bin".into(), bytes: vec![0, 255, 7] },
            ])),
        ]
    }

    #[test]
    fn every_value_type_survives_its_file_unchanged() {
        let dir = tempfile::tempdir().unwrap();
        let values = every_value();
        let mut types: Vec<ValueType> = values.iter().map(Value::value_type).collect();
        types.dedup();
        assert_eq!(types, ValueType::ALL, "one value of every type, in the order of ValueType::ALL");
        for value in values {
            let ty = value.value_type();
            let path = dir.path().join(file_name(ty, "port"));
            write_value(&value, &path).unwrap();
            let back = read_value(ty, &path).unwrap_or_else(|e| panic!("{ty}: {e}"));
            assert!(back == value, "{ty} changed on its way through {}", path.display());
        }
    }

    #[test]
    fn a_surface_with_only_a_front_depth_gets_normals_and_a_mirrored_back() {
        let dir = tempfile::tempdir().unwrap();
        let s = surface();
        let path = dir.path().join("depth.exr");
        let bytes = imageio::encode_exr_with(
            s.width(),
            s.height(),
            vec![("mask", channel(&s.mask, |m| m as u8 as f32)), ("front.Z", s.front_depth.data.clone())],
            vec![("pixel_size", AttributeValue::F32(0.3)), ("distance_unit", AttributeValue::Text("mm".into()))],
        )
        .unwrap();
        std::fs::write(&path, bytes).unwrap();
        let Value::Surface(read) = read_value(ValueType::Surface, &path).unwrap() else { panic!("a surface") };
        assert!((read.pixel_size - 0.3).abs() < 1e-7);
        assert_eq!(read.back_depth.data, s.front_depth.data.iter().map(|z| -z).collect::<Vec<_>>());
        // Normals from the depth's differences: close to the analytic ones inside the patch.
        let centre = (s.height() / 2) * s.width() + s.width() / 2;
        let (a, b) = (read.front_normals.0.data[centre], s.front_normals.0.data[centre]);
        assert!((0..3).all(|c| (a[c] - b[c]).abs() < 0.05), "{a:?} vs {b:?}");
    }

    #[test]
    fn malformed_files_are_errors_that_name_the_file_and_what_is_missing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.json");
        std::fs::write(&path, "{\"lights\": 3}").unwrap();
        let e = read_value(ValueType::LightSet, &path).unwrap_err().message;
        assert!(e.contains("bad.json") && e.contains("light set"), "{e}");
        let exr = dir.path().join("s.exr");
        std::fs::write(&exr, imageio::encode_scalar_exr(&surface().front_depth, "Y").unwrap()).unwrap();
        let e = read_value(ValueType::Surface, &exr).unwrap_err().message;
        assert!(e.contains("s.exr") && e.contains("pixel_size"), "{e}");
        let e = read_value(ValueType::Image, &dir.path().join("missing.exr")).unwrap_err().message;
        assert!(e.contains("missing.exr"), "{e}");
    }
}
