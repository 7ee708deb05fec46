//! The camera sensor: Poisson-Gaussian noise, quantization and saturation
//! (REFERENCES.md, "Sensor noise").
//!
//! A reading is a fraction of full scale: 1.0 is the full well. Shot noise is
//! Poisson in electrons; for large counts its Gaussian approximation (mean
//! and variance λ) is exact to well under a quantization step, so counts
//! from [`EXACT_POISSON_BELOW`] electrons up take that path, which costs one
//! normal deviate per sample.

use rand::Rng;
use rand_distr::StandardNormal;

/// Below this mean count shot noise is drawn exactly (Knuth's method).
pub const EXACT_POISSON_BELOW: f64 = 16.0;

/// Sensor parameters from the acquisition profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Sensor {
    pub noise: bool,
    pub full_well_e: f64,
    pub read_noise_e: f64,
    /// 2^bits − 1.
    pub levels: f64,
}

impl Sensor {
    /// The recorded value of an ideal (noise-free) reading `signal`.
    /// Without noise only saturation applies; with noise, electrons =
    /// Poisson(signal · full well) + Normal(0, read noise), then quantized
    /// to `levels` and clipped to [0, 1].
    #[inline]
    pub fn record<R: Rng + ?Sized>(&self, signal: f32, rng: &mut R) -> f32 {
        let s = signal.max(0.0);
        if !self.noise {
            return s.min(1.0);
        }
        let fw = self.full_well_e as f32;
        let rn = self.read_noise_e as f32;
        let lambda = s * fw;
        let electrons = if lambda < EXACT_POISSON_BELOW as f32 {
            let shot = poisson_knuth(f64::from(lambda), rng) as f32;
            let z: f32 = rng.sample(StandardNormal);
            shot + rn * z
        } else if lambda > 4.0 * fw {
            // Far beyond saturation: the noise cannot bring it back.
            lambda
        } else {
            let z: f32 = rng.sample(StandardNormal);
            lambda + (lambda + rn * rn).sqrt() * z
        };
        // Quantize: round half up to a level (non-negative after clamping,
        // so the truncating cast rounds).
        let levels = self.levels as f32;
        let dn = (electrons * (levels / fw)).clamp(0.0, levels);
        ((dn + 0.5) as u32).min(self.levels as u32) as f32 * (1.0 / levels)
    }
}

/// An exact Poisson deviate for a small mean (Knuth: multiply uniforms
/// until the product drops under e^−λ).
fn poisson_knuth<R: Rng + ?Sized>(lambda: f64, rng: &mut R) -> f64 {
    if lambda <= 0.0 {
        return 0.0;
    }
    let limit = (-lambda).exp();
    let mut k = 0.0;
    let mut p: f64 = rng.random();
    while p > limit {
        k += 1.0;
        p *= rng.random::<f64>();
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn sensor(noise: bool) -> Sensor {
        Sensor {
            noise,
            full_well_e: 15000.0,
            read_noise_e: 5.0,
            levels: 4095.0,
        }
    }

    #[test]
    fn noise_free_only_saturates() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(0);
        let s = sensor(false);
        assert_eq!(s.record(0.25, &mut rng), 0.25);
        assert_eq!(s.record(3.0, &mut rng), 1.0);
        assert_eq!(s.record(-1.0, &mut rng), 0.0);
    }

    #[test]
    fn noise_has_the_poisson_gaussian_variance() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let s = sensor(true);
        for signal in [0.0012f32, 0.01, 0.3] {
            let n = 40000;
            let v: Vec<f64> = (0..n)
                .map(|_| f64::from(s.record(signal, &mut rng)))
                .collect();
            let mean = v.iter().sum::<f64>() / n as f64;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
            let lambda = f64::from(signal) * 15000.0;
            let q = 1.0 / 4095.0;
            // Electrons variance λ + σr², in full-scale units, plus q²/12.
            let want = (lambda + 25.0) / 15000.0f64.powi(2) + q * q / 12.0;
            let mean_err = (mean - f64::from(signal)).abs();
            assert!(
                mean_err < 4.0 * (want / n as f64).sqrt() + 1e-5,
                "signal {signal}: mean {mean}"
            );
            assert!(
                (var / want - 1.0).abs() < 0.1,
                "signal {signal}: var {var} want {want}"
            );
            assert!(v.iter().all(|x| (0.0..=1.0).contains(x)));
        }
    }
}
