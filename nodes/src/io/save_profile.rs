//! `save_profile`: a profile as JSON samples plus a PNG plot.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    ChannelProfile, Files, Node, NodeError, OutputFile, ParamSpec, Params, PortSpec, Profile, RunContext, Value,
    ValueType,
};
use serde::Deserialize;
use serde_json::json;

use crate::plot;

pub struct SaveProfile;

#[derive(Deserialize)]
struct P {
    name: String,
    log_scale: bool,
    samples: i64,
}

const MAX_SAMPLES: i64 = 1_000_000;

impl P {
    fn check(&self) -> Result<(String, usize), NodeError> {
        let name = super::output_name("name", &self.name)?;
        if !(2..=MAX_SAMPLES).contains(&self.samples) {
            return Err(NodeError::param("samples", format!("{} is outside [2, {MAX_SAMPLES}]", self.samples)));
        }
        Ok((name, self.samples as usize))
    }
}

/// How many transport mean free paths a dipole-only plot may span: 8 / sigma_tr alone is
/// hundreds of mm for a material that barely absorbs, where Rd is long negligible.
const DIPOLE_MAX_FREE_PATHS: f64 = 50.0;

fn dipole_extent(channel: &ChannelProfile) -> Option<f64> {
    let d = channel.dipole?;
    let by_tr = 8.0 / d.sigma_tr();
    let cap = DIPOLE_MAX_FREE_PATHS / d.sigma_t_prime();
    [by_tr.min(cap), by_tr, cap].into_iter().find(|x| x.is_finite() && *x > 0.0)
}

/// The range [0, support] over which channel `c` is sampled: the smooth curve's last knot,
/// else the raw basis radius, else (a dipole alone has infinite support) the widest finite
/// support of the other channels, so all channels share one axis, else 8 / sigma_tr capped
/// at [`DIPOLE_MAX_FREE_PATHS`] mean free paths.
pub(crate) fn sample_support(profile: &Profile, c: usize) -> f64 {
    let finite = |ch: &ChannelProfile| {
        let s = match (&ch.smooth, &ch.raw) {
            (Some(curve), _) => curve.knots.last().copied(),
            (None, Some((basis, _))) => Some(basis.radius),
            (None, None) => None,
        };
        s.filter(|s| s.is_finite() && *s > 0.0)
    };
    if let Some(s) = finite(&profile.channels[c]) {
        return s;
    }
    let others = profile.channels.iter().filter_map(finite).fold(0.0, f64::max);
    if others > 0.0 {
        return others;
    }
    dipole_extent(&profile.channels[c])
        .or_else(|| profile.channels.iter().filter_map(dipole_extent).reduce(f64::max))
        .unwrap_or(1.0)
}

/// `samples` uniform distances over [0, support] and Rd at each ([`sample_at`]).
pub(crate) fn sample_channel(profile: &Profile, c: usize, samples: usize) -> (Vec<f64>, Vec<f64>) {
    let support = sample_support(profile, c);
    let r: Vec<f64> = (0..samples).map(|i| support * i as f64 / (samples - 1) as f64).collect();
    let rd = sample_at(&profile.channels[c], &r);
    (r, rd)
}

/// Rd of `channel` at increasing distances `r`, as every writer of sampled profiles gives it.
///
/// The smooth curve and the dipole are non-increasing, but rounding in their evaluation can
/// raise a sample on a flat stretch by an ulp; a running minimum keeps the samples exactly
/// non-increasing, as the representation is. A raw expansion is sampled as it is.
pub(crate) fn sample_at(channel: &ChannelProfile, r: &[f64]) -> Vec<f64> {
    let mut rd: Vec<f64> = r.iter().map(|&r| channel.eval(r)).collect();
    if channel.smooth.is_some() || channel.dipole.is_some() {
        for i in 1..rd.len() {
            rd[i] = rd[i].min(rd[i - 1]);
        }
    }
    rd
}

/// Which representation `ChannelProfile::eval` used, so a reader can restore the same one.
pub(crate) fn rd_source(channel: &ChannelProfile) -> &'static str {
    if channel.smooth.is_some() {
        "smooth"
    } else if channel.dipole.is_some() {
        "dipole"
    } else if channel.raw.is_some() {
        "raw"
    } else {
        "none"
    }
}

pub(crate) fn channel_name(c: usize) -> String {
    plot::CHANNEL_NAMES.get(c).map(|s| s.to_string()).unwrap_or_else(|| format!("c{c}"))
}

/// The profile.json document (see the module's node doc for the contract).
pub(crate) fn profile_json(profile: &Profile, samples: &[(Vec<f64>, Vec<f64>)]) -> serde_json::Value {
    let channels: Vec<serde_json::Value> = profile
        .channels
        .iter()
        .zip(samples)
        .enumerate()
        .map(|(c, (channel, (r, rd)))| {
            let mut o = json!({
                "channel": channel_name(c),
                "r": r,
                "rd": rd,
                "rd_source": rd_source(channel),
                "raw_bins": channel.raw.as_ref().map(|(_, w)| w.clone()).unwrap_or_default(),
            });
            if let Some((basis, _)) = &channel.raw {
                o["basis"] = json!(basis);
            }
            if let Some(d) = &channel.dipole {
                o["dipole"] = json!({"sigma_s_prime": d.sigma_s_prime, "sigma_a": d.sigma_a, "eta": d.eta});
            }
            o
        })
        .collect();
    json!({"distance_unit": profile.unit.as_str(), "channels": channels})
}

impl Node for SaveProfile {
    fn kind(&self) -> &'static str {
        "save_profile"
    }
    fn doc(&self) -> &'static str {
        "Save a diffusion profile as `{name}.json` and a plot `{name}.png`. The JSON holds \
         `distance_unit` and per channel (r, g, b): `samples` distances `r` uniform over \
         [0, support] with `rd` = Rd(r) of the best representation (smooth curve, else dipole, \
         else raw expansion; named by `rd_source`), `raw_bins` (the solver's weights, [] if \
         none), `basis` and `dipole` when present. The support is the smooth curve's last knot, \
         else the basis radius; a dipole alone uses the other channels' support, else 8/sigma_tr \
         capped at 50 mean free paths. The plot shows the raw bins as steps (markers for other \
         bases) and the sampled curve, optionally on a log y axis that leaves out values <= 0."
    }
    fn version(&self) -> u32 {
        // 3: a log plot drawn linear is a warning of the result.
        bssrdf_api::compose_version(3, &[crate::plot::VERSION])
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("profile", ValueType::Profile, "the profile to save")]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("files", ValueType::Files, "{name}.json and {name}.png")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::string("name", "profile", "file name without extension, relative to the output folder"),
            ParamSpec::bool("log_scale", false, "plot Rd on a logarithmic axis"),
            ParamSpec::int("samples", 256, "number of uniform samples of Rd per channel (at least 2)"),
        ]
    }
    fn output_files(&self, params: &Params) -> Vec<String> {
        super::declared_files(params, |p: P| {
            p.check().map(|(name, _)| vec![format!("{name}.json"), format!("{name}.png")])
        })
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        let (name, n) = p.check()?;
        let profile = ctx.input::<Profile>("profile")?;
        if profile.channels.is_empty() {
            return Err(NodeError::input("profile", "has no channels; connect the output of a solve or fit node"));
        }
        let samples: Vec<_> = (0..profile.channels.len()).map(|c| sample_channel(profile, c, n)).collect();
        let text = serde_json::to_string_pretty(&profile_json(profile, &samples))
            .map_err(|e| NodeError::new(format!("cannot encode {name}.json: {e}")))?;
        let chart = plot::profile_plot(profile, &samples, p.log_scale, &name);
        let (png, warning) = plot::render_png(&chart, plot::WIDTH, plot::HEIGHT)?;
        if let Some(warning) = warning {
            ctx.warn(format!("{name}.png: {warning} Or set `log_scale: false`."));
        }
        Ok(Outputs::from([(
            "files".to_string(),
            Value::from(Files(vec![
                OutputFile { name: format!("{name}.json"), bytes: text.into_bytes() },
                OutputFile { name: format!("{name}.png"), bytes: png },
            ])),
        )]))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::io::testutil::{run, s};
    use bssrdf_api::{Basis, BasisKind, DipoleParams, DistanceUnit, HermiteCurve};

    /// Raw bins, a smooth curve and a dipole per channel, as a fit would leave them.
    pub(crate) fn full_profile() -> Profile {
        let basis = Basis { kind: BasisKind::PiecewiseConstant, count: 20, radius: 20.0 };
        let channels = (0..3)
            .map(|c| {
                let d =
                    DipoleParams { sigma_s_prime: 2.0 + 0.3 * c as f64, sigma_a: 0.003 + 0.02 * c as f64, eta: 1.3 };
                let weights: Vec<f64> =
                    (0..20).map(|h| d.rd(basis.bin_center(h)) * (1.0 + 0.1 * (h % 3) as f64)).collect();
                let knots: Vec<f64> = (0..=20).map(|k| k as f64 * 0.9).collect();
                let values: Vec<f64> = knots.iter().map(|&r| d.rd(r)).collect();
                let slopes = crate::io::load_profile::monotone_slopes(&knots, &values);
                ChannelProfile {
                    raw: Some((basis, weights)),
                    smooth: Some(HermiteCurve { knots, values, slopes }),
                    dipole: Some(d),
                }
            })
            .collect();
        Profile { unit: DistanceUnit::Mm, channels }
    }

    pub(crate) fn save(profile: Profile, set: &[(&str, ron::Value)]) -> Files {
        let out = run(&SaveProfile, set, vec![("profile", Value::from(profile))]).unwrap();
        match &out["files"] {
            Value::Files(f) => f.clone(),
            v => panic!("{:?}", v.value_type()),
        }
    }

    #[test]
    fn written_samples_of_a_curve_with_flat_stretches_never_rise() {
        // A monotone curve whose flat stretches evaluate an ulp high here and there, as the
        // smoothing leaves them: h00 v + h01 v is not always exactly v.
        let knots: Vec<f64> = (0..=12).map(|k| k as f64 * 0.25).collect();
        let values: Vec<f64> = knots
            .iter()
            .map(|&r| {
                if r < 1.0 {
                    0.9 - 0.5 * r
                } else if r < 2.5 {
                    0.16040514549752602
                } else {
                    0.0
                }
            })
            .collect();
        let slopes = crate::io::load_profile::monotone_slopes(&knots, &values);
        let curve = HermiteCurve { knots, values, slopes };
        let channel = ChannelProfile { raw: None, smooth: Some(curve), dipole: None };
        let profile = Profile { unit: DistanceUnit::Mm, channels: vec![channel.clone(), channel.clone(), channel] };
        let samples = 4001;
        let direct: Vec<f64> = (0..samples).map(|i| profile.channels[0].eval(3.0 * i as f64 / 4000.0)).collect();
        assert!(direct.windows(2).any(|w| w[1] > w[0]), "the direct evaluation should rise by an ulp somewhere");
        let files = save(profile, &[("samples", ron::Value::Number(samples.into()))]);
        let json: serde_json::Value = serde_json::from_slice(&files.0[0].bytes).unwrap();
        for ch in json["channels"].as_array().unwrap() {
            let rd: Vec<f64> = ch["rd"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert_eq!(rd.len(), samples as usize);
            for (i, w) in rd.windows(2).enumerate() {
                assert!(w[1] <= w[0], "rd rises at sample {i}: {} -> {}", w[0], w[1]);
            }
            // The running minimum only removes rounding: every sample is within 1e-15 of the curve.
            for (a, b) in rd.iter().zip(&direct) {
                assert!((a - b).abs() <= 1e-15 * b.abs().max(1e-300), "{a} vs {b}");
            }
        }
    }

    #[test]
    fn json_follows_the_contract() {
        let profile = full_profile();
        let files = save(profile.clone(), &[("name", s("out/prof")), ("samples", ron::Value::Number(11.into()))]);
        assert_eq!(files.0.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), ["out/prof.json", "out/prof.png"]);
        let json: serde_json::Value = serde_json::from_slice(&files.0[0].bytes).unwrap();
        assert_eq!(json["distance_unit"], "mm");
        let ch = &json["channels"][1];
        assert_eq!(ch["channel"], "g");
        assert_eq!(ch["basis"], json!({"kind": "piecewise_constant", "count": 20, "radius": 20.0}));
        assert_eq!(ch["raw_bins"].as_array().unwrap().len(), 20);
        let r = ch["r"].as_array().unwrap();
        assert_eq!(r.len(), 11);
        // Support is the smooth curve's last knot, 18.
        assert_eq!(r[10].as_f64().unwrap(), 18.0);
        assert_eq!(ch["rd"][3].as_f64().unwrap(), profile.channels[1].eval(r[3].as_f64().unwrap()));
        assert_eq!(ch["dipole"]["sigma_a"].as_f64().unwrap(), profile.channels[1].dipole.unwrap().sigma_a);
    }

    #[test]
    fn dipole_only_support_is_finite_and_sensible() {
        let d = DipoleParams { sigma_s_prime: 2.29, sigma_a: 0.003, eta: 1.0 };
        let only = Profile {
            unit: DistanceUnit::Mm,
            channels: vec![ChannelProfile { dipole: Some(d), ..Default::default() }; 3],
        };
        let s0 = sample_support(&only, 0);
        assert!((s0 - 50.0 / 2.293).abs() < 1e-9, "{s0}");
        // A strongly absorbing dipole is cut at 8 / sigma_tr instead.
        let dark = DipoleParams { sigma_s_prime: 1.0, sigma_a: 1.0, eta: 1.3 };
        let p = Profile {
            unit: DistanceUnit::Mm,
            channels: vec![ChannelProfile { dipole: Some(dark), ..Default::default() }],
        };
        assert!((sample_support(&p, 0) - 8.0 / dark.sigma_tr()).abs() < 1e-12);
        // Next to a raw channel, the dipole shares its axis.
        let mut mixed = only.clone();
        mixed.channels[0] = full_profile().channels[0].clone();
        mixed.channels[0].smooth = None;
        assert_eq!(sample_support(&mixed, 2), 20.0);
        let files = save(only, &[("log_scale", ron::Value::Bool(true))]);
        let json: serde_json::Value = serde_json::from_slice(&files.0[0].bytes).unwrap();
        assert_eq!(json["channels"][0]["raw_bins"], json!([]));
        assert!(json["channels"][0].get("basis").is_none());
        assert_eq!(json["channels"][0]["rd_source"], "dipole");
    }

    #[test]
    fn plot_png_is_not_blank() {
        let files = save(full_profile(), &[]);
        let img = image::load_from_memory(&files.0[1].bytes).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (plot::WIDTH, plot::HEIGHT));
        assert!(img.pixels().filter(|p| p.0 != [255, 255, 255]).count() > 5000);
        if let Ok(dir) = std::env::var("BSSRDF_PLOT_DIR") {
            std::fs::write(format!("{dir}/profile.png"), &files.0[1].bytes).unwrap();
            let log = save(full_profile(), &[("log_scale", ron::Value::Bool(true))]);
            std::fs::write(format!("{dir}/profile_log.png"), &log.0[1].bytes).unwrap();
        }
    }

    #[test]
    fn bad_params_and_empty_profile() {
        let p = Profile { unit: DistanceUnit::Mm, channels: vec![] };
        let err = run(&SaveProfile, &[], vec![("profile", Value::from(p.clone()))]).unwrap_err().message;
        assert!(err.contains("input `profile`"), "{err}");
        let err =
            run(&SaveProfile, &[("samples", ron::Value::Number(1.into()))], vec![("profile", Value::from(p.clone()))])
                .unwrap_err()
                .message;
        assert!(err.contains("parameter `samples`"), "{err}");
        let err = run(&SaveProfile, &[("name", s("../x"))], vec![("profile", Value::from(p))]).unwrap_err().message;
        assert!(err.contains("parameter `name`"), "{err}");
        let err = run(&SaveProfile, &[], vec![]).unwrap_err().message;
        assert!(err.contains("input `profile`") && err.contains("not connected"), "{err}");
    }
}
