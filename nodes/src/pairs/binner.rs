//! [`Binner`], the map from a squared pair distance to a bin that the histogram kernels and
//! the profile table share, so that a pair lands in the same bin in assembly and rendering.

/// Maps a squared pair distance u (pixel units) to a bin: `q(u) + c(u)` where q is a
/// log-spaced quantum and c a uniform coarse bin, both non-decreasing in u, so each bin
/// is an interval of distance inside one quantum and one coarse bin.
///
/// Quanta: 0 holds u < u_min (a power of two); quantum k >= 1 holds the 2^-bits-wide slice
/// k-1 of the octaves of u above u_min, read straight off the f32 bit pattern; the last
/// quantum also holds everything beyond. Coarse: `min(floor(sqrt(u) * scale), cap)`, plus
/// one when u > cut.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Binner {
    q_base: i32,
    q_shift: u32,
    /// Largest value of the shifted offset, so quanta are 0..=q_top+1.
    q_top: i32,
    scale: f32,
    cap: f32,
    cut: f32,
}

/// What a [`Binner`] knows about one of its bins.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BinInfo {
    pub quantum: usize,
    /// Coarse index c(u) of every pair in the bin.
    pub coarse: usize,
    /// Distance range covered, pixel units (approximate at the edges, for sanity checks).
    pub r_lo: f64,
    pub r_hi: f64,
}

impl Binner {
    /// No quanta: bins are the coarse bins only.
    ///
    /// Panics unless `scale` is finite and >= 0, `cap` <= [`Binner::MAX_CAP`] and `cut_u`
    /// is not NaN: every index is then below [`Binner::bins`] for any input, which the
    /// histogram and table kernels rely on.
    pub fn coarse(scale: f64, cap: usize, cut_u: f64) -> Binner {
        Self::check_grid(scale, cap, cut_u);
        Binner { q_base: 0, q_shift: 23, q_top: -1, scale: scale as f32, cap: cap as f32, cut: cut_u as f32 }
    }

    /// The largest coarse cap: exact in f32, and far beyond any image's pair distances.
    pub const MAX_CAP: usize = 1 << 24;

    fn check_grid(scale: f64, cap: usize, cut_u: f64) {
        assert!(scale.is_finite() && scale >= 0.0 && (scale as f32).is_finite(), "Binner: bad scale {scale}");
        assert!(cap <= Self::MAX_CAP, "Binner: cap {cap} above {}", Self::MAX_CAP);
        assert!(!cut_u.is_nan(), "Binner: the cut is NaN");
    }

    /// Quanta of 2^-`bits` octave of u from u_min = 2^`min_exp` up to `u_max`, combined
    /// with a coarse grid. Panics on the arguments [`Binner::coarse`] rejects, on more than
    /// 10 bits and on a `min_exp` outside -120..=120.
    pub fn fine(min_exp: i32, bits: u32, u_max: f64, scale: f64, cap: usize, cut_u: f64) -> Binner {
        assert!(bits <= 10 && (-120..=120).contains(&min_exp));
        Self::check_grid(scale, cap, cut_u);
        let u_min = 2f32.powi(min_exp);
        let q_base = u_min.to_bits() as i32;
        let q_shift = 23 - bits;
        // A little headroom: f32 pair distances may round above an f64 bound.
        let top = ((u_max * 1.001).max(u_min as f64).min(f32::MAX as f64) as f32).to_bits() as i32;
        let q_top = ((top - q_base) >> q_shift).max(0);
        Binner { q_base, q_shift, q_top, scale: scale as f32, cap: cap as f32, cut: cut_u as f32 }
    }

    #[inline(always)]
    pub fn quantum(&self, u: f32) -> i32 {
        ((u.to_bits() as i32 - self.q_base) >> self.q_shift).max(-1).min(self.q_top) + 1
    }

    #[inline(always)]
    pub fn coarse_of(&self, u: f32, r: f32) -> i32 {
        self.coarse_with::<true>(u, r)
    }

    /// [`Binner::coarse_of`], with the cut test compiled out when `CUT` is false, which is
    /// exact when the binner has no cut ([`Binner::has_cut`] false: u > infinity never holds).
    #[inline(always)]
    fn coarse_with<const CUT: bool>(&self, u: f32, r: f32) -> i32 {
        let x = r * self.scale;
        // Written as comparisons (cap for NaN), which are one vector min and max each;
        // `f32::min`'s NaN rule costs two more instructions per vector.
        let x = if x < self.cap { x } else { self.cap };
        let x = if x > 0.0 { x } else { 0.0 };
        // SAFETY: x is in [0, cap] for any u and r (NaN went to cap, negatives to 0), and cap
        // <= MAX_CAP (checked by the constructors) fits i32.
        let c: i32 = unsafe { x.to_int_unchecked() };
        if CUT {
            c + (u > self.cut) as i32
        } else {
            c
        }
    }

    /// Bin of a pair with squared distance u and distance r = sqrt(u).
    #[inline(always)]
    pub fn index(&self, u: f32, r: f32) -> i32 {
        self.index_with::<true>(u, r)
    }

    #[inline(always)]
    pub(super) fn index_with<const CUT: bool>(&self, u: f32, r: f32) -> i32 {
        self.quantum(u) + self.coarse_with::<CUT>(u, r)
    }

    /// Whether a coarse index can be raised by the cut (a finite cut).
    pub fn has_cut(&self) -> bool {
        self.cut.is_finite()
    }

    /// Number of bins; every index is below it.
    pub fn bins(&self) -> usize {
        let coarse_max = self.cap as usize + usize::from(self.has_cut());
        (self.q_top + 1) as usize + coarse_max + 1
    }

    /// Quantum `q`'s range of u as f32 bit patterns, inclusive.
    fn quantum_bits(&self, q: i32) -> (u32, u32) {
        let lo = if q == 0 { 0 } else { self.q_base + ((q - 1) << self.q_shift) };
        let hi = if q == self.q_top + 1 {
            f32::MAX.to_bits() as i32
        } else if q == 0 {
            self.q_base - 1
        } else {
            lo + (1 << self.q_shift) - 1
        };
        (lo as u32, hi as u32)
    }

    /// The range of u in quantum q (f64, upper end exclusive; infinity for the last).
    pub fn quantum_range(&self, q: usize) -> (f64, f64) {
        let q = q as i32;
        let (lo, _) = self.quantum_bits(q);
        let lo = if q == 0 { 0.0 } else { f32::from_bits(lo) as f64 };
        let hi = if q == self.q_top + 1 { f64::INFINITY } else { f32::from_bits(self.quantum_bits(q + 1).0) as f64 };
        (lo, hi)
    }

    /// The nominal range of u of quantum q (for the last one, the slice it would cover
    /// without the catch-all beyond), in which [`Binner::local_t`] runs from 0 to 1.
    pub fn quantum_span(&self, q: usize) -> (f64, f64) {
        let q = q as i32;
        if q == 0 {
            return (0.0, f32::from_bits(self.q_base as u32) as f64);
        }
        let lo = self.q_base + ((q - 1) << self.q_shift);
        (f32::from_bits(lo as u32) as f64, f32::from_bits((lo + (1 << self.q_shift)) as u32) as f64)
    }

    /// Quantum-local coordinate t in [0, 1) of u, linear in u: the mantissa bits below the
    /// quantum index, or u / u_min in quantum 0.
    #[inline(always)]
    pub fn local_t(&self, u: f32) -> f32 {
        let mask = (1u32 << self.q_shift) - 1;
        let low = (u.to_bits() & mask) as f32 * f32::from_bits((127 - self.q_shift) << 23);
        let u_min = f32::from_bits(self.q_base as u32);
        let first = u / u_min;
        if u.to_bits() < self.q_base as u32 {
            first
        } else {
            low
        }
    }

    /// For every bin: its quantum, coarse index and distance range. Bins that no distance
    /// maps to (gaps where quantum and coarse edges coincide) are `None`. The ranges are
    /// found by bisection over f32 bit patterns, so they are exactly the sets of f32
    /// squared distances that [`Binner::index`] sends to each bin.
    pub fn bin_info(&self) -> Vec<Option<BinInfo>> {
        let mut info = vec![None; self.bins()];
        let coarse = |bits: u32| {
            let u = f32::from_bits(bits);
            self.coarse_of(u, u.sqrt())
        };
        // First bit pattern in [lo, hi] whose coarse index is >= c (hi + 1 if none).
        let first_at_least = |c: i32, lo: u32, hi: u32| {
            let (mut a, mut b) = (lo as u64, hi as u64 + 1);
            while a < b {
                let mid = (a + b) / 2;
                if coarse(mid as u32) >= c {
                    b = mid;
                } else {
                    a = mid + 1;
                }
            }
            a
        };
        for q in 0..=(self.q_top + 1) {
            let (lo, hi) = self.quantum_bits(q);
            let (c_lo, c_hi) = (coarse(lo), coarse(hi));
            for c in c_lo..=c_hi {
                let start = first_at_least(c, lo, hi);
                let end = first_at_least(c + 1, lo, hi);
                if start >= end {
                    continue;
                }
                let r = |bits: u64| (f32::from_bits(bits as u32) as f64).sqrt();
                let r_hi = if q == self.q_top + 1 && c == c_hi { f64::INFINITY } else { r(end - 1) };
                info[(q + c) as usize] =
                    Some(BinInfo { quantum: q as usize, coarse: c as usize, r_lo: r(start), r_hi });
            }
        }
        info
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pairs::splitmix;

    /// Any f32 at all: random bit patterns, with the special values mixed in.
    fn any_f32(state: &mut u64) -> f32 {
        let bits = splitmix(state);
        match bits % 16 {
            0 => [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, f32::MAX, f32::MIN][(bits >> 8) as usize % 6],
            _ => f32::from_bits((bits >> 16) as u32),
        }
    }

    #[test]
    fn every_binner_index_is_a_bin_for_any_input_even_nan_negative_or_huge() {
        let mut state = 7u64;
        for trial in 0..200 {
            let scale = (splitmix(&mut state) % 1000) as f64 / 7.0;
            let cap = (splitmix(&mut state) % 300) as usize;
            let cut = if trial % 2 == 0 { f64::INFINITY } else { (splitmix(&mut state) % 5000) as f64 };
            let binners =
                [Binner::coarse(scale, cap, cut), Binner::fine(-(trial % 9), (trial % 6) as u32, 1e6, scale, cap, cut)];
            for b in binners {
                for _ in 0..2000 {
                    let (u, r) = (any_f32(&mut state), any_f32(&mut state));
                    let i = b.index(u, r);
                    assert!(i >= 0 && (i as usize) < b.bins(), "{b:?}: index({u}, {r}) = {i} of {}", b.bins());
                    assert!(b.coarse_of(u, r) >= 0);
                }
            }
        }
    }

    #[test]
    fn binner_constructors_reject_scales_and_caps_that_would_index_outside() {
        for (scale, cap, cut) in [
            (-1.0, 10, f64::INFINITY),
            (f64::NAN, 10, f64::INFINITY),
            (f64::INFINITY, 10, f64::INFINITY),
            (1e300, 10, f64::INFINITY),
            (1.0, Binner::MAX_CAP + 1, f64::INFINITY),
            (1.0, 10, f64::NAN),
        ] {
            for fine in [false, true] {
                let made = std::panic::catch_unwind(|| {
                    if fine {
                        Binner::fine(-4, 4, 1e4, scale, cap, cut)
                    } else {
                        Binner::coarse(scale, cap, cut)
                    }
                });
                assert!(made.is_err(), "accepted scale {scale}, cap {cap}, cut {cut} (fine: {fine})");
            }
        }
    }

    #[test]
    fn quanta_follow_the_octaves_of_u_and_coarse_bins_split_them() {
        let b = Binner::fine(-4, 4, 1e4, 0.1, 20, f64::INFINITY);
        // Below u_min = 1/16: quantum 0; exact powers of two start a quantum.
        assert_eq!(b.quantum(0.0), 0);
        assert_eq!(b.quantum(0.0624), 0);
        assert_eq!(b.quantum(0.0625), 1);
        assert_eq!(b.quantum(0.125), 17);
        assert_eq!(b.quantum(1.0), 65);
        // Beyond u_max everything lands in the last quantum.
        assert_eq!(b.quantum(1e30), b.q_top + 1);
        let info = b.bin_info();
        assert_eq!(info.len(), b.bins());
        // Sample u densely: each pair's bin must agree with the bin's recorded quantum and
        // coarse index, and the index must be non-decreasing in u.
        let mut last = 0;
        let mut u = 1e-6f32;
        while u < 2e4 {
            let r = u.sqrt();
            let i = b.index(u, r);
            assert!(i >= last && (i as usize) < b.bins());
            last = i;
            let bi = info[i as usize].expect("a reached bin is described");
            assert_eq!(bi.quantum as i32, b.quantum(u));
            assert_eq!(bi.coarse as i32, b.coarse_of(u, r));
            assert!(r as f64 >= bi.r_lo * (1.0 - 1e-6) && r as f64 <= bi.r_hi * (1.0 + 1e-6), "u {u} {bi:?}");
            u *= 1.0007;
        }
    }

    #[test]
    fn local_t_is_linear_in_u_inside_a_quantum() {
        let b = Binner::fine(-8, 4, 1e5, 0.0, 0, f64::INFINITY);
        for &u in &[0.001f32, 0.5, 1.0, 3.7, 123.4, 9999.0] {
            let q = b.quantum(u) as usize;
            let (lo, hi) = b.quantum_range(q);
            let expect = (u as f64 - lo) / (hi - lo);
            assert!((b.local_t(u) as f64 - expect).abs() < 1e-6, "u {u}: {} vs {expect}", b.local_t(u));
        }
    }
}
