//! Node kinds of the `fit` stage: what comes after the linear solve.
//!
//! - [`anneal_hermite`]: the paper's smoothing (Eq. 10), a monotone piecewise cubic Hermite
//!   curve found by simulated annealing.
//! - [`scale_profile`]: the size change of Eq. 11.
//! - [`profile_to_mm`]: a profile in object widths (or mm) expressed in mm, given its size.
//! - [`dipole_fit`]: the validation fit of the classical dipole (Section 3, "Validation").
//! - [`profile_error`]: the error measure of Table 1 against a reference profile.
//!
//! Parts of [`anneal_hermite`] and [`dipole_fit`] in modules of their own: [`anneal`] (the
//! knots and Hermite basis, the discretised Eq. 10, the annealing and the check of a flat tail)
//! and [`dipole`] (the residuals of both routes, the fast dipole, the grid search and
//! Levenberg–Marquardt, the record's bound warnings and comparison with a known truth).

use bssrdf_api::Registry;

mod anneal;
pub mod anneal_hermite;
/// The flat-tail check `anneal_hermite` warns with, for callers that judge profiles too.
pub use anneal::{flat_tail, FlatTail};
mod dipole;
pub mod dipole_fit;
pub mod profile_error;
pub mod profile_to_mm;
pub mod scale_profile;

pub fn register(registry: &mut Registry) {
    registry.register(anneal_hermite::AnnealHermite);
    registry.register(scale_profile::ScaleProfile);
    registry.register(dipole_fit::DipoleFit);
    registry.register(profile_error::ProfileError);
    registry.register(profile_to_mm::ProfileToMm);
}

/// The name of channel `c` in messages.
pub(crate) fn channel_name(c: usize) -> String {
    match c {
        0 => "0 (R)".into(),
        1 => "1 (G)".into(),
        2 => "2 (B)".into(),
        _ => c.to_string(),
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    pub use crate::testing::{int, num as float, params, run, run_warned};

    #[test]
    fn every_fit_kind_declares_its_defaults_consistently() {
        let mut registry = bssrdf_api::Registry::new();
        super::register(&mut registry);
        for node in registry.kinds() {
            let params = params(node.as_ref(), &[]);
            node.check_params(&params).unwrap_or_else(|e| panic!("{}: defaults rejected: {e}", node.kind()));
            for p in node.params() {
                assert_eq!(p.ty.check(&p.default).as_ref(), Ok(&p.default), "{}.{}", node.kind(), p.name);
            }
            assert!(node.version() >= 1, "{}: versions start at 1", node.kind());
            assert!(!node.doc().is_empty());
        }
        assert_eq!(
            registry.names().collect::<Vec<_>>(),
            ["anneal_hermite", "dipole_fit", "profile_error", "profile_to_mm", "scale_profile"]
        );
    }
}
