//! The single-image baselines the multi-light inspection is measured
//! against.
//!
//! Why these two: they are what a line would do with one camera and one
//! light instead of a hemisphere of lighting situations. (a) **top light**:
//! one image under the LED nearest the zenith (the usual coaxial/ring-light
//! setup); (b) **mean image**: the mean over all situations, i.e. what a
//! diffuse dome would show (all light directions at once), which averages
//! the noise down by the number of situations but also averages away the
//! direction-dependent responses of scratches, dents and coating faults.
//!
//! To measure the lighting and nothing else, everything else is the same as
//! `inspect::compare`: the same good parts registered the same way (the
//! golden model's recorded transforms), the same resampling, a golden image
//! with per-pixel mean and spread (Welford in f64) and the spread model of
//! `inspect::deviation::SpreadModel` (per-pixel, pooled and noise-floor
//! variance, predictive factor 1 + 1/n), the sample warped by the transform
//! `compare` registered, a robust median-of-ratios gain
//! (`inspect::normalize::estimate_gain`, rejected outside
//! [1/`MAX_GAIN_FACTOR`, `MAX_GAIN_FACTOR`]), the per-pixel signed z of
//! `inspect::deviation::pixel_z` (saturation and dark limits included) and
//! the same segmentation (`inspect::defects::segment`) with the profile's
//! thresholds. The anomaly score of a pixel is |z| (there is one situation,
//! so no rank).
//!
//! The noise floor of the mean image is the sensor's for a mean of N
//! independent readings: shot and read-noise variance divided by N (full
//! well × N, read noise × √N), the relative floor unchanged (it stands for
//! what does not average out: placement, texture, resampling). Its dark
//! limit is `dark_sigma` of that averaged sensor noise.

use super::EvalError;
use crate::abtf::{AbtfError, AbtfReader};
use crate::golden::{GoldenModel, NoiseModel};
use crate::image_buf::ImageF32;
use crate::inspect::compare::MAX_GAIN_FACTOR;
use crate::inspect::deviation::{ScoreLimits, SpreadModel, pixel_z};
use crate::inspect::normalize::estimate_gain;
use crate::inspect::{Rigid, warp_rigid_into};
use crate::lighting::SituationTable;
use crate::profile::{InspectionSettings, Resample};
use std::path::{Path, PathBuf};

/// Which single image a baseline judges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Baseline {
    /// (a) The image under the light nearest the zenith.
    TopLight,
    /// (b) The mean image over all lighting situations.
    MeanImage,
}

impl Baseline {
    pub const ALL: [Baseline; 2] = [Baseline::TopLight, Baseline::MeanImage];

    pub fn name(self) -> &'static str {
        match self {
            Baseline::TopLight => "top-light",
            Baseline::MeanImage => "mean-image",
        }
    }
}

/// The situation nearest the zenith: smallest θ, then smallest φ; `None`
/// for an empty table.
pub fn top_situation(table: &SituationTable) -> Option<usize> {
    table
        .situations()
        .iter()
        .enumerate()
        .min_by(|(_, a), (_, b)| {
            a.theta_deg
                .total_cmp(&b.theta_deg)
                .then(a.phi_deg.total_cmp(&b.phi_deg))
        })
        .map(|(i, _)| i)
}

/// The two images of one ABTF that the baselines look at.
#[derive(Debug, Clone)]
pub struct BaselineImages {
    /// Plane `top` as stored.
    pub top: ImageF32,
    /// Per pixel and channel the mean over situations of the finite values
    /// (NaN where none is finite).
    pub mean: ImageF32,
    /// Situations averaged.
    pub situations: usize,
}

impl BaselineImages {
    pub fn get(&self, b: Baseline) -> &ImageF32 {
        match b {
            Baseline::TopLight => &self.top,
            Baseline::MeanImage => &self.mean,
        }
    }
}

/// Read the top-light plane and the mean image of an ABTF in one pass.
pub fn baseline_images(reader: &AbtfReader, top: usize) -> Result<BaselineImages, AbtfError> {
    let h = reader.header();
    let (w, ht, ch) = (h.width, h.height, h.channels);
    let spp = reader.samples_per_plane();
    let n = reader.plane_count();
    let mut sum = vec![0f64; spp];
    let mut cnt = vec![0u32; spp];
    let mut buf = vec![0f32; spp];
    let mut top_img = ImageF32::new(w, ht, ch);
    for i in 0..n {
        reader.read_plane_f32(i, &mut buf)?;
        if i == top {
            top_img.data.copy_from_slice(&buf);
        }
        for ((s, c), &v) in sum.iter_mut().zip(&mut cnt).zip(&buf) {
            if v.is_finite() {
                *s += f64::from(v);
                *c += 1;
            }
        }
    }
    let mut mean = ImageF32::new(w, ht, ch);
    for ((m, &s), &c) in mean.data.iter_mut().zip(&sum).zip(&cnt) {
        *m = if c > 0 {
            (s / f64::from(c)) as f32
        } else {
            f32::NAN
        };
    }
    Ok(BaselineImages {
        top: top_img,
        mean,
        situations: n,
    })
}

/// The sensor noise of a mean of `n` independent readings: shot and read
/// variance divided by n (full well × n, read noise × √n); quantization,
/// storage step and relative floor unchanged.
pub fn averaged_noise(noise: &NoiseModel, n: usize) -> NoiseModel {
    let n = n.max(1) as f64;
    NoiseModel {
        full_well_e: noise.full_well_e * n,
        read_noise_e: noise.read_noise_e * n.sqrt(),
        ..*noise
    }
}

/// A one-image golden model: per pixel and channel the mean and the spread
/// of the good parts' image, in the golden frame.
#[derive(Debug, Clone)]
pub struct BaselineGolden {
    pub baseline: Baseline,
    /// The plane of the top light (both baselines record it).
    pub top_situation: usize,
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    /// Interleaved; NaN where no part covered the pixel.
    pub mean: Vec<f32>,
    /// The spread z divides by (`SpreadModel`), interleaved.
    pub spread: Vec<f32>,
    /// Parts that covered each pixel.
    pub count: Vec<u32>,
    /// The floor the spread was built with.
    pub noise: NoiseModel,
    pub limits: ScoreLimits,
    pub resample: Resample,
}

/// A baseline's judgement of one sample.
#[derive(Debug, Clone)]
pub struct BaselineScore {
    /// |z| per pixel of the golden frame, 0 where not scored.
    pub anomaly: Vec<f32>,
    pub gain: f64,
    /// The gain was implausible: nothing was scored.
    pub rejected: bool,
}

impl BaselineGolden {
    /// Build the one-image golden of `baseline` from the good parts of the
    /// golden model `golden`: `part_paths` are their ABTF files in the
    /// model's part order (the first is the reference), registered by the
    /// transforms the model recorded and warped with its resampling.
    pub fn from_golden(
        golden: &GoldenModel,
        part_paths: &[PathBuf],
        baseline: Baseline,
        settings: &InspectionSettings,
        exposure_s: f64,
    ) -> Result<Self, EvalError> {
        let parts = golden.parts();
        if parts.len() != part_paths.len() || parts.is_empty() {
            return Err(EvalError::Config(format!(
                "{}: the golden model holds {} parts, {} part files given",
                golden.dir().display(),
                parts.len(),
                part_paths.len()
            )));
        }
        let gh = golden.header();
        let top = top_situation(&gh.situations).ok_or_else(|| {
            EvalError::Config(format!(
                "{}: no lighting situations",
                golden.dir().display()
            ))
        })?;
        let (w, h, ch) = (gh.width, gh.height, gh.channels as usize);
        let pixels = w as usize * h as usize;
        let method = golden.info().resample;
        let mut count = vec![0u32; pixels];
        let mut mean = vec![0f64; pixels * ch];
        let mut m2 = vec![0f64; pixels * ch];
        let mut warped = ImageF32::new(0, 0, 0);
        let mut valid = Vec::new();
        for (part, path) in parts.iter().zip(part_paths) {
            let reader = AbtfReader::open(path)?;
            check_same_frame(golden, &reader, path)?;
            let images = baseline_images(&reader, top)?;
            let gfs = Rigid::from(part.golden_from_sample);
            warp_rigid_into(images.get(baseline), &gfs, method, &mut warped, &mut valid).map_err(
                |e| EvalError::Warp {
                    path: path.clone(),
                    message: e.to_string(),
                },
            )?;
            // Welford per pixel and channel over the parts that cover it.
            for p in 0..pixels {
                if !valid[p] {
                    continue;
                }
                count[p] += 1;
                let n = f64::from(count[p]);
                for k in 0..ch {
                    let i = p * ch + k;
                    let x = f64::from(warped.data[i]);
                    let d = x - mean[i];
                    mean[i] += d / n;
                    m2[i] += d * (x - mean[i]);
                }
            }
        }
        let base_noise = *golden.noise_model();
        let noise = match baseline {
            Baseline::TopLight => base_noise,
            Baseline::MeanImage => averaged_noise(&base_noise, golden.situation_count()),
        };
        let mean: Vec<f32> = mean
            .iter()
            .enumerate()
            .map(|(i, &m)| {
                if count[i / ch] == 0 {
                    f32::NAN
                } else {
                    m as f32
                }
            })
            .collect();
        let m2: Vec<f32> = m2.iter().map(|&v| v as f32).collect();
        let model = SpreadModel::new(&count, w, h, ch, noise);
        let mut spread = vec![0f32; pixels * ch];
        let mut table = Vec::new();
        model.spread_plane(&mean, &m2, &mut spread, &mut table);
        let limits = ScoreLimits {
            saturated: (settings.saturation_level / exposure_s) as f32,
            dark: (settings.dark_sigma * noise.sensor_variance(0.0).sqrt()) as f32,
        };
        Ok(Self {
            baseline,
            top_situation: top,
            width: w,
            height: h,
            channels: ch as u32,
            mean,
            spread,
            count,
            noise,
            limits,
            resample: method,
        })
    }

    /// Score a sample's image of this baseline (`images.get(baseline)`),
    /// warped into the golden frame by `golden_from_sample`.
    pub fn score(
        &self,
        image: &ImageF32,
        golden_from_sample: &Rigid,
        path: &Path,
    ) -> Result<BaselineScore, EvalError> {
        if (image.width, image.height, image.channels) != (self.width, self.height, self.channels) {
            return Err(EvalError::Config(format!(
                "{}: image {}x{}x{}, the baseline golden has {}x{}x{}",
                path.display(),
                image.width,
                image.height,
                image.channels,
                self.width,
                self.height,
                self.channels
            )));
        }
        let ch = self.channels as usize;
        let pixels = self.count.len();
        let mut warped = ImageF32::new(0, 0, 0);
        let mut valid = Vec::new();
        warp_rigid_into(
            image,
            golden_from_sample,
            self.resample,
            &mut warped,
            &mut valid,
        )
        .map_err(|e| EvalError::Warp {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let g = estimate_gain(
            &warped.data,
            &self.mean,
            &valid,
            ch,
            self.limits.dark,
            self.limits.saturated,
            &mut Vec::new(),
        );
        let rejected = !(g.gain >= 1.0 / MAX_GAIN_FACTOR && g.gain <= MAX_GAIN_FACTOR);
        let mut anomaly = vec![0f32; pixels];
        if !rejected {
            let inv_gain = (1.0 / g.gain) as f32;
            for (p, a) in anomaly.iter_mut().enumerate() {
                if !valid[p] {
                    continue;
                }
                let r = p * ch..(p + 1) * ch;
                if let Ok(z) = pixel_z(
                    &warped.data[r.clone()],
                    &self.mean[r.clone()],
                    &self.spread[r],
                    inv_gain,
                    &self.limits,
                ) {
                    *a = z.abs();
                }
            }
        }
        Ok(BaselineScore {
            anomaly,
            gain: g.gain,
            rejected,
        })
    }
}

/// A part file must have the golden's size and channels.
fn check_same_frame(
    golden: &GoldenModel,
    reader: &AbtfReader,
    path: &Path,
) -> Result<(), EvalError> {
    let (g, s) = (golden.header(), reader.header());
    if (g.width, g.height, g.channels) != (s.width, s.height, s.channels)
        || reader.plane_count() != golden.situation_count()
    {
        return Err(EvalError::Config(format!(
            "{}: {}x{}x{} with {} situations, the golden model has {}x{}x{} with {}",
            path.display(),
            s.width,
            s.height,
            s.channels,
            reader.plane_count(),
            g.width,
            g.height,
            g.channels,
            golden.situation_count()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn averaged_noise_divides_the_sensor_variance() {
        let noise = NoiseModel {
            exposure_s: 0.01,
            full_well_e: 15_000.0,
            read_noise_e: 5.0,
            bit_depth: 24,
            relative_floor: 0.0,
            storage_step: 0.0,
        };
        let avg = averaged_noise(&noise, 80);
        for x in [0.0, 5.0, 40.0] {
            let (a, b) = (noise.sensor_variance(x), avg.sensor_variance(x));
            // 24-bit quantization is negligible: the ratio is 80 within 1e-4.
            assert!(
                (a / b - 80.0).abs() < 80.0 * 1e-4,
                "x {x}: variance {a} vs averaged {b}"
            );
        }
        let same = averaged_noise(&noise, 1);
        assert_eq!(same, noise);
    }

    #[test]
    fn top_situation_is_the_smallest_theta_then_phi() {
        use crate::lighting::Situation;
        let t = SituationTable::new(vec![
            Situation::from_angles(30.0, 0.0),
            Situation::from_angles(4.5, 90.0),
            Situation::from_angles(4.5, 45.0),
            Situation::from_angles(60.0, 45.0),
        ]);
        assert_eq!(top_situation(&t), Some(2));
        assert_eq!(top_situation(&SituationTable::new(Vec::new())), None);
    }
}
