//! The parts of [`super::anneal_hermite`], so that the node's file holds the node and the
//! smoothing of one channel: the knots and the Hermite basis ([`hermite`]), the discretised
//! Eq. 10 ([`objective`]), the annealing ([`moves`]) and the check of the result's tail
//! ([`tail`]).

mod hermite;
mod moves;
mod objective;
mod tail;

pub(super) use hermite::knot_positions;
pub(super) use moves::{anneal, State};
pub(super) use objective::{Problem, Quadratic};
pub use tail::{flat_tail, FlatTail};
