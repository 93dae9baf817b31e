//! `piecewise_constant_basis`: the paper's basis (Section 3.1), m indicator functions of
//! uniform bins over [0, R); assembly is a histogram of pair distances weighted by K.

use bssrdf_api::{BasisKind, Node};

use super::system::assembly_node_methods;

pub struct PiecewiseConstantBasis;

impl Node for PiecewiseConstantBasis {
    fn kind(&self) -> &'static str {
        "piecewise_constant_basis"
    }

    fn doc(&self) -> &'static str {
        "Assembles the linear system A X = B of Eq. 7-9 for m piecewise-constant basis functions, the \
         indicators of uniform bins [h R/m, (h+1) R/m): for every usable pixel i, a_ih = Ft_i/pi * sum over \
         all object pixels j of K_j [r_ij in bin h] + Kb_j [rb_ij in bin h], with K = E dA from the \
         irradiance maps and b_i the pixel's radiance. The sum runs over every pixel pair, front and back: \
         near pairs exactly, and tiles of sources far from a square of receivers through their weight and \
         moments, spread over the bins the way their points straddle them (`exact: true` sums every pair \
         exactly). Assumes the orthographic view, distant lights and the back of the surface (by default the \
         front mirrored through z = 0). With `projection`, also bins the pair kernel onto fine \
         log-spaced distances for fitting analytic profiles to the same data."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(
            4,
            &[
                crate::pairs::VERSION,
                crate::assemble::system::VERSION,
                crate::optics::VERSION,
                crate::assemble::irradiance_maps::VERSION,
                crate::render::render::VERSION,
            ],
        )
    }

    assembly_node_methods!(BasisKind::PiecewiseConstant);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::irradiance_maps;
    use crate::assemble::system::tests::{brute_rows, small_problem, F32_SUMS};
    use crate::assemble::system::{assemble, Assembled};
    use crate::optics::material;
    use crate::pairs::testing::{int, key_light, num, params, run, sphere};
    use crate::pairs::{Receivers, Sources};
    use crate::render::render::{forward, profile_table};
    use bssrdf_api::{Basis, ChannelProfile, Grid, ImageValue, LinearSystem, MaskValue, Scalar, Surface, Value};

    fn rows(s: &Surface, irr: &bssrdf_api::Irradiance, receivers: &[u32], basis: Basis, projection: bool) -> Assembled {
        let src = Sources::new(s, irr);
        let rec = Receivers::new(s, irr, receivers.to_vec());
        assemble(s, &src, &rec, basis, projection, true, &bssrdf_api::Progress::silent())
    }

    #[test]
    fn rows_are_the_exact_histogram_of_eval_all() {
        let (s, irr, receivers) = small_problem(26);
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 17, radius: 5.3 };
        let same = brute_rows(&s, &irr, &receivers, &basis, true);
        let exact = brute_rows(&s, &irr, &receivers, &basis, false);
        let src = Sources::new(&s, &irr);
        let k_max = src.kf.iter().chain(&src.kb).flat_map(|k| k.iter().copied()).fold(0.0, f64::max) / 3.0;
        for projection in [false, true] {
            let fast = rows(&s, &irr, &receivers, basis, projection).rows;
            // The histogram adds in f32: entries agree to a few parts in 10^7. A pair exactly on
            // a bin edge may fall either side with f32 distances: allow a few entries to differ
            // by one pair's weight, none by more.
            let mut moved = 0;
            for (f, b) in fast.iter().zip(&same) {
                let d = (f - b).abs();
                if d > F32_SUMS * b.abs().max(1e-9) {
                    moved += 1;
                    assert!(d <= 1.01 * k_max, "{f} vs {b}");
                }
            }
            assert!(moved * 200 <= fast.len(), "{moved} of {} entries differ", fast.len());
            // Row sums over all bins do not care which side of an edge a pair falls.
            for (f, b) in fast.chunks(17).zip(exact.chunks(17)) {
                let (sf, sb): (f64, f64) = (f.iter().sum(), b.iter().sum());
                assert!((sf - sb).abs() <= 1e-5 * sb + 1.01 * k_max, "{sf} vs {sb}");
            }
        }
    }

    /// The assembly reports its progress by receivers, and ends at the total.
    #[test]
    fn assembly_reports_progress_up_to_every_receiver() {
        struct Record(std::sync::Mutex<Vec<(u64, u64)>>);
        impl bssrdf_api::ProgressSink for Record {
            fn report(&self, done: u64, total: u64) {
                self.0.lock().unwrap().push((done, total));
            }
        }
        let (s, irr, receivers) = small_problem(40);
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, receivers.clone());
        let sink = Record(std::sync::Mutex::new(Vec::new()));
        let params = bssrdf_api::Params::default();
        let inputs = std::collections::BTreeMap::new();
        let ctx = bssrdf_api::RunContext::new("basis", &params, &inputs).with_progress(&sink);
        let progress = ctx.progress(rec.len() as u64);
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 8, radius: 5.0 };
        assemble(&s, &src, &rec, basis, true, true, &progress);
        let reports = sink.0.into_inner().unwrap();
        assert!(reports.len() > 1, "{reports:?}");
        assert!(reports.iter().all(|&(done, total)| total == receivers.len() as u64 && done <= total));
        assert_eq!(reports.iter().map(|r| r.0).max(), Some(receivers.len() as u64));
    }

    #[test]
    fn rows_of_coloured_lights_match_the_brute_force_sums() {
        // Two and three lights of different colours need two and three weight channels.
        let s = crate::pairs::testing::bumpy(22, 0.31);
        let receivers: Vec<u32> = (0..s.mask.len()).filter(|&p| s.mask.data[p]).map(|p| p as u32).collect();
        let light = |direction, intensity| bssrdf_api::Light { direction, intensity };
        let sets = [
            vec![light([0.3, 0.2, 0.93], [1.0, 0.1, 0.0]), light([0.9, 0.0, 0.44], [0.0, 0.4, 1.0])],
            vec![
                light([0.3, 0.2, 0.93], [1.0, 0.2, 0.0]),
                light([0.9, 0.0, 0.44], [0.0, 1.0, 0.3]),
                light([-0.2, 0.5, -0.84], [0.2, 0.0, 1.0]),
            ],
        ];
        for (set, rank) in sets.into_iter().zip([2, 3]) {
            let dirs = irradiance_maps::light_directions(&bssrdf_api::LightSet { lights: set }, "lights").unwrap();
            let irr = irradiance_maps::compute(&s, &dirs, 1.3);
            assert_eq!(crate::pairs::WeightBasis::new(&Sources::new(&s, &irr)).rank(), rank);
            let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 11, radius: 40.0 };
            let exact = brute_rows(&s, &irr, &receivers, &basis, true);
            for projection in [false, true] {
                let fast = rows(&s, &irr, &receivers, basis, projection).rows;
                crate::assemble::system::tests::assert_rows_match(&fast, &exact, 11, F32_SUMS);
            }
        }
    }

    #[test]
    fn projection_reproduces_a_transpose_b_of_a_dipole_render() {
        let s = sphere(48, 0.25, 5.8);
        let lights = irradiance_maps::light_directions(&key_light(), "lights").unwrap();
        let irr = irradiance_maps::compute(&s, &lights, 1.3);
        let receivers: Vec<u32> =
            (0..s.mask.len()).filter(|&p| s.mask.data[p] && p % 5 != 0).map(|p| p as u32).collect();
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 20, radius: 9.0 };
        let out = rows(&s, &irr, &receivers, basis, true);
        let proj = out.projection.expect("projection requested");
        let src = Sources::new(&s, &irr);
        let rec = Receivers::new(&s, &irr, receivers.clone());
        let mut worst = 0f64;
        for name in ["potato", "marble", "ketchup"] {
            let dip = material(name).unwrap().dipoles(1.3);
            let channels: Vec<ChannelProfile> =
                dip.iter().map(|d| ChannelProfile { dipole: Some(*d), ..Default::default() }).collect();
            let table = profile_table(&channels, s.pixel_size, src.max_distance_px().powi(2));
            let b = forward(&src, &rec, &table, &bssrdf_api::Progress::silent());
            for c in 0..3 {
                let p = &proj[c];
                for h in 0..20 {
                    let atb: f64 = (0..receivers.len()).map(|i| out.rows[(i * 3 + c) * 20 + h] * b[i][c]).sum();
                    let approx: f64 =
                        (0..p.weight.cols).map(|k| p.weight.get(h, k) * dip[c].rd(p.centroid.get(h, k))).sum();
                    let rel = (approx - atb).abs() / atb.abs();
                    worst = worst.max(rel);
                    assert!(rel < 1e-3, "{name} channel {c} h {h}: {approx} vs {atb} ({rel:.1e})");
                }
            }
        }
        println!("largest relative error of the projection: {worst:.1e}");
        // Weights are the rows' projections: summed over k they give sum_i a_ih Ft_i/pi sum_j K.
        let totals: Vec<f64> = (0..receivers.len())
            .map(|i| {
                let p = receivers[i] as usize;
                let ft = irr.exit_transmittance.data[p] as f64 / std::f64::consts::PI;
                ft * src.kf.iter().chain(&src.kb).map(|k| k[0]).sum::<f64>()
            })
            .collect();
        for h in 0..20 {
            let want: f64 = (0..receivers.len()).map(|i| out.rows[i * 60 + h] * totals[i]).sum();
            let got: f64 = proj[0].weight.row(h).iter().sum();
            assert!((got - want).abs() <= F32_SUMS * want.abs(), "h {h}: {got} vs {want}");
        }
    }

    fn inputs(s: &Surface, usable: Grid<bool>, image: Grid<[f32; 3]>) -> Vec<(&'static str, Value)> {
        let lights = irradiance_maps::light_directions(&key_light(), "lights").unwrap();
        vec![
            ("image", Value::Image(ImageValue(image))),
            ("usable", Value::Mask(MaskValue(usable))),
            ("surface", s.clone().into()),
            ("irradiance", Value::Irradiance(irradiance_maps::compute(s, &lights, 1.3))),
        ]
    }

    #[test]
    fn the_node_packages_rows_radiance_and_receivers() {
        let s = sphere(30, 0.3, 4.0);
        let usable =
            Grid { data: s.mask.data.iter().enumerate().map(|(p, m)| *m && p % 2 == 0).collect(), ..s.mask.clone() };
        let image = Grid { data: (0..900).map(|p| [p as f32, 2.0 * p as f32, 0.5]).collect(), width: 30, height: 30 };
        let out = run(&PiecewiseConstantBasis, &[("count", int(8))], inputs(&s, usable.clone(), image)).unwrap();
        let Value::System(sys) = &out["system"] else { panic!("not a system") };
        let sys: &LinearSystem = sys;
        let width = crate::pairs::mask_width_px(&s.mask) as f64 * 0.3;
        assert_eq!(sys.basis, Basis { kind: BasisKind::PiecewiseConstant, count: 8, radius: width });
        let want: Vec<u32> = (0..900).filter(|&p| usable.data[p as usize]).collect();
        assert_eq!(sys.receivers, want);
        assert_eq!((sys.width, sys.height, sys.channels.len()), (30, 30, 3));
        for (c, ch) in sys.channels.iter().enumerate() {
            assert_eq!((ch.a.rows, ch.a.cols), (want.len(), 8));
            assert_eq!(ch.b[3], [want[3] as f64, 2.0 * want[3] as f64, 0.5][c]);
            assert!(ch.a.data.iter().all(|v| v.is_finite() && *v >= 0.0));
            assert!(ch.projection.is_some());
        }
        let out = run(
            &PiecewiseConstantBasis,
            &[("projection", ron::Value::Bool(false))],
            inputs(&s, usable, Grid::filled(30, 30, [1.0; 3])),
        )
        .unwrap();
        let Value::System(sys) = &out["system"] else { panic!() };
        assert!(sys.channels.iter().all(|c| c.projection.is_none()));
    }

    #[test]
    fn bad_inputs_and_parameters_are_named() {
        let s = sphere(20, 0.3, 2.5);
        let ok_usable = s.mask.clone();
        let img = Grid::filled(20, 20, [1.0f32; 3]);
        let e = run(&PiecewiseConstantBasis, &[], inputs(&s, ok_usable.clone(), Grid::filled(21, 20, [1.0; 3])))
            .unwrap_err();
        assert!(e.message.contains("input `image`"), "{e}");
        let e = run(&PiecewiseConstantBasis, &[], inputs(&s, Grid::filled(20, 19, true), img.clone())).unwrap_err();
        assert!(e.message.contains("input `usable`"), "{e}");
        let e = run(&PiecewiseConstantBasis, &[], inputs(&s, Grid::filled(20, 20, false), img.clone())).unwrap_err();
        assert!(e.message.contains("input `usable`") && e.message.contains("no usable pixel"), "{e}");
        let e = run(&PiecewiseConstantBasis, &[], inputs(&s, Grid::filled(20, 20, true), img.clone())).unwrap_err();
        assert!(e.message.contains("outside"), "{e}");
        let mut nan = img.clone();
        nan.data[210] = [f32::NAN; 3];
        let e = run(&PiecewiseConstantBasis, &[], inputs(&s, ok_usable.clone(), nan)).unwrap_err();
        assert!(e.message.contains("input `image`"), "{e}");
        let mut small = inputs(&s, ok_usable, img);
        small[3].1 = Value::Scalar(Scalar(1.0));
        let e = run(&PiecewiseConstantBasis, &[], small).unwrap_err();
        assert!(e.message.contains("input `irradiance`"), "{e}");
        for (name, v) in [("count", int(0)), ("count", int(100_000)), ("radius", num(-1.0)), ("radius", num(f64::NAN))]
        {
            let e = PiecewiseConstantBasis.check_params(&params(&PiecewiseConstantBasis, &[(name, v)])).unwrap_err();
            assert!(e.message.contains(&format!("parameter `{name}`")), "{e}");
        }
    }
}
