//! `gaussian_basis`: m zero-mean gaussians exp(-r^2 / (2 s_h^2)) with s_h geometric from
//! R/100 to R (inspired by \[dLE07\]), evaluated at every pair.

use bssrdf_api::{Basis, BasisKind, Node};

use super::system::{assembly_node_methods, LaneBasis};
use crate::pairs::LANES;

pub struct GaussianBasis;

/// exp(x) for x <= 0, branch-free so that it vectorises: x = k ln 2 + f with |f| <= ln2/2,
/// a degree-13 Taylor polynomial for e^f (truncation below 1e-17), and 2^k from the bits.
/// Results below 2^-1022 are flushed to 0.
#[inline(always)]
pub(crate) fn exp_neg(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    // ln 2 split so that k * LN2_HI is exact for |k| < 2^20.
    const LN2_HI: f64 = 0.693_147_180_369_123_8;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // Adding 1.5 * 2^52 rounds to an integer held in the low mantissa bits.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let x = x.max(-709.0);
    let shifted = x * LOG2E + MAGIC;
    let k = shifted - MAGIC;
    let f = (x - k * LN2_HI) - k * LN2_LO;
    let mut p = 1.0 / 6_227_020_800.0;
    for c in [
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * f + c;
    }
    let ki = (shifted.to_bits() as i64).wrapping_sub(MAGIC.to_bits() as i64);
    let scale = f64::from_bits(((ki + 1023) << 52) as u64);
    if x > -708.0 {
        p * scale
    } else {
        0.0
    }
}

/// Gaussians per pair lane: -1 / (2 s_h^2) for every h.
pub(crate) struct GaussianLanes {
    neg_inv_two_var: Vec<f64>,
}

impl GaussianLanes {
    pub fn new(basis: &Basis) -> Self {
        GaussianLanes {
            neg_inv_two_var: (0..basis.count)
                .map(|h| {
                    let s = basis.gaussian_sigma(h);
                    -1.0 / (2.0 * s * s)
                })
                .collect(),
        }
    }
}

impl LaneBasis for GaussianLanes {
    #[inline(always)]
    fn eval(&self, r: &[f64; LANES], out: &mut [[f64; LANES]]) {
        let mut r2 = [0f64; LANES];
        for l in 0..LANES {
            r2[l] = r[l] * r[l];
        }
        for (g, o) in self.neg_inv_two_var.iter().zip(out.iter_mut()) {
            // Vectorise across lanes, not across functions.
            let g: f64 = *std::hint::black_box(g);
            for l in 0..LANES {
                o[l] = exp_neg(r2[l] * g);
            }
        }
    }
}

impl Node for GaussianBasis {
    fn kind(&self) -> &'static str {
        "gaussian_basis"
    }

    fn doc(&self) -> &'static str {
        "Assembles the linear system of Eq. 7-9 for m zero-mean gaussians exp(-r^2 / (2 s_h^2)) on [0, R], \
         s_h geometric from R/100 to R (zero beyond R): a_ih = Ft_i/pi * sum over all object pixel pairs, front \
         and back, of K B_h(r), every function evaluated at every pair. Table 1 of the paper finds this basis \
         badly conditioned; it is here for comparison. Assumes the orthographic view, distant lights and the \
         surface's back (by default the mirrored front); `projection` adds the fine-binned pair kernel."
    }

    fn version(&self) -> u32 {
        bssrdf_api::compose_version(3, &[crate::pairs::VERSION, crate::assemble::system::VERSION])
    }

    assembly_node_methods!(BasisKind::Gaussian, GaussianLanes::new);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::system::tests::assert_rows_match_brute;

    #[test]
    fn exp_neg_matches_std_to_a_few_ulps() {
        let mut x = 0.0f64;
        while x > -708.0 {
            let (got, want) = (exp_neg(x), x.exp());
            assert!((got - want).abs() <= 4e-16 * want, "x {x}: {got} vs {want}");
            x -= 0.0137;
        }
        assert_eq!(exp_neg(0.0), 1.0);
        assert_eq!(exp_neg(-1e6), 0.0);
        assert_eq!(exp_neg(f64::NEG_INFINITY), 0.0);
    }

    #[test]
    fn lanes_match_eval_all() {
        let basis = Basis { kind: BasisKind::Gaussian, count: 13, radius: 2.5 };
        let lanes = GaussianLanes::new(&basis);
        let r: [f64; LANES] = std::array::from_fn(|l| l as f64 * 2.5 / 15.0);
        let mut out = vec![[0.0; LANES]; 13];
        lanes.eval(&r, &mut out);
        let mut want = vec![0.0; 13];
        for l in 0..LANES {
            basis.eval_all(r[l], &mut want);
            for h in 0..13 {
                // The exponent is formed with one rounding more than eval_all's.
                let arg = r[l] * r[l] / (2.0 * basis.gaussian_sigma(h).powi(2));
                let tol = 4e-16 * (1.0 + arg) * want[h];
                assert!((out[h][l] - want[h]).abs() <= tol, "h {h} r {}: {} vs {}", r[l], out[h][l], want[h]);
            }
        }
    }

    #[test]
    fn rows_match_eval_all_pair_by_pair() {
        assert_rows_match_brute(BasisKind::Gaussian, 22, &[(7, 3.3), (12, 40.0)], GaussianLanes::new, 1e-12, 2e-5);
    }
}
