//! Where images come from: the virtual rig, a capture folder, or a hardware
//! rig driven by commands. Every rig the builder reads is a [`FrameSource`]
//! that it pulls frames from, one situation at a time, from many threads; a
//! hardware rig is sequential, so it captures into a capture folder first
//! ([`scan`], [`command`]) and the folder is the frame source.

pub mod command;
pub mod folder;
pub mod scan;
pub mod sim;

use crate::image_buf::ImageF32;
use std::path::PathBuf;

/// How the light of one frame is given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameLight {
    /// Rig form: LED polar angle and turntable angle.
    Rig { theta_deg: f64, rotary_deg: f64 },
    /// Dome form: light direction in the camera frame (unit), no turntable.
    Dome { dir: [f64; 3] },
}

/// One frame (image) a rig can deliver.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInfo {
    /// A name for messages: the file name for folders, "θ=..,R=.." for the sim.
    pub label: String,
    pub light: FrameLight,
    /// Relative light intensity per channel; the image is divided by it.
    pub intensity: Option<[f64; 3]>,
    /// Exposure time; the image is divided by it.
    pub exposure_s: Option<f64>,
}

/// How the tool turns the frames into an ABTF: geometry shared by all frames.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureGeometry {
    pub camera_px: [u32; 2],
    pub channels: u32,
    pub rotation_center_px: [f64; 2],
    pub arc_azimuth_deg: f64,
    /// x, y, width, height in back-rotated pixels.
    pub roi_px: [u32; 4],
    pub mm_per_px: f64,
    pub part_id: String,
}

/// Errors from rigs and capture folders.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: cannot decode image: {message}")]
    Image { path: PathBuf, message: String },
    #[error("{0}")]
    Other(String),
}

/// A rig seen by the builder. `load` must be callable from several threads.
pub trait FrameSource: Sync {
    fn geometry(&self) -> &CaptureGeometry;
    fn frames(&self) -> &[FrameInfo];
    /// Frame `index` as a linear image of `geometry().camera_px` and
    /// `geometry().channels` (decoded per the transfer function).
    fn load(&self, index: usize) -> Result<ImageF32, RigError>;
    /// A one-word description for the ABTF metadata ("sim", "folder:DIR").
    fn describe(&self) -> String;
    /// What the rig declares about its sensor (capture.toml's sensor keys,
    /// the virtual rig's profile); recorded in the ABTF for inspection.
    fn sensor(&self) -> Option<DeclaredSensor> {
        None
    }
}

/// Sensor facts a rig may declare; every one optional. Inspection fits the
/// noise from the golden parts and uses these only where the data cannot
/// tell (a one-part golden model).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DeclaredSensor {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bit_depth: Option<u32>,
    /// In the files' code values (see capture.toml).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub black_level: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub white_level: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub full_well_e: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub read_noise_e: Option<f64>,
}
