//! Running mean and sum of squared deviations (Welford; Chan et al. merge).
//!
//! Why not Σx and Σx²: ABTF values sit far from zero compared with their
//! spread (a pixel reading 50 ± 0.7), and `Σx² − (Σx)²/n` subtracts two
//! numbers that agree in most of their digits, so the variance drowns in
//! rounding error as parts accumulate. Welford's update keeps the mean and
//! M2 = Σ(x − mean)² directly; each step adds a non-negative term, so M2 never
//! goes negative and its relative error stays at a few ulps over any number
//! of samples (Welford 1962; Knuth TAOCP vol. 2, 4.2.2).
//!
//! Adding parts to an existing model uses the pairwise merge of Chan, Golub
//! and LeVeque (1979): with δ = mean_b − mean_a and n = n_a + n_b,
//!
//! ```text
//! mean = mean_a + δ · n_b / n
//! M2   = M2_a + M2_b + δ² · n_a · n_b / n
//! ```
//!
//! which is exact algebra, so a model extended by a batch equals the model of
//! all parts at once up to rounding.

/// Welford step for one sample `x`; `n` is the count *including* `x` (≥ 1).
#[inline(always)]
pub(crate) fn push(mean: &mut f64, m2: &mut f64, n: u32, x: f64) {
    let delta = x - *mean;
    *mean += delta / f64::from(n);
    // delta · (x − new mean) = delta² (n − 1) / n ≥ 0.
    *m2 += delta * (x - *mean);
}

/// Chan merge of (n_a, mean_a, M2_a) and (n_b, mean_b, M2_b); returns the
/// merged (mean, M2). Either side may be empty (count 0).
#[inline(always)]
pub(crate) fn merge(
    na: u32,
    mean_a: f64,
    m2_a: f64,
    nb: u32,
    mean_b: f64,
    m2_b: f64,
) -> (f64, f64) {
    if nb == 0 {
        return (mean_a, m2_a);
    }
    if na == 0 {
        return (mean_b, m2_b);
    }
    let (na, nb) = (f64::from(na), f64::from(nb));
    let n = na + nb;
    let delta = mean_b - mean_a;
    (
        mean_a + delta * (nb / n),
        m2_a + m2_b + delta * delta * (na * nb / n),
    )
}

/// Running statistics of one scalar: count, mean, M2.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunningStats {
    pub count: u32,
    pub mean: f64,
    /// Σ (x − mean)².
    pub m2: f64,
}

impl RunningStats {
    /// Add one sample. Counts saturate at `u32::MAX` (never reached by a
    /// golden model: that many parts would not fit on any disk).
    pub fn push(&mut self, x: f64) {
        self.count = self.count.saturating_add(1);
        push(&mut self.mean, &mut self.m2, self.count, x);
    }

    /// Merge another set of statistics into this one.
    pub fn merge(&mut self, other: &RunningStats) {
        let (mean, m2) = merge(
            self.count,
            self.mean,
            self.m2,
            other.count,
            other.mean,
            other.m2,
        );
        self.count = self.count.saturating_add(other.count);
        self.mean = mean;
        self.m2 = m2;
    }

    /// Sample variance M2 / (n − 1); 0 with fewer than two samples.
    pub fn sample_variance(&self) -> f64 {
        sample_variance(self.count, self.m2)
    }
}

/// Sample variance M2 / (n − 1), 0 for n < 2 (and never negative).
#[inline]
pub fn sample_variance(count: u32, m2: f64) -> f64 {
    if count < 2 {
        0.0
    } else {
        (m2 / f64::from(count - 1)).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// Two-pass reference with the correction term of Chan, Golub and
    /// LeVeque ("corrected two-pass"): M2 = Σ(x − m)² − (Σ(x − m))² / n.
    fn two_pass(xs: &[f64]) -> (f64, f64) {
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let (s1, s2) = xs.iter().fold((0.0, 0.0), |(a, b), &x| {
            let d = x - mean;
            (a + d, b + d * d)
        });
        (mean, s2 - s1 * s1 / n)
    }

    fn data(seed: u64, n: usize, offset: f64, sigma: f64) -> Vec<f64> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..n)
            .map(|_| offset + sigma * rng.sample::<f64, _>(StandardNormal))
            .collect()
    }

    #[test]
    fn welford_matches_two_pass_where_naive_fails() {
        // Offset 1e4 with noise 1e-4: Σx² is about 1e8 per sample, whose
        // rounding (1e8 · 1.1e-16) is as large as the variance itself.
        for (seed, offset, sigma) in [(1, 0.0, 1.0), (2, 50.0, 0.7), (3, 1e4, 1e-4)] {
            let xs = data(seed, 5000, offset, sigma);
            let (mean_ref, m2_ref) = two_pass(&xs);
            let mut s = RunningStats::default();
            xs.iter().for_each(|&x| s.push(x));
            let rel_mean = (s.mean - mean_ref).abs() / mean_ref.abs().max(1e-300);
            let rel_m2 = (s.m2 - m2_ref).abs() / m2_ref;
            assert!(
                rel_mean < 1e-12 || (s.mean - mean_ref).abs() < 1e-12,
                "offset {offset}: mean {} vs two-pass {mean_ref}",
                s.mean
            );
            assert!(
                rel_m2 < 1e-9,
                "offset {offset}: M2 {} vs two-pass {m2_ref} (relative {rel_m2:e})",
                s.m2
            );
            if offset == 1e4 {
                let n = xs.len() as f64;
                let (sum, sq) = xs.iter().fold((0.0, 0.0), |(a, b), &x| (a + x, b + x * x));
                let naive = sq - sum * sum / n;
                let rel_naive = (naive - m2_ref).abs() / m2_ref;
                assert!(
                    rel_naive > 1e-3,
                    "the test data should defeat the naive formula (relative error {rel_naive:e})"
                );
            }
        }
    }

    #[test]
    fn merge_equals_all_at_once() {
        let xs = data(7, 1001, 1e4, 0.01);
        let mut all = RunningStats::default();
        xs.iter().for_each(|&x| all.push(x));
        for split in [0, 1, 2, 500, 1000, 1001] {
            let (a, b) = xs.split_at(split);
            let mut sa = RunningStats::default();
            let mut sb = RunningStats::default();
            a.iter().for_each(|&x| sa.push(x));
            b.iter().for_each(|&x| sb.push(x));
            sa.merge(&sb);
            assert_eq!(sa.count, all.count, "split {split}");
            assert!(
                (sa.mean - all.mean).abs() <= 1e-12 * all.mean.abs(),
                "split {split}: mean {} vs {}",
                sa.mean,
                all.mean
            );
            assert!(
                (sa.m2 - all.m2).abs() <= 1e-9 * all.m2,
                "split {split}: M2 {} vs {}",
                sa.m2,
                all.m2
            );
        }
    }

    #[test]
    fn variance_needs_two_samples_and_is_never_negative() {
        let mut s = RunningStats::default();
        assert_eq!(s.sample_variance(), 0.0);
        s.push(3.0);
        assert_eq!(s.sample_variance(), 0.0);
        s.push(5.0);
        assert_eq!(s.sample_variance(), 2.0);
        assert_eq!(sample_variance(4, -1e-20), 0.0);
        // Identical samples: M2 stays exactly 0.
        let mut s = RunningStats::default();
        for _ in 0..100 {
            s.push(0.1 + 1e4);
        }
        assert_eq!(s.m2, 0.0);
    }

    #[test]
    fn random_values_never_give_negative_m2() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        for _ in 0..200 {
            let mut s = RunningStats::default();
            let base: f64 = rng.random_range(-1e6..1e6);
            for _ in 0..rng.random_range(1..50) {
                s.push(base + rng.random_range(-1e-6..1e-6));
            }
            assert!(s.m2 >= 0.0, "M2 {} after {} samples", s.m2, s.count);
        }
    }
}
