//! Photometric normalization: one gain per lighting situation.
//!
//! Why: the LEDs drift by a few percent from scan to scan and from firing to
//! firing, and an exposure or LED current change scales a whole image. Such
//! a change multiplies every pixel of one situation by the same factor, while
//! damage changes a small part of the image. The golden spread (a 2 %
//! relative floor) is of the same order as the drift, so without a
//! correction a 5 % brighter LED would already push good pixels to 2-3 σ,
//! and a 10 % exposure change would flag the whole part.
//!
//! The gain of situation i is the median over reliable pixels of the ratio
//! `warped sample / golden mean`. The median ignores whatever a defect does
//! to the few percent of pixels it covers (its breakdown point is 50 %), so
//! the gain follows the lighting, not the damage. Reliable means: the warped
//! sample is valid (inside the sample, finite), neither value is saturated,
//! and the golden mean is well above the noise (at least
//! [`MIN_RATIO_SIGNAL_FACTOR`] times the dark limit), so the ratio is not a
//! ratio of two noise values. The ratio's median is unbiased for symmetric
//! noise around the true gain; with ~2 % relative noise and a defect on 3 % of
//! the pixels its error is below 0.1 %, i.e. < 0.05 z.
//!
//! To bound the cost on large images the pixels are visited with a stride
//! that leaves at most [`MAX_GAIN_SAMPLES`] of them (the median of 16 k
//! ratios has a relative standard error of about 2 %/√16 k · 1.25 ≈ 0.02 %).

/// At most this many pixels enter the median of one situation.
pub const MAX_GAIN_SAMPLES: usize = 16_384;
/// With fewer reliable pixels than this, the gain is not estimated (1.0).
pub const MIN_GAIN_SAMPLES: usize = 64;
/// A pixel enters the gain only where the golden mean is at least this many
/// times the dark limit of scoring.
pub const MIN_RATIO_SIGNAL_FACTOR: f32 = 10.0;

/// The gain of one situation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GainEstimate {
    /// sample ≈ gain × golden mean; 1.0 when not estimated.
    pub gain: f64,
    /// Pixels (× channels) the median was taken over; 0 when not estimated.
    pub samples: usize,
}

/// Median-of-ratios gain of a warped sample plane against the golden mean
/// (interleaved, `channels` per pixel; `valid` per pixel). `dark` and
/// `saturated` are the scoring limits in ABTF units: a ratio is used only
/// where the golden mean is at least `MIN_RATIO_SIGNAL_FACTOR × dark` and
/// both values are below `saturated`. `scratch` is reused between calls.
pub fn estimate_gain(
    warped: &[f32],
    mean: &[f32],
    valid: &[bool],
    channels: usize,
    dark: f32,
    saturated: f32,
    scratch: &mut Vec<f32>,
) -> GainEstimate {
    scratch.clear();
    let pixels = valid.len();
    if channels == 0 || pixels == 0 {
        return GainEstimate {
            gain: 1.0,
            samples: 0,
        };
    }
    let stride = (pixels * channels).div_ceil(MAX_GAIN_SAMPLES).max(1);
    let floor = (dark * MIN_RATIO_SIGNAL_FACTOR).max(f32::MIN_POSITIVE);
    let mut k = 0;
    while k < pixels {
        if valid[k] {
            let base = k * channels;
            for c in 0..channels {
                let (s, m) = (warped[base + c], mean[base + c]);
                if m >= floor && m < saturated && s < saturated && s.is_finite() {
                    scratch.push(s / m);
                }
            }
        }
        k += stride;
    }
    if scratch.len() < MIN_GAIN_SAMPLES {
        return GainEstimate {
            gain: 1.0,
            samples: 0,
        };
    }
    let n = scratch.len();
    let mid = n / 2;
    let (_, &mut upper, _) = scratch.select_nth_unstable_by(mid, f32::total_cmp);
    let median = if n % 2 == 1 {
        f64::from(upper)
    } else {
        // The largest of the lower half is the other middle value.
        let lower = scratch[..mid]
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        0.5 * (f64::from(lower) + f64::from(upper))
    };
    GainEstimate {
        gain: median,
        samples: n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texture(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| 20.0 + 10.0 * ((i as f32) * 0.37).sin() + (i % 7) as f32)
            .collect()
    }

    #[test]
    fn recovers_a_global_gain_despite_a_defect() {
        let n = 4096;
        let mean = texture(n);
        let valid = vec![true; n];
        for &g in &[0.9f32, 1.0, 1.1] {
            let mut warped: Vec<f32> = mean.iter().map(|m| m * g).collect();
            // A bright defect on 5 % of the pixels.
            for v in warped.iter_mut().take(n / 20) {
                *v *= 3.0;
            }
            let est = estimate_gain(&warped, &mean, &valid, 1, 0.1, 1e9, &mut Vec::new());
            assert!(
                (est.gain - f64::from(g)).abs() < 1e-5,
                "gain {g}: estimated {}",
                est.gain
            );
            assert_eq!(est.samples, n);
        }
    }

    #[test]
    fn ignores_invalid_dark_and_saturated_pixels() {
        let n = 1000;
        let mut mean = texture(n);
        let mut warped: Vec<f32> = mean.iter().map(|m| m * 1.05).collect();
        let mut valid = vec![true; n];
        for i in 0..300 {
            valid[i] = false;
            warped[i] = f32::NAN;
        }
        for i in 300..400 {
            mean[i] = 0.01; // dark
            warped[i] = 5.0;
        }
        warped[400..450].fill(100.0); // saturated samples
        let est = estimate_gain(&warped, &mean, &valid, 1, 0.1, 100.0, &mut Vec::new());
        assert!((est.gain - 1.05).abs() < 1e-5, "estimated {}", est.gain);
        assert_eq!(est.samples, 550);
    }

    #[test]
    fn too_few_pixels_give_unit_gain() {
        let mean = vec![0.0f32; 1000];
        let warped = vec![1.0f32; 1000];
        let est = estimate_gain(&warped, &mean, &[true; 1000], 1, 0.1, 1e9, &mut Vec::new());
        assert_eq!(
            est,
            GainEstimate {
                gain: 1.0,
                samples: 0
            }
        );
    }

    #[test]
    fn stride_bounds_the_work() {
        let n = 200_000;
        let mean = texture(n);
        let warped: Vec<f32> = mean.iter().map(|m| m * 0.95).collect();
        let est = estimate_gain(&warped, &mean, &vec![true; n], 1, 0.1, 1e9, &mut Vec::new());
        assert!(est.samples <= MAX_GAIN_SAMPLES, "{} samples", est.samples);
        assert!((est.gain - 0.95).abs() < 1e-5, "estimated {}", est.gain);
    }
}
