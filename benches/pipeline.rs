//! The whole controlled graph on the bundled example capture (200 x 160 pixels, ~17,000
//! object pixels, all pairs): from a cold cache, and the cached rerun after changing only
//! the smoothing seed. The single-image graph on the same photo from a cold cache, with each
//! node's share of one run printed.

use bssrdf::session::{RunConfig, Session};
use criterion::{criterion_group, criterion_main, Criterion};

fn session() -> Session {
    let mut registry = bssrdf_api::Registry::new();
    bssrdf_nodes::register_all(&mut registry);
    Session::new(registry)
}

fn controlled(c: &mut Criterion) {
    // Figures are only comparable on the same CPU and instruction set: say which.
    eprintln!("CPU: {}", bssrdf_nodes::pairs::describe_cpu());
    let session = session();
    let graph = concat!(env!("CARGO_MANIFEST_DIR"), "/graphs/controlled.ron");
    let out = tempfile::tempdir().unwrap();
    let mut group = c.benchmark_group("controlled graph");
    group.sample_size(10);
    let cold = RunConfig { no_cache: true, out_dir: Some(out.path().join("cold")), ..Default::default() };
    let request = session.request(graph, &[], &[]);
    group.bench_function("cold cache", |b| b.iter(|| session.run(&request, &cold).unwrap()));

    let cache = tempfile::tempdir().unwrap();
    let warm = RunConfig {
        cache_dir: Some(cache.path().to_path_buf()),
        out_dir: Some(out.path().join("warm")),
        ..Default::default()
    };
    session.run(&request, &warm).unwrap();
    let mut seed = 0u64;
    group.bench_function("cached rerun after changing smooth.seed", |b| {
        b.iter(|| {
            seed += 1;
            let r = session.request(graph, &[format!("smooth.seed={seed}")], &[]);
            session.run(&r, &warm).unwrap()
        })
    });
    group.finish();
}

fn single_image(c: &mut Criterion) {
    let session = session();
    let graph = concat!(env!("CARGO_MANIFEST_DIR"), "/graphs/single-image.ron");
    let out = tempfile::tempdir().unwrap();
    let cold = RunConfig { no_cache: true, out_dir: Some(out.path().to_path_buf()), ..Default::default() };
    let request = session.request(graph, &[], &[]);
    let run = session.run(&request, &cold).unwrap();
    let total: f64 = run.report.nodes.iter().map(|n| n.seconds).sum();
    let mut shares: Vec<(String, f64)> = run.report.nodes.iter().map(|n| (n.id.clone(), n.seconds)).collect();
    shares.sort_by(|a, b| b.1.total_cmp(&a.1));
    eprintln!("single-image graph, one cold run: node seconds (share of their sum, {total:.3} s)");
    for (id, s) in shares.iter().take(8) {
        eprintln!("  {id:<14} {s:.4} s  {:5.1} %", 100.0 * s / total);
    }
    let mut group = c.benchmark_group("single-image graph");
    group.sample_size(10);
    group.bench_function("cold cache", |b| b.iter(|| session.run(&request, &cold).unwrap()));
    group.finish();
}

criterion_group!(benches, controlled, single_image);
criterion_main!(benches);
