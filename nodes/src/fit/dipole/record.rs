//! What `dipole_fit` says about a fit beside its coefficients: a warning for a coefficient
//! that rests on the end of its search range, and the record's comparison with a known truth.

use bssrdf_api::{DistanceUnit, NodeError};

use super::levenberg::{End, Fit};
use crate::fit::channel_name;

/// `record` with the true coefficients and the fit's percentage errors added, when `truth`
/// (load_capture's record) is known. An extinction per object width has no true value to meet
/// (the capture's is per mm), so only the albedo is compared then.
pub(in crate::fit) fn compare_with_truth(
    mut record: serde_json::Value,
    truth: &serde_json::Value,
    fits: &[Fit],
    unit: DistanceUnit,
) -> Result<serde_json::Value, NodeError> {
    if truth["known"] != true {
        return Ok(record);
    }
    let numbers = |name: &str| -> Result<Vec<f64>, NodeError> {
        truth[name]
            .as_array()
            .filter(|a| a.len() == fits.len())
            .and_then(|a| a.iter().map(serde_json::Value::as_f64).collect::<Option<Vec<f64>>>())
            .filter(|v| v.iter().all(|x| x.is_finite() && *x > 0.0))
            .ok_or_else(|| {
                NodeError::input("truth", format!("`{name}` must be {} positive numbers, one per channel", fits.len()))
            })
    };
    let percent = |fit: Vec<f64>, truth: &[f64]| -> Vec<f64> {
        fit.iter().zip(truth).map(|(f, t)| 100.0 * (f - t) / t).collect()
    };
    let albedo = numbers("reduced_albedo")?;
    let extinction = numbers("reduced_extinction_per_mm")?;
    let mut errors = serde_json::Map::new();
    errors.insert(
        "reduced_albedo".into(),
        serde_json::json!(percent(fits.iter().map(|f| f.dipole.reduced_albedo()).collect(), &albedo)),
    );
    if unit == DistanceUnit::Mm {
        errors.insert(
            "reduced_extinction".into(),
            serde_json::json!(percent(fits.iter().map(|f| f.dipole.sigma_t_prime()).collect(), &extinction)),
        );
    }
    record["truth"] = serde_json::json!({
        "material": truth["material"],
        "reduced_albedo": albedo,
        "reduced_extinction_per_mm": extinction,
    });
    record["error_percent"] = serde_json::Value::Object(errors);
    Ok(record)
}

/// What the user is told about channel `c` of a fit whose coefficient rests on the end of
/// its search range: the data do not determine it.
pub(in crate::fit) fn bound_warnings(c: usize, f: &Fit, unit: &str) -> Vec<String> {
    let values = [f.dipole.sigma_t_prime(), f.dipole.reduced_albedo()];
    let what = [format!("reduced extinction (per {unit})"), "reduced albedo".to_string()];
    let advice = [
        format!(
            "Check that the profile's distances are in {unit}, as it says, and that its support covers \
             the decay"
        ),
        "Check the profile's tail. For a single image, the estimated shape moves the albedo most, above all \
         its depth, which a matte does not give: if the object is flatter or deeper than it is narrow, set \
         `depth_scale` of `depth_layers` to its depth over its narrowest width"
            .to_string(),
    ];
    // Extinctions span decades; albedos near the ends differ in the ninth digit.
    let show = |p: usize, x: f64| if p == 0 { format!("{x:.4e}") } else { format!("{x:.9}") };
    (0..2)
        .filter_map(|p| {
            let end = f.ends[p]?;
            Some(format!(
                "channel {}: the fitted {} is {}, at the {} end of the range the fit searches ({} to {}), \
                 so the profile does not determine it and this channel's dipole coefficients (sigma_s', \
                 sigma_a) are doubtful. {}.",
                channel_name(c),
                what[p],
                show(p, values[p]),
                if end == End::Upper { "upper" } else { "lower" },
                show(p, f.limits[p].0),
                show(p, f.limits[p].1),
                advice[p]
            ))
        })
        .collect()
}
