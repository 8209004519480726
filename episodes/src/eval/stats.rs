//! How sure a rate is: Wilson score intervals for a success count, and Fisher's exact test
//! for two policies' counts (LeRobot's evaluation statistics are the model). A rate of 40
//! episodes is about ±10 points, so every rate in a report carries its interval, and two
//! models run on the same episodes are compared by a test, not by their difference.

/// z for a two-sided 95% interval.
const Z95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval (95%) of `k` successes in `n` trials, as rates in [0, 1];
/// `[0, 1]` for no trials. Unlike the normal approximation it stays inside [0, 1] and is
/// not degenerate at 0 or `n` successes.
pub fn wilson(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (k, n) = (k.min(n) as f64, n as f64);
    let p = k / n;
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    // At 0 or n successes the bound is exactly 0 or 1 (rounding leaves it a hair inside).
    let lo = if k == 0.0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [lo, hi]
}

/// `ln(n!)` for every `n` up to `max`.
fn ln_factorials(max: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(max + 1);
    let mut acc = 0.0;
    out.push(0.0);
    for i in 1..=max {
        acc += (i as f64).ln();
        out.push(acc);
    }
    out
}

/// The hypergeometric probabilities of the 2 × 2 tables with the margins of `a` of `n1`
/// against `b` of `n2`: per possible `a'` (from `lo`), its probability.
fn hypergeometric(a: usize, n1: usize, b: usize, n2: usize) -> (usize, Vec<f64>) {
    let (a, b) = (a.min(n1), b.min(n2));
    let k = a + b;
    let n = n1 + n2;
    let lf = ln_factorials(n);
    let ln_choose = |n: usize, r: usize| lf[n] - lf[r] - lf[n - r];
    let lo = k.saturating_sub(n2);
    let hi = k.min(n1);
    let total = ln_choose(n, k);
    let probs = (lo..=hi)
        .map(|x| (ln_choose(n1, x) + ln_choose(n2, k - x) - total).exp())
        .collect();
    (lo, probs)
}

/// Two-sided Fisher exact test of `a` successes of `n1` against `b` of `n2`: the
/// probability, with the margins fixed, of a table at most as likely as the one seen
/// (R's `fisher.test` rule, with its relative tolerance of 1e-7).
pub fn fisher_two_sided(a: usize, n1: usize, b: usize, n2: usize) -> f64 {
    if n1 == 0 || n2 == 0 {
        return 1.0;
    }
    let (lo, probs) = hypergeometric(a, n1, b, n2);
    let seen = probs[a.min(n1) - lo];
    let p: f64 = probs.iter().filter(|&&q| q <= seen * (1.0 + 1e-7)).sum();
    p.min(1.0)
}

/// One-sided Fisher exact test that the first rate is below the second: the probability,
/// with the margins fixed, of `a` or fewer successes in the first group.
pub fn fisher_less(a: usize, n1: usize, b: usize, n2: usize) -> f64 {
    if n1 == 0 || n2 == 0 {
        return 1.0;
    }
    let (lo, probs) = hypergeometric(a, n1, b, n2);
    let p: f64 = probs[..=a.min(n1) - lo].iter().sum();
    p.min(1.0)
}

/// `87.5% [74.0, 94.5]`: a rate with its interval, for people.
pub fn rate_words(rate: f64, interval: [f64; 2]) -> String {
    format!(
        "{:.1}% [{:.1}, {:.1}]",
        rate * 100.0,
        interval[0] * 100.0,
        interval[1] * 100.0
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn wilson_matches_the_published_values() {
        // 35 of 40: 74–95% (the figure); statsmodels' proportion_confint
        // (method="wilson") gives 0.7389, 0.9454.
        let [lo, hi] = wilson(35, 40);
        assert!(
            close(lo, 0.7389, 5e-4) && close(hi, 0.9454, 5e-4),
            "{lo} {hi}"
        );
        let [lo, hi] = wilson(0, 10);
        assert!(lo == 0.0 && close(hi, 0.2775, 5e-4), "{hi}");
        let [lo, hi] = wilson(10, 10);
        assert!(close(lo, 0.7225, 5e-4) && hi == 1.0, "{lo}");
        assert_eq!(wilson(0, 0), [0.0, 1.0]);
    }

    #[test]
    fn fisher_matches_the_published_values() {
        // The figures: 35/40 against 33/40 gives p = 0.76; 106/120 against 89/120
        // gives p = 0.008 (scipy.stats.fisher_exact: 0.7555 and 0.00766).
        assert!(close(fisher_two_sided(35, 40, 33, 40), 0.7555, 1e-3));
        assert!(close(fisher_two_sided(106, 120, 89, 120), 0.00766, 2e-4));
        // Fisher's tea-tasting table [[3, 1], [1, 3]]: two-sided 0.4857, one-sided 0.9857.
        assert!(close(fisher_two_sided(3, 4, 1, 4), 0.4857, 1e-4));
        assert!(close(fisher_less(3, 4, 1, 4), 0.9857, 1e-4));
        assert!(close(fisher_less(1, 4, 3, 4), 0.2429, 1e-4));
        // Symmetric, and 1 for equal counts.
        assert_eq!(
            fisher_two_sided(10, 40, 30, 40),
            fisher_two_sided(30, 40, 10, 40)
        );
        assert!(close(fisher_two_sided(20, 40, 20, 40), 1.0, 1e-9));
        assert_eq!(fisher_two_sided(1, 0, 3, 4), 1.0);
    }

    #[test]
    fn a_clear_drop_is_significant_one_sided() {
        assert!(fisher_less(30, 40, 40, 40) < 0.01);
        assert!(fisher_less(39, 40, 40, 40) > 0.05);
    }
}
