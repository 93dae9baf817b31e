//! Benchmarks of the `render` node on a 200 x 200 sphere of radius 12 mm with 0.14 mm
//! pixels (about 23,000 object pixels): a raw 30-bin piecewise-constant profile, the same
//! kind of profile smoothed into a 32-knot Hermite curve, and the marble dipole, each
//! through the far-field approximation (the default) and the exact all-pairs sum
//! (`exact: true`).
//!
//! `cargo bench -p bssrdf-nodes --bench render -- --warm-up-time 1 --measurement-time 5`

mod common;

use bssrdf_api::{Basis, BasisKind, ChannelProfile, DistanceUnit, HermiteCurve, Profile, Value};
use bssrdf_nodes::render::analytic_surface::AnalyticSurface;
use bssrdf_nodes::render::dipole_profile::DipoleProfile;
use bssrdf_nodes::render::known_light::KnownLight;
use bssrdf_nodes::render::render::Render;
use common::run;
use criterion::{criterion_group, criterion_main, Criterion};

fn num(x: f64) -> ron::Value {
    ron::Value::Number(x.into())
}

fn bench(c: &mut Criterion) {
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
}

criterion_group!(benches, bench);
criterion_main!(benches);
