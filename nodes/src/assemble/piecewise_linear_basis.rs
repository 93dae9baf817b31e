//! `piecewise_linear_basis`: hat functions on m uniform points over [0, R], the
//! representation of \[MSY09\] tested in Table 1.

use bssrdf_api::{BasisKind, Node};

use super::system::assembly_node_methods;

pub struct PiecewiseLinearBasis;

impl Node for PiecewiseLinearBasis {
    fn kind(&self) -> &'static str {
        "piecewise_linear_basis"
    }

    fn doc(&self) -> &'static str {
        "Assembles the linear system of Eq. 7-9 for m piecewise-linear hat functions centred on m uniform \
         points over [0, R] (the representation of [MSY09]): a_ih = Ft_i/pi * sum over all object pixel pairs, \
         front and back, of K B_h(r) (far tiles of sources through their moments unless `exact`). Within a cell a hat function is linear in r, so \
         the pair sum is formed from per-cell sums of K and K r. Assumes the orthographic view, distant \
         lights and the surface's back (by default the mirrored front); `projection` adds the fine-binned \
         pair kernel for fitting analytic profiles."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(3, &[crate::pairs::VERSION, crate::assemble::system::VERSION])
    }

    assembly_node_methods!(BasisKind::PiecewiseLinear);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::system::tests::{assert_rows_match_brute, F32_SUMS};

    #[test]
    fn rows_match_eval_all_pair_by_pair() {
        let cases = [(9, 4.1), (1, 3.0), (2, 30.0), (25, 30.0)];
        assert_rows_match_brute(BasisKind::PiecewiseLinear, 24, &cases, F32_SUMS, 2e-5);
    }
}
