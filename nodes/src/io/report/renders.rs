//! The Renders section: the profile on analytic spheres of known size under three white
//! lights, by the exact sphere solution of [`sphere_radiosity`].

use std::fmt::Write as _;

use bssrdf_api::{DistanceUnit, Image, NodeError, Profile, Surface};
use rayon::prelude::*;

use super::html::{esc, figure, num};
use super::picture::{shared_scale, Picture};
use crate::assemble::irradiance_maps::DirectedLight;
use crate::io::save_report::Spec;
use crate::pairs::mask_width_px;
use crate::render::render::profile_in_surface_unit;
use crate::render::{analytic_surface, sphere_radiosity};

/// The render lights (unit directions towards the light, white): a key light from the
/// upper left in front, a grazing light from the right, and one behind the object, up and
/// to the right, whose light reaches the camera only through the material.
const RENDER_LIGHTS: [(&str, [f64; 3]); 3] = [
    ("front (upper left)", [-0.35, 0.35, 0.868]),
    ("side (right, grazing)", [0.995, 0.0, 0.1]),
    ("back-lit rim", [0.3, 0.4, -0.866]),
];

/// Share of the frame's side the rendered sphere spans, leaving a dark border around it.
const SPHERE_FILL: f64 = 0.9;

/// A sphere of `diameter` mm filling SPHERE_FILL of an `n` x `n` grid.
fn sphere_surface(n: usize, diameter: f64) -> Surface {
    let radius = diameter / 2.0;
    let ps = diameter / (SPHERE_FILL * n as f64);
    analytic_surface::build(&analytic_surface::Spec { radii: [radius; 3], width: n, height: n, ps })
}

/// The profile in mm for a sphere, and how it was placed there.
fn profile_for_sphere(
    profile: &Profile,
    sphere: &Surface,
    mm_per_unit: Option<f64>,
) -> Result<(Profile, String), NodeError> {
    match (profile.unit, mm_per_unit) {
        (DistanceUnit::ObjectWidth, Some(mm)) => {
            let mut p = profile.scaled(mm);
            p.unit = DistanceUnit::Mm;
            Ok((p, format!("1 object width = {} mm (mm_per_unit)", num(mm))))
        }
        (DistanceUnit::ObjectWidth, None) => {
            let width = mask_width_px(&sphere.mask) as f64 * sphere.pixel_size;
            Ok((
                profile_in_surface_unit(profile, sphere, "profile")?,
                format!("1 object width = the sphere's width, {} mm", num(width)),
            ))
        }
        (DistanceUnit::Mm, _) => Ok((profile.clone(), "profile in mm".to_string())),
    }
}

pub(in crate::io) fn render_section(profile: &Profile, spec: &Spec) -> Result<String, NodeError> {
    let n = spec.resolution;
    let lights: Vec<DirectedLight> = RENDER_LIGHTS
        .iter()
        .map(|(_, d)| {
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            ([d[0] / len, d[1] / len, d[2] / len], [1.0; 3])
        })
        .collect();
    // renders[size][light], and how the profile was scaled per size. The forward model on a
    // sphere is a Legendre series in n.l (see `sphere_radiosity`): one radiosity table per size,
    // shared by its lights; the sizes run in parallel.
    let mut scenes = vec![];
    let mut placement = vec![];
    for &d in &spec.sphere_mm {
        let sphere = sphere_surface(n, d);
        let (p, how) = profile_for_sphere(profile, &sphere, spec.mm_per_unit)?;
        placement.push(how);
        scenes.push((sphere, d / 2.0, p));
    }
    let degree = scenes.iter().map(|(s, r, _)| sphere_radiosity::degree(*r, s.pixel_size)).max().unwrap_or(1);
    let transmission = sphere_radiosity::Transmission::new(spec.eta, degree)?;
    let renders: Vec<Vec<Image>> = scenes
        .par_iter()
        .map(|(sphere, radius, p)| sphere_radiosity::render_sphere(sphere, *radius, p, &lights, &transmission))
        .collect::<Result<_, _>>()?;
    // One exposure per light over all sizes: the back-lit sphere is far darker than the
    // front-lit one, but whether a small sphere glows more than a large one should show.
    let scales: Vec<f64> =
        (0..lights.len()).map(|l| shared_scale(&renders.iter().map(|row| &row[l]).collect::<Vec<_>>())).collect();
    let uris: Vec<Vec<String>> = renders
        .par_iter()
        .map(|row| {
            row.par_iter().zip(&scales).map(|(image, &scale)| Picture::tone_mapped(image, scale).uri()).collect()
        })
        .collect::<Result<_, _>>()?;
    let mut out = String::new();
    for (s, row) in uris.iter().enumerate() {
        let _ = writeln!(out, "<h3>{} mm sphere</h3>\n<div class=\"grid\">", num(spec.sphere_mm[s]));
        for (l, uri) in row.iter().enumerate() {
            let d = lights[l].0;
            out.push_str(&figure(
                uri,
                &format!("{} mm sphere, {} light", num(spec.sphere_mm[s]), RENDER_LIGHTS[l].0),
                &format!("{}: light ({}, {}, {})", RENDER_LIGHTS[l].0, num(d[0]), num(d[1]), num(d[2])),
                "render",
            ));
        }
        let _ = writeln!(out, "</div>\n<p>{}.</p>", esc(&placement[s]));
    }
    let _ = writeln!(
        out,
        "<p>Eq. 3 on analytic spheres of {n}x{n} pixels (the sphere spans {}% of the frame), white distant \
         lights, eta = {}, computed exactly for a sphere: its front and mirrored back are the whole \
         sphere, so the radiosity B depends only on n·l and is a Legendre series in it (Funk–Hecke theorem, \
         degree {degree}) whose terms are the products of the profile's and the entry irradiance's \
         coefficients; each pixel is Ft(eta, n·c)/π B at its centre, with no pixel quadrature. Each light's \
         renders share one exposure (99th luminance percentile at 0.9).</p>",
        num(SPHERE_FILL * 100.0),
        num(spec.eta)
    );
    Ok(out)
}
