//! `gaussian_basis`: m zero-mean gaussians exp(-r^2 / (2 s_h^2)) with s_h geometric from
//! R/100 to R (inspired by \[dLE07\]); rows from the fine distance histogram by each
//! function's tangent per bin (`assemble/system/pass.rs`).

use bssrdf_api::{BasisKind, Node};

use super::system::assembly_node_methods;

pub struct GaussianBasis;

impl Node for GaussianBasis {
    fn kind(&self) -> &'static str {
        "gaussian_basis"
    }

    fn doc(&self) -> &'static str {
        "Assembles the linear system of Eq. 7-9 for m zero-mean gaussians exp(-r^2 / (2 s_h^2)) on [0, R], \
         s_h geometric from R/100 to R (zero beyond R): a_ih = Ft_i/pi * sum over all object pixel pairs, front \
         and back, of K B_h(r), every function replaced on each of the fine distance bins by its tangent at the bin's middle, which the bin's sums of K and K r give exactly (within 1e-5 of a row's largest entry for up to 30 functions); far tiles of sources enter through their moments unless `exact`. Table 1 of the paper finds this basis \
         badly conditioned; it is here for comparison. Assumes the orthographic view, distant lights and the \
         surface's back (by default the mirrored front); `projection` adds the fine-binned pair kernel."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(4, &[crate::pairs::VERSION, crate::assemble::system::VERSION])
    }

    assembly_node_methods!(BasisKind::Gaussian);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::system::tests::{assert_rows_match_brute, SMOOTH_ROWS};

    #[test]
    fn rows_match_eval_all_pair_by_pair() {
        assert_rows_match_brute(BasisKind::Gaussian, 22, &[(7, 3.3), (12, 40.0)], SMOOTH_ROWS, SMOOTH_ROWS);
    }
}
