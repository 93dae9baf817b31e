//! [`ProfileTable`], a radial profile tabulated per bin of a [`Binner`], and
//! [`TableRender`], the render kernel's sum over pairs through it.

use super::{Binner, Chunk, Consumer, LANES};

/// A radial profile tabulated for rendering: per bin of a [`Binner`], one cubic in the
/// quantum-local coordinate t (linear in u = r^2) for each of three channels, coefficient
/// k of channel c at `coef[bin].0[4 k + c]`.
/// Built only by [`ProfileTable::new`], which checks that every bin has its row: the
/// table kernel reads rows unchecked.
pub struct ProfileTable {
    binner: Binner,
    coef: Vec<TableRow>,
}

#[derive(Clone, Copy, Debug, Default)]
#[repr(C, align(64))]
pub struct TableRow(pub [f32; 16]);

impl ProfileTable {
    /// Panics unless `coef` holds a row for each of the binner's bins.
    pub fn new(binner: Binner, coef: Vec<TableRow>) -> ProfileTable {
        assert!(coef.len() >= binner.bins(), "a profile table needs {} rows, not {}", binner.bins(), coef.len());
        ProfileTable { binner, coef }
    }

    pub fn binner(&self) -> &Binner {
        &self.binner
    }

    /// One row per bin of [`ProfileTable::binner`].
    pub fn rows(&self) -> &[TableRow] {
        &self.coef
    }
    /// Rd per channel at squared distance u (pixel units): the same arithmetic as the
    /// render kernel.
    #[inline(always)]
    pub fn eval(&self, u: f32) -> [f32; 4] {
        let r = u.sqrt();
        let i = self.binner.index(u, r) as usize;
        let t = self.binner.local_t(u);
        eval_row(&self.coef[i.min(self.coef.len() - 1)], t)
    }

    /// How many leading coefficients of the cubics are not zero in every row and channel:
    /// 1 for a piecewise-constant profile, whose evaluators may then skip the others.
    pub fn terms(&self) -> usize {
        let nonzero = |k: usize| self.coef.iter().any(|row| row.0[4 * k..4 * k + 3].iter().any(|&x| x != 0.0));
        (1..=4).rev().find(|&n| nonzero(n - 1)).unwrap_or(1)
    }
}

#[inline(always)]
fn eval_row(row: &TableRow, t: f32) -> [f32; 4] {
    let c = &row.0;
    let mut v = [0f32; 4];
    for e in 0..4 {
        v[e] = ((c[12 + e] * t + c[8 + e]) * t + c[4 + e]) * t + c[e];
    }
    v
}

/// Sum over pairs of K Rd(r), front and back, per channel, with Rd from a table.
pub struct TableRender<'a> {
    pub table: &'a ProfileTable,
    /// Partial sums per lane; the result is their total.
    pub acc: [[f64; 4]; LANES],
}

impl TableRender<'_> {
    pub fn new(table: &ProfileTable) -> TableRender<'_> {
        TableRender { table, acc: [[0.0; 4]; LANES] }
    }

    pub fn total(&self) -> [f64; 4] {
        let mut t = [0f64; 4];
        for a in &self.acc {
            for e in 0..4 {
                t[e] += a[e];
            }
        }
        t
    }
}

impl Consumer for TableRender<'_> {
    #[inline(always)]
    fn chunk(&mut self, c: &Chunk) {
        let binner = &self.table.binner;
        let mut idf = [0i32; LANES];
        let mut idb = [0i32; LANES];
        let mut tf = [0f32; LANES];
        let mut tb = [0f32; LANES];
        for l in 0..LANES {
            let (uf, ub) = (c.uf[l], c.ub[l]);
            idf[l] = binner.index(uf, uf.sqrt());
            idb[l] = binner.index(ub, ub.sqrt());
            tf[l] = binner.local_t(uf);
            tb[l] = binner.local_t(ub);
        }
        // One partial sum per lane: each is touched once per chunk, so consecutive pairs
        // never wait on one another's additions.
        for l in 0..LANES {
            // SAFETY: Binner::index is below bins() for any input, and ProfileTable::new
            // checked that the table has a row per bin.
            let rowf = unsafe { self.table.coef.get_unchecked(idf[l] as usize) };
            let rowb = unsafe { self.table.coef.get_unchecked(idb[l] as usize) };
            let vf = eval_row(rowf, tf[l]);
            let vb = eval_row(rowb, tb[l]);
            let (kf, kb, mut a) = (c.kf[l], c.kb[l], self.acc[l]);
            for e in 0..4 {
                a[e] += vf[e] as f64 * kf[e] + vb[e] as f64 * kb[e];
            }
            self.acc[l] = a;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_profile_table_without_a_row_per_bin_is_refused() {
        let b = Binner::coarse(1.0, 8, f64::INFINITY);
        assert!(std::panic::catch_unwind(|| ProfileTable::new(b, vec![TableRow::default(); 3])).is_err());
        assert_eq!(ProfileTable::new(b, vec![TableRow::default(); b.bins()]).rows().len(), b.bins());
    }
}
