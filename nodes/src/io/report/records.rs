//! Records (the solver's diagnostics, the dipole fit, the exports) as nested HTML tables,
//! with the JSON itself folded away below.

use std::fmt::Write as _;

use bssrdf_api::{DipoleParams, DistanceUnit};
use serde_json::Value as Json;

use super::html::{esc, key_html, missing, num};

/// Longest list of numbers shown in full; longer ones are cut with a count.
const MAX_LIST: usize = 24;
/// Most rows of an array-of-objects table.
const MAX_ROWS: usize = 64;

fn is_scalar(v: &Json) -> bool {
    !(v.is_array() || v.is_object())
}

fn scalar_html(v: &Json) -> String {
    match v {
        Json::Null => "<span class=\"missing\">null</span>".to_string(),
        Json::Bool(b) => b.to_string(),
        Json::Number(n) => n.as_f64().map(num).unwrap_or_else(|| n.to_string()),
        Json::String(s) => esc(s),
        _ => unreachable!("not a scalar"),
    }
}

/// A record as nested tables: objects as key/value rows (lists of three numbers, the usual
/// per-channel values, as three aligned cells), lists of objects as one table with a column
/// per key, lists of scalars inline.
fn json_html(v: &Json) -> String {
    match v {
        Json::Array(a) if a.is_empty() => "[ ]".to_string(),
        Json::Array(a) if a.iter().all(is_scalar) => {
            let mut s: Vec<String> = a.iter().take(MAX_LIST).map(scalar_html).collect();
            if a.len() > MAX_LIST {
                s.push(format!("… ({} values)", a.len()));
            }
            s.join(", ")
        }
        Json::Array(a) if a.iter().all(Json::is_object) => {
            let mut keys: Vec<&String> = vec![];
            for o in a.iter().filter_map(Json::as_object) {
                for k in o.keys() {
                    if !keys.contains(&k) {
                        keys.push(k);
                    }
                }
            }
            let mut out = String::from("<table><tr>");
            for k in &keys {
                let _ = write!(out, "<th>{}</th>", key_html(k));
            }
            out.push_str("</tr>\n");
            for o in a.iter().filter_map(Json::as_object).take(MAX_ROWS) {
                out.push_str("<tr>");
                for k in &keys {
                    let _ = write!(out, "<td>{}</td>", o.get(*k).map_or(String::new(), json_html));
                }
                out.push_str("</tr>\n");
            }
            if a.len() > MAX_ROWS {
                let _ = writeln!(out, "<tr><td colspan=\"{}\">… {} rows in all</td></tr>", keys.len(), a.len());
            }
            out + "</table>"
        }
        Json::Array(a) => {
            let items: String = a.iter().take(MAX_ROWS).map(|v| format!("<li>{}</li>", json_html(v))).collect();
            format!("<ol start=\"0\">{items}</ol>")
        }
        Json::Object(o) if o.is_empty() => "{ }".to_string(),
        Json::Object(o) => {
            let triple = |v: &Json| v.as_array().filter(|a| a.len() == 3 && a.iter().all(Json::is_number)).cloned();
            let wide = o.values().any(|v| triple(v).is_some());
            let mut out = String::from("<table>\n");
            for (k, v) in o {
                let _ = write!(out, "<tr><th>{}</th>", key_html(k));
                match triple(v) {
                    Some(a) => a.iter().for_each(|x| {
                        let _ = write!(out, "<td class=\"n\">{}</td>", scalar_html(x));
                    }),
                    None if wide => {
                        let _ = write!(out, "<td colspan=\"3\">{}</td>", json_html(v));
                    }
                    None => {
                        let _ = write!(out, "<td>{}</td>", json_html(v));
                    }
                }
                out.push_str("</tr>\n");
            }
            out + "</table>"
        }
        v => scalar_html(v),
    }
}

pub(in crate::io) fn record_html(record: Option<&Json>, port: &str) -> String {
    let Some(v) = record else { return missing(port) };
    let pretty = serde_json::to_string_pretty(v).unwrap_or_else(|_| v.to_string());
    format!(
        "<div class=\"record\">{}</div>\n<details><summary>{} as JSON</summary><pre>{}</pre></details>\n",
        json_html(v),
        esc(port),
        esc(&pretty)
    )
}

/// The dipoles of the capture's true material, one per channel, from the dipole fit's record
/// (its `truth`, at the fit's eta), when the profile's distances are in mm like the truth's.
pub(in crate::io) fn true_dipoles(dipole: Option<&Json>, unit: DistanceUnit) -> Option<Vec<DipoleParams>> {
    let record = dipole?;
    if unit != DistanceUnit::Mm {
        return None;
    }
    let numbers = |name: &str| -> Option<Vec<f64>> {
        record["truth"][name].as_array()?.iter().map(Json::as_f64).collect::<Option<Vec<f64>>>()
    };
    let (albedo, extinction, eta) =
        (numbers("reduced_albedo")?, numbers("reduced_extinction_per_mm")?, record["eta"].as_f64()?);
    (albedo.len() == extinction.len()).then(|| {
        albedo
            .iter()
            .zip(&extinction)
            .map(|(a, t)| DipoleParams { sigma_s_prime: a * t, sigma_a: t - a * t, eta })
            .collect()
    })
}

/// The fit against the capture's true material, a table per coefficient and channel, when
/// the record compares them (`error_percent`); else nothing.
pub(in crate::io) fn truth_html(dipole: Option<&Json>) -> String {
    let Some(record) = dipole.filter(|r| r["error_percent"].is_object()) else { return String::new() };
    let material = record["truth"]["material"].as_str().map_or(String::new(), |m| format!(" ({})", esc(m)));
    let mut out = format!(
        "<h3>Against the truth{material}</h3>\n<table class=\"numbers\"><tr><th>coefficient</th><th>channel</th>\
         <th>fit</th><th>truth</th><th>error</th></tr>\n"
    );
    // Albedos near 1 differ in the fourth digit, which `num` would round away. The
    // extinction is compared only for a profile in mm, so fit and truth share its key.
    let albedo: fn(f64) -> String = |x| format!("{x:.5}");
    let rows = [
        ("reduced albedo", "reduced_albedo", "reduced_albedo", albedo),
        ("reduced extinction [1/mm]", "reduced_extinction", "reduced_extinction_per_mm", num),
    ];
    for (label, error_key, key, show) in rows {
        let Some(errors) = record["error_percent"][error_key].as_array() else { continue };
        for (c, error) in errors.iter().enumerate() {
            let _ = writeln!(
                out,
                "<tr><td>{label}</td><td>{}</td><td>{}</td><td>{}</td><td>{} %</td></tr>",
                ["R", "G", "B"].get(c).copied().unwrap_or("?"),
                record[key][c].as_f64().map_or("—".into(), show),
                record["truth"][key][c].as_f64().map_or("—".into(), show),
                error.as_f64().map_or("—".into(), |e| format!("{e:+.2}"))
            );
        }
    }
    out.push_str("</table>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn records_become_tables() {
        let long: Vec<i32> = (0..100).collect();
        let h = json_html(&json!({"a": [{"x": 1}, {"y": "<b>"}], "n": long, "rgb": [1, 2, 3]}));
        assert!(h.contains("<th>x</th><th>y</th>") && h.contains("&lt;b&gt;"), "{h}");
        assert!(h.contains("… (100 values)"));
        assert!(h.contains("<td colspan=\"3\">"), "{h}");
    }
}
