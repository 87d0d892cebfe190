//! Scalar functions the CPU twins share, written so that loops over them
//! vectorise (no calls into libm, no branches).

/// `e^x` to within 2 ulp for the normal range (Cephes' polynomial on a
/// Cody-Waite range reduction); results that would overflow or fall below the
/// smallest normal float are clamped to the range's ends. NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split in two so that n * LN2_HI is exact for |n| < 2^10.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5 * 2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let shifted = x * LOG2_E + ROUND;
    let n = shifted - ROUND;
    // The same integer from the bits (the low mantissa bits of `shifted`):
    // integer arithmetic vectorises, where `n as i32` (a saturating cast) does not.
    let n_int = shifted.to_bits() as i32 - ROUND.to_bits() as i32;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5e-1; // 5.000_000_1e-1 in the fit, the same f32
    let e = p * r * r + r + 1.0;
    // 2^n through the exponent bits; n is in [-126, 127] after the clamp.
    e * f32::from_bits(((n_int + 127) << 23) as u32)
}

/// The logistic function `1 / (1 + e^-x)`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_2_ulp_of_libm_over_the_normal_range() {
        let mut worst = 0.0f64;
        for i in 0..200_001 {
            let x = -87.0 + 175.0 * i as f32 / 200_000.0;
            let (ours, reference) = (exp(x) as f64, (x as f64).exp());
            let ulp = (reference as f32).abs() * f32::EPSILON;
            worst = worst.max((ours - reference).abs() / ulp as f64);
        }
        assert!(worst <= 2.0, "worst error {worst} ulp");
    }

    #[test]
    fn exp_clamps_and_keeps_nan() {
        assert!(exp(1000.0).is_finite() && exp(1000.0) > 1e38);
        assert!(exp(-1000.0) > 0.0 && exp(-1000.0) < 1.3e-38, "{}", exp(-1000.0));
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn sigmoid_matches_its_definition() {
        for i in -400..=400 {
            let x = i as f32 * 0.05;
            let reference = 1.0 / (1.0 + (-(x as f64)).exp());
            assert!((sigmoid(x) as f64 - reference).abs() < 2e-7, "sigmoid({x})");
        }
        assert_eq!(sigmoid(-200.0), sigmoid(-100.0));
        assert!(sigmoid(200.0) == 1.0);
    }
}
