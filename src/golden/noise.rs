//! The sensor noise model that puts a floor under the golden spread.
//!
//! Why a floor: with one good part (or a handful) the sample variance of a
//! pixel is zero or a wildly uncertain estimate, and a per-pixel z-score
//! against it would flag every photon of shot noise. The camera's own noise
//! is known from the acquisition profile, so the golden spread is never
//! allowed below what the sensor alone must produce.
//!
//! An ABTF value is `x = reading / exposure_s` with the reading a fraction of
//! full scale (1.0 = full well; `build` divides by the exposure). In reading
//! units the Poisson-Gaussian sensor (REFERENCES.md, "Sensor noise") has
//!
//! ```text
//! var(reading) = reading / full_well            (shot: λ = reading·full_well electrons)
//!              + (read_noise / full_well)²      (read noise, electrons RMS)
//!              + q² / 12,   q = 1 / (2^bits − 1) (uniform quantization of one DN)
//! ```
//!
//! so `var(x) = var(reading) / exposure²`. Two terms follow the sensor:
//!
//! - `storage_step² / 12`: the quantization of the ABTF file itself, for
//!   u8/u16 files (`value_scale`, in x units); 0 for f16/f32, whose rounding
//!   (2⁻¹¹ relative at most for f16) is far below the relative floor;
//! - `(relative_floor · x)²`: what no sensor model covers. Good parts differ
//!   by more than photon noise: the LEDs drift by a few percent between scans
//!   (the virtual rig draws 3 % per LED), registration leaves a residual of a
//!   tenth of a pixel that turns texture gradients into value changes, the
//!   bilinear warp smooths texture by an amount that depends on the sub-pixel
//!   shift, and the placement changes the finite-distance shading slightly.
//!   Each is a multiplicative error of order one percent; 2 % (the default)
//!   covers them together without hiding real damage, which changes the
//!   reflectance by tens of percent in the situations where it shows.
//!
//! The floor is applied when the spread is read ([`GoldenModel::spread_plane`]),
//! never baked into the stored statistics, so the raw sample variance stays
//! available and the floor can be changed without rebuilding.
//!
//! [`GoldenModel::spread_plane`]: super::GoldenModel::spread_plane

use crate::abtf::{AbtfHeader, SampleType};
use crate::profile::Profile;
use serde::{Deserialize, Serialize};

/// The sensor and the unmodelled variation, in the units of ABTF values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseModel {
    /// Exposure time the ABTF values were divided by, seconds (> 0).
    pub exposure_s: f64,
    /// Full-well capacity, electrons (> 0): reading 1.0.
    pub full_well_e: f64,
    /// Read noise, electrons RMS (≥ 0).
    pub read_noise_e: f64,
    /// Sensor bits (1..=32); one DN is 1 / (2^bits − 1) of full scale.
    pub bit_depth: u32,
    /// Relative standard deviation of everything the sensor model does not
    /// cover (≥ 0); see the module docs for why 2 % is the default.
    pub relative_floor: f64,
    /// Quantization step of the ABTF files themselves, in ABTF value units:
    /// `value_scale` of u8/u16 files, 0 for float files.
    #[serde(default)]
    pub storage_step: f64,
}

impl NoiseModel {
    /// The default [`relative_floor`](Self::relative_floor).
    pub const DEFAULT_RELATIVE_FLOOR: f64 = 0.02;

    /// The sensor of the profile's acquisition, default relative floor.
    /// For integer sample types the storage step is the one `build` uses for
    /// a capture without intensity factors (full scale / exposure mapped to
    /// the integer maximum); [`with_storage_of`](Self::with_storage_of)
    /// takes it from an actual file instead.
    pub fn from_profile(profile: &Profile) -> Self {
        let a = &profile.acquisition;
        let full_scale = 1.0 / a.exposure_s;
        let storage_step = match a.sample_type {
            SampleType::U8 => full_scale / 255.0,
            SampleType::U16 => full_scale / 65535.0,
            SampleType::F16 | SampleType::F32 => 0.0,
        };
        Self {
            exposure_s: a.exposure_s,
            full_well_e: a.full_well_e,
            read_noise_e: a.read_noise_e,
            bit_depth: a.bit_depth,
            relative_floor: Self::DEFAULT_RELATIVE_FLOOR,
            storage_step,
        }
    }

    /// This model with the storage step of an ABTF file with `header`.
    pub fn with_storage_of(mut self, header: &AbtfHeader) -> Self {
        self.storage_step = storage_step_of(header);
        self
    }

    /// Check the fields (finite, in range); `Err` names the field.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("exposure_s", self.exposure_s),
            ("full_well_e", self.full_well_e),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{key} = {v} (must be finite and > 0)"));
            }
        }
        let non_negative = [
            ("read_noise_e", self.read_noise_e),
            ("relative_floor", self.relative_floor),
            ("storage_step", self.storage_step),
        ];
        for (key, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{key} = {v} (must be finite and >= 0)"));
            }
        }
        if !(1..=32).contains(&self.bit_depth) {
            return Err(format!("bit_depth = {} (must be 1..=32)", self.bit_depth));
        }
        Ok(())
    }

    /// One DN as a fraction of full scale, q = 1 / (2^bits − 1).
    pub fn dn(&self) -> f64 {
        1.0 / ((2f64).powi(self.bit_depth as i32) - 1.0)
    }

    /// Variance of the sensor alone for ABTF value `x` (negative values,
    /// possible only through resampling overshoot, count as dark).
    pub fn sensor_variance(&self, x: f64) -> f64 {
        let reading = (x.max(0.0) * self.exposure_s).max(0.0);
        let fw = self.full_well_e;
        let read = self.read_noise_e / fw;
        let q = self.dn();
        (reading / fw + read * read + q * q / 12.0) / (self.exposure_s * self.exposure_s)
    }

    /// The floor variance for ABTF value `x`: sensor + storage quantization +
    /// (relative_floor · x)². Always finite and > 0 for a valid model.
    pub fn variance(&self, x: f64) -> f64 {
        let rel = self.relative_floor * x;
        self.sensor_variance(x) + self.storage_step * self.storage_step / 12.0 + rel * rel
    }

    /// The floor standard deviation for ABTF value `x`.
    pub fn sigma(&self, x: f64) -> f64 {
        self.variance(x).sqrt()
    }
}

/// `value_scale` for integer files, 0 for float files.
pub(crate) fn storage_step_of(header: &AbtfHeader) -> f64 {
    if header.sample_type.is_float() {
        0.0
    } else {
        f64::from(header.value_scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> NoiseModel {
        NoiseModel {
            exposure_s: 0.01,
            full_well_e: 15000.0,
            read_noise_e: 5.0,
            bit_depth: 12,
            relative_floor: 0.0,
            storage_step: 0.0,
        }
    }

    #[test]
    fn sensor_variance_matches_the_formula() {
        let m = model();
        // Reading 0.5 of full scale: x = 50.
        let x = 50.0;
        let q = 1.0 / 4095.0;
        let want = (0.5 / 15000.0 + (5.0f64 / 15000.0).powi(2) + q * q / 12.0) / 1e-4;
        let got = m.variance(x);
        assert!((got - want).abs() <= 1e-12 * want, "want {want}, got {got}");
        // Shot noise dominates: about sqrt(0.5 · 15000) = 87 electrons.
        let electrons = m.sigma(x) * m.exposure_s * m.full_well_e;
        assert!((electrons - 86.6).abs() < 0.5, "{electrons} electrons RMS");
    }

    #[test]
    fn floors_add_and_dark_is_not_zero() {
        let mut m = model();
        let dark = m.variance(0.0);
        assert!(dark > 0.0 && dark.is_finite(), "dark variance {dark}");
        assert_eq!(m.variance(-3.0), dark, "negative values count as dark");
        m.relative_floor = 0.02;
        m.storage_step = 0.5;
        let want = model().variance(50.0) + 0.25 / 12.0 + 1.0;
        let got = m.variance(50.0);
        assert!((got - want).abs() <= 1e-12 * want, "want {want}, got {got}");
    }

    #[test]
    fn from_profile_reads_the_acquisition() {
        let p = Profile::builtin("default").expect("default profile is built in");
        let m = NoiseModel::from_profile(&p);
        assert_eq!(m.exposure_s, p.acquisition.exposure_s);
        assert_eq!(m.full_well_e, p.acquisition.full_well_e);
        assert_eq!(m.read_noise_e, p.acquisition.read_noise_e);
        assert_eq!(m.bit_depth, p.acquisition.bit_depth);
        assert_eq!(m.relative_floor, NoiseModel::DEFAULT_RELATIVE_FLOOR);
        assert_eq!(m.storage_step, 0.0, "the default profile stores f16");
        m.validate().unwrap();
    }

    #[test]
    fn validate_names_the_field() {
        let mut m = model();
        m.exposure_s = 0.0;
        assert!(m.validate().unwrap_err().contains("exposure_s"));
        let mut m = model();
        m.relative_floor = f64::NAN;
        assert!(m.validate().unwrap_err().contains("relative_floor"));
        let mut m = model();
        m.bit_depth = 0;
        assert!(m.validate().unwrap_err().contains("bit_depth"));
    }
}
