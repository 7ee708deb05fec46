//! Rig, acquisition and inspection profiles (`profiles/*.toml`).
//!
//! Parse, then validate: the raw TOML becomes a [`Profile`] whose fields are
//! known to be consistent (ordered angles in range, ROI inside the image at
//! every turntable angle). Errors name the key and the value at fault.

use crate::abtf::SampleType;
use std::path::{Path, PathBuf};

/// How the back-rotation resamples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Resample {
    Nearest,
    Bilinear,
    /// Catmull-Rom bicubic (the higher-order option).
    Bicubic,
}

/// Which rig produces images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RigKind {
    Sim,
    Folder,
    Command,
}

/// A region of interest in back-rotated image pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Roi {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// Rig geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct RigProfile {
    pub kind: RigKind,
    /// LED polar angles, strictly increasing, in (0, 90).
    pub led_theta_deg: Vec<f64>,
    /// Turntable angles, strictly increasing, in [0, 360).
    pub rotary_deg: Vec<f64>,
    /// α: azimuth of the LED arc plane (0 = image right).
    pub arc_azimuth_deg: f64,
    /// Distance of the LEDs from the rotation centre on the part plane.
    pub arc_radius_mm: f64,
    /// Rotation centre in camera pixels.
    pub rotation_center_px: [f64; 2],
    /// Camera image size (width, height).
    pub camera_px: [u32; 2],
    pub mm_per_px: f64,
    pub roi: Roi,
}

/// Acquisition settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Acquisition {
    pub sample_type: SampleType,
    /// 1 (mono) or 3 (RGB).
    pub channels: u32,
    pub exposure_s: f64,
    /// Sensor bit depth (8..=16).
    pub bit_depth: u32,
    pub full_well_e: f64,
    pub read_noise_e: f64,
    pub resample: Resample,
}

/// Virtual-rig settings (used when `rig.kind = "sim"`).
#[derive(Debug, Clone, PartialEq)]
pub struct SimSettings {
    /// Material name, one of `crate::rig::sim::Material::NAMES`.
    pub material: String,
    /// Maximum placement shift (px) and rotation (deg) drawn per part from the seed.
    pub placement_shift_px: f64,
    pub placement_rotation_deg: f64,
    /// Relative standard deviation of per-LED intensity drift.
    pub led_drift: f64,
    /// Sensor noise on/off (shot + read, quantization to `bit_depth`).
    pub noise: bool,
    /// Irradiance at the rotation centre from one LED (scene-referred units
    /// such that a white diffuse surface at normal incidence reads about this
    /// fraction of full scale at `exposure_s`).
    pub irradiance: f64,
}

/// Inspection settings; filled in by the inspection stage.
#[derive(Debug, Clone, PartialEq)]
pub struct InspectionSettings {
    /// Hysteresis thresholds on the deviation score (robust z-score units).
    pub threshold_high: f64,
    pub threshold_low: f64,
    pub min_defect_area_mm2: f64,
    /// Verdict rules.
    pub max_defect_count: u32,
    pub max_defect_area_mm2: f64,
}

/// A validated profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    pub name: String,
    pub description: String,
    /// Where it was loaded from, if from a file.
    pub source: Option<PathBuf>,
    pub rig: RigProfile,
    pub acquisition: Acquisition,
    pub sim: SimSettings,
    pub inspection: InspectionSettings,
}

/// A profile that could not be read or is not valid.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: invalid value for `{key}` ({value}): {why}")]
    Invalid {
        path: PathBuf,
        key: String,
        value: String,
        why: String,
    },
}

impl Profile {
    /// Load and validate a profile file.
    pub fn load(path: &Path) -> Result<Self, ProfileError> {
        let _ = path;
        todo!("profile load")
    }

    /// Parse and validate TOML text; `path` is used only in messages.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ProfileError> {
        let _ = (text, path);
        todo!("profile parse")
    }
}
