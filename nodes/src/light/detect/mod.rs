//! The parts of [`super::detect_lights`], so that the node's file holds the outline of the
//! method: the contour's azimuths and number of lights ([`contour`]), the interior's
//! directions ([`shading`]) and the non-negative least squares both fit with ([`nnls`]).

mod contour;
mod nnls;
mod shading;

pub(super) use contour::{bin_by_angle, choose_lights, contour_pixels, contour_variance};
pub(super) use shading::{
    direction, dot, fit_directions, interior_samples, shading_fit, InteriorFit, Signal, MAX_BLUR, MAX_INTERIOR,
    MAX_WRAP,
};
