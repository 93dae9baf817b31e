//! How the controlled graph's cost grows with the object's pixel count: a sphere of marble
//! rendered by the project's own nodes in square frames of 100, 200 and 400 pixels (the
//! sphere's diameter 90 % of the frame), each estimated once from a cold cache. Prints one
//! table row per size: object pixels, the basis node's seconds, the estimation's seconds (every
//! node after loading the capture), the process's peak resident memory so far, the dipole
//! fit's largest error against the material (over the channels), and the seconds of the
//! single-image graph on the same photo and matte with downscaling off.
//!
//!   cargo bench --bench scaling                          # 100, 200, 400 px
//!   BSSRDF_SCALING_SIZES=100,200,400,1000 cargo bench --bench scaling
//!
//! One run per size, not a statistic: the 400 px run takes about 10 s here, the 1000 px one
//! minutes. The sizes run in increasing order, so the peak memory after each is its own.

use bssrdf::session::{RunConfig, Session};

fn session() -> Session {
    let mut registry = bssrdf_api::Registry::new();
    bssrdf_nodes::register_all(&mut registry);
    Session::new(registry)
}

/// The peak resident set of this process in MB (Linux), or None elsewhere.
fn peak_memory_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn main() {
    // `cargo bench` passes `--bench`; this harness takes no other arguments.
    let sizes: Vec<usize> = std::env::var("BSSRDF_SCALING_SIZES")
        .unwrap_or_else(|_| "100,200,400".into())
        .split(',')
        .map(|s| s.trim().parse().expect("BSSRDF_SCALING_SIZES: comma-separated pixel counts"))
        .collect();
    eprintln!("CPU: {}", bssrdf_nodes::pairs::describe_cpu());
    let session = session();
    let repo = env!("CARGO_MANIFEST_DIR");
    let tmp = tempfile::tempdir().unwrap();
    println!(
        "| frame | object pixels | basis node | estimation | peak memory | albedo error | extinction error | \
         single-image graph, full resolution |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for size in sizes {
        // The same sphere in millimetres at every size: 18 mm across, so the material's
        // profile covers the same share of the object and only the pixel count changes.
        let mm_per_pixel = 20.0 / size as f64;
        let dir = tmp.path().join(format!("sphere-{size}"));
        let make = [
            "shape.shape=\"sphere\"".to_string(),
            "shape.radii=(9.0, 9.0, 9.0)".into(),
            format!("shape.width={size}"),
            format!("shape.height={size}"),
            format!("shape.mm_per_pixel={mm_per_pixel}"),
            "render.exact=false".into(),
            "save.name=capture".into(),
        ];
        let config = RunConfig { no_cache: true, out_dir: Some(dir.clone()), ..Default::default() };
        session.run(&session.request(format!("{repo}/graphs/make-example.ron"), &make, &[]), &config).unwrap();
        let capture = dir.join("capture");
        let sets = [format!("capture.dir={}", capture.display())];
        let config = RunConfig { no_cache: true, out_dir: Some(dir.join("estimate")), ..Default::default() };
        let run = session.run(&session.request(format!("{repo}/graphs/controlled.ron"), &sets, &[]), &config).unwrap();
        let seconds = |id: &str| run.report.nodes.iter().find(|n| n.id == id).map_or(0.0, |n| n.seconds);
        let estimation: f64 = run.report.nodes.iter().filter(|n| n.id != "capture").map(|n| n.seconds).sum();
        let matte = bssrdf_nodes::imageio::read_mask(
            &capture.join("matte.png"),
            bssrdf_nodes::imageio::MatteChannel::Auto,
            0.5,
        )
        .unwrap();
        let pixels = matte.data.iter().filter(|&&m| m).count();
        let memory = peak_memory_mb().map_or("-".into(), |mb| format!("{mb:.0} MB"));
        // The dipole fit's largest error against the material, over the channels.
        let dipole: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("estimate/dipole.json")).unwrap()).unwrap();
        let worst = |key: &str| {
            dipole["error_percent"][key]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap().abs())
                .fold(0.0, f64::max)
        };
        // The same photo and matte through the single-image graph, downscaling off (after the
        // memory reading, which is the controlled graph's).
        let sets = [
            format!("image.path={}", capture.join("image.exr").display()),
            format!("matte.path={}", capture.join("matte.png").display()),
            "downscale.keep_full_resolution=true".into(),
        ];
        let config = RunConfig { no_cache: true, out_dir: Some(dir.join("single")), ..Default::default() };
        let single = session.run(&session.request(format!("{repo}/graphs/single-image.ron"), &sets, &[]), &config);
        let single = single.unwrap().report.nodes.iter().map(|n| n.seconds).sum::<f64>();
        println!(
            "| {size} x {size} | {pixels} | {:.2} s | {estimation:.2} s | {memory} | {:.3} % | {:.3} % | {single:.2} s |",
            seconds("basis"),
            worst("reduced_albedo"),
            worst("reduced_extinction")
        );
    }
}
