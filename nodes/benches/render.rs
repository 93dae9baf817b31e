//! Benchmarks of the `render` node on a 200 x 200 sphere of radius 12 mm with 0.14 mm
//! pixels (about 23,000 object pixels): a raw 30-bin piecewise-constant profile, the same
//! kind of profile smoothed into a 32-knot Hermite curve, and the marble dipole, each
//! through the far-field approximation (the default) and the exact all-pairs sum
//! (`exact: true`).
//!
//! `report_spheres`: the report's six sphere renders (10 and 40 mm spheres at 128 px under
//! its three lights, the marble dipole) by six `render` runs, as the report made them
//! before, and by `sphere_radiosity`, as it makes them now; and the whole `save_report`
//! node with only a profile connected.
//!
//! `cargo bench -p bssrdf-nodes --bench render -- --warm-up-time 1 --measurement-time 5`

mod common;

use bssrdf_api::{Basis, BasisKind, ChannelProfile, DistanceUnit, HermiteCurve, Light, LightSet, Profile, Value};
use bssrdf_nodes::io::save_report::SaveReport;
use bssrdf_nodes::render::analytic_surface::AnalyticSurface;
use bssrdf_nodes::render::dipole_profile::DipoleProfile;
use bssrdf_nodes::render::known_light::KnownLight;
use bssrdf_nodes::render::render::Render;
use bssrdf_nodes::render::sphere_radiosity::{degree, render_sphere, Transmission};
use common::run;
use criterion::{criterion_group, criterion_main, Criterion};
use rayon::prelude::*;

fn num(x: f64) -> ron::Value {
    ron::Value::Number(x.into())
}

fn bench(c: &mut Criterion) {
    // Figures are only comparable on the same CPU and instruction set: say which.
    eprintln!("CPU: {}", bssrdf_nodes::pairs::describe_cpu());
    let sphere = [
        ("shape", ron::Value::String("sphere".into())),
        ("radii", ron::Value::Seq(vec![num(12.0), num(12.0), num(12.0)])),
        ("width", ron::Value::Number(200.into())),
        ("height", ron::Value::Number(200.into())),
        ("mm_per_pixel", num(0.14)),
    ];
    let geometry = run(&AnalyticSurface, &sphere, &[]);
    let surface = &geometry["surface"];
    let key = ron::Value::Seq(vec![num(-0.45), num(0.45), num(0.77)]);
    let lights = &run(&KnownLight, &[("direction", key)], &[])["lights"];
    let dipole = &run(&DipoleProfile, &[("material", ron::Value::String("marble".into()))], &[])["profile"];
    // 30 bins of 0.5 mm, decaying like a translucent material's profile.
    let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 30, radius: 15.0 };
    let raw = Value::Profile(Profile {
        unit: DistanceUnit::Mm,
        channels: (0..3)
            .map(|c| {
                let w = (0..30).map(|h| (-(h as f64) * 0.25 * (c + 1) as f64).exp()).collect();
                ChannelProfile { raw: Some((basis, w)), ..Default::default() }
            })
            .collect(),
    });
    // The same profile smoothed as `anneal_hermite` lays it out: knots at 0, half a bin,
    // then every bin edge.
    let knots: Vec<f64> = [0.0, 0.25].into_iter().chain((1..=30).map(|h| h as f64 * 0.5)).collect();
    let smooth = Value::Profile(Profile {
        unit: DistanceUnit::Mm,
        channels: (0..3)
            .map(|c| {
                let rate = 0.5 * (c + 1) as f64;
                let values = knots.iter().map(|r| (-r * rate).exp()).collect();
                let slopes = knots.iter().map(|r| -rate * (-r * rate).exp()).collect();
                ChannelProfile {
                    smooth: Some(HermiteCurve { knots: knots.clone(), values, slopes }),
                    ..Default::default()
                }
            })
            .collect(),
    });
    let Value::Mask(m) = &geometry["matte"] else { panic!("matte is a mask") };
    eprintln!("{} object pixels", m.data.iter().filter(|&&x| x).count());

    let mut group = c.benchmark_group("render_200");
    group.sample_size(10);
    for (name, profile) in [("piecewise_constant_30", &raw), ("hermite_30", &smooth), ("dipole_marble", dipole)] {
        let inputs = [("profile", profile), ("surface", surface), ("lights", lights)];
        for exact in [false, true] {
            let id = format!("{name}/{}", if exact { "exact" } else { "fast" });
            group.bench_function(id, |b| b.iter(|| run(&Render, &[("exact", ron::Value::Bool(exact))], &inputs)));
        }
    }
    group.finish();
    report_spheres(c, dipole);
}

fn report_spheres(c: &mut Criterion, profile: &Value) {
    let Value::Profile(p) = profile else { panic!("a profile") };
    let lights: Vec<([f64; 3], [f64; 3])> = [[-0.35, 0.35, 0.868], [0.995, 0.0, 0.1], [0.3, 0.4, -0.866]]
        .iter()
        .map(|d: &[f64; 3]| {
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            (d.map(|v| v / n), [1.0; 3])
        })
        .collect();
    let light_sets: Vec<Value> = lights
        .iter()
        .map(|(d, i)| Value::LightSet(LightSet { lights: vec![Light { direction: *d, intensity: *i }] }))
        .collect();
    // The report's spheres: the diameter spans 90% of 128 pixels.
    let spheres: Vec<(Value, f64)> = [10.0, 40.0]
        .iter()
        .map(|&d: &f64| {
            let params = [
                ("shape", ron::Value::String("sphere".into())),
                ("radii", ron::Value::Seq(vec![num(d / 2.0); 3])),
                ("width", ron::Value::Number(128.into())),
                ("height", ron::Value::Number(128.into())),
                ("mm_per_pixel", num(d / (0.9 * 128.0))),
            ];
            (run(&AnalyticSurface, &params, &[])["surface"].clone(), d / 2.0)
        })
        .collect();
    let Value::Surface(first) = &spheres[0].0 else { panic!("a surface") };
    let l = degree(spheres[0].1, first.pixel_size);
    let mut group = c.benchmark_group("report_spheres");
    group.sample_size(10);
    group.bench_function("render_x6", |b| {
        b.iter(|| {
            spheres
                .par_iter()
                .map(|(s, _)| {
                    light_sets
                        .par_iter()
                        .map(|l| run(&Render, &[], &[("profile", profile), ("surface", s), ("lights", l)]))
                        .collect::<Vec<_>>()
                })
                .collect::<Vec<_>>()
        })
    });
    group.bench_function("sphere_radiosity_x6", |b| {
        b.iter(|| {
            let tr = Transmission::new(1.3, l).expect("eta is valid");
            spheres
                .par_iter()
                .map(|(s, r)| {
                    let Value::Surface(s) = s else { panic!("a surface") };
                    render_sphere(s, *r, p, &lights, &tr).expect("the sphere renders")
                })
                .collect::<Vec<_>>()
        })
    });
    group.bench_function("save_report_profile_only", |b| b.iter(|| run(&SaveReport, &[], &[("profile", profile)])));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
