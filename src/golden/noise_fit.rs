//! The sensor noise fitted from the golden parts themselves: the photon
//! transfer curve (EMVA 1288) as a Poisson–Gaussian model (Foi et al. 2008)
//! in reading units (a reading is a fraction of full scale),
//!
//! ```text
//! var(r) = a·r + b + c·r²
//! ```
//!
//! with `a` the shot-noise slope (1 / electrons at full scale), `b` the
//! variance at zero signal (read noise and quantization) and `c` the
//! relative variance nothing in the sensor explains (LED drift, residual
//! misregistration, fixed-pattern response).
//!
//! Where the samples come from: every golden pixel that all parts cover, in
//! every situation, gives a mean μ and a sample variance s² over the parts
//! (ν = n − 1 degrees of freedom), converted to reading units with the
//! plane's gain from the ABTF's acquisition record. Good parts differ by
//! more than noise (texture, edges, a part's own micro-texture), and a
//! defect on a golden part adds more, never less: the variance of a pixel is
//! the noise plus something non-negative. So per bin of μ (log-spaced) the
//! fit takes a **lower quantile** of s² (the quietest pixels of that
//! brightness) and divides it by the same quantile of s²/σ² for pure noise,
//! χ²_ν(p)/ν (Wilson–Hilferty), which makes it an unbiased noise estimate
//! where at least that fraction of pixels is noise-limited and an upper
//! bound elsewhere. `a`, `b`, `c ≥ 0` follow by weighted least squares on
//! the bins (relative errors), with every subset of the non-negativity
//! constraints tried.
//!
//! Clipping: bins whose mean reading lies above [`SATURATED_READING`] are
//! left out (a clipped value has less variance), and so are pixels whose
//! parts hold values at or below zero (clipped blacks); the fraction of
//! such values is reported and warned about.

use serde::{Deserialize, Serialize};

/// Lower quantile of the per-bin variances the fit uses.
pub const QUANTILE: f64 = 0.25;
/// Bins per decade of mean reading.
const BINS_PER_DECADE: f64 = 10.0;
/// The smallest mean reading binned (1e-6 of full scale).
const LOG10_MIN: f64 = -6.0;
/// Number of bins: 1e-6 … 1.
const BINS: usize = 61;
/// Bins with fewer samples are not fitted.
const MIN_BIN_SAMPLES: usize = 64;
/// Means above this reading are left out (clipping reduces the variance).
pub const SATURATED_READING: f64 = 0.9;
/// At most this many (mean, variance) samples are kept, spread evenly over
/// the planes and pixels (deterministic stride).
pub const MAX_SAMPLES: usize = 2_000_000;
/// A fit needs this many bins.
const MIN_BINS: usize = 3;

/// One channel's fit, reading units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelFit {
    /// Shot-noise slope: var per unit reading (1 / full-well electrons for
    /// a linear sensor).
    pub a: f64,
    /// Variance at zero signal.
    pub b: f64,
    /// Relative variance (σ/r)² not explained by the sensor.
    pub c: f64,
    /// Root mean square of the relative residual of the bins' noise
    /// estimates against the fit.
    pub residual: f64,
    /// Samples (pixel × situation) the fit used.
    pub samples: u64,
    /// Bins the fit used.
    pub bins: usize,
    /// Smallest and largest mean reading of a fitted bin.
    pub range: [f64; 2],
}

impl ChannelFit {
    /// Variance at reading `r` (negative readings count as zero signal).
    pub fn variance(&self, r: f64) -> f64 {
        let r0 = r.max(0.0);
        self.a * r0 + self.b + self.c * r * r
    }

    /// Full-well electrons implied by the shot slope, if any.
    pub fn full_well_e(&self) -> Option<f64> {
        (self.a > 0.0).then(|| 1.0 / self.a)
    }
}

/// The noise model of a golden model, fitted from its parts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NoiseFit {
    /// Per channel.
    pub channels: Vec<ChannelFit>,
    /// Degrees of freedom of the per-pixel variances (parts − 1).
    pub dof: u32,
    /// The quantile of the per-bin variances the fit used.
    pub quantile: f64,
    /// Fraction of the parts' values at or below zero (clipped blacks).
    pub black_clipped_fraction: f64,
    /// Reading above which values are treated as saturated.
    pub saturation_reading: f64,
    /// The largest reading seen in any part (above 1: the gains of the
    /// acquisition record do not map full scale to 1).
    pub max_reading: f64,
    /// Per θ ring (the grid's rings; one entry for scattered tables): the
    /// ratio of the ring's own shot-noise estimate to the fit, for the
    /// exposure check.
    #[serde(default)]
    pub ring_ratio: Vec<f64>,
    /// What the fit found worth saying (clipped blacks, exposures that do
    /// not match the data, too few bins).
    #[serde(default)]
    pub warnings: Vec<String>,
    /// `fit` (from the parts) or `declared` (one part: the declared or
    /// profile sensor in reading units).
    #[serde(default = "fit_method")]
    pub method: String,
}

fn fit_method() -> String {
    "fit".into()
}

impl NoiseFit {
    /// The declared sensor as a model in reading units (a = 1/full well,
    /// b = (read noise/full well)² + q²/12), for models the parts cannot
    /// fit (one part).
    pub fn declared(noise: &super::NoiseModel, channels: usize) -> Self {
        let fw = noise.full_well_e;
        let read = noise.read_noise_e / fw;
        let q = noise.dn();
        let c = ChannelFit {
            a: 1.0 / fw,
            b: read * read + q * q / 12.0,
            c: 0.0,
            residual: 0.0,
            samples: 0,
            bins: 0,
            range: [0.0, 1.0],
        };
        Self {
            channels: vec![c; channels.max(1)],
            dof: 0,
            quantile: QUANTILE,
            black_clipped_fraction: 0.0,
            saturation_reading: 1.0,
            max_reading: 0.0,
            ring_ratio: Vec::new(),
            warnings: Vec::new(),
            method: "declared".into(),
        }
    }

    /// The fit of channel `k` (channels beyond the fit use its last).
    pub fn channel(&self, k: usize) -> &ChannelFit {
        &self.channels[k.min(self.channels.len() - 1)]
    }

    /// Check the fields (finite, non-negative); `Err` names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.channels.is_empty() {
            return Err("noise_fit.channels is empty".into());
        }
        for (k, c) in self.channels.iter().enumerate() {
            for (key, v) in [("a", c.a), ("b", c.b), ("c", c.c)] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(format!(
                        "noise_fit.channels[{k}].{key} = {v} (must be finite and >= 0)"
                    ));
                }
            }
            // A variance above full scale squared at zero signal is no
            // sensor: refuse rather than score nothing.
            if c.b >= 1.0 || c.a >= 1.0 {
                return Err(format!(
                    "noise_fit.channels[{k}]: a = {}, b = {} are beyond any sensor (reading units)",
                    c.a, c.b
                ));
            }
        }
        if !(self.saturation_reading.is_finite() && self.saturation_reading > 0.0) {
            return Err(format!(
                "noise_fit.saturation_reading = {} (must be > 0)",
                self.saturation_reading
            ));
        }
        Ok(())
    }
}

/// Collects (mean reading, variance) samples per channel and θ ring.
#[derive(Debug, Clone, Default)]
pub struct NoiseSamples {
    /// Per channel: (bin, ring, variance in reading units²).
    samples: Vec<Vec<(u16, u16, f32)>>,
    /// Per channel and bin: sum of mean readings (for the bin's centre).
    sum_r: Vec<Vec<f64>>,
    /// Per channel and bin: count.
    count: Vec<Vec<u64>>,
    /// Values at or below zero, and all values seen.
    pub nonpositive: u64,
    pub values: u64,
    pub max_reading: f64,
}

impl NoiseSamples {
    pub fn new(channels: usize) -> Self {
        Self {
            samples: vec![Vec::new(); channels],
            sum_r: vec![vec![0.0; BINS]; channels],
            count: vec![vec![0; BINS]; channels],
            ..Self::default()
        }
    }

    /// The bin of mean reading `r`, if binned.
    fn bin(r: f64) -> Option<u16> {
        if !(r > 0.0) || r > SATURATED_READING {
            return None;
        }
        let b = ((r.log10() - LOG10_MIN) * BINS_PER_DECADE).floor();
        (b >= 0.0 && b < BINS as f64).then_some(b as u16)
    }

    /// Add one pixel's channel `k` statistics: mean reading `r`, sample
    /// variance `var` (reading units²) in θ ring `ring`.
    pub fn push(&mut self, k: usize, ring: usize, r: f64, var: f64) {
        if let Some(b) = Self::bin(r)
            && var.is_finite()
            && var >= 0.0
        {
            self.samples[k].push((b, ring.min(u16::MAX as usize) as u16, var as f32));
            self.sum_r[k][b as usize] += r;
            self.count[k][b as usize] += 1;
        }
    }

    /// Fold `other` into this (in a fixed order, so the result does not
    /// depend on threads).
    pub fn merge(&mut self, other: NoiseSamples) {
        for (k, s) in other.samples.into_iter().enumerate() {
            self.samples[k].extend(s);
        }
        for k in 0..self.sum_r.len() {
            for b in 0..BINS {
                self.sum_r[k][b] += other.sum_r[k][b];
                self.count[k][b] += other.count[k][b];
            }
        }
        self.nonpositive += other.nonpositive;
        self.values += other.values;
        self.max_reading = self.max_reading.max(other.max_reading);
    }

    /// Fit the model; `dof` = parts − 1 (≥ 1), `rings` = number of θ rings
    /// the samples were tagged with. `None` when too few bins hold samples
    /// (a uniform part at one brightness, or nothing covered by every part).
    pub fn fit(&self, dof: u32, rings: usize) -> Option<NoiseFit> {
        if dof == 0 {
            return None;
        }
        let kappa = chi2_quantile_over_nu(QUANTILE, f64::from(dof));
        let mut channels = Vec::with_capacity(self.samples.len());
        let mut ring_ratio = vec![0.0; rings.max(1)];
        let mut ring_n = vec![0usize; rings.max(1)];
        for (k, s) in self.samples.iter().enumerate() {
            let mut per_bin: Vec<Vec<f32>> = vec![Vec::new(); BINS];
            for &(b, _, v) in s {
                per_bin[b as usize].push(v);
            }
            let mut pts = Vec::new();
            let mut used = 0u64;
            for (b, vals) in per_bin.iter_mut().enumerate() {
                if vals.len() < MIN_BIN_SAMPLES {
                    continue;
                }
                let q = quantile(vals, QUANTILE) / kappa;
                let r = self.sum_r[k][b] / self.count[k][b] as f64;
                if q > 0.0 && q.is_finite() {
                    pts.push((r, q));
                    used += vals.len() as u64;
                }
            }
            if pts.len() < MIN_BINS {
                return None;
            }
            let (a, b, c) = fit_abc(&pts);
            let residual = (pts
                .iter()
                .map(|&(r, q)| {
                    let m = a * r + b + c * r * r;
                    ((q - m) / m.max(f64::MIN_POSITIVE)).powi(2)
                })
                .sum::<f64>()
                / pts.len() as f64)
                .sqrt();
            let range = [
                pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min),
                pts.iter().map(|p| p.0).fold(0.0, f64::max),
            ];
            let fit = ChannelFit {
                a,
                b,
                c,
                residual,
                samples: used,
                bins: pts.len(),
                range,
            };
            // Per ring: the median of variance / model over the ring's
            // samples in shot-dominated bins (a·r > b), divided by the same
            // quantile's expectation.
            let mut per_ring: Vec<Vec<f32>> = vec![Vec::new(); ring_ratio.len()];
            for &(bi, ring, v) in s {
                let r = self.sum_r[k][bi as usize] / self.count[k][bi as usize].max(1) as f64;
                let m = fit.variance(r);
                if a * r > b && m > 0.0 {
                    per_ring[(ring as usize).min(ring_ratio.len() - 1)]
                        .push((f64::from(v) / m) as f32);
                }
            }
            for (i, vals) in per_ring.iter_mut().enumerate() {
                if vals.len() >= MIN_BIN_SAMPLES {
                    ring_ratio[i] += quantile(vals, QUANTILE) / kappa;
                    ring_n[i] += 1;
                }
            }
            channels.push(fit);
        }
        for (r, &n) in ring_ratio.iter_mut().zip(&ring_n) {
            *r = if n > 0 { *r / n as f64 } else { f64::NAN };
        }
        let black_clipped_fraction = if self.values > 0 {
            self.nonpositive as f64 / self.values as f64
        } else {
            0.0
        };
        Some(NoiseFit {
            channels,
            dof,
            quantile: QUANTILE,
            black_clipped_fraction,
            saturation_reading: 1.0,
            max_reading: self.max_reading,
            ring_ratio: ring_ratio
                .into_iter()
                .map(|r| if r.is_finite() { r } else { 0.0 })
                .collect(),
            warnings: Vec::new(),
            method: fit_method(),
        })
    }
}

/// The `p`-quantile of `v` (reordered in place; `v` not empty).
fn quantile(v: &mut [f32], p: f64) -> f64 {
    let k = ((v.len() - 1) as f64 * p).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    f64::from(*x)
}

/// χ²_ν(p) / ν, the `p`-quantile of s²/σ² for a sample variance with ν
/// degrees of freedom of Gaussian noise (Wilson–Hilferty; within 5 % of the
/// exact value for ν ≥ 1 at p = 0.25).
pub fn chi2_quantile_over_nu(p: f64, nu: f64) -> f64 {
    let z = normal_quantile(p);
    let h = 2.0 / (9.0 * nu);
    (1.0 - h + z * h.sqrt()).max(1e-3).powi(3)
}

/// The standard normal quantile (Acklam's rational approximation, relative
/// error below 1.2e-9).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383577518672690e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let p = p.clamp(1e-300, 1.0 - 1e-16);
    let lo = 0.02425;
    if p < lo {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - lo {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        -normal_quantile(1.0 - p)
    }
}

/// Weighted least squares of q ≈ a·r + b + c·r² with a, b, c ≥ 0 and
/// weights 1/q² (relative errors): the best of every subset of free
/// coefficients whose solution is non-negative.
fn fit_abc(pts: &[(f64, f64)]) -> (f64, f64, f64) {
    let mut best: Option<(f64, [f64; 3])> = None;
    for mask in 1u32..8 {
        let free: Vec<usize> = (0..3).filter(|i| mask & (1 << i) != 0).collect();
        let basis = |r: f64, i: usize| match i {
            0 => r,
            1 => 1.0,
            _ => r * r,
        };
        let n = free.len();
        let mut ata = [[0.0f64; 3]; 3];
        let mut atb = [0.0f64; 3];
        for &(r, q) in pts {
            let w = 1.0 / (q * q);
            for (ii, &i) in free.iter().enumerate() {
                atb[ii] += w * basis(r, i) * q;
                for (jj, &j) in free.iter().enumerate() {
                    ata[ii][jj] += w * basis(r, i) * basis(r, j);
                }
            }
        }
        let Some(sol) = solve(&mut ata, &mut atb, n) else {
            continue;
        };
        if sol[..n].iter().any(|&x| x < 0.0 || !x.is_finite()) {
            continue;
        }
        let mut coef = [0.0; 3];
        for (ii, &i) in free.iter().enumerate() {
            coef[i] = sol[ii];
        }
        let cost: f64 = pts
            .iter()
            .map(|&(r, q)| {
                let m = coef[0] * r + coef[1] + coef[2] * r * r;
                ((q - m) / q).powi(2)
            })
            .sum();
        if best.is_none_or(|(c, _)| cost < c) {
            best = Some((cost, coef));
        }
    }
    let c = best.map_or([0.0, pts[0].1, 0.0], |b| b.1);
    (c[0], c[1], c[2])
}

/// Gaussian elimination with partial pivoting of the leading n×n system.
fn solve(a: &mut [[f64; 3]; 3], b: &mut [f64; 3], n: usize) -> Option<[f64; 3]> {
    for col in 0..n {
        let piv = (col..n).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        for row in col + 1..n {
            let f = a[row][col] / a[col][col];
            for k in col..n {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 3];
    for row in (0..n).rev() {
        let mut s = b[row];
        for k in row + 1..n {
            s -= a[row][k] * x[k];
        }
        x[row] = s / a[row][row];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn normal_and_chi2_quantiles() {
        assert!((normal_quantile(0.25) + 0.674_489_75).abs() < 1e-7);
        assert!((normal_quantile(0.975) - 1.959_963_98).abs() < 1e-7);
        // χ²_3(0.25) = 1.2125, so /3 = 0.4042; χ²_1(0.25) = 0.1015.
        assert!((chi2_quantile_over_nu(0.25, 3.0) - 0.4042).abs() < 0.02);
        assert!((chi2_quantile_over_nu(0.25, 1.0) - 0.1015).abs() < 0.01);
    }

    /// Four "parts" of a textured scene under a Poisson–Gaussian sensor,
    /// with extra part-to-part variation on a third of the pixels: the fit
    /// finds the sensor.
    #[test]
    fn fit_recovers_a_poisson_gaussian_sensor_despite_texture() {
        let full_well = 12_000.0;
        let read = 4.0 / full_well;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let mut samples = NoiseSamples::new(1);
        let parts = 4;
        for i in 0..200_000 {
            let mu: f64 = 10f64.powf(rng.random_range(-3.5..-0.1));
            let texture = if i % 3 == 0 { 0.05 * mu } else { 0.0 };
            let sd = (mu / full_well + read * read).sqrt();
            let vals: Vec<f64> = (0..parts)
                .map(|_| {
                    let t = Normal::new(0.0, texture.max(1e-300))
                        .unwrap()
                        .sample(&mut rng);
                    mu + t + sd * Normal::new(0.0, 1.0).unwrap().sample(&mut rng)
                })
                .collect();
            let m = vals.iter().sum::<f64>() / parts as f64;
            let v = vals.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (parts - 1) as f64;
            samples.push(0, 0, m, v);
        }
        let fit = samples.fit(parts as u32 - 1, 1).expect("fit");
        let c = fit.channels[0];
        let fw = c.full_well_e().expect("shot slope");
        assert!(
            (fw - full_well).abs() < 0.12 * full_well,
            "full well {fw}: {c:?}"
        );
        assert!(c.c < 1e-4, "relative variance {}", c.c);
    }
}
