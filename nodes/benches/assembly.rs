//! Benchmarks of the pair kernel on the controlled capture's size: a 200 x 200 sphere of
//! 0.14 mm pixels (about 16,000 object pixels, 2 x 16k x 16k pairs per pass, of which the
//! histogram kernels visit those with a lit point), through the nodes as the engine runs them:
//! the assembly with its far field (the default) and with every pair summed (`/exact`).
//!
//! `cargo bench -p bssrdf-nodes --bench assembly -- --warm-up-time 1 --measurement-time 3`

mod common;

use bssrdf_api::Value;
use bssrdf_nodes::assemble::irradiance_maps::IrradianceMaps;
use bssrdf_nodes::assemble::legendre_basis::LegendreBasis;
use bssrdf_nodes::assemble::piecewise_constant_basis::PiecewiseConstantBasis;
use bssrdf_nodes::pairs::{LitPoints, Sources, WeightBasis};
use bssrdf_nodes::render::analytic_surface::AnalyticSurface;
use bssrdf_nodes::render::dipole_profile::DipoleProfile;
use bssrdf_nodes::render::known_light::KnownLight;
use bssrdf_nodes::render::render::Render;
use common::run;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn bench(c: &mut Criterion) {
    // Figures are only comparable on the same CPU and instruction set: say which.
    eprintln!("CPU: {}", bssrdf_nodes::pairs::describe_cpu());
    let geometry = run(&AnalyticSurface, &[], &[]);
    let (surface, matte) = (&geometry["surface"], &geometry["matte"]);
    let key = ron::Value::Seq(vec![
        ron::Value::Number((-0.45).into()),
        ron::Value::Number(0.45.into()),
        ron::Value::Number(0.77.into()),
    ]);
    let lights = &run(&KnownLight, &[("direction", key)], &[])["lights"];
    let irradiance = &run(&IrradianceMaps, &[], &[("surface", surface), ("lights", lights)])["irradiance"];
    let profile = &run(&DipoleProfile, &[("material", ron::Value::String("marble".into()))], &[])["profile"];
    let render_inputs = [("profile", profile), ("surface", surface), ("lights", lights)];
    let image = &run(&Render, &[], &render_inputs)["image"];
    let Value::Mask(m) = matte else { panic!("matte is a mask") };
    let n = m.data.iter().filter(|&&x| x).count() as u64;
    let pairs = 2 * n * n;
    let (Value::Surface(surf), Value::Irradiance(irr)) = (surface, irradiance) else {
        panic!("surface and irradiance")
    };
    let src = Sources::new(surf, irr);
    let lit = LitPoints::new(&src, &WeightBasis::new(&src)).len as u64;
    // Throughput counts all 2 n^2 pairs of Eq. 7; the histogram kernels visit n x lit of
    // them (a pair with an unlit point adds zero).
    eprintln!("{n} object pixels, {pairs} pairs per pass; {lit} lit points, so {} pairs visited", n * lit);

    let mut group = c.benchmark_group("pairs");
    group.throughput(Throughput::Elements(pairs));
    group.sample_size(10);
    let assembly_inputs = [("image", image), ("usable", matte), ("surface", surface), ("irradiance", irradiance)];
    // The default far field, and every pair summed (`exact`).
    for exact in [false, true] {
        for projection in [true, false] {
            let rows = if projection { "projection" } else { "rows_only" };
            let name = format!("piecewise_constant/{rows}{}", if exact { "/exact" } else { "" });
            let params = [("projection", ron::Value::Bool(projection)), ("exact", ron::Value::Bool(exact))];
            group.bench_function(name, |b| b.iter(|| run(&PiecewiseConstantBasis, &params, &assembly_inputs)));
        }
    }
    // A smooth basis at Table 1's largest size: the same histogram, then each function's
    // tangent on every fine bin.
    group.bench_function("legendre_30/projection", |b| {
        b.iter(|| run(&LegendreBasis, &[("count", ron::Value::Number(30.into()))], &assembly_inputs))
    });
    group.bench_function("render/dipole", |b| b.iter(|| run(&Render, &[], &render_inputs)));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
