//! Node kinds of the `render` stage: the forward model (Eq. 3) for any profile, and the
//! analytic inputs of controlled tests (geometry, a known light, dipole profiles).
//!
//! - [`render`]: L_i of Eq. 3 over all pairs of object pixels, through the shared pair kernel.
//! - [`dipole_profile`]: the classical dipole as a profile, from a measured material.
//! - [`analytic_surface`]: a smooth convex shape (sphere, ellipsoid, capsule, superellipsoid,
//!   egg), turned by three angles, with exact front and back depth and normals.
//! - [`known_light`]: one distant light.
//! - [`merge_lights`]: one light set from two, for several known lights.
//! - [`composite`]: a render put into a photograph through its matte (material transfer).
//!
//! Shared code, not a node: [`sphere_radiosity`], the forward model on an analytic sphere
//! under distant lights, exactly, as a Legendre series (Funk-Hecke), for the report's renders.
//!
//! Parts of [`render`] in their own files: [`table`] (the profile tabulated per bin) and
//! [`far_field`] (the tile pyramid that summarises distant sources).

use bssrdf_api::Registry;

pub mod analytic_surface;
pub mod composite;
pub mod dipole_profile;
mod far_field;
pub mod known_light;
pub mod merge_lights;
#[allow(clippy::module_inception)]
pub mod render;
pub mod sphere_radiosity;
mod table;

pub fn register(registry: &mut Registry) {
    registry.register(render::Render);
    registry.register(dipole_profile::DipoleProfile);
    registry.register(analytic_surface::AnalyticSurface);
    registry.register(known_light::KnownLight);
    registry.register(merge_lights::MergeLights);
    registry.register(composite::Composite);
}

/// A `vec3` parameter as three numbers (it decodes as a list).
pub(crate) fn vec3_param(name: &str, v: &[f64]) -> Result<[f64; 3], bssrdf_api::NodeError> {
    <[f64; 3]>::try_from(v).map_err(|_| bssrdf_api::NodeError::param(name, format!("needs 3 numbers, got {}", v.len())))
}
