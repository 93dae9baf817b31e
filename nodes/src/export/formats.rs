//! The files `export_material` writes, one function per renderer: pbrt-v4, Mitsuba 3 (XML
//! and `mi.load_dict` Python), Blender (a Python script building a Principled BSDF), and the
//! profile as CSV. Each takes the checked settings and the material's numbers (in 1/mm) and
//! returns the file's text; what the numbers mean to each renderer is the module doc of
//! [`super::export_material`].

use bssrdf_api::Profile;

use super::export_material::{file_names, Material, Settings};
use crate::io::save_profile::sample_at;

/// A number as pbrt, XML, Python and CSV readers all parse it, round-tripping the f64 (Rust's
/// shortest representation), in exponent form when the plain one would be long, and always
/// with a `.` or exponent so Python reads a float.
pub(super) fn number(x: f64) -> String {
    if x == 0.0 {
        return "0.0".into();
    }
    let s = if (1e-4..1e7).contains(&x.abs()) { format!("{x}") } else { format!("{x:e}") };
    if s.contains(['.', 'e']) {
        s
    } else {
        s + ".0"
    }
}

pub(super) fn numbers(v: &[f64], separator: &str) -> String {
    v.iter().map(|&x| number(x)).collect::<Vec<_>>().join(separator)
}

/// The line that states the object width a single-image estimate was sized for.
pub(super) fn size_note(width_mm: Option<f64>) -> Option<String> {
    width_mm.map(|w| {
        format!(
            "Sized for an object {} mm wide: estimated from one photo in object widths, with this width assumed.",
            number(w)
        )
    })
}

/// `text` with `note` as a first comment line after `prefix`.
pub(super) fn with_note(note: &Option<String>, prefix: &str, text: String) -> String {
    match note {
        Some(n) => format!("{prefix}{n}\n{text}"),
        None => text,
    }
}

pub(super) fn pbrt(s: &Settings, m: &Material) -> String {
    format!(
        "# pbrt-v4 subsurface material \"{name}\", exported by bssrdf (export_material).\n\
         # sigma_a and sigma_s are in 1/mm; sigma_s is the reduced scattering coefficient sigma_s',\n\
         # which is pbrt's sigma_s when g = 0. pbrt multiplies both by \"scale\", the mm in one scene\n\
         # unit ({scale} here), so it sees them in 1/scene unit. Use it with: NamedMaterial \"{name}\"\n\
         MakeNamedMaterial \"{name}\"\n\
         \x20   \"string type\" [ \"subsurface\" ]\n\
         \x20   \"rgb sigma_a\" [ {sigma_a} ]\n\
         \x20   \"rgb sigma_s\" [ {sigma_s} ]\n\
         \x20   \"float scale\" [ {scale} ]\n\
         \x20   \"float eta\" [ {eta} ]\n\
         \x20   \"float g\" [ 0.0 ]\n",
        name = s.material,
        sigma_a = numbers(&m.sigma_a, " "),
        sigma_s = numbers(&m.sigma_s, " "),
        scale = number(s.scene_unit_mm),
        eta = number(m.eta),
    )
}

pub(super) fn mitsuba_xml(s: &Settings, m: &Material) -> String {
    format!(
        "<?xml version=\"1.0\" encoding=\"utf-8\"?>\n\
         <!-- Mitsuba 3 medium \"{name}\" and its boundary, exported by bssrdf (export_material).\n\
         \x20    sigma_t is in 1/mm; Mitsuba multiplies it by scale, the mm in one scene unit, to get\n\
         \x20    1/scene unit. albedo = sigma_s' / sigma_t with an isotropic phase function.\n\
         \x20    Use: <include filename=\"{file}\"/>, then inside the shape\n\
         \x20    <ref id=\"{name}-boundary\"/> <ref name=\"interior\" id=\"{name}\"/>,\n\
         \x20    with a volumetric integrator (volpath) and an RGB variant. -->\n\
         <scene version=\"3.0.0\">\n\
         \x20   <bsdf type=\"dielectric\" id=\"{name}-boundary\">\n\
         \x20       <float name=\"int_ior\" value=\"{eta}\"/>\n\
         \x20       <float name=\"ext_ior\" value=\"1.0\"/>\n\
         \x20   </bsdf>\n\
         \x20   <medium type=\"homogeneous\" id=\"{name}\">\n\
         \x20       <rgb name=\"albedo\" value=\"{albedo}\"/>\n\
         \x20       <rgb name=\"sigma_t\" value=\"{sigma_t}\"/>\n\
         \x20       <float name=\"scale\" value=\"{scale}\"/>\n\
         \x20       <phase type=\"isotropic\"/>\n\
         \x20   </medium>\n\
         </scene>\n",
        name = s.material,
        file = file_names(s)[1].rsplit('/').next().unwrap_or_default(),
        eta = number(m.eta),
        albedo = numbers(&m.albedo, ", "),
        sigma_t = numbers(&m.sigma_t, ", "),
        scale = number(s.scene_unit_mm),
    )
}

pub(super) fn mitsuba_py(s: &Settings, m: &Material) -> String {
    format!(
        "# Mitsuba 3 medium \"{name}\" and its boundary as mi.load_dict dictionaries, exported by bssrdf.\n\
         # sigma_t is in 1/mm; Mitsuba multiplies it by 'scale', the mm in one scene unit, to get\n\
         # 1/scene unit. albedo = sigma_s' / sigma_t with an isotropic phase function.\n\
         # Use: {{'type': 'ply', 'filename': ..., 'bsdf': bsdf, 'interior': medium}} in the scene,\n\
         # with {{'type': 'volpath'}} as integrator and an RGB variant (mi.set_variant('scalar_rgb')).\n\
         medium = {{\n\
         \x20   'type': 'homogeneous',\n\
         \x20   'albedo': {{'type': 'rgb', 'value': [{albedo}]}},\n\
         \x20   'sigma_t': {{'type': 'rgb', 'value': [{sigma_t}]}},\n\
         \x20   'scale': {scale},\n\
         \x20   'phase': {{'type': 'isotropic'}},\n\
         }}\n\
         bsdf = {{'type': 'dielectric', 'int_ior': {eta}, 'ext_ior': 1.0}}\n",
        name = s.material,
        albedo = numbers(&m.albedo, ", "),
        sigma_t = numbers(&m.sigma_t, ", "),
        scale = number(s.scene_unit_mm),
        eta = number(m.eta),
    )
}

pub(super) fn blender_py(s: &Settings, m: &Material) -> String {
    let color = [m.diffuse_reflectance[0], m.diffuse_reflectance[1], m.diffuse_reflectance[2], 1.0];
    format!(
        "# Blender 4.x (Cycles) material \"{name}\", exported by bssrdf (export_material).\n\
         # Base Color is the dipole's total diffuse reflectance per channel and Subsurface Radius its\n\
         # diffuse mean free path 1/sigma_tr in mm; Subsurface Scale (1 / mm per scene unit) turns the\n\
         # radius into scene units. Node colour inputs are scene-linear while the colour picker shows\n\
         # display sRGB: the Base Color below is linear, so set it from this script, not by hex code.\n\
         # Run it in Blender's Python console or Text Editor; it adds the material to the active mesh.\n\
         import bpy\n\
         \n\
         mat = bpy.data.materials.new(name=\"{name}\")\n\
         mat.use_nodes = True\n\
         bsdf = mat.node_tree.nodes[\"Principled BSDF\"]\n\
         # Random Walk uses the radius as given and refracts into the medium with IOR.\n\
         bsdf.subsurface_method = \"RANDOM_WALK\"\n\
         bsdf.inputs[\"Base Color\"].default_value = ({color})\n\
         bsdf.inputs[\"Subsurface Weight\"].default_value = 1.0\n\
         bsdf.inputs[\"Subsurface Radius\"].default_value = ({radius})\n\
         bsdf.inputs[\"Subsurface Scale\"].default_value = {scale}\n\
         bsdf.inputs[\"IOR\"].default_value = {eta}\n\
         # A smooth boundary, as the dipole and the pbrt and Mitsuba exports assume.\n\
         bsdf.inputs[\"Roughness\"].default_value = 0.0\n\
         \n\
         obj = bpy.context.active_object\n\
         if obj is not None and obj.type == \"MESH\":\n\
         \x20   obj.data.materials.append(mat)\n",
        name = s.material,
        color = numbers(&color, ", "),
        radius = numbers(&m.radius_mm, ", "),
        scale = number(1.0 / s.scene_unit_mm),
        eta = number(m.eta),
    )
}

/// `samples` uniform distances over [0, max] and Rd of each channel at each ([`sample_at`]).
pub(super) fn csv(profile: &Profile, max: f64, samples: usize) -> String {
    let r: Vec<f64> = (0..samples).map(|i| max * i as f64 / (samples - 1) as f64).collect();
    let columns: Vec<Vec<f64>> = profile.channels.iter().map(|c| sample_at(c, &r)).collect();
    let mut text = String::from("r_mm,R,G,B\n");
    for (i, r) in r.iter().enumerate() {
        let rd: Vec<f64> = columns.iter().map(|column| column[i]).collect();
        text.push_str(&format!("{},{}\n", number(*r), numbers(&rd, ",")));
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_round_trip_and_read_as_floats() {
        for x in [0.0, 1.0, 1000.0, 0.7, 1.3, 1e-4, 9.99e-5, 1.4e-12, 2.5e7, 123456.789, 1.0 / 3.0] {
            let s = number(x);
            assert_eq!(s.parse::<f64>().unwrap(), x, "{s}");
            assert!(s.contains(['.', 'e']), "{s}");
            assert!(s.len() < 26, "{s}");
        }
    }
}
