//! Statistics over seeds, for the report: means, spreads, bootstrap
//! intervals and the two tests a comparison with the paper needs (Welch's
//! t-test against published per-seed summaries, and an exact paired
//! permutation test for "A scores higher than B" on the same seeds).
//! Everything here is deterministic: the same values give the same report.

use rand::{Rng, SeedableRng};

/// Bootstrap resamples per interval.
pub const RESAMPLES: usize = 10_000;

pub fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// The sample standard deviation (n - 1 in the denominator); NaN below two values.
pub fn sample_sd(values: &[f64]) -> f64 {
    if values.len() < 2 {
        return f64::NAN;
    }
    let m = mean(values);
    (values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (values.len() - 1) as f64).sqrt()
}

/// The mean and half the population standard deviation (the paper's band).
pub fn mean_half_std(values: &[f64]) -> (f64, f64) {
    let m = mean(values);
    let std = (values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / values.len() as f64).sqrt();
    (m, 0.5 * std)
}

/// The interquartile mean: the mean of what is left when a quarter of the
/// values (rounded down) is cut from each end, as `scipy.stats.trim_mean(x, 0.25)`.
pub fn interquartile_mean(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let cut = sorted.len() / 4;
    mean(&sorted[cut..sorted.len() - cut])
}

/// A statistic over seeds, with its percentile-bootstrap 95% interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    pub value: f64,
    /// None with fewer than two seeds.
    pub ci: Option<(f64, f64)>,
}

/// `statistic` of `values` and its 95% interval from [`RESAMPLES`] resamples
/// of the seeds with replacement (a fixed stream: the same report every time).
pub fn bootstrap(values: &[f64], statistic: fn(&[f64]) -> f64) -> Option<Estimate> {
    if values.is_empty() {
        return None;
    }
    let value = statistic(values);
    if values.len() < 2 {
        return Some(Estimate { value, ci: None });
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut sample = vec![0.0; values.len()];
    let mut stats: Vec<f64> = (0..RESAMPLES)
        .map(|_| {
            for slot in sample.iter_mut() {
                *slot = values[rng.random_range(0..values.len())];
            }
            statistic(&sample)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    let at = |q: f64| stats[((q * (RESAMPLES - 1) as f64).round() as usize).min(RESAMPLES - 1)];
    Some(Estimate { value, ci: Some((at(0.025), at(0.975))) })
}

/// A sample as its summary: what a paper's table gives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    pub mean: f64,
    pub sd: f64,
    pub n: usize,
}

impl Summary {
    pub fn of(values: &[f64]) -> Summary {
        Summary { mean: mean(values), sd: sample_sd(values), n: values.len() }
    }
}

/// Welch's unequal-variance t-test of two samples' means.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Welch {
    pub t: f64,
    /// Welch-Satterthwaite degrees of freedom.
    pub df: f64,
    /// Two-sided p-value.
    pub p: f64,
}

/// Welch's t-test from two summaries (as `scipy.stats.ttest_ind_from_stats(...,
/// equal_var=False)`); None unless both have two or more values and some spread.
pub fn welch(a: Summary, b: Summary) -> Option<Welch> {
    if a.n < 2 || b.n < 2 {
        return None;
    }
    let (va, vb) = (a.sd * a.sd / a.n as f64, b.sd * b.sd / b.n as f64);
    if !(va + vb > 0.0) || !(va + vb).is_finite() {
        return None;
    }
    let t = (a.mean - b.mean) / (va + vb).sqrt();
    let df = (va + vb).powi(2) / (va * va / (a.n - 1) as f64 + vb * vb / (b.n - 1) as f64);
    Some(Welch { t, df, p: student_t_two_sided(t, df) })
}

/// P(|T| >= |t|) for Student's t with `df` degrees of freedom.
pub fn student_t_two_sided(t: f64, df: f64) -> f64 {
    regularized_incomplete_beta(df / 2.0, 0.5, df / (df + t * t))
}

/// The exact paired permutation test that `a` is higher than `b`, seed by
/// seed: of the 2^n ways to swap the members of each pair, the share whose
/// mean difference is at least the observed one (one-sided p; the observed
/// assignment counts, so p >= 2^-n). Above 20 pairs, 2^20 random swaps from
/// a fixed stream stand in for the full enumeration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Paired {
    pub pairs: usize,
    /// Pairs where `a` is strictly higher.
    pub a_higher: usize,
    pub mean_difference: f64,
    pub p: f64,
}

pub fn paired_permutation(pairs: &[(f64, f64)]) -> Option<Paired> {
    if pairs.is_empty() {
        return None;
    }
    let diffs: Vec<f64> = pairs.iter().map(|(a, b)| a - b).collect();
    let observed: f64 = diffs.iter().sum();
    // A relative tolerance so that an assignment equal to the observed one counts despite rounding.
    let tolerance = 1e-9 * diffs.iter().map(|d| d.abs()).sum::<f64>();
    let signed_sum =
        |signs: u64| -> f64 { diffs.iter().enumerate().map(|(i, d)| if signs >> i & 1 == 1 { -d } else { *d }).sum() };
    let (at_least, tried) = if diffs.len() <= 20 {
        let all = 1u64 << diffs.len();
        ((0..all).filter(|&s| signed_sum(s) >= observed - tolerance).count() as u64, all)
    } else {
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let tries = 1u64 << 20;
        let mut count = 1; // the observed assignment
        for _ in 1..tries {
            let sum: f64 = diffs.iter().map(|d| if rng.random::<bool>() { -d } else { *d }).sum();
            count += u64::from(sum >= observed - tolerance);
        }
        (count, tries)
    };
    Some(Paired {
        pairs: pairs.len(),
        a_higher: pairs.iter().filter(|(a, b)| a > b).count(),
        mean_difference: observed / pairs.len() as f64,
        p: at_least as f64 / tried as f64,
    })
}

/// ln Γ(x) for x > 0 (Lanczos' approximation, g = 7, nine terms: about 15 digits).
fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const COEFFICIENTS: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // The reflection formula keeps the series where it is accurate.
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut sum = COEFFICIENTS[0];
    for (i, c) in COEFFICIENTS.iter().enumerate().skip(1) {
        sum += c / (x + i as f64);
    }
    let t = x + G + 0.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

/// I_x(a, b), the regularized incomplete beta function, by its continued
/// fraction (modified Lentz), on the side of x where that converges fast.
pub fn regularized_incomplete_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front = (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_continued_fraction(a, b, x) / a
    } else {
        1.0 - front * beta_continued_fraction(b, a, 1.0 - x) / b
    }
}

fn beta_continued_fraction(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let nonzero = |v: f64| if v.abs() < TINY { TINY } else { v };
    let mut c = 1.0;
    let mut d = 1.0 / nonzero(1.0 - (a + b) * x / (a + 1.0));
    let mut h = d;
    for m in 1..=500 {
        let m = m as f64;
        // The even step of the fraction, then the odd one.
        let even = m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m));
        d = 1.0 / nonzero(1.0 + even * d);
        c = nonzero(1.0 + even / c);
        h *= d * c;
        let odd = -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0));
        d = 1.0 / nonzero(1.0 + odd * d);
        c = nonzero(1.0 + odd / c);
        let step = d * c;
        h *= step;
        if (step - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tolerance: f64) -> bool {
        (a - b).abs() <= tolerance * b.abs().max(1e-300)
    }

    #[test]
    fn student_t_matches_scipy() {
        // scipy.stats.t.sf(t, df) * 2
        for (t, df, p) in [
            (2.0, 10.0, 0.07338803477074037),
            (2.228138852, 10.0, 0.04999999999883647),
            (0.5, 3.7, 0.6453356333199318),
            (7.3, 1.2, 0.06112098928035577),
        ] {
            let got = student_t_two_sided(t, df);
            assert!(close(got, p, 1e-9), "t = {t}, df = {df}: {got} against {p}");
            assert!(close(student_t_two_sided(-t, df), p, 1e-9));
        }
        assert_eq!(student_t_two_sided(0.0, 4.0), 1.0);
    }

    #[test]
    fn welch_matches_scipy_from_stats() {
        // scipy.stats.ttest_ind_from_stats on these samples' mean, sd (ddof 1) and n, equal_var=False.
        let ours = [4996.0, 4500.0, 4800.0, 4732.0];
        let authors = [6648.0, 5634.0, 4972.0, 6632.0, 5141.0];
        let w = welch(Summary::of(&ours), Summary::of(&authors)).unwrap();
        assert!(close(w.t, -2.818111636208901, 1e-9), "{w:?}");
        assert!(close(w.p, 0.04045296151329953, 1e-8), "{w:?}");
        assert!(close(sample_sd(&ours), 204.64929350802396, 1e-12));
        // No spread or one value: no test.
        assert_eq!(welch(Summary::of(&[1.0, 1.0]), Summary::of(&[1.0, 1.0])), None);
        assert_eq!(welch(Summary::of(&[1.0]), Summary::of(&authors)), None);
    }

    #[test]
    fn incomplete_beta_at_known_points() {
        // I_x(1, 1) = x; I_x(a, b) = 1 - I_{1-x}(b, a); I_0.5(a, a) = 0.5.
        for x in [0.1, 0.37, 0.9] {
            assert!(close(regularized_incomplete_beta(1.0, 1.0, x), x, 1e-12));
            let (a, b) = (2.5, 0.7);
            let sum = regularized_incomplete_beta(a, b, x) + regularized_incomplete_beta(b, a, 1.0 - x);
            assert!(close(sum, 1.0, 1e-12));
        }
        assert!(close(regularized_incomplete_beta(3.3, 3.3, 0.5), 0.5, 1e-12));
        // I_x(a, 1) = x^a.
        assert!(close(regularized_incomplete_beta(4.0, 1.0, 0.6), 0.6f64.powi(4), 1e-12));
    }

    #[test]
    fn paired_permutation_counts_every_swap() {
        // All five pairs favour a: only the observed assignment is as extreme, p = 1/32.
        let all_higher: Vec<(f64, f64)> = (1..=5).map(|i| (10.0 + i as f64, i as f64)).collect();
        let p = paired_permutation(&all_higher).unwrap();
        assert_eq!((p.pairs, p.a_higher), (5, 5));
        assert!(close(p.p, 1.0 / 32.0, 1e-15));
        assert!(close(p.mean_difference, 10.0, 1e-15));
        // Differences +3, -1, +1 sum to 3; the 8 sign patterns give ±3 ± 1 ± 1, of which 5, 3 and 3 are >= 3.
        let mixed = [(4.0, 1.0), (0.0, 1.0), (2.0, 1.0)];
        let p = paired_permutation(&mixed).unwrap();
        assert!(close(p.p, 3.0 / 8.0, 1e-15), "{p:?}");
        assert_eq!(p.a_higher, 2);
        // The reverse question is the mirror image.
        let reversed: Vec<(f64, f64)> = mixed.iter().map(|&(a, b)| (b, a)).collect();
        assert!(close(paired_permutation(&reversed).unwrap().p, 7.0 / 8.0, 1e-15));
        assert_eq!(paired_permutation(&[]), None);
    }

    #[test]
    fn interquartile_mean_cuts_a_quarter_from_each_end() {
        // scipy.stats.trim_mean([1, 2, 3, 4, 5, 6, 7, 100], 0.25) = mean(3, 4, 5, 6) = 4.5
        assert_eq!(interquartile_mean(&[100.0, 2.0, 7.0, 1.0, 3.0, 6.0, 5.0, 4.0]), 4.5);
        assert_eq!(interquartile_mean(&[1.0, 2.0, 9.0]), 4.0, "fewer than 4: nothing cut");
    }

    #[test]
    fn bootstrap_intervals_hold_the_estimate_and_narrow_with_more_seeds() {
        assert_eq!(bootstrap(&[], mean), None);
        assert_eq!(bootstrap(&[3.0], mean), Some(Estimate { value: 3.0, ci: None }));
        let few: Vec<f64> = (0..5).map(|i| (i * 37 % 11) as f64).collect();
        let many: Vec<f64> = (0..80).map(|i| (i * 37 % 11) as f64).collect();
        let (a, b) = (bootstrap(&few, mean).unwrap(), bootstrap(&many, mean).unwrap());
        let (lo, hi) = a.ci.unwrap();
        assert!(lo <= a.value && a.value <= hi && lo < hi, "{a:?}");
        let width = |e: Estimate| e.ci.unwrap().1 - e.ci.unwrap().0;
        assert!(width(b) < width(a) / 2.0, "{a:?} {b:?}");
        assert_eq!(bootstrap(&few, mean), bootstrap(&few, mean), "the same report every time");
    }
}
