//! The classical dipole evaluated fast, for the many evaluations of one fit.

use bssrdf_api::DipoleParams;

/// DipoleParams::rd with the per-dipole constants hoisted out of the loop over distances.
pub(super) struct DipoleEval {
    c: f64,
    zr: f64,
    zv: f64,
    str_: f64,
}

impl DipoleEval {
    pub(super) fn new(d: &DipoleParams) -> Self {
        let st = d.sigma_t_prime();
        let fdr = DipoleParams::fdr(d.eta);
        let a = (1.0 + fdr) / (1.0 - fdr);
        let zr = 1.0 / st;
        DipoleEval {
            c: d.reduced_albedo() / (4.0 * std::f64::consts::PI),
            zr,
            zv: zr * (1.0 + 4.0 * a / 3.0),
            str_: d.sigma_tr(),
        }
    }

    pub(super) fn rd(&self, r: f64) -> f64 {
        let r2 = r * r;
        let dr = (r2 + self.zr * self.zr).sqrt();
        let dv = (r2 + self.zv * self.zv).sqrt();
        self.c
            * (self.zr * (self.str_ * dr + 1.0) * (-self.str_ * dr).exp() / (dr * dr * dr)
                + self.zv * (self.str_ * dv + 1.0) * (-self.str_ * dv).exp() / (dv * dv * dv))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::material;

    #[test]
    fn fast_dipole_matches_the_api() {
        for d in material("ketchup").unwrap().dipoles(1.3).iter().chain(&material("cream").unwrap().dipoles(1.5)) {
            let e = DipoleEval::new(d);
            for r in [0.0, 1e-3, 0.1, 1.0, 7.0, 30.0] {
                assert!((e.rd(r) - d.rd(r)).abs() <= 1e-13 * d.rd(r), "{r}");
            }
        }
    }
}
