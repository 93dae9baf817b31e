//! The node kinds of bssrdf, one kind per file, grouped by stage.
//!
//! - [`io`]: loading captures, images, mattes, depth and normal maps; saving profiles,
//!   records and captures.
//! - [`prepare`]: highlight removal and indirect-light subtraction (Section 3.1).
//! - [`assemble`]: irradiance maps (Eq. 2) and basis assembly (Eq. 4-7), one kind per basis.
//! - [`solve`]: the solvers of the normal equations (Jacobi-preconditioned QMR, dense).
//! - [`fit`]: what comes after the solve: Hermite smoothing (Eq. 10), profile scaling
//!   (Eq. 11), the dipole fit.
//! - [`render`]: the forward model (Eq. 3) for any profile, analytic geometry and
//!   analytic (dipole) profiles.
//! - [`shape`]: depth and normals from a single image (Section 4): bilateral base/detail
//!   layers, a silhouette dome, known depth.
//! - [`light`]: downscaling and light detection from a single image (\[LMHRG10\]).
//! - [`export`]: a fitted material for other renderers (pbrt-v4, Mitsuba 3, Blender, CSV).
//! - [`external`]: an external program as a node (`command`), over files in standard formats.
//!
//! Shared code: [`optics`] (Fresnel, measured materials), [`pairs`] (the pair kernel over all
//! object pixels that assembly and rendering share), [`imageio`] (image files), [`plot`],
//! [`vector_state`] (every call into faer goes through it).
//!
//! [`register_all`] is the one place that lists every kind; the engine calls it and knows
//! no kind by name.
// The module docs are for people working on the nodes: they link to the internals they describe.
#![allow(rustdoc::private_intra_doc_links)]

use bssrdf_api::Registry;

pub mod assemble;
pub mod export;
pub mod external;
pub mod fit;
pub mod imageio;
pub mod io;
pub mod light;
pub mod optics;
pub mod pairs;
pub mod plot;
pub mod prepare;
pub mod render;
pub mod shape;
pub mod solve;
pub mod vector_state;

#[cfg(test)]
mod testing;

/// Register every node kind of this crate.
pub fn register_all(registry: &mut Registry) {
    io::register(registry);
    prepare::register(registry);
    assemble::register(registry);
    solve::register(registry);
    fit::register(registry);
    render::register(registry);
    shape::register(registry);
    light::register(registry);
    export::register(registry);
    external::register(registry);
}
