//! `hermite_basis`: Hermite polynomials H_h(t), t = 2r/R - 1, on [0, R], evaluated at every
//! pair by the physicists' recurrence.

use bssrdf_api::{Basis, BasisKind, Node};

use super::system::{assembly_node_methods, LaneBasis};
use crate::pairs::LANES;

pub struct HermiteBasis;

/// H_0..H_{m-1} per lane, with exactly the operations of `Basis::eval_all`.
pub(crate) struct HermiteLanes {
    count: usize,
    radius: f64,
}

impl HermiteLanes {
    pub fn new(basis: &Basis) -> Self {
        HermiteLanes { count: basis.count, radius: basis.radius }
    }
}

impl LaneBasis for HermiteLanes {
    #[inline(always)]
    fn eval(&self, r: &[f64; LANES], out: &mut [[f64; LANES]]) {
        let mut t = [0f64; LANES];
        for l in 0..LANES {
            t[l] = 2.0 * r[l] / self.radius - 1.0;
        }
        let mut prev = [1f64; LANES];
        let mut cur = [0f64; LANES];
        for l in 0..LANES {
            cur[l] = 2.0 * t[l];
        }
        out[0] = [1.0; LANES];
        if self.count > 1 {
            out[1] = cur;
        }
        for k in 1..self.count.saturating_sub(1) {
            let two_k = 2.0 * k as f64;
            let mut next = [0f64; LANES];
            for l in 0..LANES {
                next[l] = 2.0 * t[l] * cur[l] - two_k * prev[l];
            }
            prev = cur;
            cur = next;
            out[k + 1] = cur;
        }
    }
}

impl Node for HermiteBasis {
    fn kind(&self) -> &'static str {
        "hermite_basis"
    }

    fn doc(&self) -> &'static str {
        "Assembles the linear system of Eq. 7-9 for m Hermite polynomials H_h(t), t = 2r/R - 1, on [0, R] \
         (zero beyond R): a_ih = Ft_i/pi * sum over all object pixel pairs, front and back, of K B_h(r), every \
         polynomial evaluated at every pair. Table 1 of the paper finds it does not converge beyond 20 \
         functions; it is here for comparison. Assumes the orthographic view, distant lights and the \
         surface's back (by default the mirrored front); `projection` adds the fine-binned pair kernel."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(3, &[crate::pairs::VERSION, crate::assemble::system::VERSION])
    }

    assembly_node_methods!(BasisKind::Hermite, HermiteLanes::new);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::system::tests::{assert_lanes_equal_eval_all, assert_rows_match_brute};

    #[test]
    fn lanes_equal_eval_all_bit_for_bit() {
        assert_lanes_equal_eval_all(BasisKind::Hermite, HermiteLanes::new);
    }

    #[test]
    fn rows_match_eval_all_pair_by_pair() {
        assert_rows_match_brute(BasisKind::Hermite, 22, &[(6, 3.1), (10, 40.0)], HermiteLanes::new, 1e-11, 1e-5);
    }
}
