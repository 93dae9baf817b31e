//! The check of `anneal_hermite`'s result for a far tail that carries light without falling
//! off, which a diffusion profile does not have.

/// A far tail that carries light without falling off.
pub struct FlatTail {
    /// Share of the integral of 2 pi r Rd beyond half the support.
    pub far_fraction: f64,
    /// Rd(0.9 R) / Rd(0.5 R).
    pub ratio: f64,
}

/// The channel's tail when it is flat and carries light: Rd(0.9 R) above half of
/// Rd(0.5 R) while more than a tenth of the integral of 2 pi r Rd lies beyond 0.5 R, R the
/// profile's support.
pub fn flat_tail(ch: &bssrdf_api::ChannelProfile) -> Option<FlatTail> {
    let support = ch.support();
    if !(support.is_finite() && support > 0.0) {
        return None;
    }
    const STEPS: usize = 1000;
    let (mut near, mut far) = (0.0, 0.0);
    for i in 0..STEPS {
        let r = (i as f64 + 0.5) / STEPS as f64 * support;
        let ring = r * ch.eval(r).max(0.0);
        if r > 0.5 * support {
            far += ring;
        } else {
            near += ring;
        }
    }
    let at_half = ch.eval(0.5 * support);
    let ratio = if at_half > 0.0 { ch.eval(0.9 * support) / at_half } else { 0.0 };
    let far_fraction = if near + far > 0.0 { far / (near + far) } else { 0.0 };
    (ratio > 0.5 && far_fraction > 0.1).then_some(FlatTail { far_fraction, ratio })
}

#[cfg(test)]
mod tests {
    use super::*;
    use bssrdf_api::HermiteCurve;

    #[test]
    fn a_flat_far_tail_is_found_and_a_falling_one_is_not() {
        let curve = |values: Vec<f64>| bssrdf_api::ChannelProfile {
            smooth: Some(HermiteCurve {
                knots: (0..values.len()).map(|k| k as f64 / (values.len() - 1) as f64).collect(),
                slopes: vec![0.0; values.len()],
                values,
            }),
            ..Default::default()
        };
        // A drop to a plateau of a tenth, from 0.3 on: most of 2 pi r Rd lies far out.
        let flat = curve(vec![1.0, 0.5, 0.2, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]);
        let tail = flat_tail(&flat).expect("a flat tail");
        assert!(tail.far_fraction > 0.3 && tail.ratio > 0.9, "{} {}", tail.far_fraction, tail.ratio);
        // An exponential fall carries almost nothing beyond half the support.
        let falling = curve((0..11).map(|k| (-(k as f64)).exp()).collect());
        assert!(flat_tail(&falling).is_none());
        // Flat but carrying little light: not reported.
        let faint = curve(vec![1.0, 0.2, 0.01, 0.001, 0.001, 0.001, 0.001, 0.001, 0.001, 0.001, 0.001]);
        assert!(flat_tail(&faint).is_none());
    }
}
