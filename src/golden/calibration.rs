//! Thresholds from a false-reject rate, calibrated on the golden parts.
//!
//! Each golden part is scored against the model of the others
//! (leave-one-out: its own contribution removed from the mean and M2 by
//! the inverse Welford update, the spread recomputed as for any model),
//! exactly as `compare` scores a sample: per-situation gain, the same
//! spread, dark and saturation limits, the `score_rank`-th largest |z| per
//! pixel. Those anomaly maps are the null distribution: what good parts
//! score. Four parts show a few hundred thousand pixel scores, so the
//! threshold for a false-reject rate of 1 % per part lies beyond anything
//! observed, and a tail model extrapolates it:
//!
//! - **Tail.** The exceedances of the pooled scores over a high threshold
//!   `u` (the [`TAIL_QUANTILE`] quantile) follow a generalized Pareto
//!   distribution (Pickands–Balkema–de Haan), fitted by probability-weighted
//!   moments (Hosking & Wallis 1987): P(S > t) = p_u·(1 + ξ(t − u)/σ)^(−1/ξ).
//! - **Clusters.** Neighbouring pixels exceed together (the warp and the
//!   spread pools correlate them), and a part fails once, however many of
//!   its pixels exceed. The extremal index θ is estimated as the number of
//!   8-connected clusters of exceedances over the number of exceeding
//!   pixels (runs declustering in 2-D), so a part has about θ·N·P(S > t)
//!   independent chances to fail.
//! - **Threshold.** `threshold_high` solves 1 − exp(−θ·N·P(S > t)) =
//!   `false_reject_rate`, with N the scored pixels of a part;
//!   `threshold_low` keeps the profile's ratio low/high. Both are clamped to
//!   [[`MIN_THRESHOLD`], [`MAX_THRESHOLD`]], and never below the largest
//!   leave-one-out score times [`OBSERVED_MARGIN`] (what the parts showed is
//!   not extrapolated away).
//!
//! The leave-one-out model has one part fewer than the final one, so its
//! spread is a little wider in expectation but its estimate noisier: the
//! thresholds it gives are conservative for the final model.

use serde::{Deserialize, Serialize};

/// Quantile of the pooled null scores above which the tail is fitted.
pub const TAIL_QUANTILE: f64 = 0.995;
/// The smallest threshold calibration sets.
pub const MIN_THRESHOLD: f64 = 3.0;
/// The largest threshold calibration sets; above it the golden parts differ
/// too much from each other to inspect anything (a warning says so).
pub const MAX_THRESHOLD: f64 = 200.0;
/// The high threshold is at least the largest leave-one-out score × this.
pub const OBSERVED_MARGIN: f64 = 1.05;
/// Fewer exceedances than this: no tail fit (the largest observed score
/// sets the threshold, with a warning).
const MIN_EXCEEDANCES: usize = 30;
/// Most parts scored leave-one-out (the first ones).
pub const MAX_LOO_PARTS: usize = 12;

/// A generalized Pareto fit of the exceedances over `u`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TailFit {
    /// The threshold the exceedances are over.
    pub u: f64,
    /// Shape ξ (> 0 heavy tail, 0 exponential, < 0 bounded).
    pub shape: f64,
    /// Scale σ.
    pub scale: f64,
    /// Exceedances, and their fraction of all scores (p_u).
    pub exceedances: u64,
    pub p_u: f64,
    /// Extremal index θ (clusters / exceeding pixels).
    pub extremal_index: f64,
}

impl TailFit {
    /// P(S > t) for t ≥ u.
    pub fn survival(&self, t: f64) -> f64 {
        let y = (t - self.u).max(0.0);
        let s = if self.shape.abs() < 1e-9 {
            (-y / self.scale).exp()
        } else {
            let base = 1.0 + self.shape * y / self.scale;
            if base <= 0.0 {
                0.0
            } else {
                base.powf(-1.0 / self.shape)
            }
        };
        self.p_u * s
    }

    /// The t with P(S > t) = `p` (p < p_u), or the upper end point.
    pub fn quantile(&self, p: f64) -> f64 {
        let r = (p / self.p_u).clamp(f64::MIN_POSITIVE, 1.0);
        if self.shape.abs() < 1e-9 {
            self.u - self.scale * r.ln()
        } else {
            self.u + self.scale / self.shape * (r.powf(-self.shape) - 1.0)
        }
    }
}

/// How the thresholds of a golden model were set (`golden.json` →
/// `thresholds`, `summary.json` → `thresholds.calibration`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThresholdCalibration {
    /// `leave-one-out`, or `too-few-parts` (no calibration: the profile's
    /// thresholds).
    pub method: String,
    /// Parts scored leave-one-out.
    pub parts: usize,
    /// The per-part false-reject rate aimed at.
    pub false_reject_rate: f64,
    /// The per-pixel exceedance probability that rate gives.
    pub pixel_rate: f64,
    /// Mean scored pixels per part.
    pub pixels: f64,
    /// Per part (in model order), its largest leave-one-out anomaly score.
    pub max_scores: Vec<f64>,
    /// Quantiles 0.5, 0.99, 0.999 of the pooled null scores.
    pub null_quantiles: [f64; 3],
    /// The tail fit, if there were enough exceedances.
    pub tail: Option<TailFit>,
    /// The thresholds set.
    pub threshold_high: f64,
    pub threshold_low: f64,
    /// What limited the result (clamps, the observed maximum, no tail).
    pub note: String,
}

impl ThresholdCalibration {
    /// Check the values a model may carry; `Err` names the field.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !ok(self.threshold_high)
            || !(self.threshold_low.is_finite() && self.threshold_low >= 0.0)
        {
            return Err(format!(
                "thresholds.threshold_high = {}, threshold_low = {} (must be finite, > 0 and >= 0)",
                self.threshold_high, self.threshold_low
            ));
        }
        if self.threshold_low > self.threshold_high {
            return Err(format!(
                "thresholds.threshold_low = {} above threshold_high = {}",
                self.threshold_low, self.threshold_high
            ));
        }
        if !(self.false_reject_rate > 0.0 && self.false_reject_rate < 1.0) {
            return Err(format!(
                "thresholds.false_reject_rate = {} (must be in (0, 1))",
                self.false_reject_rate
            ));
        }
        Ok(())
    }
}

/// The null scores of the leave-one-out parts: per part its anomaly map
/// (NaN: not scored), `width` × `height`.
pub struct NullScores<'a> {
    pub maps: &'a [Vec<f32>],
    pub width: usize,
    pub height: usize,
}

/// Calibrate the thresholds for `false_reject_rate` per part, keeping
/// `low_ratio` = low / high.
pub fn calibrate(
    null: &NullScores<'_>,
    false_reject_rate: f64,
    low_ratio: f64,
) -> ThresholdCalibration {
    let mut all: Vec<f32> = null
        .maps
        .iter()
        .flat_map(|m| m.iter().copied().filter(|v| v.is_finite()))
        .collect();
    let parts = null.maps.len();
    let max_scores: Vec<f64> = null
        .maps
        .iter()
        .map(|m| {
            m.iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(0f32, f32::max)
                .into()
        })
        .collect();
    let observed = max_scores.iter().copied().fold(0.0, f64::max);
    let pixels = all.len() as f64 / parts.max(1) as f64;
    let pixel_rate = if pixels > 0.0 {
        -(1.0 - false_reject_rate).ln() / pixels
    } else {
        false_reject_rate
    };
    let mut note = Vec::new();
    let q = |v: &mut Vec<f32>, p: f64| -> f64 {
        if v.is_empty() {
            return 0.0;
        }
        let k = ((v.len() - 1) as f64 * p).round() as usize;
        let (_, x, _) = v.select_nth_unstable_by(k, f32::total_cmp);
        f64::from(*x)
    };
    let null_quantiles = [q(&mut all, 0.5), q(&mut all, 0.99), q(&mut all, 0.999)];
    let u = q(&mut all, TAIL_QUANTILE);
    let mut exc: Vec<f64> = all
        .iter()
        .map(|&v| f64::from(v))
        .filter(|&v| v > u)
        .map(|v| v - u)
        .collect();
    let tail = if exc.len() >= MIN_EXCEEDANCES {
        exc.sort_by(f64::total_cmp);
        let (shape, scale) = gpd_pwm(&exc);
        let theta = extremal_index(null, u as f32);
        Some(TailFit {
            u,
            shape,
            scale,
            exceedances: exc.len() as u64,
            p_u: exc.len() as f64 / all.len().max(1) as f64,
            extremal_index: theta,
        })
    } else {
        None
    };
    let mut high = match &tail {
        Some(t) => {
            let p = pixel_rate / t.extremal_index.max(1e-6);
            if p >= t.p_u {
                note.push("the rate lies inside the observed scores".to_string());
                // Inside the data: the empirical quantile.
                q(&mut all, 1.0 - p)
            } else {
                t.quantile(p)
            }
        }
        None => {
            note.push(format!(
                "fewer than {MIN_EXCEEDANCES} exceedances: no tail fit, the largest observed score sets the threshold"
            ));
            observed
        }
    };
    if !high.is_finite() {
        note.push("the tail fit gave no finite threshold".to_string());
        high = MAX_THRESHOLD;
    }
    if high < observed * OBSERVED_MARGIN {
        note.push(format!(
            "raised to {OBSERVED_MARGIN} × the largest leave-one-out score {observed:.2}"
        ));
        high = observed * OBSERVED_MARGIN;
    }
    if high < MIN_THRESHOLD {
        note.push(format!("raised to the minimum {MIN_THRESHOLD}"));
        high = MIN_THRESHOLD;
    }
    if high > MAX_THRESHOLD {
        note.push(format!(
            "clamped to {MAX_THRESHOLD}: the golden parts differ from each other far more than noise"
        ));
        high = MAX_THRESHOLD;
    }
    let low = (high * low_ratio.clamp(0.0, 1.0)).max(0.0);
    ThresholdCalibration {
        method: "leave-one-out".into(),
        parts,
        false_reject_rate,
        pixel_rate,
        pixels,
        max_scores,
        null_quantiles,
        tail,
        threshold_high: high,
        threshold_low: low,
        note: note.join("; "),
    }
}

/// Probability-weighted-moment estimates (shape ξ, scale σ) of a
/// generalized Pareto distribution from ascending exceedances `y`.
fn gpd_pwm(y: &[f64]) -> (f64, f64) {
    let m = y.len() as f64;
    let a0 = y.iter().sum::<f64>() / m;
    // a1 = E[Y (1 − F(Y))], unbiased plotting positions.
    let a1 = y
        .iter()
        .enumerate()
        .map(|(i, &v)| v * (m - 1.0 - i as f64) / (m - 1.0))
        .sum::<f64>()
        / m;
    let d = a0 - 2.0 * a1;
    if !(d > 0.0) {
        // Degenerate (all equal): exponential with the mean.
        return (0.0, a0.max(f64::MIN_POSITIVE));
    }
    // Hosking & Wallis: k = a0/d − 2, α = 2·a0·a1/d; ξ = −k.
    let k = a0 / d - 2.0;
    let alpha = 2.0 * a0 * a1 / d;
    (-k, alpha.max(f64::MIN_POSITIVE))
}

/// Clusters of 8-connected pixels above `u` over the pixels above `u`,
/// pooled over the maps (1 when nothing exceeds).
fn extremal_index(null: &NullScores<'_>, u: f32) -> f64 {
    let (w, h) = (null.width, null.height);
    let mut clusters = 0usize;
    let mut pixels = 0usize;
    let mut seen = vec![false; w * h];
    let mut stack = Vec::new();
    for m in null.maps {
        seen.fill(false);
        for start in 0..w * h {
            if seen[start] || !(m[start] > u) {
                continue;
            }
            clusters += 1;
            seen[start] = true;
            stack.push(start);
            while let Some(p) = stack.pop() {
                pixels += 1;
                let (x, y) = ((p % w) as i64, (p / w) as i64);
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (nx, ny) = (x + dx, y + dy);
                        if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                            continue;
                        }
                        let q = ny as usize * w + nx as usize;
                        if !seen[q] && m[q] > u {
                            seen[q] = true;
                            stack.push(q);
                        }
                    }
                }
            }
        }
    }
    if pixels == 0 {
        1.0
    } else {
        clusters as f64 / pixels as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Exp};
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn pwm_recovers_an_exponential_tail() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let e = Exp::new(0.5).unwrap();
        let mut y: Vec<f64> = (0..50_000).map(|_| e.sample(&mut rng)).collect();
        y.sort_by(f64::total_cmp);
        let (xi, sigma) = gpd_pwm(&y);
        assert!(xi.abs() < 0.03, "shape {xi}");
        assert!((sigma - 2.0).abs() < 0.06, "scale {sigma}");
    }

    /// Independent |N(0,1)| scores on four 128² maps: the threshold for 1 %
    /// per part lies near the exact quantile (|z| with P = 0.01/16384 per
    /// pixel: 4.9), far beyond the largest observed score.
    #[test]
    fn gaussian_null_extrapolates_near_the_exact_quantile() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        let n = rand_distr::Normal::new(0.0f32, 1.0).unwrap();
        let maps: Vec<Vec<f32>> = (0..4)
            .map(|_| (0..128 * 128).map(|_| n.sample(&mut rng).abs()).collect())
            .collect();
        let c = calibrate(
            &NullScores {
                maps: &maps,
                width: 128,
                height: 128,
            },
            0.01,
            0.5,
        );
        let t = c.tail.expect("tail fit");
        assert!(
            t.extremal_index > 0.8,
            "independent pixels: θ {}",
            t.extremal_index
        );
        assert!(
            (4.5..5.6).contains(&c.threshold_high),
            "threshold {} ({c:?})",
            c.threshold_high
        );
        assert_eq!(c.threshold_low, c.threshold_high * 0.5);
        c.validate().unwrap();
    }

    #[test]
    fn a_heavier_null_gives_a_higher_threshold() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        let light: Vec<Vec<f32>> = (0..4)
            .map(|_| {
                (0..64 * 64)
                    .map(|_| Exp::new(1.0f32).unwrap().sample(&mut rng))
                    .collect()
            })
            .collect();
        let heavy: Vec<Vec<f32>> = light
            .iter()
            .map(|m| m.iter().map(|v| v * v * 0.5 + v).collect())
            .collect();
        let cal = |maps: &[Vec<f32>]| {
            calibrate(
                &NullScores {
                    maps,
                    width: 64,
                    height: 64,
                },
                0.01,
                0.5,
            )
        };
        assert!(cal(&heavy).threshold_high > cal(&light).threshold_high + 1.0);
    }
}
