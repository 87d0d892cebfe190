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

/// The natural log of a positive normal `x`, to within 2 ulp (Cephes'
/// polynomial on the mantissa in [sqrt(1/2), sqrt(2))). Zero, negative,
/// subnormal and non-finite inputs are outside its domain (the Box-Muller
/// draws that use it take uniforms in (0, 1]).
#[inline(always)]
pub fn ln(x: f32) -> f32 {
    const SQRT_HALF: f32 = std::f32::consts::FRAC_1_SQRT_2;
    let bits = x.to_bits();
    // x = m 2^e with m in [0.5, 1).
    let mut e = ((bits >> 23) & 0xff) as i32 - 126;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f00_0000);
    let small = m < SQRT_HALF;
    e -= small as i32;
    m = if small { m + m - 1.0 } else { m - 1.0 };
    let z = m * m;
    let mut y = 7.037_683_6e-2f32;
    y = y * m - 1.151_461e-1;
    y = y * m + 1.167_699_9e-1;
    y = y * m - 1.242_014_1e-1;
    y = y * m + 1.424_932_3e-1;
    y = y * m - 1.666_805_8e-1;
    y = y * m + 2.000_071_4e-1;
    y = y * m - 2.499_999_4e-1;
    y = y * m + 3.333_333e-1;
    y = y * m * z;
    let e = e as f32;
    y += -2.121_944_4e-4 * e;
    y += -0.5 * z;
    m + y + 0.693_359_4 * e
}

/// `cos(2 pi u)` for `u` in [0, 1), to within a few ulp: folded to an angle
/// in [0, pi/4] and Cephes' sine or cosine polynomial there. Branch-free and
/// without calls (no `floor`), so loops over it vectorise.
#[inline(always)]
pub fn cos_turns(u: f32) -> f32 {
    // cos(2 pi u) = cos(2 pi w) with w = min(u, 1 - u) in [0, 1/2] (exact for u >= 1/2).
    let w = if u > 0.5 { 1.0 - u } else { u };
    // cos(2 pi w) = -cos(2 pi (1/2 - w)): fold to [0, 1/4].
    let flip = w > 0.25;
    let w = if flip { 0.5 - w } else { w };
    // cos(t) = sin(pi/2 - t): past pi/4 use the sine of the complement.
    let use_sin = w > 0.125;
    let t = std::f32::consts::TAU * if use_sin { 0.25 - w } else { w };
    let z = t * t;
    let cos = 1.0 - 0.5 * z + z * z * ((2.443_315_7e-5 * z - 1.388_731_6e-3) * z + 4.166_664_6e-2);
    let sin = t + t * z * ((-1.951_529_6e-4 * z + 8.332_161e-3) * z - 1.666_665_5e-1);
    let v = if use_sin { sin } else { cos };
    if flip { -v } else { v }
}

/// `a * b + c` rounded once to f32, in software: the bits of the CPU's
/// fused multiply-add, for CPUs without one. The product of two f32 is exact
/// in f64; the sum is taken in f64 and rounded to odd (where inexact, its
/// last bit is forced to 1 toward the exact sum, using TwoSum's error term),
/// and a round-to-odd value of at least 2 x 24 + 2 bits rounds to the
/// correctly rounded f32. Branch-free, so a loop over it vectorises.
#[inline(always)]
pub fn fma_exact(a: f32, b: f32, c: f32) -> f32 {
    let p = a as f64 * b as f64;
    let c = c as f64;
    let s = p + c;
    // TwoSum: s + err is exactly p + c.
    let bb = s - p;
    let err = (p - (s - bb)) + (c - bb);
    // Written with masks and 64-bit adds, shifts and ands only, which SSE2 has,
    // so that a loop over it vectorises on x86-64's baseline.
    let bits = s.to_bits() as i64;
    let even = (bits & 1) - 1; // all ones where the last bit is 0
    let inexact = -((err != 0.0) as i64);
    let finite = -((s.abs() < f64::INFINITY) as i64);
    // One ulp toward the exact sum: +1 in magnitude where err has s's sign, else -1.
    let differ = ((err.to_bits() ^ s.to_bits()) >> 63) as i64;
    let step = 1 - 2 * differ;
    f64::from_bits((bits + (step & even & inexact & finite)) as u64) as f32
}

/// `tanh(x)` to within 2 ulp (Cephes' `tanhf`: its odd polynomial
/// below |x| = 0.625, `1 - 2 / (e^2|x| + 1)` above), computed branch-free on
/// |x| with the sign copied back, so that loops over it vectorise where
/// libm's `tanhf` is a scalar call. Saturates to +-1; NaN stays NaN.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let ax = x.abs();
    let z = ax * ax;
    let mut p = -5.704_988_7e-3f32;
    p = p * z + 2.063_909e-2;
    p = p * z - 5.373_971_6e-2;
    p = p * z + 1.333_144_2e-1;
    p = p * z - 3.333_328e-1;
    let small = p * z * ax + ax;
    let large = 1.0 - 2.0 / (exp(ax + ax) + 1.0);
    (if ax < 0.625 { small } else { large }).copysign(x)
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
    fn ln_and_cos_turns_are_close_to_libm() {
        let mut worst = (0.0f64, 0.0f64);
        for i in 1..=(1 << 16) {
            let x = i as f32 / 65_536.0;
            let reference = (x as f64).ln();
            let err = (ln(x) as f64 - reference).abs() / (reference.abs().max(1e-30) * f32::EPSILON as f64);
            worst.0 = worst.0.max(if reference == 0.0 { (ln(x) as f64).abs() } else { err });
            let u = (i - 1) as f32 / 65_536.0;
            let reference = (std::f64::consts::TAU * u as f64).cos();
            worst.1 = worst.1.max((cos_turns(u) as f64 - reference).abs());
        }
        assert!(worst.0 <= 2.0, "ln: worst {} ulp", worst.0);
        assert!(worst.1 <= 3e-7, "cos_turns: worst absolute error {}", worst.1);
        assert_eq!(ln(1.0), 0.0);
        assert_eq!(cos_turns(0.0), 1.0);
    }

    #[test]
    fn software_fma_gives_the_fused_bits() {
        // libm's fmaf is correctly rounded too; random triples and the cases
        // where a plain multiply-then-add differs (cancellation, ties, tiny, huge).
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut cases: Vec<(f32, f32, f32)> = (0..200_000)
            .map(|_| {
                let r = next();
                let scale =
                    |bits: u64| f32::from_bits((bits as u32 & 0x807f_ffff) | (((bits >> 23) as u32 % 60 + 97) << 23));
                (scale(r), scale(r >> 21), scale(r >> 42) * if r & 1 == 0 { 1.0 } else { 1e-8 })
            })
            .collect();
        cases.extend([
            (1.0 + f32::EPSILON, 1.0 - f32::EPSILON, -1.0),
            (0.1, 10.0, -1.0),
            (3e38, 2.0, -3e38),
            (1e-20, 1e-20, 0.0),
            (f32::MAX, 2.0, 0.0),
            (-0.0, 0.0, -0.0),
            (f32::NAN, 1.0, 1.0),
            (f32::INFINITY, 1.0, -1.0),
        ]);
        for &(a, b, c) in &cases {
            let (ours, reference) = (fma_exact(a, b, c), libm::fmaf(a, b, c));
            assert!(
                ours.to_bits() == reference.to_bits() || (ours.is_nan() && reference.is_nan()),
                "fma({a:e}, {b:e}, {c:e}) = {ours:e}, libm says {reference:e}"
            );
        }
    }

    #[test]
    fn tanh_is_within_2_ulp_and_keeps_signs_saturation_and_nan() {
        let mut worst = 0.0f64;
        let mut check = |x: f32| {
            let reference = (x as f64).tanh();
            let ulp = ((reference.abs() as f32).max(f32::MIN_POSITIVE) * f32::EPSILON) as f64;
            worst = worst.max((tanh(x) as f64 - reference).abs() / ulp);
        };
        for i in -200_000..=200_000 {
            check(i as f32 * 1e-4); // [-20, 20]
            check(i as f32 * 1e-9); // near zero, where the polynomial answers
        }
        for x in [0.625f32, 0.625f32.next_down(), 0.625f32.next_up(), 1e-30, 1e-38, 9.0, 44.0, 1e30] {
            check(x);
            check(-x);
        }
        assert!(worst <= 2.0, "worst error {worst} ulp");
        assert_eq!(tanh(0.0).to_bits(), 0.0f32.to_bits());
        assert_eq!(tanh(-0.0).to_bits(), (-0.0f32).to_bits());
        assert_eq!((tanh(1e30), tanh(-1e30), tanh(f32::INFINITY)), (1.0, -1.0, 1.0));
        assert!(tanh(f32::NAN).is_nan());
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
