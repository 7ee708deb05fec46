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
    estimate_gain_by(
        valid.len(),
        channels,
        dark,
        saturated,
        scratch,
        |k| valid[k],
        |i| (warped[i], mean[i]),
    )
}

/// [`estimate_gain`] with the values read through closures: `valid(pixel)`
/// and `values(sample index)` = (warped sample, golden mean), so that a
/// caller can blend its planes on the fly at the few pixels the gain
/// visits. The same pixels, the same ratios, the same median.
pub fn estimate_gain_by(
    pixels: usize,
    channels: usize,
    dark: f32,
    saturated: f32,
    scratch: &mut Vec<f32>,
    valid: impl Fn(usize) -> bool,
    values: impl Fn(usize) -> (f32, f32),
) -> GainEstimate {
    scratch.clear();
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
        if valid(k) {
            let base = k * channels;
            for c in 0..channels {
                let (s, m) = values(base + c);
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
    GainEstimate {
        gain: median(scratch),
        samples: scratch.len(),
    }
}

/// The golden pixels whose ratios make the gain of a `width × height`
/// frame with `channels` per pixel: every `step`-th row, and in it every
/// `col_step`-th pixel, so that at most about [`MAX_GAIN_SAMPLES`] values
/// enter (all of them in a frame of up to 16 384 values). Whole rows, not a
/// stride over all pixels: a row is what the vectorized warp produces, and
/// the golden mean is read a row at a time (a stride of 4 pixels touches
/// every cache line of the plane).
pub fn gain_rows(width: usize, height: usize, channels: usize) -> GainRows {
    let per_row = (width * channels.max(1)).max(1);
    let col_step = per_row.div_ceil(MAX_GAIN_SAMPLES).max(1);
    let row_values = per_row.div_ceil(col_step);
    let rows = (MAX_GAIN_SAMPLES / row_values).max(1);
    GainRows {
        width,
        height,
        step: height.div_ceil(rows).max(1),
        col_step,
    }
}

/// Which golden pixels the gain visits ([`gain_rows`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GainRows {
    pub width: usize,
    pub height: usize,
    /// Every `step`-th row from row 0.
    pub step: usize,
    /// Every `col_step`-th pixel of such a row from column 0 (1 unless a row
    /// alone holds more than [`MAX_GAIN_SAMPLES`] values).
    pub col_step: usize,
}

impl GainRows {
    /// The rows, as pixel index ranges (whole rows).
    pub fn rows(&self) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        (0..self.height)
            .step_by(self.step)
            .map(|y| y * self.width..(y + 1) * self.width)
    }

    /// The pixels, in ascending order.
    pub fn pixels(&self) -> impl Iterator<Item = usize> + '_ {
        self.rows().flat_map(|r| r.step_by(self.col_step))
    }
}

/// [`estimate_gain`] over the pixels of [`gain_rows`] of a `width`-wide
/// frame: what `compare` uses.
#[allow(clippy::too_many_arguments, reason = "the planes and the limits")]
pub fn estimate_gain_frame(
    warped: &[f32],
    mean: &[f32],
    valid: &[bool],
    width: usize,
    channels: usize,
    dark: f32,
    saturated: f32,
    scratch: &mut Vec<f32>,
) -> GainEstimate {
    let height = valid.len() / width.max(1);
    let rows = gain_rows(width, height, channels);
    let px: Vec<usize> = rows.pixels().collect();
    estimate_gain_by(
        px.len(),
        channels,
        dark,
        saturated,
        scratch,
        |k| valid[px[k]],
        |i| {
            let (k, c) = (i / channels, i % channels);
            let j = px[k] * channels + c;
            (warped[j], mean[j])
        },
    )
}

/// Append to `out` the ratios `sample / mean` of one row as
/// [`estimate_gain_by`] takes them (one channel): where the pixel is
/// inside, the sample finite and below `saturated`, and the golden mean
/// (as the reader maps a stored value: NaN → 0) in [`floor`, `saturated`).
/// Branch-free: every ratio is written and the length advanced by the
/// condition, so that it vectorizes.
pub fn push_ratios(
    values: &[f32],
    mean: &[f32],
    inside: &[bool],
    floor: f32,
    saturated: f32,
    out: &mut Vec<f32>,
) {
    let n = values.len().min(mean.len()).min(inside.len());
    let start = out.len();
    out.resize(start + n, 0.0);
    let dst = &mut out[start..];
    let mut k = 0;
    for i in 0..n {
        let (s, m) = (values[i], mean[i]);
        let m = if m.is_nan() {
            0.0
        } else {
            m.clamp(-f32::MAX, f32::MAX)
        };
        let ok = inside[i] & s.is_finite() & (m >= floor) & (m < saturated) & (s < saturated);
        dst[k] = s / m;
        k += usize::from(ok);
    }
    out.truncate(start + k);
}

/// The median of `values` (not empty; reordered): the middle value by
/// `f32::total_cmp`, or the mean of the two middle values in f64.
///
/// Why not a plain `select_nth_unstable`: a comparison takes one median
/// per situation (480 of 16 384 ratios at `default.toml`), and a full
/// selection over 16 k floats cost about as much as scoring the plane. The
/// ratios cluster tightly around the gain, so the median is found in a
/// narrow window: the window's bounds come from the quantiles of a small
/// strided subsample, one branch-free pass counts the values below it and
/// gathers those inside, and the selection runs over the few inside. The
/// order is that of `total_cmp` throughout (the keys below), so the result
/// is exactly the full selection's; when the window misses the middle
/// (never for a real plane; a test forces it) the full selection runs.
pub fn median(values: &mut [f32]) -> f64 {
    let n = values.len();
    if n == 0 {
        return f64::NAN;
    }
    let mid = n / 2;
    // The middle rank(s): mid, and mid − 1 for an even count.
    let lo_rank = if n % 2 == 1 { mid } else { mid - 1 };
    if n >= 1024 {
        // Keys that order like total_cmp: flip the magnitude bits of
        // negative values.
        let key = |v: f32| {
            let b = v.to_bits() as i32;
            b ^ (((b >> 31) as u32) >> 1) as i32
        };
        let step = 16;
        let mut sample: Vec<i32> = values.iter().step_by(step).map(|&v| key(v)).collect();
        let m = sample.len();
        // ± 3 standard errors of the sample quantile around the middle,
        // at least ± 8 ranks.
        let half = ((3.0 * (m as f64).sqrt() * 0.5) as usize).max(8);
        let (a, b) = (m / 2 - half.min(m / 2), (m / 2 + half).min(m - 1));
        let lo = *sample.select_nth_unstable(a).1;
        let hi = *sample.select_nth_unstable(b).1;
        let below = values.iter().filter(|&&v| key(v) < lo).count();
        let mut window: Vec<i32> = values
            .iter()
            .map(|&v| key(v))
            .filter(|&k| k >= lo && k <= hi)
            .collect();
        if below <= lo_rank && below + window.len() > mid {
            let hi_v = *window.select_nth_unstable(mid - below).1;
            let from_key = |k: i32| f32::from_bits((k ^ (((k >> 31) as u32) >> 1) as i32) as u32);
            let upper = from_key(hi_v);
            if n % 2 == 1 {
                return f64::from(upper);
            }
            let lower = window[..mid - below]
                .iter()
                .copied()
                .max()
                .map_or(upper, from_key);
            // The largest below the window's start can only be the lower
            // middle when mid − 1 < below, which the check above excludes.
            return 0.5 * (f64::from(lower) + f64::from(upper));
        }
    }
    let (_, &mut upper, _) = values.select_nth_unstable_by(mid, f32::total_cmp);
    if n % 2 == 1 {
        f64::from(upper)
    } else {
        // The largest of the lower half is the other middle value.
        let lower = values[..mid]
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        0.5 * (f64::from(lower) + f64::from(upper))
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

    /// The reference: a full selection by total_cmp.
    fn median_reference(v: &[f32]) -> f64 {
        let mut v = v.to_vec();
        v.sort_by(f32::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            f64::from(v[n / 2])
        } else {
            0.5 * (f64::from(v[n / 2 - 1]) + f64::from(v[n / 2]))
        }
    }

    #[test]
    fn the_windowed_median_equals_the_full_selection() {
        let mut state = 0x9e3779b97f4a7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for n in [1usize, 2, 3, 1023, 1024, 1025, 4096, 16_383, 16_384] {
            for case in 0..6 {
                let v: Vec<f32> = (0..n)
                    .map(|i| match case {
                        // Tight around a gain, the real case.
                        0 => (1.03 + 0.02 * (next() - 0.5)) as f32,
                        // Many ties.
                        1 => (1.0 + (i % 5) as f64 * 0.001) as f32,
                        // Signed values and zeros of both signs.
                        2 => [(next() - 0.5) as f32, 0.0, -0.0][i % 3],
                        // Bimodal: the window misses the middle of a
                        // subsample that straddles the gap.
                        3 => {
                            if i % 2 == 0 {
                                1.0
                            } else {
                                50.0 + next() as f32
                            }
                        }
                        // A defect: a tenth of the values far off.
                        4 => {
                            if i % 10 == 0 {
                                9.0
                            } else {
                                (0.97 + 0.01 * next()) as f32
                            }
                        }
                        // Sorted ascending (a worst case for a strided sample).
                        _ => i as f32 * 1e-4,
                    })
                    .collect();
                let want = median_reference(&v);
                let got = median(&mut v.clone());
                assert_eq!(
                    got.to_bits(),
                    want.to_bits(),
                    "n {n}, case {case}: got {got}, want {want}"
                );
            }
        }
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
