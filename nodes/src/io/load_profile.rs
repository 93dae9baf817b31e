//! `load_profile`: read back a profile.json written by `save_profile`.

use std::path::Path;

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Basis, ChannelProfile, DipoleParams, DistanceUnit, HermiteCurve, Node, NodeError, ParamSpec, Params, PortSpec,
    Profile, RunContext, Value, ValueType,
};
use serde::Deserialize;

pub struct LoadProfile;

#[derive(Deserialize)]
struct P {
    path: String,
}

impl P {
    fn check(&self) -> Result<std::path::PathBuf, NodeError> {
        super::required_path("path", &self.path, "a profile .json written by save_profile")
    }
}

/// One channel as save_profile writes it; unknown fields are ignored.
#[derive(Deserialize)]
struct JsonChannel {
    #[serde(default)]
    channel: Option<String>,
    r: Vec<f64>,
    rd: Vec<f64>,
    #[serde(default)]
    rd_source: Option<String>,
    #[serde(default)]
    raw_bins: Vec<f64>,
    #[serde(default)]
    basis: Option<Basis>,
    #[serde(default)]
    dipole: Option<DipoleParams>,
    /// The curve's own slopes at `r` (the `command` kind's files): the curve is then restored
    /// exactly instead of given monotone slopes.
    #[serde(default)]
    slopes: Option<Vec<f64>>,
}

#[derive(Deserialize)]
struct JsonProfile {
    distance_unit: DistanceUnit,
    channels: Vec<JsonChannel>,
}

/// Fritsch–Carlson slopes: a cubic Hermite interpolant through (x, y) with these slopes is
/// monotone wherever the data are, so a falling profile never overshoots below zero or
/// bounces between samples.
pub fn monotone_slopes(x: &[f64], y: &[f64]) -> Vec<f64> {
    let n = x.len().min(y.len());
    if n < 2 {
        return vec![0.0; n];
    }
    let delta: Vec<f64> = (0..n - 1).map(|k| (y[k + 1] - y[k]) / (x[k + 1] - x[k])).collect();
    let mut m = vec![0.0; n];
    m[0] = delta[0];
    m[n - 1] = delta[n - 2];
    for k in 1..n - 1 {
        m[k] = if delta[k - 1] * delta[k] <= 0.0 { 0.0 } else { 0.5 * (delta[k - 1] + delta[k]) };
    }
    for k in 0..n - 1 {
        if delta[k] == 0.0 {
            m[k] = 0.0;
            m[k + 1] = 0.0;
            continue;
        }
        let (a, b) = (m[k] / delta[k], m[k + 1] / delta[k]);
        // Endpoint slopes of the wrong sign would overshoot at once.
        if a < 0.0 {
            m[k] = 0.0;
        }
        if b < 0.0 {
            m[k + 1] = 0.0;
        }
        let s = a * a + b * b;
        if s > 9.0 {
            let tau = 3.0 / s.sqrt();
            m[k] = tau * a * delta[k];
            m[k + 1] = tau * b * delta[k];
        }
    }
    m
}

fn channel_from_json(path: &Path, c: usize, ch: JsonChannel) -> Result<ChannelProfile, NodeError> {
    let label = ch.channel.clone().unwrap_or_else(|| c.to_string());
    let bad = |msg: String| NodeError::file(path, format!("channel {label}: {msg}"));
    let raw = match ch.basis {
        Some(basis) => {
            if ch.raw_bins.len() != basis.count {
                return Err(bad(format!(
                    "`raw_bins` has {} weights but `basis` has {} functions",
                    ch.raw_bins.len(),
                    basis.count
                )));
            }
            if !(basis.radius.is_finite() && basis.radius > 0.0) {
                return Err(bad(format!("`basis.radius` must be positive, found {}", basis.radius)));
            }
            Some((basis, ch.raw_bins))
        }
        None if !ch.raw_bins.is_empty() => {
            return Err(bad("has `raw_bins` but no `basis` saying what they weigh".into()));
        }
        None => None,
    };
    if let Some(d) = &ch.dipole {
        if ![d.sigma_s_prime, d.sigma_a, d.eta].iter().all(|x| x.is_finite() && *x >= 0.0) || d.eta <= 0.0 {
            return Err(bad(format!("`dipole` coefficients must be non-negative and eta positive, found {d:?}")));
        }
    }
    let source = ch.rd_source.as_deref().unwrap_or("smooth");
    let smooth = match source {
        "smooth" => {
            if ch.r.len() != ch.rd.len() || ch.r.len() < 2 {
                return Err(bad(format!(
                    "`r` and `rd` must be equally long with at least 2 samples, found {} and {}",
                    ch.r.len(),
                    ch.rd.len()
                )));
            }
            if let Some(k) =
                (1..ch.r.len()).find(|&k| ch.r[k].partial_cmp(&ch.r[k - 1]) != Some(std::cmp::Ordering::Greater))
            {
                return Err(bad(format!(
                    "`r` must increase strictly, but r[{k}] = {} follows {}",
                    ch.r[k],
                    ch.r[k - 1]
                )));
            }
            if let Some(k) = ch.r.iter().chain(&ch.rd).position(|v| !v.is_finite()) {
                return Err(bad(format!("sample {k} of `r`/`rd` is not a finite number")));
            }
            let slopes = match ch.slopes {
                None => monotone_slopes(&ch.r, &ch.rd),
                Some(slopes) if slopes.len() == ch.r.len() && slopes.iter().all(|v| v.is_finite()) => slopes,
                Some(slopes) => {
                    return Err(bad(format!(
                        "`slopes` must be {} finite numbers, one per sample of `r`, found {}",
                        ch.r.len(),
                        slopes.len()
                    )))
                }
            };
            Some(HermiteCurve { knots: ch.r, values: ch.rd, slopes })
        }
        // The samples were computed from a representation restored exactly here.
        "dipole" | "raw" | "none" => None,
        other => return Err(bad(format!("unknown `rd_source` {other:?}; expected smooth, dipole, raw or none"))),
    };
    let missing = match source {
        "dipole" => ch.dipole.is_none(),
        "raw" => raw.is_none(),
        _ => false,
    };
    if missing {
        return Err(bad(format!(
            "`rd_source` is {source:?} but the file has no `{}`",
            if source == "raw" { "basis" } else { source }
        )));
    }
    Ok(ChannelProfile { raw, smooth, dipole: ch.dipole })
}

/// Parse profile.json text; `path` is only for messages.
pub(crate) fn parse_profile(path: &Path, text: &str) -> Result<Profile, NodeError> {
    let json = serde_json::from_str::<serde_json::Value>(text)
        .map_err(|e| NodeError::file(path, format!("not valid JSON: {e}")))?;
    let doc: JsonProfile = serde_json::from_value(json).map_err(|e| {
        NodeError::file(
            path,
            format!("not a profile written by save_profile (distance_unit, channels[r, rd, ...]): {e}"),
        )
    })?;
    if doc.channels.is_empty() {
        return Err(NodeError::file(path, "the profile has no channels"));
    }
    let channels =
        doc.channels.into_iter().enumerate().map(|(c, ch)| channel_from_json(path, c, ch)).collect::<Result<_, _>>()?;
    Ok(Profile { unit: doc.distance_unit, channels })
}

impl Node for LoadProfile {
    fn kind(&self) -> &'static str {
        "load_profile"
    }
    fn doc(&self) -> &'static str {
        "Read a profile.json written by save_profile back into a profile: the raw expansion from \
         `basis` and `raw_bins`, the dipole when present, and the smooth curve from the (r, rd) \
         samples as a cubic Hermite curve with monotone (Fritsch–Carlson) slopes. When \
         `rd_source` says the samples came from the dipole or the raw expansion, that exact \
         representation is restored instead of an interpolated curve."
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("profile", ValueType::Profile, "the profile read back")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::path("path", "a profile .json written by save_profile")]
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let path = ctx.params::<P>()?.check()?;
        crate::imageio::check_regular_file(&path)?;
        let text = std::fs::read_to_string(&path).map_err(|e| NodeError::file(&path, format!("cannot read: {e}")))?;
        let profile = parse_profile(&path, &text)?;
        Ok(Outputs::from([("profile".to_string(), Value::from(profile))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::save_profile::tests::{full_profile, save};
    use crate::io::testutil::{run, s};

    fn load_bytes(bytes: &[u8]) -> Result<Profile, NodeError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("profile.json");
        std::fs::write(&path, bytes).unwrap();
        let out = run(&LoadProfile, &[("path", s(path.to_str().unwrap()))], vec![])?;
        match &out["profile"] {
            Value::Profile(p) => Ok(p.clone()),
            v => panic!("{:?}", v.value_type()),
        }
    }

    #[test]
    fn round_trip_restores_every_representation() {
        let original = full_profile();
        let files = save(original.clone(), &[]);
        let loaded = load_bytes(&files.0[0].bytes).unwrap();
        assert_eq!(loaded.unit, original.unit);
        for (a, b) in original.channels.iter().zip(&loaded.channels) {
            let ((ba, wa), (bb, wb)) = (a.raw.as_ref().unwrap(), b.raw.as_ref().unwrap());
            assert_eq!(ba, bb);
            assert_eq!(wa, wb);
            assert_eq!(a.dipole, b.dipole);
            let peak = a.eval(0.0);
            for i in 0..=400 {
                let r = 18.0 * i as f64 / 400.0;
                assert!((a.eval(r) - b.eval(r)).abs() < 2e-3 * peak, "r {r}: {} vs {}", a.eval(r), b.eval(r));
            }
            assert_eq!(b.support(), a.support());
        }
        // Saving the loaded profile again gives the same file: the curve passes through its knots.
        let again = save(loaded, &[]);
        assert_eq!(std::str::from_utf8(&again.0[0].bytes).unwrap(), std::str::from_utf8(&files.0[0].bytes).unwrap());
    }

    #[test]
    fn dipole_only_profile_round_trips_exactly() {
        let d = DipoleParams { sigma_s_prime: 2.19, sigma_a: 0.0021, eta: 1.3 };
        let p = Profile {
            unit: DistanceUnit::ObjectWidth,
            channels: vec![ChannelProfile { dipole: Some(d), ..Default::default() }; 3],
        };
        let loaded = load_bytes(&save(p.clone(), &[]).0[0].bytes).unwrap();
        assert_eq!(loaded.unit, DistanceUnit::ObjectWidth);
        assert!(loaded.channels.iter().all(|c| c.smooth.is_none() && c.raw.is_none()));
        assert_eq!(loaded.channels, p.channels);
    }

    #[test]
    fn monotone_slopes_do_not_overshoot() {
        // A steep drop followed by a plateau: plain central differences overshoot below 0.
        let x = [0.0, 1.0, 2.0, 3.0, 4.0];
        let y = [10.0, 9.0, 0.5, 0.0, 0.0];
        let c = HermiteCurve { knots: x.to_vec(), values: y.to_vec(), slopes: monotone_slopes(&x, &y) };
        let mut prev = f64::INFINITY;
        for i in 0..=400 {
            let v = c.eval(4.0 * i as f64 / 400.0);
            assert!(v <= prev + 1e-12 && v >= -1e-12, "{v} after {prev}");
            prev = v;
        }
        // Linear data keep their slope.
        assert_eq!(monotone_slopes(&[0.0, 1.0, 2.0], &[2.0, 1.0, 0.0]), vec![-1.0, -1.0, -1.0]);
    }

    #[test]
    fn malformed_files_name_the_file_and_field() {
        let err = load_bytes(b"[1, 2]").unwrap_err().message;
        assert!(err.contains("profile.json") && err.contains("not a profile"), "{err}");
        let err = load_bytes(br#"{"distance_unit": "mm", "channels": []}"#).unwrap_err().message;
        assert!(err.contains("no channels"), "{err}");
        let doc =
            br#"{"distance_unit": "mm", "channels": [{"channel": "r", "r": [0, 1], "rd": [1, 0], "raw_bins": [1, 2],
            "basis": {"kind": "piecewise_constant", "count": 3, "radius": 1.0}}]}"#;
        let err = load_bytes(doc).unwrap_err().message;
        assert!(err.contains("channel r") && err.contains("2 weights") && err.contains("3 functions"), "{err}");
        let doc = br#"{"distance_unit": "mm", "channels": [{"r": [0, 0], "rd": [1, 0]}]}"#;
        let err = load_bytes(doc).unwrap_err().message;
        assert!(err.contains("increase strictly"), "{err}");
        let doc = br#"{"distance_unit": "mm", "channels": [{"r": [0, 1], "rd": [1, 0], "rd_source": "dipole"}]}"#;
        let err = load_bytes(doc).unwrap_err().message;
        assert!(err.contains("no `dipole`"), "{err}");
        let err = run(&LoadProfile, &[("path", s("/nonexistent/p.json"))], vec![]).unwrap_err().message;
        assert!(err.contains("p.json") && err.contains("cannot read"), "{err}");
    }
}
