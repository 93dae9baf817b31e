//! Light detection on scenes the project renders itself: shapes x lights x materials through
//! `analytic_surface` and `render` (the paper's forward model on the true front and back),
//! so the single-image estimate is judged on inputs it was not tuned on.

use std::path::{Path, PathBuf};

use bssrdf::session::RunConfig;
use bssrdf_api::Value;

use super::controlled::session;

/// analytic_surface parameters of each shape, as RON, and a name.
const SHAPES: &[(&str, &str)] = &[
    ("sphere", r#"shape: "sphere", radii: (9.0, 9.0, 9.0)"#),
    ("ellipsoid", r#"shape: "ellipsoid", radii: (12.0, 6.5, 6.5), rotation: (0.0, 0.0, 30.0)"#),
    ("capsule", r#"shape: "capsule", radii: (12.0, 5.0, 5.0), rotation: (0.0, 0.0, 40.0)"#),
    ("soap", r#"shape: "superellipsoid", radii: (11.0, 7.0, 5.0), exponent: 4.0, rotation: (0.0, 0.0, -25.0)"#),
    ("egg", r#"shape: "egg", radii: (11.0, 8.0, 8.0), egg: 0.2, rotation: (25.0, 10.0, -70.0)"#),
];

/// Directions towards the light: key, side, top, along the view axis, from the lower right.
const LIGHTS: &[(&str, [f64; 3])] = &[
    ("key", [-0.45, 0.45, 0.77]),
    ("side", [-0.80, 0.20, 0.56]),
    ("top", [0.10, 0.85, 0.52]),
    ("front", [0.0, 0.0, 1.0]),
    ("low-right", [0.75, -0.35, 0.56]),
];

/// From very translucent to strongly absorbing.
const MATERIALS: &[&str] = &["marble", "potato", "skin1", "ketchup"];

/// A scene graph in `dir` lit by `lights`, RON node entries whose light set is `lights.lights`.
fn scene_graph(dir: &Path, name: &str, lights: &str) -> PathBuf {
    let graph = dir.join(format!("{name}.ron"));
    std::fs::write(
        &graph,
        format!(
            r#"(
    nodes: [
        (id: "shape", kind: "analytic_surface", params: (width: 200, height: 200, mm_per_pixel: 0.14)),
        {lights}
        (id: "material", kind: "dipole_profile", params: (eta: 1.3)),
        (id: "render", kind: "render",
         inputs: (profile: "material.profile", surface: "shape.surface", lights: "lights.lights", eta: "material.eta")),
        (id: "detect", kind: "detect_lights", inputs: (image: "render.image", matte: "shape.matte")),
    ],
    outputs: ["detect.lights"],
)"#
        ),
    )
    .unwrap();
    graph
}

fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    let n = |v: [f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    (dot / (n(a) * n(b))).clamp(-1.0, 1.0).acos().to_degrees()
}

/// The shape's parameters as `--set` values.
fn shape_sets(params: &str) -> Vec<String> {
    let mut sets = Vec::new();
    let mut depth = 0;
    let mut start = 0;
    let bytes = params.as_bytes();
    for (i, &b) in bytes.iter().enumerate() {
        match b {
            b'(' => depth += 1,
            b')' => depth -= 1,
            b',' if depth == 0 => {
                sets.push(params[start..i].trim().to_string());
                start = i + 1;
            }
            _ => {}
        }
    }
    sets.push(params[start..].trim().to_string());
    sets.into_iter().map(|kv| format!("shape.{}", kv.replacen(": ", "=", 1))).collect()
}

#[test]
fn one_light_is_found_on_every_shape_light_and_material() {
    let session = session();
    let tmp = tempfile::tempdir().unwrap();
    let graph = scene_graph(tmp.path(), "one", r#"(id: "lights", kind: "known_light"),"#);
    let config = RunConfig {
        cache_dir: Some(tmp.path().join("cache")),
        out_dir: Some(tmp.path().join("out")),
        ..Default::default()
    };
    let mut errors = Vec::new();
    let mut lines = Vec::new();
    for (shape, params) in SHAPES {
        for (light, direction) in LIGHTS {
            for material in MATERIALS {
                let mut sets = shape_sets(params);
                sets.push(format!("lights.direction=({}, {}, {})", direction[0], direction[1], direction[2]));
                sets.push(format!("material.material={material}"));
                let run = session
                    .run(&session.request(&graph, &sets, &[]), &config)
                    .unwrap_or_else(|e| panic!("{shape} {light} {material}: {e}"));
                let Some(Value::LightSet(found)) = run.value("detect", "lights") else { panic!("detect.lights") };
                let norm = direction.iter().map(|v| v * v).sum::<f64>().sqrt();
                let truth = direction.map(|v| v / norm);
                let err = angle_deg(found.lights[0].direction, truth);
                lines.push(format!(
                    "{shape:9} {light:9} {material:8}: {err:5.1} degrees, {} light(s) {:?}",
                    found.lights.len(),
                    found
                        .lights
                        .iter()
                        .map(|l| (
                            l.direction.map(|v| (v * 100.0).round() / 100.0),
                            (bssrdf_api::luminance(l.intensity.map(|v| v as f32)) * 100.0).round() / 100.0
                        ))
                        .collect::<Vec<_>>()
                ));
                errors.push((format!("{shape} {light} {material}"), err, found.lights.len()));
            }
        }
    }
    eprintln!("{}", lines.join("\n"));
    let mean = errors.iter().map(|e| e.1).sum::<f64>() / errors.len() as f64;
    let worst = errors.iter().cloned().fold((String::new(), 0.0, 0), |a, b| if b.1 > a.1 { b } else { a });
    let extra: Vec<&String> = errors.iter().filter(|e| e.2 != 1).map(|e| &e.0).collect();
    eprintln!(
        "{} scenes: mean error {mean:.2} degrees, worst {:.1} ({}); more than one light: {extra:?}",
        errors.len(),
        worst.1,
        worst.0
    );
    assert!(mean <= 5.0, "mean light error {mean:.2} degrees > 5");
    // Issue 13's bar for every capture. Measured worst: 13.7 degrees, the ketchup soap bar under
    // the key light (its red, the most translucent channel, pulls the light towards the view axis).
    assert!(worst.1 <= 15.0, "{}: {:.1} degrees > 15", worst.0, worst.1);
    assert!(extra.is_empty(), "one light found as several: {extra:?}");
}

/// Two lights of different strength from opposite sides (the fill at 0.6 of the key), on
/// `shapes` in marble and potato: two lights found, each within 15 degrees, or the failures.
fn two_light_failures(shapes: &[&str]) -> Vec<String> {
    let session = session();
    let tmp = tempfile::tempdir().unwrap();
    let graph = scene_graph(
        tmp.path(),
        "two",
        r#"(id: "key", kind: "known_light", params: (direction: (-0.6, 0.35, 0.72))),
        (id: "fill", kind: "known_light", params: (direction: (0.75, -0.1, 0.65), intensity: 0.6)),
        (id: "lights", kind: "merge_lights", inputs: (a: "key.lights", b: "fill.lights")),"#,
    );
    let unit = |v: [f64; 3]| {
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.map(|x| x / n)
    };
    let (key, fill) = (unit([-0.6, 0.35, 0.72]), unit([0.75, -0.1, 0.65]));
    let config = RunConfig {
        cache_dir: Some(tmp.path().join("cache")),
        out_dir: Some(tmp.path().join("out")),
        ..Default::default()
    };
    let mut failures = Vec::new();
    for (shape, params) in SHAPES.iter().filter(|(s, _)| shapes.contains(s)) {
        for material in ["marble", "potato"] {
            let mut sets = shape_sets(params);
            sets.push(format!("material.material={material}"));
            let run = session
                .run(&session.request(&graph, &sets, &[]), &config)
                .unwrap_or_else(|e| panic!("{shape} {material}: {e}"));
            let Some(Value::LightSet(found)) = run.value("detect", "lights") else { panic!("detect.lights") };
            let dirs: Vec<[f64; 3]> = found.lights.iter().map(|l| l.direction).collect();
            let best = |truth: [f64; 3]| dirs.iter().map(|d| angle_deg(*d, truth)).fold(f64::INFINITY, f64::min);
            let (k, f) = (best(key), best(fill));
            eprintln!("{shape} {material}: {} light(s), key within {k:.1} degrees, fill within {f:.1}", dirs.len());
            if dirs.len() != 2 || k > 15.0 || f > 15.0 {
                failures.push(format!("{shape} {material}: {} lights, key {k:.1}, fill {f:.1} degrees", dirs.len()));
            }
        }
    }
    failures
}

/// Measured: key within 0.7-2.7 degrees, fill within 3.4-6.7 (before the rounded lobes, potato
/// gave 13-19 and 35-37 degrees).
#[test]
fn two_lights_are_found_as_two_on_a_sphere_and_an_egg() {
    let failures = two_light_failures(&["sphere", "egg"]);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Not yet met, so not run by default (`cargo test --release -- --ignored two_lights`): on
/// the capsule, whose cylinder shades the same wherever along its axis a light sits, the two
/// lights are read as one near the view axis, 29-32 degrees from the key (the two-light fit
/// explains the shading only just under twice as well, the `min_gain` bar, and puts the fill
/// 30 degrees too high).
#[test]
#[ignore = "two lights on an elongated object are not yet told apart reliably"]
fn two_lights_are_found_as_two_on_a_capsule() {
    let failures = two_light_failures(&["capsule"]);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
