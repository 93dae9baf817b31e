//! Issue 13's appearance criterion: the single-image estimate from one path-traced photo,
//! sized by the object's true width and relit onto other objects under other lights, against
//! the material's truth there; beside it the controlled estimate (true geometry and light)
//! from the same photo, relit the same way. The targets are rendered here with the
//! material's true dipole through the project's forward model, so both estimates are judged
//! by one yardstick, and the ratio of their errors says what estimating the shape and the
//! light from the photo costs.

use std::path::{Path, PathBuf};

use bssrdf::session::RunConfig;

use super::controlled::{session, shared_groundtruth};
use super::single::{captures, json, repo, rms_after_one_gain};

/// New objects and lights the estimates are relit on: none is a capture's own.
const TARGETS: [(&str, [&str; 6]); 3] = [
    (
        "(0.55, -0.30, 0.78)",
        [
            "shape=\"ellipsoid\"",
            "radii=(9.0, 7.0, 6.0)",
            "rotation=(20.0, 30.0, 0.0)",
            "width=170",
            "height=150",
            "egg=0.3",
        ],
    ),
    (
        "(-0.75, 0.25, 0.61)",
        [
            "shape=\"capsule\"",
            "radii=(7.0, 5.0, 5.0)",
            "rotation=(0.0, 0.0, 35.0)",
            "width=170",
            "height=150",
            "egg=0.3",
        ],
    ),
    (
        "(0.20, 0.60, 0.77)",
        ["shape=\"egg\"", "radii=(10.0, 7.5, 7.5)", "rotation=(0.0, 0.0, -20.0)", "width=180", "height=170", "egg=0.3"],
    ),
];

fn run(graph: &Path, sets: &[String], out: &Path, cache: &Path) {
    let session = session();
    let config =
        RunConfig { out_dir: Some(out.to_path_buf()), cache_dir: Some(cache.to_path_buf()), ..Default::default() };
    session
        .run(&session.request(graph, sets, &[]), &config)
        .unwrap_or_else(|e| panic!("{} {sets:?}: {e}", graph.display()));
}

fn read_rgb(path: &Path) -> bssrdf_api::Image {
    bssrdf_nodes::imageio::read_rgb(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn read_matte(path: &Path) -> bssrdf_api::Mask {
    bssrdf_nodes::imageio::read_mask(path, bssrdf_nodes::imageio::MatteChannel::Auto, 0.5)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn vec3(info: &serde_json::Value, key: &str) -> String {
    format!("({}, {}, {})", info[key][0], info[key][1], info[key][2])
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[test]
fn the_single_image_estimate_relit_on_new_objects_is_close_to_the_controlled_one() {
    let Some(gt) = shared_groundtruth() else { return };
    // The path-traced captures only: the dipole-* ones are the model's own images.
    let cases: Vec<PathBuf> = captures(&gt)
        .into_iter()
        .filter(|p| p.join("case.json").is_file() && !p.file_name().unwrap().to_string_lossy().starts_with("dipole-"))
        .collect();
    assert!(!cases.is_empty(), "no capture in {}", gt.display());
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let mut ratios = Vec::new();
    for case in &cases {
        let name = case.file_name().unwrap().to_string_lossy().to_string();
        let info = json(&case.join("case.json"));
        let mm_per_pixel = info["mm_per_pixel"].as_f64().unwrap();
        let width_mm = bssrdf_nodes::pairs::mask_width_px(&read_matte(&case.join("matte.png"))) as f64 * mm_per_pixel;
        let controlled = tmp.path().join(&name).join("controlled");
        run(&repo().join("graphs/controlled.ron"), &[format!("capture.dir={}", case.display())], &controlled, &cache);
        let single = tmp.path().join(&name).join("single");
        let sets = [
            format!("image.path={}", case.join("image.exr").display()),
            format!("matte.path={}", case.join("matte.png").display()),
        ];
        run(&repo().join("graphs/single-image.ron"), &sets, &single, &cache);

        let (mut err_single, mut err_controlled) = (0.0, 0.0);
        for (t, (light, shape)) in TARGETS.iter().enumerate() {
            let target = tmp.path().join(&name).join(format!("target{t}"));
            let mut sets: Vec<String> = shape.iter().map(|s| format!("shape.{s}")).collect();
            sets.extend([
                format!("light.direction={light}"),
                "material.material=\"\"".into(),
                format!("material.sigma_s_prime={}", vec3(&info, "sigma_s_prime_per_mm")),
                format!("material.sigma_a={}", vec3(&info, "sigma_a_per_mm")),
                format!("material.eta={}", info["eta"]),
                "save.name=capture".into(),
            ]);
            run(&repo().join("graphs/make-example.ron"), &sets, &target, &cache);
            let capture = target.join("capture");
            let truth = read_rgb(&capture.join("image.exr"));
            let matte = read_matte(&capture.join("matte.png"));
            let relit = |profile: &Path, mm_per_unit: f64, out: &str| -> f64 {
                let out = target.join(out);
                let sets = [
                    format!("profile.path={}", profile.display()),
                    format!("scale.mm_per_unit={mm_per_unit}"),
                    format!("target.dir={}", capture.display()),
                ];
                run(&repo().join("graphs/relight.ron"), &sets, &out, &cache);
                rms_after_one_gain(&read_rgb(&out.join("render.exr")), &truth, &matte)
            };
            let c = relit(&controlled.join("profile.json"), 1.0, "relit-controlled");
            let s = relit(&single.join("profile.json"), width_mm, "relit-single");
            eprintln!("{name} on target {t}: relative RMS single-image {s:.4}, controlled {c:.4}");
            err_single += s * s;
            err_controlled += c * c;
        }
        let ratio = (err_single / err_controlled).sqrt();
        eprintln!(
            "{name}: relit over {} targets, single-image {:.4} against controlled {:.4}: {ratio:.2} times",
            TARGETS.len(),
            (err_single / TARGETS.len() as f64).sqrt(),
            (err_controlled / TARGETS.len() as f64).sqrt()
        );
        ratios.push((name, ratio));
    }
    let median_ratio = median(ratios.iter().map(|r| r.1).collect());
    let worst = ratios.iter().cloned().fold((String::new(), 0.0), |a, b| if b.1 > a.1 { b } else { a });
    eprintln!("single-image over controlled relit error: median {median_ratio:.2}, worst {:.2} ({})", worst.1, worst.0);
    assert!(median_ratio <= 1.5, "median ratio {median_ratio:.2} > 1.5: {ratios:?}");
    assert!(worst.1 <= 2.5, "worst ratio {:.2} > 2.5 ({}): {ratios:?}", worst.1, worst.0);
}
