//! Calls into faer, leaving the vector registers as the rest of the code expects them.
//!
//! faer's x86 matrix kernels return with the upper halves of the AVX registers in use (no
//! `vzeroupper`). Until something clears them, every SSE instruction of code built for the
//! baseline x86-64 target, which is most of this crate outside the dispatched pair kernels,
//! carries a false dependency on those halves and runs many times slower: measured on the
//! dipole fit, its objective evaluations after one Gram product ran 15x slower. So every
//! faer call goes through [`faer()`], which clears the upper halves when it returns.

/// Run `call` (anything that calls faer's kernels) and clear the vector registers' upper
/// halves afterwards.
#[inline]
pub fn faer<T>(call: impl FnOnce() -> T) -> T {
    let out = call();
    clear_upper_halves();
    out
}

#[inline]
fn clear_upper_halves() {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX, so `vzeroupper` exists; it only zeroes bits 128 and up of
        // the vector registers, which no live value of the caller holds across this call.
        unsafe { std::arch::x86_64::_mm256_zeroupper() };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faer_returns_the_calls_value() {
        let m = ::faer::Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 2.0 } else { 0.0 });
        let det = faer(|| m.determinant());
        assert_eq!(det, 8.0);
    }
}
