//! Issue 3's acceptance: the estimator of Section 3 on dipole renders (the paper's Table 2
//! protocol) and on path-traced captures it did not make.

use std::path::{Path, PathBuf};

use bssrdf::session::{RunConfig, Session};
use serde_json::Value as J;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn session() -> Session {
    let mut registry = bssrdf_api::Registry::new();
    bssrdf_nodes::register_all(&mut registry);
    Session::new(registry)
}

pub fn shared_groundtruth() -> Option<PathBuf> {
    let dir = repo().join("../shared/groundtruth");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: ../shared/groundtruth is not present beside the repository");
        None
    }
}

fn run(session: &Session, graph: &str, sets: &[String], swaps: &[String], out: &Path, cache: &Path) {
    let request = session.request(repo().join(graph), sets, swaps);
    let config =
        RunConfig { out_dir: Some(out.to_path_buf()), cache_dir: Some(cache.to_path_buf()), ..Default::default() };
    if let Err(e) = session.run(&request, &config) {
        panic!("{graph} {sets:?} {swaps:?}: {e}");
    }
}

fn json(path: &Path) -> J {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

fn triple(v: &J) -> [f64; 3] {
    std::array::from_fn(|c| v[c].as_f64().unwrap())
}

fn rel_err(est: f64, truth: f64) -> f64 {
    (est - truth).abs() / truth.abs()
}

/// Print the per-channel errors of (estimated, true) reduced albedo and extinction, and
/// return the channels over the acceptance tolerances (albedo 0.5 %, extinction 2 %).
fn over_tolerance(label: &str, albedo: ([f64; 3], [f64; 3]), extinction: ([f64; 3], [f64; 3])) -> Vec<String> {
    let mut failures = Vec::new();
    for c in 0..3 {
        let (ea, ee) = (rel_err(albedo.0[c], albedo.1[c]), rel_err(extinction.0[c], extinction.1[c]));
        eprintln!("{label} channel {c}: albedo error {:.4}%, extinction error {:.3}%", ea * 100.0, ee * 100.0);
        if ea > 0.005 || ee > 0.02 {
            failures.push(format!("{label} channel {c}: albedo {:.4}% extinction {:.3}%", ea * 100.0, ee * 100.0));
        }
    }
    failures
}

/// Render a capture of `material` on `shape` with the dipole renderer, estimate it with
/// graphs/controlled.ron, and return (estimated, true) reduced albedo and extinction.
fn estimate_dipole_render(material: &str, shape: &[&str], tmp: &Path) -> ([f64; 3], [f64; 3], [f64; 3], [f64; 3]) {
    let session = session();
    let cache = tmp.join("cache");
    let name = format!("{material}-{}", shape.join("-").replace(['(', ')', ',', ' ', '.', '"', ':', '='], ""));
    let mut sets: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
    sets.push(format!("material.material={material}"));
    sets.push(format!("save.name={name}"));
    run(&session, "graphs/make-example.ron", &sets, &[], tmp, &cache);
    let out = tmp.join(format!("{name}-estimate"));
    run(&session, "graphs/controlled.ron", &[format!("capture.dir={}", tmp.join(&name).display())], &[], &out, &cache);
    let est = json(&out.join("dipole.json"));
    let truth = json(&tmp.join(&name).join("case.json"));
    (
        triple(&est["reduced_albedo"]),
        triple(&truth["reduced_albedo"]),
        triple(&est["reduced_extinction_per_mm"]),
        triple(&truth["reduced_extinction_per_mm"]),
    )
}

#[test]
fn dipole_renders_of_measured_materials_are_recovered_better_than_table_2() {
    let tmp = tempfile::tempdir().unwrap();
    let shapes: [&[&str]; 2] = [
        &["shape.shape=sphere", "shape.radii=(10.0, 10.0, 10.0)", "shape.width=160", "shape.height=160"],
        &["shape.shape=ellipsoid", "shape.radii=(12.0, 8.0, 7.0)", "shape.width=200", "shape.height=140"],
    ];
    let mut worst = (0.0f64, 0.0f64);
    let mut failures = Vec::new();
    for material in ["apple", "cream", "marble", "potato", "skimmilk", "wholemilk"] {
        for shape in shapes {
            let (a, a_true, e, e_true) = estimate_dipole_render(material, shape, tmp.path());
            for c in 0..3 {
                let (ea, ee) = (rel_err(a[c], a_true[c]), rel_err(e[c], e_true[c]));
                worst = (worst.0.max(ea), worst.1.max(ee));
                eprintln!(
                    "{material} {} channel {c}: albedo error {:.4}%, extinction error {:.3}%",
                    shape[0],
                    ea * 100.0,
                    ee * 100.0
                );
                if ea > 0.005 || ee > 0.02 {
                    failures.push(format!(
                        "{material} {} channel {c}: albedo {:.4}% extinction {:.3}%",
                        shape[0],
                        ea * 100.0,
                        ee * 100.0
                    ));
                }
            }
        }
    }
    eprintln!("worst: albedo {:.4}%, extinction {:.3}%", worst.0 * 100.0, worst.1 * 100.0);
    assert!(failures.is_empty(), "over tolerance (albedo 0.5 %, extinction 2 %):\n{}", failures.join("\n"));
}

#[test]
fn a_sphere_lit_along_the_view_axis_is_recovered_as_well() {
    // Under a head-on light a sphere's radiance is nearly all albedo; the extinction shows
    // only in the dim rim, and the fit has a second valley that misses it by 30-70 %.
    let tmp = tempfile::tempdir().unwrap();
    let sphere = [
        "shape.shape=sphere",
        "shape.radii=(10.0, 10.0, 10.0)",
        "shape.width=160",
        "shape.height=160",
        "light.direction=(0.0, 0.0, 1.0)",
    ];
    let mut failures = Vec::new();
    for material in ["marble", "cream"] {
        let (a, a_true, e, e_true) = estimate_dipole_render(material, &sphere, tmp.path());
        failures.extend(over_tolerance(&format!("{material} head-on"), (a, a_true), (e, e_true)));
    }
    assert!(failures.is_empty(), "over tolerance (albedo 0.5 %, extinction 2 %):\n{}", failures.join("\n"));
}

/// A dipole render under two lights of different colours and directions, estimated the
/// controlled way with the same two lights: no capture folder (whose case.json holds one
/// light), the graph joins the lights itself.
const TWO_LIGHTS: &str = r#"(
    nodes: [
        (id: "shape", kind: "analytic_surface",
         params: (shape: "sphere", radii: (10.0, 10.0, 10.0), width: 160, height: 160, mm_per_pixel: 0.14)),
        (id: "key", kind: "known_light", params: (direction: (-0.45, 0.45, 0.77), color: (1.0, 0.8, 0.6))),
        (id: "fill", kind: "known_light", params: (direction: (0.7, -0.2, 0.68), intensity: 0.5, color: (0.4, 0.7, 1.0))),
        (id: "lights", kind: "merge_lights", inputs: (a: "key.lights", b: "fill.lights")),
        (id: "material", kind: "dipole_profile", params: (material: "marble", eta: 1.3)),
        (id: "render", kind: "render", params: (exact: true),
         inputs: (profile: "material.profile", surface: "shape.surface", lights: "lights.lights", eta: "material.eta")),
        (id: "highlights", kind: "remove_highlights", inputs: (image: "render.image", matte: "shape.matte")),
        (id: "irradiance", kind: "irradiance_maps",
         inputs: (surface: "shape.surface", lights: "lights.lights", eta: "material.eta")),
        (id: "basis", kind: "piecewise_constant_basis",
         inputs: (image: "render.image", usable: "highlights.usable", surface: "shape.surface",
                  irradiance: "irradiance.irradiance")),
        (id: "solve", kind: "qmr_solve", inputs: (system: "basis.system")),
        (id: "dipole", kind: "dipole_fit",
         inputs: (profile: "solve.profile", system: "basis.system", eta: "material.eta")),
        (id: "save", kind: "save_json", params: (file: "dipole.json"), inputs: (record: "dipole.dipole")),
        (id: "truth", kind: "save_json", params: (file: "truth.json"), inputs: (record: "material.record")),
    ],
)"#;

#[test]
fn two_lights_of_different_colours_are_recovered_as_well() {
    let tmp = tempfile::tempdir().unwrap();
    let graph = tmp.path().join("two-lights.ron");
    std::fs::write(&graph, TWO_LIGHTS).unwrap();
    let session = session();
    let mut failures = Vec::new();
    for material in ["marble", "apple"] {
        let out = tmp.path().join(material);
        let request = session.request(&graph, &[format!("material.material={material}")], &[]);
        let config = RunConfig { out_dir: Some(out.clone()), no_cache: true, ..Default::default() };
        session.run(&request, &config).unwrap_or_else(|e| panic!("{material}: {e}"));
        let (est, truth) = (json(&out.join("dipole.json")), json(&out.join("truth.json")));
        let (a, a_true) = (triple(&est["reduced_albedo"]), triple(&truth["reduced_albedo"]));
        let (e, e_true) = (triple(&est["reduced_extinction_per_mm"]), triple(&truth["reduced_extinction_per_mm"]));
        failures.extend(over_tolerance(&format!("{material} two lights"), (a, a_true), (e, e_true)));
    }
    assert!(failures.is_empty(), "over tolerance (albedo 0.5 %, extinction 2 %):\n{}", failures.join("\n"));
}

#[test]
fn path_traced_captures_give_the_reduced_albedo_within_two_percent_and_the_report_compares_it() {
    let Some(gt) = shared_groundtruth() else { return };
    let session = session();
    let tmp = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for case in ["apple-sphere-key", "marble-sphere-key", "skimmilk-sphere-key"] {
        let dir = gt.join(case);
        if !dir.is_dir() {
            eprintln!("skipping {case}: not in ../shared/groundtruth");
            continue;
        }
        let out = tmp.path().join(case);
        run(
            &session,
            "graphs/controlled.ron",
            &[format!("capture.dir={}", dir.display())],
            &[],
            &out,
            &tmp.path().join("cache"),
        );
        let est = json(&out.join("dipole.json"));
        let truth = json(&dir.join("case.json"));
        let (a, a_true) = (triple(&est["reduced_albedo"]), triple(&truth["reduced_albedo"]));
        let (e, e_true) = (triple(&est["reduced_extinction_per_mm"]), triple(&truth["reduced_extinction_per_mm"]));
        for c in 0..3 {
            let (ea, ee) = (rel_err(a[c], a_true[c]), rel_err(e[c], e_true[c]));
            eprintln!("{case} channel {c}: albedo {:.4} (true {:.4}, error {:.2}%), extinction {:.3} (true {:.3}, error {:.1}%)",
                a[c], a_true[c], ea * 100.0, e[c], e_true[c], ee * 100.0);
            // Skim milk is not optically thick: reported, not asserted.
            if !case.starts_with("skimmilk") && ea > 0.02 {
                failures.push(format!("{case} channel {c}: albedo error {:.2}%", ea * 100.0));
            }
            // The record and the report carry the same comparison, signed.
            let reported = est["error_percent"]["reduced_albedo"][c].as_f64().unwrap_or(f64::NAN);
            if (reported - 100.0 * (a[c] - a_true[c]) / a_true[c]).abs() > 1e-9 {
                failures.push(format!("{case} channel {c}: dipole.json says an albedo error of {reported} %"));
            }
        }
        let report = String::from_utf8(std::fs::read(out.join("report.html")).unwrap()).unwrap();
        let material = truth["material"].as_str().unwrap();
        if !report.contains(&format!("Against the truth ({material})")) || !report.contains("dashed: the dipole") {
            failures.push(format!("{case}: the report shows neither the true profile nor the errors"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Relative RMS of `a` against `b` over the pixels of `mask`, all channels.
pub fn relative_rms(a: &bssrdf_api::Image, b: &bssrdf_api::Image, mask: &bssrdf_api::Mask) -> f64 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for i in (0..mask.len()).filter(|&i| mask.data[i]) {
        for c in 0..3 {
            let (x, y) = (a.data[i][c] as f64, b.data[i][c] as f64);
            num += (x - y).powi(2);
            den += y * y;
        }
    }
    (num / den).sqrt()
}

const RERENDER: &str = r#"(
    nodes: [
        (id: "capture", kind: "load_capture"),
        (id: "highlights", kind: "remove_highlights", inputs: (image: "capture.image", matte: "capture.matte")),
        (id: "indirect", kind: "subtract_indirect", params: (enabled: false),
         inputs: (image: "capture.image", matte: "capture.matte", usable: "highlights.usable")),
        (id: "irradiance", kind: "irradiance_maps",
         inputs: (surface: "capture.surface", lights: "capture.lights", eta: "capture.eta")),
        (id: "basis", kind: "piecewise_constant_basis",
         inputs: (image: "indirect.image", usable: "highlights.usable", surface: "capture.surface",
                  irradiance: "irradiance.irradiance")),
        (id: "solve", kind: "qmr_solve", inputs: (system: "basis.system")),
        (id: "smooth", kind: "anneal_hermite", inputs: (profile: "solve.profile")),
        (id: "truth", kind: "dipole_profile", inputs: (eta: "capture.eta")),
        (id: "raw", kind: "render", inputs: (profile: "solve.profile", surface: "capture.surface", lights: "capture.lights", eta: "capture.eta")),
        (id: "smoothed", kind: "render", inputs: (profile: "smooth.profile", surface: "capture.surface", lights: "capture.lights", eta: "capture.eta")),
        (id: "true", kind: "render", inputs: (profile: "truth.profile", surface: "capture.surface", lights: "capture.lights", eta: "capture.eta")),
    ],
    outputs: ["capture.image", "capture.matte", "raw.image", "smoothed.image", "true.image"],
)"#;

#[test]
fn re_rendering_with_the_estimate_explains_path_traced_images_as_well_as_the_true_dipole() {
    let Some(gt) = shared_groundtruth() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let graph = tmp.path().join("rerender.ron");
    std::fs::write(&graph, RERENDER).unwrap();
    let session = session();
    let mut failures = Vec::new();
    for (case, material) in
        [("apple-sphere-key", "apple"), ("marble-sphere-key", "marble"), ("skimmilk-sphere-key", "skimmilk")]
    {
        let dir = gt.join(case);
        if !dir.is_dir() {
            continue;
        }
        let sets = [format!("capture.dir={}", dir.display()), format!("truth.material={material}")];
        let request = session.request(&graph, &sets, &[]);
        let config = RunConfig {
            cache_dir: Some(tmp.path().join("cache")),
            out_dir: Some(tmp.path().join("out")),
            ..Default::default()
        };
        let out = session.run(&request, &config).unwrap_or_else(|e| panic!("{case}: {e}"));
        let image = |id: &str| match out.value(id, "image") {
            Some(bssrdf_api::Value::Image(i)) => i.0.clone(),
            v => panic!("{id}.image: {v:?}"),
        };
        let Some(bssrdf_api::Value::Mask(mask)) = out.value("capture", "matte") else { panic!("capture.matte") };
        let photo = image("capture");
        let (raw, smooth, truth) = (
            relative_rms(&image("raw"), &photo, mask),
            relative_rms(&image("smoothed"), &photo, mask),
            relative_rms(&image("true"), &photo, mask),
        );
        eprintln!(
            "{case}: relative RMS over the matte: raw estimate {raw:.4}, smoothed {smooth:.4}, true dipole {truth:.4}"
        );
        if raw > truth {
            failures.push(format!("{case}: raw estimate {raw:.4} > true dipole {truth:.4}"));
        }
        // Smoothing must not cost what the image shows.
        if smooth > 1.05 * raw.max(truth) {
            failures.push(format!("{case}: smoothed {smooth:.4} > 1.05 x max(raw {raw:.4}, true {truth:.4})"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// The five basis kinds of Table 1.
const BASES: [&str; 5] =
    ["piecewise_constant_basis", "piecewise_linear_basis", "gaussian_basis", "hermite_basis", "legendre_basis"];

/// Sweep `graph` over every basis swap times `other`, cached in and written to a fresh
/// folder (kept alive by the returned guard).
fn sweep_bases(graph: &str, other: bssrdf::sweep::Axis) -> (tempfile::TempDir, Vec<bssrdf::sweep::SweepRow>) {
    let tmp = tempfile::tempdir().unwrap();
    let session = session();
    let axes = [bssrdf::sweep::Axis::swap_each(&format!("basis={}", BASES.join(","))).unwrap(), other];
    let request = session.request(repo().join(graph), &[], &[]);
    let config = RunConfig { cache_dir: Some(tmp.path().join("cache")), ..Default::default() };
    let rows = bssrdf::sweep::sweep(&session, &request, &axes, &config, tmp.path(), None, None).unwrap().rows;
    (tmp, rows)
}

#[test]
fn table_1_ordering_piecewise_constant_is_best_conditioned_gaussians_and_hermite_worst() {
    let bases = BASES;
    let (tmp, rows) = sweep_bases("graphs/basis-study.ron", bssrdf::sweep::Axis::vary("basis.count=10,20").unwrap());
    let cond = |basis: &str, m: &str| -> f64 {
        let r = rows.iter().find(|r| r.values == [basis.to_string(), m.to_string()]).unwrap();
        // A solver that fails on an ill-conditioned basis counts as infinitely ill-conditioned.
        r.fields.get("solve.channels.g.condition_number").and_then(|v| v.parse().ok()).unwrap_or(f64::INFINITY)
    };
    for m in ["10", "20"] {
        let pc = cond("piecewise_constant_basis", m);
        eprintln!("m = {m}: condition numbers {:?}", bases.map(|b| cond(b, m)));
        for other in &bases[1..] {
            assert!(pc < cond(other, m), "m = {m}: piecewise constant {pc:e} vs {other} {:e}", cond(other, m));
        }
        let worst_two = cond("gaussian_basis", m).min(cond("hermite_basis", m));
        assert!(worst_two > cond("piecewise_linear_basis", m), "m = {m}");
        assert!(worst_two > cond("piecewise_constant_basis", m), "m = {m}");
    }
    assert!(std::fs::read_to_string(tmp.path().join("sweep.md")).unwrap().contains("| variant |"));
}

#[test]
fn every_basis_and_solver_swap_runs_the_controlled_graph_to_a_dipole() {
    // `--swap basis=...` and `--swap solve=...` must work: the smooth bases give a numerically
    // singular A^T A, which the dipole fit has to take as well as the solvers do.
    let solvers = bssrdf::sweep::Axis::swap_each("solve=qmr_solve,dense_solve").unwrap();
    let (_tmp, rows) = sweep_bases("graphs/controlled.ron", solvers);
    assert_eq!(rows.len(), 10);
    let mut failures = vec![];
    for row in &rows {
        let albedo: Vec<f64> = ["r", "g", "b"]
            .iter()
            .filter_map(|c| row.fields.get(&format!("dipole.reduced_albedo.{c}")).and_then(|v| v.parse().ok()))
            .collect();
        eprintln!("{}: {:?}, albedo {albedo:?}", row.variant, row.fields.get("status"));
        if row.fields.get("status").map(String::as_str) != Some("ok") {
            failures.push(format!("{}: {:?}", row.variant, row.fields.get("error")));
        } else if albedo.len() != 3 || !albedo.iter().all(|a| (0.0..=1.0).contains(a)) {
            failures.push(format!("{}: reduced albedo {albedo:?}", row.variant));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
