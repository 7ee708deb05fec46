//! The golden model: per pixel, per channel and per lighting situation, the
//! mean and the spread of good parts, which inspection compares samples with.
//!
//! Why it is built this way:
//!
//! - **Registered first.** No two parts lie on the turntable in the same
//!   place, and a per-pixel statistic of misaligned parts measures the
//!   placement, not the parts. Every part is registered to the first
//!   (the reference, which defines the golden frame) on its
//!   [`registration_image`], and every plane is warped into the golden frame
//!   before it is accumulated. A golden pixel whose source falls outside a
//!   part is not accumulated for that part, so the count is per pixel.
//! - **Exact over thousands of parts.** Welford accumulation in f64, the
//!   mean and M2 persisted, and a Chan merge when parts are added later, so
//!   [`extend_golden`] continues exactly as if all parts had been given at
//!   once (up to the f32 rounding of the stored planes).
//! - **Lighting azimuth left as measured.** A part turned by ψ was lit
//!   from azimuths shifted by ψ; the spread over the parts' rotations is
//!   what lets `compare` tolerate the azimuth effects the φ grid cannot
//!   resolve, so interpolating each part to the reference's azimuths is an
//!   option ([`GoldenOptions::azimuth`]), off by default.
//! - **A floor from physics.** The spread is never below the sensor's noise
//!   ([`NoiseModel`]), so a model of a single good part already works.
//! - **Streaming.** One situation per worker at a time, read from the parts'
//!   memory mappings; nothing ever holds all planes of all parts.
//! - **Atomic.** A model folder is either the old one or the complete new
//!   one, never a mixture (`docs/golden-format.md`).

pub mod audit;
mod builder;
pub mod calibration;
mod model;
mod noise;
pub mod noise_fit;
mod welford;

pub use audit::{AUDIT_FILE, AuditAction, AuditNote, AuditRow};
pub use builder::{registration_image, registration_image_of};
pub use calibration::ThresholdCalibration;
pub use model::{
    COHERENT_FILE, COUNT_FILE, FORMAT, FORMAT_VERSION, GoldenInfo, GoldenModel, GoldenPart,
    GoldenSettings, INFO_FILE, M2_FILE, MEAN_FILE, MEAN_LO_FILE, PartTransform, REFERENCE_FILE,
    SPREAD_FILE, ScoreFactors,
};
pub use noise::NoiseModel;
pub use noise_fit::NoiseFit;
pub use welford::{RunningStats, sample_variance};

use crate::abtf::AbtfError;
use crate::inspect::planes::{AzimuthCompensation, RegistrationImage};
use crate::inspect::{RegisterError, RegisterOptions, Rigid};
use crate::profile::{InspectionSettings, Profile, Resample};
use crate::resample::ResampleError;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// How to build or extend a golden model.
#[derive(Debug, Clone)]
pub struct GoldenOptions {
    /// The floor under the spread (stored in the model; an extension keeps
    /// the model's own).
    pub noise: NoiseModel,
    /// How planes are warped into the golden frame (an extension uses the
    /// model's own method).
    pub resample: Resample,
    /// Registration of each part to the reference part.
    pub register: RegisterOptions,
    /// Whether the lighting azimuth of a part turned relative to the
    /// reference is compensated by interpolating its planes over φ
    /// (`inspect::planes`). Off by default: the uncompensated spread over
    /// the parts' rotations is what tolerates the azimuth effects the φ
    /// grid cannot resolve, and a compensated (tighter) model made
    /// `compare` worse on the virtual rig for brushed steel and woven
    /// textile (`docs/golden-format.md`).
    pub azimuth: AzimuthCompensation,
    /// The image parts are registered on; an extension uses the model's
    /// own. Default: [`RegistrationImage::NormalizedMidTheta`] (see there
    /// why; session 3 before it: `NormalizedMean`).
    pub registration_image: RegistrationImage,
    /// [`build_golden`]: replace a golden model already at the output path
    /// (atomically) instead of refusing. Never replaces anything that is not
    /// a golden model.
    pub replace: bool,
    /// Set it to stop the work early; the call then fails with
    /// [`GoldenError::Cancelled`] and leaves the target untouched.
    pub cancel: Option<Arc<AtomicBool>>,
    /// The inspection settings the model carries and calibrates its
    /// thresholds for (score rank, limits, false-reject rate); `None`: the
    /// shipped defaults. An extension keeps the model's own.
    pub inspection: Option<InspectionSettings>,
    /// What `golden.json` → `settings` records (the resolved profile and
    /// where it came from); an extension keeps the model's own.
    pub settings: Option<GoldenSettings>,
    /// Score every part against the model of the others and set the
    /// thresholds from the false-reject rate (models of two or more parts).
    pub calibrate: bool,
    /// Divide each part's plane by its gain against the reference before it
    /// is accumulated (LED drift between scans is then not part variation).
    /// Off by default: a model so built is no longer exactly the sum of its
    /// parts (an extension normalizes to the model's mean, a new build to the
    /// reference part), and it is not yet measured on the benchmarks.
    pub normalize_gain: bool,
    /// What the audit log records of this call (`audit.csv`: verdicts at
    /// the time, reason, who; [`audit`]).
    pub audit: AuditNote,
}

impl GoldenOptions {
    /// Options for parts scanned with `profile`: its sensor as the noise
    /// floor, bilinear warping, registration bounds from the profile's
    /// placement tolerance ([`RegisterOptions::for_profile`]).
    pub fn from_profile(profile: &Profile) -> Self {
        Self {
            register: RegisterOptions::for_profile(profile),
            inspection: Some(profile.inspection.clone()),
            settings: Some(GoldenSettings {
                profile_toml: profile.to_toml_string(),
                source: profile.source.as_ref().map_or_else(
                    || format!("profile {}", profile.name),
                    |p| format!("profile file {}", p.display()),
                ),
            }),
            ..Self::new(NoiseModel::from_profile(profile))
        }
    }

    /// Options with `noise` as the floor, bilinear warping, default
    /// registration.
    pub fn new(noise: NoiseModel) -> Self {
        Self {
            noise,
            resample: Resample::Bilinear,
            register: RegisterOptions::default(),
            azimuth: AzimuthCompensation::Off,
            registration_image: RegistrationImage::NormalizedMidTheta,
            replace: false,
            cancel: None,
            inspection: None,
            settings: None,
            calibrate: true,
            normalize_gain: false,
            audit: AuditNote::default(),
        }
    }
}

/// Progress of a build or extension, for a UI. Sent from worker threads.
#[derive(Debug, Clone, PartialEq)]
pub enum GoldenProgress {
    /// Registration images computed (one streamed pass per part).
    RegistrationImages { done: usize, total: usize },
    /// Part `index` (of this call) was registered.
    Registered {
        index: usize,
        path: PathBuf,
        golden_from_sample: PartTransform,
        residual: f64,
    },
    /// Situations accumulated and written.
    Planes { done: usize, total: usize },
    /// Everything is written; the model is being moved into place.
    Committing,
}

/// What a build or extension did.
#[derive(Debug, Clone, PartialEq)]
pub struct GoldenReport {
    /// The model folder.
    pub path: PathBuf,
    /// Parts in the model now.
    pub part_count: usize,
    /// The parts this call added, as recorded in `golden.json`.
    pub added: Vec<GoldenPart>,
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub situations: usize,
    /// Wall time of the whole call.
    pub seconds: f64,
    /// Wall time up to the end of registration (opening, registration
    /// images, registration).
    pub register_seconds: f64,
    /// Wall time of the streamed accumulation and writing of the planes.
    pub accumulate_seconds: f64,
}

/// Why a golden model could not be built, extended or opened; names the
/// file at fault.
#[derive(Debug, thiserror::Error)]
pub enum GoldenError {
    #[error("no parts given: a golden model needs at least one good part")]
    NoParts,
    #[error("{0}")]
    Abtf(#[from] AbtfError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {what} (compared with {reference})")]
    Incompatible {
        path: PathBuf,
        reference: PathBuf,
        what: String,
    },
    #[error("{path}: {source} (registered to {reference})")]
    Register {
        path: PathBuf,
        reference: PathBuf,
        source: RegisterError,
    },
    #[error("{path}: warping into the golden frame failed: {source}")]
    Warp {
        path: PathBuf,
        source: ResampleError,
    },
    #[error("{path}: already exists (extend it, or build with replace)")]
    Exists { path: PathBuf },
    #[error("{path}: refusing to replace, it is not a golden model ({why})")]
    NotReplaceable { path: PathBuf, why: String },
    #[error("{path}: no golden model here")]
    NotFound { path: PathBuf },
    #[error(
        "{path}: missing; an interrupted update left the previous model at {previous} (rename it back to {path})"
    )]
    Interrupted { path: PathBuf, previous: PathBuf },
    #[error("{path}: invalid golden model: {message}")]
    InvalidModel { path: PathBuf, message: String },
    #[error("{path}: unsupported golden model version {version} (this build reads version 1)")]
    UnsupportedVersion { path: PathBuf, version: u32 },
    #[error("invalid golden options: {0}")]
    Options(String),
    #[error("cancelled; nothing was written")]
    Cancelled,
}

pub(crate) fn io_err(path: &Path, source: std::io::Error) -> GoldenError {
    GoldenError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl From<Rigid> for PartTransform {
    fn from(r: Rigid) -> Self {
        Self {
            dx_px: r.dx_px,
            dy_px: r.dy_px,
            rotation_deg: r.rotation_deg,
        }
    }
}

impl From<PartTransform> for Rigid {
    fn from(t: PartTransform) -> Self {
        Rigid::new(t.dx_px, t.dy_px, t.rotation_deg)
    }
}

/// Build a golden model at `out` (a folder, which must not exist unless
/// `opts.replace`) from good parts. The first part is the reference: it
/// defines the golden frame and every other part is registered to it. All
/// parts must agree in size, channels, situation table, pixel pitch and
/// profile. Nothing appears at `out` unless the whole model was written.
pub fn build_golden(
    parts: &[PathBuf],
    out: &Path,
    opts: &GoldenOptions,
) -> Result<GoldenReport, GoldenError> {
    build_golden_with_progress(parts, out, opts, &|_| {})
}

/// [`build_golden`] reporting progress to `progress` (called from worker
/// threads; keep it cheap, e.g. a channel send).
pub fn build_golden_with_progress(
    parts: &[PathBuf],
    out: &Path,
    opts: &GoldenOptions,
    progress: &(dyn Fn(&GoldenProgress) + Sync),
) -> Result<GoldenReport, GoldenError> {
    builder::run(out, None, parts, opts, opts.replace, progress)
}

/// Add good parts to the golden model at `golden`: they are registered to
/// the model's reference image and merged into its statistics, giving the
/// model that all parts at once would have given. The model is replaced
/// atomically; on any failure the old model stays as it was.
pub fn extend_golden(
    golden: &Path,
    parts: &[PathBuf],
    opts: &GoldenOptions,
) -> Result<GoldenReport, GoldenError> {
    extend_golden_with_progress(golden, parts, opts, &|_| {})
}

/// [`extend_golden`] reporting progress to `progress`.
pub fn extend_golden_with_progress(
    golden: &Path,
    parts: &[PathBuf],
    opts: &GoldenOptions,
    progress: &(dyn Fn(&GoldenProgress) + Sync),
) -> Result<GoldenReport, GoldenError> {
    let model = GoldenModel::open(golden)?;
    builder::run(golden, Some(&model), parts, opts, true, progress)
}
