//! Reading a golden model folder: `golden.json` plus five ABTF files
//! (`docs/golden-format.md`).
//!
//! The statistics are stored raw (mean and M2 per pixel, channel and
//! situation; a per-pixel count) and everything derived, the sample variance
//! and the floored spread, is computed when a plane is read. That keeps the
//! files exactly what an extension needs to continue the accumulation, and
//! lets the noise floor change without touching the data.

use super::calibration::ThresholdCalibration;
use super::noise::NoiseModel;
use super::noise_fit::NoiseFit;
use super::welford::sample_variance;
use super::{GoldenError, io_err};
use crate::abtf::{AbtfHeader, AbtfReader, SampleType};
use crate::image_buf::ImageF32;
use crate::inspect::planes::RegistrationImage;
use crate::profile::Resample;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `format` value of `golden.json`.
pub const FORMAT: &str = "abtf-golden";
/// The golden format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// The description of the model.
pub const INFO_FILE: &str = "golden.json";
/// Per-situation mean (f32 ABTF, the parts' situation table).
pub const MEAN_FILE: &str = "mean.abtf";
/// The rounding residual of the mean, `mean − f32(mean)` (f32 ABTF): with
/// [`MEAN_FILE`] it carries the f64 mean (about 48 bits), so an extension
/// continues from the exact mean. Only extensions read it.
pub const MEAN_LO_FILE: &str = "mean_lo.abtf";
/// Per-situation M2, the sum of squared deviations from the mean (f32 ABTF).
pub const M2_FILE: &str = "m2.abtf";
/// Per-situation spread σ that inspection divides by (f32 ABTF, the
/// parts' situation table): `inspect::deviation::SpreadModel` of the model's
/// M2, counts and noise model, computed once when the model is written
/// instead of on every comparison. Derived data: a model without it (written
/// before it existed) is still valid, and inspection computes σ itself.
pub const SPREAD_FILE: &str = "spread.abtf";
/// Per-pixel count of parts that cover the pixel (f32 ABTF, 1 plane, 1 channel).
pub const COUNT_FILE: &str = "count.abtf";
/// Registration image of the reference part, the golden frame (f32 ABTF,
/// 1 plane, 1 channel).
pub const REFERENCE_FILE: &str = "reference.abtf";
/// The golden parts' coherent statistics (f32 ABTF, 1 plane, 4 channels:
/// per pixel Σ a², Σ q, Σ q² and the number of parts, each part scored
/// leave-one-out; `inspect::coherent`). Optional: a model without it (one
/// part, or written before it existed) has no coherent score.
pub const COHERENT_FILE: &str = "coherent.abtf";
/// Largest `golden.json` accepted (a million parts fit easily).
const MAX_INFO_LEN: u64 = 256 << 20;

/// A rigid transform as stored in `golden.json`: `golden_from_sample`, the
/// placement of a part relative to the reference part (see
/// `crate::inspect::Rigid` for the exact convention).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PartTransform {
    pub dx_px: f64,
    pub dy_px: f64,
    pub rotation_deg: f64,
}

/// One part of the model, as recorded in `golden.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoldenPart {
    /// The ABTF the part was read from (absolute where it could be resolved).
    pub path: String,
    /// `part_id` from the ABTF metadata.
    pub part_id: String,
    /// RFC 3339 UTC time the part was added to the model.
    pub added_utc: String,
    /// Where the part lay relative to the reference part (identity for the
    /// reference part itself, the first of the model).
    pub golden_from_sample: PartTransform,
    /// Registration residual (as reported by the registration).
    pub residual: f64,
    /// Normalized cross-correlation of the registered images (1 for the
    /// reference part).
    pub ncc: f64,
    /// Fraction of golden pixels the part covers after the warp.
    pub valid_fraction: f64,
    /// Azimuth compensation: golden situation φ took the part at its own
    /// azimuth φ − this (degrees; the part's registered rotation). 0 for
    /// the reference, for parts not compensated (scattered situation
    /// tables, compensation off) and in models written before it existed.
    #[serde(default)]
    pub azimuth_compensation_deg: f64,
}

/// The contents of `golden.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoldenInfo {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`FORMAT_VERSION`].
    pub version: u32,
    /// The profile of the parts (ABTF metadata `profile`).
    pub profile: String,
    /// RFC 3339 UTC time the model was first built.
    pub created_utc: String,
    /// RFC 3339 UTC time of the last build or extension.
    pub updated_utc: String,
    /// Number of parts, `parts.len()`.
    pub part_count: usize,
    /// How the parts' planes were warped into the golden frame.
    pub resample: Resample,
    /// The floor under the spread.
    pub noise_model: NoiseModel,
    /// The parts, in the order they were added; the first is the reference.
    pub parts: Vec<GoldenPart>,
    /// The image parts are registered on (`reference.abtf` holds the
    /// reference's). New key (session 3); models without it are `mean`.
    #[serde(default = "legacy_registration_image")]
    pub registration_image: RegistrationImage,
    /// Per situation (plane order) the sensitivity `auto:N` selects by
    /// (`inspect::select::plane_sensitivity` of the mean and the stored
    /// spread), written with the spread so that a comparison need not read
    /// every plane to choose. New key (session 5); without it (older models)
    /// a comparison computes it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensitivity: Option<Vec<f64>>,
    /// Per plane and channel: stored value = reading × gain, from the
    /// reference part's acquisition record (`build::AcquisitionRecord`);
    /// absent for parts built without one (then the profile's
    /// `exposure_s` stands in).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plane_gain: Option<Vec<Vec<f32>>>,
    /// The sensor noise fitted from the parts (`golden::NoiseFit`); absent
    /// for one-part models (the floor then comes from `noise_model`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_fit: Option<NoiseFit>,
    /// The inspection settings the model was built with and where they came
    /// from; `compare` uses them unless told otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settings: Option<GoldenSettings>,
    /// How the thresholds were calibrated from the parts (leave-one-out).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thresholds: Option<ThresholdCalibration>,
    /// What the build found worth saying (named warnings: too few parts to
    /// calibrate, clipped blacks, a part much brighter than the reference).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    /// Per situation (plane order) the RMS of the golden parts'
    /// leave-one-out smoothed z (`inspect::coherent::smoothed_z`): what the
    /// smoothed score is divided by; 0 for a plane without one. Absent: no
    /// smoothed score (one part, or a model written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub smooth_scale: Option<Vec<f64>>,
    /// What the coherent and smoothed scores are multiplied by to put them
    /// on the plain score's scale (`docs/inspection.md`, stage 5a).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_factors: Option<ScoreFactors>,
}

/// `golden.json` → `score_factors`: the ratio of the threshold the plain
/// per-situation score alone would be calibrated to over the one each
/// extra score alone would be (at most 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScoreFactors {
    pub coherent: f64,
    pub smoothed: f64,
    /// The plain score's own calibrated threshold.
    pub plain_threshold: f64,
}

/// The inspection settings a golden model carries (`golden.json` →
/// `settings`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoldenSettings {
    /// The resolved profile as TOML (`Profile::to_toml_string`): what
    /// `compare` inspects with when no `--profile` is given.
    pub profile_toml: String,
    /// Where the profile came from: `--profile ARG`, `part metadata`
    /// (the ABTF's recorded profile), or `defaults` (a capture built
    /// without a profile: the shipped defaults and the ABTF's geometry).
    pub source: String,
}

impl GoldenInfo {
    /// The gain (stored value per unit reading) of `plane`, channel `k`,
    /// from the acquisition record; `None` for models without one.
    pub fn plane_gain(&self, plane: usize, k: usize) -> Option<f64> {
        let g = self.plane_gain.as_ref()?.get(plane)?;
        g.get(k.min(g.len().checked_sub(1)?)).map(|&x| f64::from(x))
    }

    /// The floor variance of `plane`, channel `k`, as the coefficients of
    /// `c0 + c1·max(x, 0) + c2·x²` in stored-value units: the fitted noise
    /// scaled by the plane's gain (var(x) = g²·var(x / g)) where the model
    /// has a fit, the declared noise model otherwise; the relative floor
    /// and the storage quantization are added either way.
    pub fn floor_coefficients(&self, plane: usize, k: usize) -> [f64; 3] {
        let legacy = crate::inspect::deviation::floor_coefficients(&self.noise_model);
        match (&self.noise_fit, self.plane_gain(plane, k)) {
            (Some(fit), Some(g)) => {
                let c = fit.channel(k);
                let step = self.noise_model.storage_step;
                let rel = self.noise_model.relative_floor;
                [
                    c.b * g * g + step * step / 12.0,
                    c.a * g,
                    c.c.max(rel * rel),
                ]
            }
            _ => legacy,
        }
    }

    /// The scoring limits of `plane` in stored-value units: saturated at
    /// `saturation_level` of full scale (the plane's smallest channel gain),
    /// dark below `dark_sigma` × the noise at zero signal (its largest).
    /// Without an acquisition record a profile's `exposure_s` stands in for
    /// the gain (1 / exposure), as before the record existed.
    pub fn score_limits(
        &self,
        plane: usize,
        channels: usize,
        saturation_level: f64,
        dark_sigma: f64,
        exposure_fallback: f64,
    ) -> crate::inspect::deviation::ScoreLimits {
        let ch = channels.max(1);
        let gains: Vec<f64> = (0..ch)
            .map(|k| self.plane_gain(plane, k).unwrap_or(1.0 / exposure_fallback))
            .collect();
        let g_min = gains.iter().copied().fold(f64::INFINITY, f64::min);
        let sat_reading = self
            .noise_fit
            .as_ref()
            .map_or(1.0, |f| f.saturation_reading);
        let dark0 = match (&self.noise_fit, self.plane_gain.is_some()) {
            (Some(fit), true) => (0..ch)
                .map(|k| fit.channel(k).b.sqrt() * gains[k])
                .fold(0.0, f64::max),
            _ => self.noise_model.sensor_variance(0.0).sqrt(),
        };
        crate::inspect::deviation::ScoreLimits {
            saturated: (saturation_level * sat_reading * g_min) as f32,
            dark: (dark_sigma * dark0) as f32,
        }
    }
}

/// What a model written before the key holds.
fn legacy_registration_image() -> RegistrationImage {
    RegistrationImage::Mean
}

/// An opened golden model: lazy (planes are read from the memory-mapped
/// ABTFs on demand), shareable across threads.
pub struct GoldenModel {
    dir: PathBuf,
    /// [`GoldenModel::version`], computed on open.
    version: String,
    info: GoldenInfo,
    mean: AbtfReader,
    mean_lo: AbtfReader,
    m2: AbtfReader,
    /// The stored spread, when the model has one ([`SPREAD_FILE`]).
    spread: Option<AbtfReader>,
    /// Parts covering each pixel, row-major.
    count: Vec<u32>,
    reference: ImageF32,
    /// The coherent null ([`COHERENT_FILE`]), when the model has one.
    coherent: Option<crate::inspect::coherent::CoherentNull>,
}

impl std::fmt::Debug for GoldenModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GoldenModel")
            .field("dir", &self.dir)
            .field("parts", &self.info.part_count)
            .field("updated_utc", &self.info.updated_utc)
            .finish_non_exhaustive()
    }
}

fn invalid(path: &Path, message: impl Into<String>) -> GoldenError {
    GoldenError::InvalidModel {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Leftover folders of an interrupted update of `dir` (`.NAME.old-*`).
fn leftovers(dir: &Path) -> Vec<PathBuf> {
    let (Some(parent), Some(name)) = (dir.parent(), dir.file_name()) else {
        return Vec::new();
    };
    let parent = if parent.as_os_str().is_empty() {
        Path::new(".")
    } else {
        parent
    };
    let prefix = format!(".{}.old-", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(parent) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    found.sort();
    found
}

/// Read and check `golden.json` in `dir`.
pub(crate) fn read_info(dir: &Path) -> Result<GoldenInfo, GoldenError> {
    let path = dir.join(INFO_FILE);
    let len = std::fs::metadata(&path)
        .map_err(|e| io_err(&path, e))?
        .len();
    if len > MAX_INFO_LEN {
        return Err(invalid(
            &path,
            format!("{len} bytes, more than the {MAX_INFO_LEN}-byte limit"),
        ));
    }
    let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
    let info: GoldenInfo = serde_json::from_str(&text)
        .map_err(|e| invalid(&path, format!("not a golden model description: {e}")))?;
    if info.format != FORMAT {
        return Err(invalid(
            &path,
            format!("format = {:?} (expected {FORMAT:?})", info.format),
        ));
    }
    if info.version != FORMAT_VERSION {
        return Err(GoldenError::UnsupportedVersion {
            path,
            version: info.version,
        });
    }
    if info.part_count == 0 || info.part_count != info.parts.len() {
        return Err(invalid(
            &path,
            format!(
                "part_count = {} but {} parts are listed (must be equal and >= 1)",
                info.part_count,
                info.parts.len()
            ),
        ));
    }
    if u32::try_from(info.part_count).is_err() {
        return Err(invalid(
            &path,
            format!("part_count = {} exceeds 2^32 - 1", info.part_count),
        ));
    }
    info.noise_model
        .validate()
        .map_err(|why| invalid(&path, format!("noise_model.{why}")))?;
    if let Some(fit) = &info.noise_fit {
        fit.validate().map_err(|why| invalid(&path, why))?;
    }
    if let Some(g) = &info.plane_gain {
        if let Some((i, bad)) = g
            .iter()
            .enumerate()
            .find(|(_, v)| v.is_empty() || !v.iter().all(|&x| x.is_finite() && x > 0.0))
        {
            return Err(invalid(
                &path,
                format!("plane_gain[{i}] = {bad:?} (must be finite and > 0)"),
            ));
        }
    }
    if let Some(t) = &info.thresholds {
        t.validate().map_err(|why| invalid(&path, why))?;
    }
    check_physical(&info).map_err(|why| invalid(&path, why))?;
    if let Some(f) = &info.score_factors
        && !(f.coherent > 0.0 && f.coherent <= 1.0 && f.smoothed > 0.0 && f.smoothed <= 1.0)
    {
        return Err(invalid(
            &path,
            format!(
                "score_factors = {} / {} (must be in (0, 1])",
                f.coherent, f.smoothed
            ),
        ));
    }
    if let Some(sc) = &info.smooth_scale
        && let Some((i, bad)) = sc
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0 && **v < 1e6))
    {
        return Err(invalid(
            &path,
            format!("smooth_scale[{i}] = {bad} (must be finite, >= 0 and below 1e6)"),
        ));
    }
    Ok(info)
}

/// Largest read noise, full well, exposure and gain any sensor has: a
/// value beyond them is a damaged or hand-edited `golden.json`, and would
/// make every pixel "dark" (unscored) or every deviation tiny.
const MAX_READ_NOISE_E: f64 = 1e5;
const MAX_FULL_WELL_E: f64 = 1e9;
const MAX_EXPOSURE_S: f64 = 1e4;
const MAX_PLANE_GAIN: f64 = 1e12;

/// Values of `golden.json` outside physical ranges (the format checks
/// only finiteness and sign); names the key.
fn check_physical(info: &GoldenInfo) -> Result<(), String> {
    let n = &info.noise_model;
    if n.read_noise_e > MAX_READ_NOISE_E || n.read_noise_e > n.full_well_e {
        return Err(format!(
            "noise_model.read_noise_e = {} (beyond any sensor: at most {MAX_READ_NOISE_E} e and at most full_well_e = {})",
            n.read_noise_e, n.full_well_e
        ));
    }
    if n.full_well_e > MAX_FULL_WELL_E {
        return Err(format!(
            "noise_model.full_well_e = {} (beyond any sensor: at most {MAX_FULL_WELL_E} e)",
            n.full_well_e
        ));
    }
    if n.exposure_s > MAX_EXPOSURE_S {
        return Err(format!(
            "noise_model.exposure_s = {} (at most {MAX_EXPOSURE_S} s)",
            n.exposure_s
        ));
    }
    if n.relative_floor > 1.0 {
        return Err(format!(
            "noise_model.relative_floor = {} (a relative standard deviation, at most 1)",
            n.relative_floor
        ));
    }
    if let Some(g) = &info.plane_gain
        && let Some((i, bad)) = g
            .iter()
            .enumerate()
            .find(|(_, v)| v.iter().any(|&x| f64::from(x) > MAX_PLANE_GAIN))
    {
        return Err(format!(
            "plane_gain[{i}] = {bad:?} (at most {MAX_PLANE_GAIN})"
        ));
    }
    if let Some(fit) = &info.noise_fit {
        let f = |key: &str, v: f64, ok: bool| {
            if ok && v.is_finite() {
                Ok(())
            } else {
                Err(format!("noise_fit.{key} = {v} (out of range)"))
            }
        };
        f(
            "black_clipped_fraction",
            fit.black_clipped_fraction,
            (0.0..=1.0).contains(&fit.black_clipped_fraction),
        )?;
        f(
            "saturation_reading",
            fit.saturation_reading,
            fit.saturation_reading <= 1e3,
        )?;
        f("max_reading", fit.max_reading, fit.max_reading >= 0.0)?;
    }
    if let Some(sens) = &info.sensitivity
        && let Some((i, v)) = sens
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
    {
        return Err(format!("sensitivity[{i}] = {v} (must be finite and >= 0)"));
    }
    for (i, p) in info.parts.iter().enumerate() {
        let t = &p.golden_from_sample;
        let checks = [
            (
                "valid_fraction",
                p.valid_fraction,
                (0.0..=1.0).contains(&p.valid_fraction),
            ),
            ("residual", p.residual, p.residual >= 0.0),
            ("ncc", p.ncc, (-1.0 - 1e-9..=1.0 + 1e-9).contains(&p.ncc)),
            ("golden_from_sample.dx_px", t.dx_px, t.dx_px.is_finite()),
            ("golden_from_sample.dy_px", t.dy_px, t.dy_px.is_finite()),
            (
                "golden_from_sample.rotation_deg",
                t.rotation_deg,
                t.rotation_deg.abs() <= 360.0,
            ),
        ];
        for (key, v, ok) in checks {
            if !(ok && v.is_finite()) {
                return Err(format!("parts[{i}].{key} = {v} (out of range)"));
            }
        }
    }
    Ok(())
}

/// A single-plane, single-channel f32 ABTF of `width` × `height`.
fn check_single_plane(r: &AbtfReader, width: u32, height: u32) -> Result<(), GoldenError> {
    let h = r.header();
    if h.width != width || h.height != height || h.channels != 1 || r.plane_count() != 1 {
        return Err(invalid(
            r.path(),
            format!(
                "{}x{} pixels, {} channels, {} planes (expected {width}x{height}, 1 channel, 1 plane)",
                h.width,
                h.height,
                h.channels,
                r.plane_count()
            ),
        ));
    }
    Ok(())
}

fn check_f32(r: &AbtfReader) -> Result<(), GoldenError> {
    if r.header().sample_type != SampleType::F32 {
        return Err(invalid(
            r.path(),
            format!(
                "sample type {} (golden files are f32)",
                r.header().sample_type.name()
            ),
        ));
    }
    Ok(())
}

/// The file's recorded role (`extra.golden_role`) and part count
/// (`extra.golden_part_count`) must be the expected ones where recorded.
fn check_role(r: &AbtfReader, role: &str, part_count: usize) -> Result<(), GoldenError> {
    let extra = &r.header().metadata.extra;
    if let Some(found) = extra.get("golden_role") {
        if found.as_str() != Some(role) {
            return Err(invalid(
                r.path(),
                format!("holds the golden {found} (metadata golden_role), not the {role}"),
            ));
        }
    }
    if let Some(n) = extra.get("golden_part_count") {
        if n.as_u64() != Some(part_count as u64) {
            return Err(invalid(
                r.path(),
                format!(
                    "was written for a model of {n} parts (metadata golden_part_count), golden.json has {part_count}: the files come from different builds"
                ),
            ));
        }
    }
    Ok(())
}

impl GoldenModel {
    /// Open the golden model folder `dir` and check that its files agree.
    pub fn open(dir: &Path) -> Result<Self, GoldenError> {
        if !dir.is_dir() {
            let left = leftovers(dir);
            if !left.is_empty() {
                return Err(GoldenError::Interrupted {
                    path: dir.to_path_buf(),
                    previous: left[0].clone(),
                });
            }
            return Err(GoldenError::NotFound {
                path: dir.to_path_buf(),
            });
        }
        let info = read_info(dir)?;
        let mean = AbtfReader::open(&dir.join(MEAN_FILE))?;
        let mean_lo = AbtfReader::open(&dir.join(MEAN_LO_FILE))?;
        let m2 = AbtfReader::open(&dir.join(M2_FILE))?;
        let spread_path = dir.join(SPREAD_FILE);
        let spread = if spread_path.exists() {
            Some(AbtfReader::open(&spread_path)?)
        } else {
            None
        };
        let count_r = AbtfReader::open(&dir.join(COUNT_FILE))?;
        let reference_r = AbtfReader::open(&dir.join(REFERENCE_FILE))?;
        // Each file says what it is and of how many parts (its metadata,
        // written by the builder): swapped files (mean.abtf and m2.abtf) or
        // a file of another build of the model are refused.
        for (r, role) in [
            (&mean, "mean"),
            (&mean_lo, "mean_lo"),
            (&m2, "m2"),
            (&count_r, "count"),
            (&reference_r, "reference"),
        ]
        .into_iter()
        .chain(spread.as_ref().map(|r| (r, "spread")))
        {
            check_role(r, role, info.part_count)?;
        }
        check_f32(&mean)?;
        let mh = mean.header();
        for other in [&mean_lo, &m2].into_iter().chain(spread.as_ref()) {
            check_f32(other)?;
            let oh = other.header();
            if (oh.width, oh.height, oh.channels) != (mh.width, mh.height, mh.channels)
                || oh.situations.situations() != mh.situations.situations()
            {
                return Err(invalid(
                    other.path(),
                    format!(
                        "{}x{}x{} with {} situations does not match {} ({}x{}x{}, {} situations)",
                        oh.width,
                        oh.height,
                        oh.channels,
                        oh.situations.len(),
                        mean.path().display(),
                        mh.width,
                        mh.height,
                        mh.channels,
                        mh.situations.len()
                    ),
                ));
            }
        }
        if let Some(g) = &info.plane_gain
            && g.len() != mh.situations.len()
        {
            return Err(invalid(
                &dir.join(INFO_FILE),
                format!(
                    "plane_gain has {} planes, the model {} situations",
                    g.len(),
                    mh.situations.len()
                ),
            ));
        }
        check_single_plane(&count_r, mh.width, mh.height)?;
        check_single_plane(&reference_r, mh.width, mh.height)?;
        let parts = info.part_count as f32;
        let mut count = Vec::with_capacity(count_r.samples_per_plane());
        for (k, &c) in count_r.plane_f32(0)?.iter().enumerate() {
            // Counts are small integers, exact in f32 up to 2^24.
            if !(c >= 0.0 && c <= parts && c.fract() == 0.0) {
                let (u, v) = (k % mh.width as usize, k / mh.width as usize);
                return Err(invalid(
                    count_r.path(),
                    format!(
                        "pixel ({u}, {v}) has count {c} (must be an integer in 0..={})",
                        info.part_count
                    ),
                ));
            }
            count.push(c as u32);
        }
        let reference = ImageF32 {
            width: mh.width,
            height: mh.height,
            channels: 1,
            data: reference_r.plane_f32(0)?,
        };
        let coherent_path = dir.join(COHERENT_FILE);
        let coherent = if coherent_path.exists() {
            let r = AbtfReader::open(&coherent_path)?;
            check_f32(&r)?;
            let h = r.header();
            let want = crate::inspect::coherent::NULL_CHANNELS as u32;
            if h.width != mh.width
                || h.height != mh.height
                || h.channels != want
                || r.plane_count() != 1
            {
                return Err(invalid(
                    r.path(),
                    format!(
                        "{}x{} pixels, {} channels, {} planes (expected {}x{}, {want} channels, 1 plane)",
                        h.width,
                        h.height,
                        h.channels,
                        r.plane_count(),
                        mh.width,
                        mh.height
                    ),
                ));
            }
            let null = crate::inspect::coherent::CoherentNull::from_sums(
                mh.width as usize,
                mh.height as usize,
                r.plane_f32(0)?,
            )
            .map_err(|e| invalid(r.path(), e.to_string()))?;
            if null.parts() as usize > info.part_count {
                return Err(invalid(
                    r.path(),
                    format!(
                        "{} parts at a pixel, the model has {}",
                        null.parts(),
                        info.part_count
                    ),
                ));
            }
            Some(null)
        } else {
            None
        };
        // The audit log is checked on open (a damaged log is an error, not
        // an empty history); the version names this content.
        super::audit::read_audit(dir)?;
        let version = super::audit::version_of(dir)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            version,
            info,
            mean,
            mean_lo,
            m2,
            spread,
            count,
            reference,
            coherent,
        })
    }

    /// Whether the model's files are still what was opened (none truncated
    /// or modified while it was read; see `AbtfReader::check_unchanged`).
    pub fn check_unchanged(&self) -> Result<(), GoldenError> {
        for r in [&self.mean, &self.mean_lo, &self.m2]
            .into_iter()
            .chain(self.spread.as_ref())
        {
            r.check_unchanged()?;
        }
        Ok(())
    }

    /// The golden parts' coherent statistics ([`COHERENT_FILE`]), when the
    /// model has them.
    pub fn coherent_null(&self) -> Option<&crate::inspect::coherent::CoherentNull> {
        self.coherent.as_ref()
    }

    /// Whether the model stores its spread ([`SPREAD_FILE`]).
    pub fn has_stored_spread(&self) -> bool {
        self.spread.is_some()
    }

    /// The stored spread σ of situation `index`; `Ok(false)` (and `out`
    /// untouched) when the model has none.
    pub fn stored_spread_plane(&self, index: usize, out: &mut [f32]) -> Result<bool, GoldenError> {
        match &self.spread {
            None => Ok(false),
            Some(r) => {
                r.read_plane_f32(index, out)?;
                Ok(true)
            }
        }
    }

    pub(crate) fn spread_reader(&self) -> Option<&AbtfReader> {
        self.spread.as_ref()
    }

    /// The stored per-situation sensitivity (`golden.json` → `sensitivity`),
    /// when it holds one value per situation.
    pub fn stored_sensitivity(&self) -> Option<&[f64]> {
        self.info
            .sensitivity
            .as_deref()
            .filter(|s| s.len() == self.situation_count() && s.iter().all(|v| v.is_finite()))
    }

    /// The folder of the model.
    /// The model's version: a hash of its content (`golden::audit`).
    pub fn version(&self) -> &str {
        &self.version
    }

    /// The model's audit log (`audit.csv`; empty for a model without one).
    pub fn audit(&self) -> Result<Vec<super::AuditRow>, GoldenError> {
        super::audit::read_audit(&self.dir)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Everything `golden.json` says.
    pub fn info(&self) -> &GoldenInfo {
        &self.info
    }

    /// Number of parts in the model.
    pub fn count(&self) -> usize {
        self.info.part_count
    }

    /// RFC 3339 UTC time of the last build or extension.
    pub fn updated_utc(&self) -> &str {
        &self.info.updated_utc
    }

    /// RFC 3339 UTC time of the first build.
    pub fn created_utc(&self) -> &str {
        &self.info.created_utc
    }

    /// The profile of the parts.
    pub fn profile_name(&self) -> &str {
        &self.info.profile
    }

    /// The parts, in the order they were added (the first is the reference).
    pub fn parts(&self) -> &[GoldenPart] {
        &self.info.parts
    }

    /// The noise model that floors the spread.
    pub fn noise_model(&self) -> &NoiseModel {
        &self.info.noise_model
    }

    /// The ABTF header of the mean: dimensions, channels, situation table
    /// and pixel pitch of the golden frame.
    pub fn header(&self) -> &AbtfHeader {
        self.mean.header()
    }

    /// Samples per plane, `width * height * channels`.
    pub fn samples_per_plane(&self) -> usize {
        self.mean.samples_per_plane()
    }

    /// Number of situations (planes).
    pub fn situation_count(&self) -> usize {
        self.mean.plane_count()
    }

    /// Per pixel (row-major), how many parts cover it. Pixels near the edge
    /// of the golden frame may be covered by fewer parts than the model has,
    /// because a shifted part's warped image does not reach them.
    pub fn valid_count(&self) -> &[u32] {
        &self.count
    }

    /// The registration image of the reference part (1 channel): the image
    /// every part of the model was registered to, and so the definition of
    /// the golden frame. Inspection registers samples to it.
    pub fn registration_image(&self) -> &ImageF32 {
        &self.reference
    }

    /// The mean of situation `index` (`samples_per_plane` samples,
    /// channels interleaved).
    pub fn mean_plane(&self, index: usize, out: &mut [f32]) -> Result<(), GoldenError> {
        Ok(self.mean.read_plane_f32(index, out)?)
    }

    /// The stored M2 (sum of squared deviations from the mean) of situation
    /// `index`.
    pub fn m2_plane(&self, index: usize, out: &mut [f32]) -> Result<(), GoldenError> {
        Ok(self.m2.read_plane_f32(index, out)?)
    }

    /// The raw sample variance M2 / (n − 1) of situation `index`, with n the
    /// pixel's count; 0 where fewer than two parts cover the pixel.
    pub fn variance_plane(&self, index: usize, out: &mut [f32]) -> Result<(), GoldenError> {
        self.m2.read_plane_f32(index, out)?;
        let ch = self.header().channels as usize;
        for (px, &n) in out.chunks_exact_mut(ch).zip(&self.count) {
            for v in px {
                *v = sample_variance(n, f64::from(*v)) as f32;
            }
        }
        Ok(())
    }

    /// The spread of situation `index`: sqrt(max(sample variance, floor
    /// variance of the mean value)), never below the noise model.
    pub fn spread_plane(&self, index: usize, out: &mut [f32]) -> Result<(), GoldenError> {
        let mut mean = vec![0f32; out.len()];
        self.mean_and_spread_plane(index, &mut mean, out)
    }

    /// Mean and floored spread of situation `index` in one read of each file
    /// (what inspection needs per situation).
    pub fn mean_and_spread_plane(
        &self,
        index: usize,
        mean: &mut [f32],
        spread: &mut [f32],
    ) -> Result<(), GoldenError> {
        self.mean.read_plane_f32(index, mean)?;
        self.m2.read_plane_f32(index, spread)?;
        let ch = self.header().channels as usize;
        let noise = &self.info.noise_model;
        for ((s_px, m_px), &n) in spread
            .chunks_exact_mut(ch)
            .zip(mean.chunks_exact(ch))
            .zip(&self.count)
        {
            for (s, &m) in s_px.iter_mut().zip(m_px) {
                let var = sample_variance(n, f64::from(*s));
                *s = var.max(noise.variance(f64::from(m))).sqrt() as f32;
            }
        }
        Ok(())
    }

    pub(crate) fn mean_reader(&self) -> &AbtfReader {
        &self.mean
    }

    pub(crate) fn mean_lo_reader(&self) -> &AbtfReader {
        &self.mean_lo
    }

    pub(crate) fn m2_reader(&self) -> &AbtfReader {
        &self.m2
    }
}
