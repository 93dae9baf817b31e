//! The parts of [`super::dipole_fit`], so that the node's file holds the node and its checks
//! of the inputs: the residuals of both routes ([`objective`]), the fast dipole they evaluate
//! ([`eval`]), the grid search and Levenberg–Marquardt descent ([`levenberg`]), and what the
//! record and the warnings say about a fit ([`record`]).

mod eval;
mod levenberg;
mod objective;
mod record;
#[cfg(test)]
pub(super) mod testing;

pub(super) use levenberg::{fit, Fit};
pub(super) use objective::Objective;
pub(super) use record::{bound_warnings, compare_with_truth};
