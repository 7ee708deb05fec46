//! Rig, acquisition and inspection profiles (`profiles/*.toml`).
//!
//! Parse, then validate: the raw TOML becomes a [`Profile`] whose fields are
//! known to be consistent (ordered angles in range, ROI inside the image at
//! every turntable angle). Errors name the key and the value at fault.
//!
//! Two layers, on purpose. The raw layer (`Raw*`, private) mirrors the file
//! one to one with `deny_unknown_fields`, so a misspelt key is caught by the
//! TOML parser with its line and column instead of being silently ignored.
//! Its numbers are kept wide (`i64`) and its names as strings so that every
//! range and name check happens in the validation layer, which reports one
//! [`ProfileError::Invalid`] naming the dotted key (`rig.led_theta_deg[3]`)
//! and the value. Nothing downstream re-checks a `Profile`.
//!
//! The ROI check is the one that matters most downstream: the builder
//! back-rotates every frame by its rotary angle, and an ROI corner that
//! leaves the camera image at some angle would fill part of the ABTF with
//! extrapolated pixels. Validation rotates the corners with the DESIGN.md
//! turntable convention and rejects such an ROI up front.

use crate::abtf::SampleType;
use crate::lighting::{RigLayout, SituationTable};
use crate::rig::CaptureGeometry;
use serde::de::{self, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

/// Materials the virtual rig can simulate (`sim.material`).
pub const MATERIALS: &[&str] = &[
    "brushed-steel",
    "coated-plastic",
    "woven-textile",
    "embossed-leather",
    "turned-metal",
];

/// Names of the profiles shipped in `profiles/` and embedded in the binary.
pub const BUILTIN_NAMES: &[&str] = &["default", "quick", "line-512"];

const BUILTIN_TEXT: &[(&str, &str)] = &[
    ("default", include_str!("../profiles/default.toml")),
    ("quick", include_str!("../profiles/quick.toml")),
    ("line-512", include_str!("../profiles/line-512.toml")),
];

/// Largest camera side accepted.
pub const MAX_CAMERA_PX: u32 = 16384;
/// Most entries one angle axis may have (LED ring or turntable steps).
pub const MAX_AXIS_COUNT: usize = 3600;
/// Consecutive angles must differ by more than this; it matches the
/// tolerance with which `lighting` recognizes grid lines, so a validated rig
/// always forms a θ × φ grid.
const MIN_ANGLE_STEP_DEG: f64 = 1e-6;
/// Slack for ROI corners landing on the image border after rotation
/// (cos 90° is 6e-17, not 0).
const ROI_TOL_PX: f64 = 1e-6;

/// Defaults of the optional keys (also documented in `profiles/default.toml`).
mod defaults {
    pub const KIND: &str = "sim";
    pub const ARC_AZIMUTH_DEG: f64 = 0.0;
    pub const SAMPLE_TYPE: &str = "f16";
    pub const CHANNELS: i64 = 1;
    pub const EXPOSURE_S: f64 = 0.01;
    pub const BIT_DEPTH: i64 = 12;
    pub const FULL_WELL_E: f64 = 15000.0;
    pub const READ_NOISE_E: f64 = 5.0;
    pub const RESAMPLE: &str = "bilinear";
    pub const MATERIAL: &str = "brushed-steel";
    pub const PLACEMENT_SHIFT_PX: f64 = 8.0;
    pub const PLACEMENT_ROTATION_DEG: f64 = 3.0;
    pub const LED_DRIFT: f64 = 0.03;
    pub const NOISE: bool = true;
    pub const IRRADIANCE: f64 = 0.5;
    pub const PART_VARIATION: f64 = 1.0;
    pub const THRESHOLD_HIGH: f64 = 6.0;
    pub const FALSE_REJECT_RATE: f64 = 0.01;
    pub const THRESHOLD_LOW: f64 = 3.0;
    pub const MIN_DEFECT_AREA_MM2: f64 = 0.02;
    pub const MAX_DEFECT_COUNT: i64 = 0;
    pub const MAX_DEFECT_AREA_MM2: f64 = 0.0;
    pub const SCORE_RANK: i64 = 2;
    pub const SATURATION_LEVEL: f64 = 0.98;
    pub const DARK_SIGMA: f64 = 3.0;
    pub const CLOSING_RADIUS_PX: i64 = 1;
    pub const MAX_INVALID_FRACTION: f64 = 0.001;
    /// Half of the part's pixels must be scored in at least one situation.
    pub const MIN_SCORED_FRACTION: f64 = 0.5;
}

/// Largest accepted `inspection.score_rank`.
pub const MAX_SCORE_RANK: u32 = 8;
/// Largest accepted `inspection.closing_radius_px`.
pub const MAX_CLOSING_RADIUS_PX: u32 = 8;

/// How the back-rotation resamples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Resample {
    Nearest,
    Bilinear,
    /// Catmull-Rom bicubic (the higher-order option).
    Bicubic,
}

impl Resample {
    pub fn name(self) -> &'static str {
        match self {
            Resample::Nearest => "nearest",
            Resample::Bilinear => "bilinear",
            Resample::Bicubic => "bicubic",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        match s {
            "nearest" => Some(Resample::Nearest),
            "bilinear" => Some(Resample::Bilinear),
            "bicubic" => Some(Resample::Bicubic),
            _ => None,
        }
    }
}

/// Which rig produces images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RigKind {
    Sim,
    Folder,
    Command,
}

impl RigKind {
    pub fn name(self) -> &'static str {
        match self {
            RigKind::Sim => "sim",
            RigKind::Folder => "folder",
            RigKind::Command => "command",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        match s {
            "sim" => Some(RigKind::Sim),
            "folder" => Some(RigKind::Folder),
            "command" => Some(RigKind::Command),
            _ => None,
        }
    }
}

fn parse_sample_type(s: &str) -> Option<SampleType> {
    [
        SampleType::U8,
        SampleType::U16,
        SampleType::F16,
        SampleType::F32,
    ]
    .into_iter()
    .find(|t| t.name() == s)
}

/// A region of interest in back-rotated image pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Roi {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl Roi {
    /// `[x, y, width, height]`, the `roi_px` layout.
    pub fn to_array(self) -> [u32; 4] {
        [self.x, self.y, self.width, self.height]
    }

    pub fn from_array(a: [u32; 4]) -> Self {
        Self {
            x: a[0],
            y: a[1],
            width: a[2],
            height: a[3],
        }
    }

    /// The four corner pixel centres (x, y), clockwise from top left.
    /// Meaningful for a non-empty ROI.
    pub fn corners(self) -> [[f64; 2]; 4] {
        let x0 = f64::from(self.x);
        let y0 = f64::from(self.y);
        let x1 = x0 + f64::from(self.width) - 1.0;
        let y1 = y0 + f64::from(self.height) - 1.0;
        [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }
}

/// The first ROI corner that leaves the camera image when the turntable is at
/// one of `rotary_deg`: `(rotary angle, corner in the back-rotated frame,
/// where it lands in the camera image)`; `None` when the ROI stays inside
/// [0, w − 1] × [0, h − 1] at every angle.
///
/// Back-rotated pixel q is sampled from the camera image at rotary R at
/// p = c + M(R)(q − c), M(R) = [[cos R, sin R], [−sin R, cos R]] (DESIGN.md
/// turntable convention). The image is convex, so checking the corners
/// suffices. An empty ROI is reported at its origin.
pub fn roi_leaves_image(
    roi: Roi,
    camera_px: [u32; 2],
    center_px: [f64; 2],
    rotary_deg: &[f64],
) -> Option<(f64, [f64; 2], [f64; 2])> {
    let xmax = f64::from(camera_px[0]) - 1.0;
    let ymax = f64::from(camera_px[1]) - 1.0;
    let inside = |p: [f64; 2]| {
        (-ROI_TOL_PX..=xmax + ROI_TOL_PX).contains(&p[0])
            && (-ROI_TOL_PX..=ymax + ROI_TOL_PX).contains(&p[1])
    };
    let origin = [f64::from(roi.x), f64::from(roi.y)];
    if roi.width == 0 || roi.height == 0 {
        return Some((rotary_deg.first().copied().unwrap_or(0.0), origin, origin));
    }
    let [cx, cy] = center_px;
    for &r in rotary_deg {
        let (s, c) = r.to_radians().sin_cos();
        for q in roi.corners() {
            let (dx, dy) = (q[0] - cx, q[1] - cy);
            let p = [cx + c * dx + s * dy, cy - s * dx + c * dy];
            if !inside(p) {
                return Some((r, q, p));
            }
        }
    }
    None
}

/// The largest square ROI centred on the rotation centre that stays inside
/// the camera image at every rotary angle (the default of `roi_px`, also in
/// capture folders). `None` when not even one pixel fits (a rotation centre
/// on or beyond the image border).
pub fn default_roi(camera_px: [u32; 2], center_px: [f64; 2], rotary_deg: &[f64]) -> Option<Roi> {
    let [w, h] = camera_px;
    let [cx, cy] = center_px;
    if !(cx.is_finite() && cy.is_finite()) || w == 0 || h == 0 {
        return None;
    }
    let square = |side: u32| -> Option<Roi> {
        let half = (f64::from(side) - 1.0) / 2.0;
        let x = (cx - half).round();
        let y = (cy - half).round();
        if x < 0.0
            || y < 0.0
            || x + f64::from(side) > f64::from(w)
            || y + f64::from(side) > f64::from(h)
        {
            return None;
        }
        let roi = Roi {
            x: x as u32,
            y: y as u32,
            width: side,
            height: side,
        };
        roi_leaves_image(roi, camera_px, center_px, rotary_deg)
            .is_none()
            .then_some(roi)
    };
    // A square of half-side a turned by R spans a(|cos R| + |sin R|) about c
    // on each axis; that bounds the side up to the ±0.5 px rounding of the
    // origin, so a short scan down from just above the bound finds the best.
    let spread = rotary_deg
        .iter()
        .map(|r| {
            let (s, c) = r.to_radians().sin_cos();
            s.abs() + c.abs()
        })
        .fold(1.0, f64::max);
    let room = cx
        .min(f64::from(w) - 1.0 - cx)
        .min(cy)
        .min(f64::from(h) - 1.0 - cy);
    if room < 0.0 {
        return None;
    }
    let estimate = (2.0 * room / spread + 1.0).floor() as u32;
    let start = estimate.saturating_add(2).min(w.min(h));
    (1..=start).rev().find_map(square)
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
    /// `[rig.command]`: how to drive a hardware rig (`scan --rig command`).
    pub command: Option<crate::rig::command::CommandSettings>,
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
    /// Material name, one of [`MATERIALS`].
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
    /// How much the micro-texture differs from part to part (brushing,
    /// orange peel, thread irregularity, albedo), as a multiplier of the
    /// virtual rig's realistic variation; 0 makes all parts of one product
    /// identical down to the pixel (`rig::sim` material docs).
    pub part_variation: f64,
}

/// Inspection settings (`[inspection]`); their use is documented in
/// `docs/inspection.md`.
#[derive(Debug, Clone, PartialEq)]
pub struct InspectionSettings {
    /// Hysteresis thresholds on the deviation score (robust z-score units).
    pub threshold_high: f64,
    pub threshold_low: f64,
    pub min_defect_area_mm2: f64,
    /// Verdict rules.
    pub max_defect_count: u32,
    pub max_defect_area_mm2: f64,
    /// The anomaly score of a pixel is its `score_rank`-th largest |z| over
    /// the lighting situations (1 = the maximum; 2, the default, ignores a
    /// single-situation outlier). 1..=[`MAX_SCORE_RANK`].
    pub score_rank: u32,
    /// A reading (ABTF value × `acquisition.exposure_s`) at or above this
    /// fraction of full scale is treated as saturated. (0, 1].
    pub saturation_level: f64,
    /// A golden mean below this many sensor-noise σ (read noise and
    /// quantization at zero signal) is too dark to score. ≥ 0.
    pub dark_sigma: f64,
    /// Radius (pixels, square structuring element) of the morphological
    /// closing applied to the defect mask; 0 disables it.
    /// 0..=[`MAX_CLOSING_RADIUS_PX`].
    pub closing_radius_px: u32,
    /// Verdict rule: fail when more than this fraction of the sample's
    /// values are NaN or infinite (they are never scored). [0, 1].
    pub max_invalid_fraction: f64,
    /// Evidence for a verdict: at least this fraction of the part's pixels
    /// (the golden frame) must be scored in at least one lighting situation,
    /// else the verdict is `invalid` (exit 2, never pass). [0, 1]; 0 turns
    /// the check off.
    pub min_scored_fraction: f64,
    /// Verdict rules per defect class (`[inspection.max_count_per_class]`);
    /// a class without a limit is bounded only by `max_defect_count`.
    pub max_count_per_class: ClassLimits,
    /// Which lighting situations a comparison scores (`inspection.situations`):
    /// all of them (default), an automatic subset of N chosen from the golden
    /// spread, or a list of plane indices.
    pub situations: SituationSelection,
    /// Coarse-to-fine (`inspection.coarse_to_fine`): score an automatic
    /// quarter of the selected situations everywhere, then the rest only in
    /// tiles where the first pass saw something.
    pub coarse_to_fine: bool,
    /// Per-part false-reject rate the golden model's calibrated thresholds
    /// aim at (`inspection.false_reject_rate`, (0, 0.5]).
    pub false_reject_rate: f64,
    /// Whether `threshold_high` / `threshold_low` were written in the
    /// profile: explicit thresholds win over calibrated ones.
    pub explicit_thresholds: bool,
    /// The coherent and smoothed scores (`inspection.coherent`, default
    /// false: opt-in): evidence over all situations against how the golden
    /// parts differ (`inspect::coherent`) joins the per-situation score,
    /// with calibrated thresholds only.
    pub coherent: bool,
}

/// Which lighting situations a comparison scores.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum SituationSelection {
    /// Every situation.
    #[default]
    All,
    /// The N most discriminative situations by the golden spread, spread
    /// over every θ ring (`"auto:N"`).
    Auto(usize),
    /// These plane indices (in the golden's plane order).
    List(Vec<usize>),
}

impl SituationSelection {
    /// `all`, `auto:N` or a comma-separated list of plane indices.
    pub fn parse(text: &str) -> Result<Self, String> {
        let t = text.trim();
        if t == "all" {
            return Ok(Self::All);
        }
        if let Some(n) = t.strip_prefix("auto:") {
            return match n.trim().parse::<usize>() {
                Ok(n) if n > 0 => Ok(Self::Auto(n)),
                _ => Err(format!("{text:?}: auto:N needs a count N ≥ 1")),
            };
        }
        let list: Result<Vec<usize>, _> = t.split(',').map(|x| x.trim().parse::<usize>()).collect();
        match list {
            Ok(l) if !l.is_empty() => Ok(Self::List(l)),
            _ => Err(format!(
                "{text:?}: expected \"all\", \"auto:N\" or a list of plane indices"
            )),
        }
    }

    /// The form [`Self::parse`] reads.
    pub fn to_spec(&self) -> String {
        match self {
            Self::All => "all".into(),
            Self::Auto(n) => format!("auto:{n}"),
            Self::List(l) => l
                .iter()
                .map(|i| i.to_string())
                .collect::<Vec<_>>()
                .join(","),
        }
    }
}

/// Optional per-class defect count limits (`[inspection.max_count_per_class]`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClassLimits {
    pub scratch: Option<u32>,
    pub dent: Option<u32>,
    pub stain: Option<u32>,
    pub coating: Option<u32>,
    pub unknown: Option<u32>,
}

impl ClassLimits {
    /// The class names, in report order.
    pub const NAMES: [&'static str; 5] = ["scratch", "dent", "stain", "coating", "unknown"];

    /// The limit of class `name` (one of [`Self::NAMES`]).
    pub fn get(&self, name: &str) -> Option<u32> {
        match name {
            "scratch" => self.scratch,
            "dent" => self.dent,
            "stain" => self.stain,
            "coating" => self.coating,
            "unknown" => self.unknown,
            _ => None,
        }
    }

    /// Whether no class has a limit.
    pub fn is_empty(&self) -> bool {
        Self::NAMES.iter().all(|n| self.get(n).is_none())
    }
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
    /// [`Profile::resolve`] found neither a file nor a shipped profile.
    #[error(
        "{arg}: no such profile file, and not a shipped profile name (default, quick, line-512)"
    )]
    NotFound { arg: String },
}

impl ProfileError {
    /// The dotted key at fault, for `Invalid`.
    pub fn key(&self) -> Option<&str> {
        match self {
            ProfileError::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

// ---------------------------------------------------------------------------
// Raw layer: the file as written.

/// An angle axis: an explicit list, or `{ first, step, count }`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
enum AngleSpec {
    List(Vec<f64>),
    Range(AngleRange),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AngleRange {
    first: f64,
    step: f64,
    count: i64,
}

impl<'de> Deserialize<'de> for AngleSpec {
    // Hand-written rather than `untagged` so errors inside either form (an
    // unknown key in the table, a string in the array) keep their message
    // and position instead of "did not match any variant".
    fn deserialize<D: de::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct SpecVisitor;
        impl<'de> Visitor<'de> for SpecVisitor {
            type Value = AngleSpec;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an array of angles or a table { first, step, count }")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<AngleSpec, A::Error> {
                Vec::<f64>::deserialize(de::value::SeqAccessDeserializer::new(seq))
                    .map(AngleSpec::List)
            }
            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<AngleSpec, A::Error> {
                AngleRange::deserialize(de::value::MapAccessDeserializer::new(map))
                    .map(AngleSpec::Range)
            }
        }
        d.deserialize_any(SpecVisitor)
    }
}

impl AngleSpec {
    /// The compact form when `v` is exactly `first + step·i` (so that
    /// expanding it again gives the same bits), else the list.
    fn compact(v: &[f64]) -> Self {
        if v.len() >= 2 {
            let first = v[0];
            let step = v[1] - v[0];
            if v.iter()
                .enumerate()
                .all(|(i, &x)| x == first + step * i as f64)
            {
                return AngleSpec::Range(AngleRange {
                    first,
                    step,
                    count: v.len() as i64,
                });
            }
        }
        AngleSpec::List(v.to_vec())
    }
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    #[serde(default)]
    profile: RawMeta,
    rig: RawRig,
    #[serde(default)]
    acquisition: RawAcquisition,
    #[serde(default)]
    sim: RawSim,
    #[serde(default)]
    inspection: RawInspection,
}

#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMeta {
    #[serde(skip_serializing_if = "Option::is_none")]
    name: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    description: Option<String>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRig {
    #[serde(skip_serializing_if = "Option::is_none")]
    kind: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    arc_azimuth_deg: Option<f64>,
    arc_radius_mm: f64,
    // Vectors, not arrays: serde's fixed-size arrays silently drop extra
    // elements, so the length is checked in validation.
    camera_px: Vec<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    rotation_center_px: Option<Vec<f64>>,
    mm_per_px: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    roi_px: Option<Vec<i64>>,
    // Tables last: TOML writes plain values before sub-tables.
    led_theta_deg: AngleSpec,
    rotary_deg: AngleSpec,
    #[serde(skip_serializing_if = "Option::is_none")]
    command: Option<RawCommand>,
}

/// `[rig.command]` as written (validated by
/// `rig::command::CommandSettings::from_raw`).
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCommand {
    #[serde(skip_serializing_if = "Option::is_none")]
    timeout_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    retries: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    retry_delay_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    image_format: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    transfer: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    setup: Option<Vec<String>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    select_led: Option<Vec<String>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    rotate: Option<Vec<String>>,
    capture: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    teardown: Option<Vec<String>>,
}

#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAcquisition {
    #[serde(skip_serializing_if = "Option::is_none")]
    sample_type: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    channels: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    exposure_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    bit_depth: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    full_well_e: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    read_noise_e: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    resample: Option<String>,
}

#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSim {
    #[serde(skip_serializing_if = "Option::is_none")]
    material: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    placement_shift_px: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    placement_rotation_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    led_drift: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    noise: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    irradiance: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    part_variation: Option<f64>,
}

#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawInspection {
    #[serde(skip_serializing_if = "Option::is_none")]
    threshold_high: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    threshold_low: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    min_defect_area_mm2: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    max_defect_count: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    max_defect_area_mm2: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    score_rank: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    saturation_level: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    dark_sigma: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    closing_radius_px: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    max_invalid_fraction: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    min_scored_fraction: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    situations: Option<RawSituations>,
    #[serde(skip_serializing_if = "Option::is_none")]
    coarse_to_fine: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    false_reject_rate: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    coherent: Option<bool>,
    // A table: last, TOML writes plain values before sub-tables.
    #[serde(skip_serializing_if = "Option::is_none")]
    max_count_per_class: Option<RawClassLimits>,
}

/// `inspection.situations`: `"all"`, `"auto:N"` or an array of plane indices.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(untagged)]
enum RawSituations {
    Spec(String),
    List(Vec<i64>),
}

#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawClassLimits {
    #[serde(skip_serializing_if = "Option::is_none")]
    scratch: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    dent: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    stain: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    coating: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    unknown: Option<i64>,
}

// ---------------------------------------------------------------------------
// Validation layer.

/// Builds the errors of one file.
struct Check<'a> {
    path: &'a Path,
}

impl Check<'_> {
    fn invalid(
        &self,
        key: impl Into<String>,
        value: impl fmt::Display,
        why: impl Into<String>,
    ) -> ProfileError {
        ProfileError::Invalid {
            path: self.path.to_path_buf(),
            key: key.into(),
            value: value.to_string(),
            why: why.into(),
        }
    }

    /// A fixed-length array, else an error showing the expected `layout`.
    fn fixed<T: Copy + fmt::Debug, const N: usize>(
        &self,
        key: &str,
        v: &[T],
        layout: &str,
    ) -> Result<[T; N], ProfileError> {
        <[T; N]>::try_from(v)
            .map_err(|_| self.invalid(key, format!("{v:?}"), format!("must be {layout}")))
    }

    /// A finite number satisfying `ok`, else an error saying `why`.
    fn number(
        &self,
        key: &str,
        v: f64,
        ok: impl Fn(f64) -> bool,
        why: &str,
    ) -> Result<f64, ProfileError> {
        if v.is_finite() && ok(v) {
            Ok(v)
        } else {
            Err(self.invalid(key, v, why))
        }
    }

    fn positive(&self, key: &str, v: f64) -> Result<f64, ProfileError> {
        self.number(key, v, |x| x > 0.0, "must be a finite number > 0")
    }

    fn non_negative(&self, key: &str, v: f64) -> Result<f64, ProfileError> {
        self.number(key, v, |x| x >= 0.0, "must be a finite number ≥ 0")
    }

    /// Expands an angle axis and checks it: at least one entry, each finite,
    /// in range (`lo_open` says whether `lo` itself is excluded; `hi` always
    /// is), strictly increasing.
    fn angles(
        &self,
        key: &str,
        spec: &AngleSpec,
        lo: f64,
        lo_open: bool,
        hi: f64,
    ) -> Result<Vec<f64>, ProfileError> {
        let values = match spec {
            AngleSpec::List(v) => {
                if v.is_empty() {
                    return Err(self.invalid(key, "[]", "needs at least one angle"));
                }
                if v.len() > MAX_AXIS_COUNT {
                    return Err(self.invalid(
                        key,
                        format!("{} angles", v.len()),
                        format!("at most {MAX_AXIS_COUNT} angles"),
                    ));
                }
                v.clone()
            }
            AngleSpec::Range(r) => {
                if r.count < 1 || r.count > MAX_AXIS_COUNT as i64 {
                    return Err(self.invalid(
                        format!("{key}.count"),
                        r.count,
                        format!("must be in 1..={MAX_AXIS_COUNT}"),
                    ));
                }
                self.number(
                    &format!("{key}.first"),
                    r.first,
                    |_| true,
                    "must be a finite number",
                )?;
                self.positive(&format!("{key}.step"), r.step)?;
                (0..r.count).map(|i| r.first + r.step * i as f64).collect()
            }
        };
        let range = if lo_open {
            format!("({lo}, {hi})")
        } else {
            format!("[{lo}, {hi})")
        };
        for (i, &a) in values.iter().enumerate() {
            let k = || format!("{key}[{i}]");
            let above_lo = if lo_open { a > lo } else { a >= lo };
            if !a.is_finite() || !above_lo || a >= hi {
                return Err(self.invalid(k(), a, format!("must be in {range} degrees")));
            }
            if i > 0 && a - values[i - 1] <= MIN_ANGLE_STEP_DEG {
                return Err(self.invalid(
                    k(),
                    a,
                    format!(
                        "angles must be strictly increasing (previous is {})",
                        values[i - 1]
                    ),
                ));
            }
        }
        Ok(values)
    }

    fn rig(&self, raw: &RawRig) -> Result<RigProfile, ProfileError> {
        let kind_s = raw.kind.as_deref().unwrap_or(defaults::KIND);
        let kind = RigKind::parse(kind_s).ok_or_else(|| {
            self.invalid(
                "rig.kind",
                format!("{kind_s:?}"),
                "must be one of sim, folder, command",
            )
        })?;
        let led_theta_deg =
            self.angles("rig.led_theta_deg", &raw.led_theta_deg, 0.0, true, 90.0)?;
        let rotary_deg = self.angles("rig.rotary_deg", &raw.rotary_deg, 0.0, false, 360.0)?;
        let arc_azimuth_deg = self.number(
            "rig.arc_azimuth_deg",
            raw.arc_azimuth_deg.unwrap_or(defaults::ARC_AZIMUTH_DEG),
            |_| true,
            "must be a finite number",
        )?;
        let arc_radius_mm = self.positive("rig.arc_radius_mm", raw.arc_radius_mm)?;

        let [w, h] = self.fixed::<i64, 2>("rig.camera_px", &raw.camera_px, "[width, height]")?;
        let side_ok = |s: i64| (1..=i64::from(MAX_CAMERA_PX)).contains(&s);
        if !side_ok(w) || !side_ok(h) {
            return Err(self.invalid(
                "rig.camera_px",
                format!("[{w}, {h}]"),
                format!("width and height must be in 1..={MAX_CAMERA_PX}"),
            ));
        }
        // In range of u32 by the check above.
        let camera_px = [w as u32, h as u32];
        let (wf, hf) = (w as f64, h as f64);

        let rotation_center_px = match &raw.rotation_center_px {
            Some(v) => self.fixed::<f64, 2>("rig.rotation_center_px", v, "[x, y]")?,
            None => [(wf - 1.0) / 2.0, (hf - 1.0) / 2.0],
        };
        let [cx, cy] = rotation_center_px;
        if !(cx.is_finite()
            && cy.is_finite()
            && (0.0..=wf - 1.0).contains(&cx)
            && (0.0..=hf - 1.0).contains(&cy))
        {
            return Err(self.invalid(
                "rig.rotation_center_px",
                format!("[{cx}, {cy}]"),
                format!("must lie inside the image, [0, {}] x [0, {}]", w - 1, h - 1),
            ));
        }
        let mm_per_px = self.positive("rig.mm_per_px", raw.mm_per_px)?;

        let roi = match &raw.roi_px {
            Some(v) => {
                let [x, y, rw, rh] =
                    self.fixed::<i64, 4>("rig.roi_px", v, "[x, y, width, height]")?;
                let shown = format!("[{x}, {y}, {rw}, {rh}]");
                if x < 0 || y < 0 || rw < 1 || rh < 1 {
                    return Err(self.invalid(
                        "rig.roi_px",
                        shown,
                        "x and y must be ≥ 0, width and height ≥ 1",
                    ));
                }
                if x + rw > w || y + rh > h {
                    return Err(self.invalid(
                        "rig.roi_px",
                        shown,
                        format!("must lie inside the {w}x{h} image"),
                    ));
                }
                // All four fit in u32 by the checks above.
                let roi = Roi::from_array([x as u32, y as u32, rw as u32, rh as u32]);
                if let Some((r, q, p)) =
                    roi_leaves_image(roi, camera_px, rotation_center_px, &rotary_deg)
                {
                    return Err(self.invalid(
                        "rig.roi_px",
                        shown,
                        format!(
                            "corner ({}, {}) leaves the {w}x{h} image at rotary {r}° (lands at ({:.2}, {:.2})); \
                             shrink the ROI or leave it out for the largest one that fits",
                            q[0], q[1], p[0], p[1]
                        ),
                    ));
                }
                roi
            }
            None => default_roi(camera_px, rotation_center_px, &rotary_deg).ok_or_else(|| {
                self.invalid(
                    "rig.rotation_center_px",
                    format!("[{cx}, {cy}]"),
                    "no ROI centred here stays inside the image at every rotary angle",
                )
            })?,
        };

        let command = match &raw.command {
            Some(c) => Some(self.command(c, led_theta_deg.len(), rotary_deg.len())?),
            None if kind == RigKind::Command => {
                return Err(self.invalid(
                    "rig.command",
                    "(missing)",
                    "rig.kind = \"command\" needs a [rig.command] section",
                ));
            }
            None => None,
        };

        Ok(RigProfile {
            kind,
            led_theta_deg,
            rotary_deg,
            arc_azimuth_deg,
            arc_radius_mm,
            rotation_center_px,
            camera_px,
            mm_per_px,
            roi,
            command,
        })
    }

    /// `[rig.command]`; errors name `rig.command.<key>`.
    fn command(
        &self,
        raw: &RawCommand,
        led_count: usize,
        rotary_count: usize,
    ) -> Result<crate::rig::command::CommandSettings, ProfileError> {
        let r = crate::rig::command::RawCommandSettings {
            setup: raw.setup.clone(),
            select_led: raw.select_led.clone(),
            rotate: raw.rotate.clone(),
            capture: raw.capture.clone(),
            teardown: raw.teardown.clone(),
            timeout_s: raw.timeout_s,
            retries: raw.retries,
            retry_delay_s: raw.retry_delay_s,
            image_format: raw.image_format.clone(),
            transfer: raw.transfer.clone(),
        };
        crate::rig::command::CommandSettings::from_raw(&r, led_count, rotary_count)
            .map_err(|e| self.invalid(format!("rig.command.{}", e.key), e.value, e.why))
    }

    fn acquisition(&self, raw: &RawAcquisition) -> Result<Acquisition, ProfileError> {
        let st = raw.sample_type.as_deref().unwrap_or(defaults::SAMPLE_TYPE);
        let sample_type = parse_sample_type(st).ok_or_else(|| {
            self.invalid(
                "acquisition.sample_type",
                format!("{st:?}"),
                "must be one of u8, u16, f16, f32",
            )
        })?;
        let channels = raw.channels.unwrap_or(defaults::CHANNELS);
        if channels != 1 && channels != 3 {
            return Err(self.invalid(
                "acquisition.channels",
                channels,
                "must be 1 (mono) or 3 (RGB)",
            ));
        }
        let exposure_s = self.positive(
            "acquisition.exposure_s",
            raw.exposure_s.unwrap_or(defaults::EXPOSURE_S),
        )?;
        let bit_depth = raw.bit_depth.unwrap_or(defaults::BIT_DEPTH);
        if !(8..=16).contains(&bit_depth) {
            return Err(self.invalid("acquisition.bit_depth", bit_depth, "must be in 8..=16"));
        }
        let full_well_e = self.positive(
            "acquisition.full_well_e",
            raw.full_well_e.unwrap_or(defaults::FULL_WELL_E),
        )?;
        let read_noise_e = self.non_negative(
            "acquisition.read_noise_e",
            raw.read_noise_e.unwrap_or(defaults::READ_NOISE_E),
        )?;
        let rs = raw.resample.as_deref().unwrap_or(defaults::RESAMPLE);
        let resample = Resample::parse(rs).ok_or_else(|| {
            self.invalid(
                "acquisition.resample",
                format!("{rs:?}"),
                "must be one of nearest, bilinear, bicubic",
            )
        })?;
        Ok(Acquisition {
            sample_type,
            channels: channels as u32,
            exposure_s,
            bit_depth: bit_depth as u32,
            full_well_e,
            read_noise_e,
            resample,
        })
    }

    fn sim(&self, raw: &RawSim) -> Result<SimSettings, ProfileError> {
        let material = raw.material.as_deref().unwrap_or(defaults::MATERIAL);
        if !MATERIALS.contains(&material) {
            return Err(self.invalid(
                "sim.material",
                format!("{material:?}"),
                format!("must be one of {}", MATERIALS.join(", ")),
            ));
        }
        Ok(SimSettings {
            material: material.to_string(),
            placement_shift_px: self.non_negative(
                "sim.placement_shift_px",
                raw.placement_shift_px
                    .unwrap_or(defaults::PLACEMENT_SHIFT_PX),
            )?,
            placement_rotation_deg: self.number(
                "sim.placement_rotation_deg",
                raw.placement_rotation_deg
                    .unwrap_or(defaults::PLACEMENT_ROTATION_DEG),
                |x| (0.0..=180.0).contains(&x),
                "must be in [0, 180] degrees",
            )?,
            led_drift: self.number(
                "sim.led_drift",
                raw.led_drift.unwrap_or(defaults::LED_DRIFT),
                |x| (0.0..1.0).contains(&x),
                "must be a relative standard deviation in [0, 1)",
            )?,
            noise: raw.noise.unwrap_or(defaults::NOISE),
            irradiance: self.positive(
                "sim.irradiance",
                raw.irradiance.unwrap_or(defaults::IRRADIANCE),
            )?,
            part_variation: self.number(
                "sim.part_variation",
                raw.part_variation.unwrap_or(defaults::PART_VARIATION),
                |x| (0.0..=4.0).contains(&x),
                "must be a multiplier in [0, 4] (1 = realistic, 0 = identical parts)",
            )?,
        })
    }

    fn inspection(&self, raw: &RawInspection) -> Result<InspectionSettings, ProfileError> {
        let threshold_high = self.positive(
            "inspection.threshold_high",
            raw.threshold_high.unwrap_or(defaults::THRESHOLD_HIGH),
        )?;
        let threshold_low = self.non_negative(
            "inspection.threshold_low",
            raw.threshold_low.unwrap_or(defaults::THRESHOLD_LOW),
        )?;
        if threshold_low > threshold_high {
            return Err(self.invalid(
                "inspection.threshold_low",
                threshold_low,
                format!("must not exceed inspection.threshold_high ({threshold_high})"),
            ));
        }
        let max_defect_count = raw.max_defect_count.unwrap_or(defaults::MAX_DEFECT_COUNT);
        let max_defect_count = u32::try_from(max_defect_count).map_err(|_| {
            self.invalid(
                "inspection.max_defect_count",
                max_defect_count,
                "must be a count ≥ 0",
            )
        })?;
        let score_rank = raw.score_rank.unwrap_or(defaults::SCORE_RANK);
        let score_rank = u32::try_from(score_rank)
            .ok()
            .filter(|r| (1..=MAX_SCORE_RANK).contains(r))
            .ok_or_else(|| {
                self.invalid(
                    "inspection.score_rank",
                    score_rank,
                    format!("must be an integer in 1..={MAX_SCORE_RANK}"),
                )
            })?;
        let closing = raw.closing_radius_px.unwrap_or(defaults::CLOSING_RADIUS_PX);
        let closing_radius_px = u32::try_from(closing)
            .ok()
            .filter(|r| *r <= MAX_CLOSING_RADIUS_PX)
            .ok_or_else(|| {
                self.invalid(
                    "inspection.closing_radius_px",
                    closing,
                    format!("must be an integer in 0..={MAX_CLOSING_RADIUS_PX}"),
                )
            })?;
        let limits = raw.max_count_per_class.as_ref();
        let class_limit = |name: &str, v: Option<i64>| -> Result<Option<u32>, ProfileError> {
            v.map(|v| {
                u32::try_from(v).map_err(|_| {
                    self.invalid(
                        format!("inspection.max_count_per_class.{name}"),
                        v,
                        "must be a count ≥ 0",
                    )
                })
            })
            .transpose()
        };
        let max_count_per_class = ClassLimits {
            scratch: class_limit("scratch", limits.and_then(|l| l.scratch))?,
            dent: class_limit("dent", limits.and_then(|l| l.dent))?,
            stain: class_limit("stain", limits.and_then(|l| l.stain))?,
            coating: class_limit("coating", limits.and_then(|l| l.coating))?,
            unknown: class_limit("unknown", limits.and_then(|l| l.unknown))?,
        };
        let situations = match &raw.situations {
            None => SituationSelection::All,
            Some(RawSituations::Spec(t)) => SituationSelection::parse(t)
                .ok()
                .filter(|s| !matches!(s, SituationSelection::List(_)))
                .ok_or_else(|| {
                    self.invalid(
                        "inspection.situations",
                        format!("{t:?}"),
                        "must be \"all\", \"auto:N\" (N ≥ 1) or an array of plane indices",
                    )
                })?,
            Some(RawSituations::List(l)) => {
                let list: Option<Vec<usize>> = l.iter().map(|&i| usize::try_from(i).ok()).collect();
                match list {
                    Some(list) if !list.is_empty() => SituationSelection::List(list),
                    _ => {
                        return Err(self.invalid(
                            "inspection.situations",
                            format!("{l:?}"),
                            "must be a non-empty array of plane indices ≥ 0",
                        ));
                    }
                }
            }
        };
        let false_reject_rate = raw.false_reject_rate.unwrap_or(defaults::FALSE_REJECT_RATE);
        if !(false_reject_rate > 0.0 && false_reject_rate <= 0.5) {
            return Err(self.invalid(
                "inspection.false_reject_rate",
                false_reject_rate,
                "must be a per-part rate in (0, 0.5]",
            ));
        }
        Ok(InspectionSettings {
            situations,
            coarse_to_fine: raw.coarse_to_fine.unwrap_or(false),
            false_reject_rate,
            explicit_thresholds: raw.threshold_high.is_some() || raw.threshold_low.is_some(),
            coherent: raw.coherent.unwrap_or(true),
            threshold_high,
            threshold_low,
            min_defect_area_mm2: self.non_negative(
                "inspection.min_defect_area_mm2",
                raw.min_defect_area_mm2
                    .unwrap_or(defaults::MIN_DEFECT_AREA_MM2),
            )?,
            max_defect_count,
            max_defect_area_mm2: self.non_negative(
                "inspection.max_defect_area_mm2",
                raw.max_defect_area_mm2
                    .unwrap_or(defaults::MAX_DEFECT_AREA_MM2),
            )?,
            score_rank,
            saturation_level: self.number(
                "inspection.saturation_level",
                raw.saturation_level.unwrap_or(defaults::SATURATION_LEVEL),
                |x| x > 0.0 && x <= 1.0,
                "must be a fraction of full scale in (0, 1]",
            )?,
            dark_sigma: self.non_negative(
                "inspection.dark_sigma",
                raw.dark_sigma.unwrap_or(defaults::DARK_SIGMA),
            )?,
            closing_radius_px,
            max_invalid_fraction: self.number(
                "inspection.max_invalid_fraction",
                raw.max_invalid_fraction
                    .unwrap_or(defaults::MAX_INVALID_FRACTION),
                |x| (0.0..=1.0).contains(&x),
                "must be a fraction in [0, 1]",
            )?,
            min_scored_fraction: self.number(
                "inspection.min_scored_fraction",
                raw.min_scored_fraction
                    .unwrap_or(defaults::MIN_SCORED_FRACTION),
                |x| (0.0..=1.0).contains(&x),
                "must be a fraction in [0, 1]",
            )?,
            max_count_per_class,
        })
    }
}

/// One-line message for a TOML error: position, the section it is in, and
/// toml's own description.
fn parse_message(text: &str, err: &toml::de::Error) -> String {
    let Some(span) = err.span() else {
        return err.message().to_string();
    };
    let start = span.start.min(text.len());
    let before = text.get(..start).unwrap_or("");
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let column = before[line_start..].chars().count() + 1;
    // The nearest `[section]` header strictly above the error line.
    let section = before[..line_start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .and_then(|l| l.split(']').next())
        .map(|l| l.trim_start_matches('[').trim().to_string());
    match section {
        Some(s) if !s.is_empty() => {
            format!("line {line}, column {column}: in [{s}]: {}", err.message())
        }
        _ => format!("line {line}, column {column}: {}", err.message()),
    }
}

impl Profile {
    /// Load and validate a profile file.
    pub fn load(path: &Path) -> Result<Self, ProfileError> {
        let text = std::fs::read_to_string(path).map_err(|source| ProfileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut profile = Self::from_toml_str(&text, path)?;
        profile.source = Some(path.to_path_buf());
        Ok(profile)
    }

    /// Parse and validate TOML text; `path` is used only in messages (and as
    /// the name when `profile.name` is missing). `source` is left `None`.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ProfileError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| ProfileError::Parse {
            path: path.to_path_buf(),
            message: parse_message(text, &e),
        })?;
        let check = Check { path };
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let name = raw
            .profile
            .name
            .as_deref()
            .unwrap_or(stem)
            .trim()
            .to_string();
        if name.is_empty() {
            return Err(check.invalid("profile.name", "\"\"", "must not be empty"));
        }
        Ok(Profile {
            name,
            description: raw.profile.description.clone().unwrap_or_default(),
            source: None,
            rig: check.rig(&raw.rig)?,
            acquisition: check.acquisition(&raw.acquisition)?,
            sim: check.sim(&raw.sim)?,
            inspection: check.inspection(&raw.inspection)?,
        })
    }

    /// The profile a part built from a capture folder without `--profile`
    /// is inspected with: the shipped defaults for everything but the rig,
    /// which describes the ABTF (`width` × `height` pixels of `mm_per_px`,
    /// `channels`; its LED and turntable lists are placeholders, the
    /// situations are the ABTF's own), and the sensor keys the capture
    /// declared (`bit_depth`, `full_well_e`, `read_noise_e`), which only a
    /// one-part golden model falls back on.
    pub fn for_capture(
        width: u32,
        height: u32,
        channels: u32,
        mm_per_px: f64,
        sensor: Option<&crate::rig::DeclaredSensor>,
    ) -> Result<Profile, ProfileError> {
        let mut acq = String::new();
        if let Some(s) = sensor {
            if let Some(b) = s.bit_depth {
                acq += &format!("bit_depth = {}\n", b.clamp(8, 16));
            }
            if let Some(f) = s.full_well_e {
                acq += &format!("full_well_e = {f:?}\n");
            }
            if let Some(r) = s.read_noise_e {
                acq += &format!("read_noise_e = {r:?}\n");
            }
        }
        let text = format!(
            "[profile]\nname = \"capture\"\ndescription = \"inspection defaults; geometry, situations and sensor from the capture\"\n\n[rig]\nkind = \"folder\"\narc_radius_mm = 200.0\ncamera_px = [{width}, {height}]\nmm_per_px = {mm_per_px:?}\nroi_px = [0, 0, {width}, {height}]\nled_theta_deg = [45.0]\nrotary_deg = [0.0]\n\n[acquisition]\nchannels = {}\n{acq}",
            if channels >= 3 { 3 } else { 1 }
        );
        Self::from_toml_str(&text, Path::new("<capture defaults>"))
    }

    /// A shipped profile (`default`, `quick`, `line-512`), embedded in the
    /// binary so the tool works from any directory.
    pub fn builtin(name: &str) -> Option<Profile> {
        let (n, text) = BUILTIN_TEXT.iter().find(|(n, _)| *n == name)?;
        Self::from_toml_str(text, Path::new(&format!("<builtin>/{n}.toml"))).ok()
    }

    /// What `--profile ARG` names: an existing file is loaded; otherwise a
    /// bare name (`quick` or `quick.toml`) is looked up as
    /// `./profiles/NAME.toml`, then among the shipped profiles.
    pub fn resolve(arg: &str) -> Result<Profile, ProfileError> {
        let path = Path::new(arg);
        if path.is_file() {
            return Self::load(path);
        }
        let name = arg.strip_suffix(".toml").unwrap_or(arg);
        let bare = !name.is_empty() && !name.contains(['/', '\\']) && name != "." && name != "..";
        if bare {
            let local = Path::new("profiles").join(format!("{name}.toml"));
            if local.is_file() {
                return Self::load(&local);
            }
            if let Some(p) = Self::builtin(name) {
                return Ok(p);
            }
        }
        Err(ProfileError::NotFound {
            arg: arg.to_string(),
        })
    }

    /// The profile as TOML that [`Profile::from_toml_str`] reads back to an
    /// equal profile (every key explicit, the ROI and rotation centre
    /// resolved); for ABTF metadata and reports.
    pub fn to_toml_string(&self) -> String {
        let r = &self.rig;
        let a = &self.acquisition;
        let s = &self.sim;
        let i = &self.inspection;
        let raw = RawFile {
            profile: RawMeta {
                name: Some(self.name.clone()),
                description: Some(self.description.clone()),
            },
            rig: RawRig {
                kind: Some(r.kind.name().to_string()),
                arc_azimuth_deg: Some(r.arc_azimuth_deg),
                arc_radius_mm: r.arc_radius_mm,
                camera_px: r.camera_px.map(i64::from).to_vec(),
                rotation_center_px: Some(r.rotation_center_px.to_vec()),
                mm_per_px: r.mm_per_px,
                roi_px: Some(r.roi.to_array().map(i64::from).to_vec()),
                led_theta_deg: AngleSpec::compact(&r.led_theta_deg),
                rotary_deg: AngleSpec::compact(&r.rotary_deg),
                command: r.command.as_ref().map(|c| {
                    let c = c.to_raw();
                    RawCommand {
                        timeout_s: c.timeout_s,
                        retries: c.retries,
                        retry_delay_s: c.retry_delay_s,
                        image_format: c.image_format,
                        transfer: c.transfer,
                        setup: c.setup,
                        select_led: c.select_led,
                        rotate: c.rotate,
                        capture: c.capture,
                        teardown: c.teardown,
                    }
                }),
            },
            acquisition: RawAcquisition {
                sample_type: Some(a.sample_type.name().to_string()),
                channels: Some(i64::from(a.channels)),
                exposure_s: Some(a.exposure_s),
                bit_depth: Some(i64::from(a.bit_depth)),
                full_well_e: Some(a.full_well_e),
                read_noise_e: Some(a.read_noise_e),
                resample: Some(a.resample.name().to_string()),
            },
            sim: RawSim {
                material: Some(s.material.clone()),
                placement_shift_px: Some(s.placement_shift_px),
                placement_rotation_deg: Some(s.placement_rotation_deg),
                led_drift: Some(s.led_drift),
                noise: Some(s.noise),
                irradiance: Some(s.irradiance),
                part_variation: Some(s.part_variation),
            },
            inspection: RawInspection {
                // Only thresholds that were written: a default threshold
                // must stay one that calibration may replace.
                threshold_high: i.explicit_thresholds.then_some(i.threshold_high),
                threshold_low: i.explicit_thresholds.then_some(i.threshold_low),
                false_reject_rate: Some(i.false_reject_rate),
                min_defect_area_mm2: Some(i.min_defect_area_mm2),
                max_defect_count: Some(i64::from(i.max_defect_count)),
                max_defect_area_mm2: Some(i.max_defect_area_mm2),
                score_rank: Some(i64::from(i.score_rank)),
                saturation_level: Some(i.saturation_level),
                dark_sigma: Some(i.dark_sigma),
                closing_radius_px: Some(i64::from(i.closing_radius_px)),
                max_invalid_fraction: Some(i.max_invalid_fraction),
                min_scored_fraction: Some(i.min_scored_fraction),
                situations: match &i.situations {
                    SituationSelection::All => None,
                    SituationSelection::Auto(_) => {
                        Some(RawSituations::Spec(i.situations.to_spec()))
                    }
                    SituationSelection::List(l) => {
                        Some(RawSituations::List(l.iter().map(|&x| x as i64).collect()))
                    }
                },
                coarse_to_fine: i.coarse_to_fine.then_some(true),
                coherent: (!i.coherent).then_some(false),
                max_count_per_class: (!i.max_count_per_class.is_empty()).then(|| {
                    let l = &i.max_count_per_class;
                    RawClassLimits {
                        scratch: l.scratch.map(i64::from),
                        dent: l.dent.map(i64::from),
                        stain: l.stain.map(i64::from),
                        coating: l.coating.map(i64::from),
                        unknown: l.unknown.map(i64::from),
                    }
                }),
            },
        };
        // Every value is finite and every key a plain identifier, so the
        // serializer has nothing it can reject.
        toml::to_string(&raw).unwrap_or_else(|e| format!("# profile not serializable: {e}\n"))
    }

    pub fn led_count(&self) -> usize {
        self.rig.led_theta_deg.len()
    }

    pub fn rotary_count(&self) -> usize {
        self.rig.rotary_deg.len()
    }

    /// Number of lighting situations: LEDs × turntable steps.
    pub fn situation_count(&self) -> usize {
        self.led_count() * self.rotary_count()
    }

    /// The situation table of a scan with this rig (φ-major grid) and where
    /// each (LED, rotary) frame goes in it.
    pub fn situation_table(&self) -> (SituationTable, RigLayout) {
        SituationTable::from_rig(
            &self.rig.led_theta_deg,
            &self.rig.rotary_deg,
            self.rig.arc_azimuth_deg,
        )
    }

    /// The builder's geometry for a part scanned with this profile.
    pub fn capture_geometry(&self, part_id: &str) -> CaptureGeometry {
        CaptureGeometry {
            camera_px: self.rig.camera_px,
            channels: self.acquisition.channels,
            rotation_center_px: self.rig.rotation_center_px,
            arc_azimuth_deg: self.rig.arc_azimuth_deg,
            roi_px: self.rig.roi.to_array(),
            mm_per_px: self.rig.mm_per_px,
            part_id: part_id.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PATH: &str = "test.toml";

    /// A small valid profile; `edit` replaces one line (matched by its start)
    /// or appends to a section.
    const BASE: &str = r#"
[profile]
name = "t"

[rig]
led_theta_deg = [10.0, 30.0, 50.0]
rotary_deg = { first = 0.0, step = 90.0, count = 4 }
arc_radius_mm = 200.0
camera_px = [64, 64]
mm_per_px = 0.1
roi_px = [16, 16, 32, 32]

[acquisition]
channels = 1
sample_type = "f16"

[sim]
material = "turned-metal"

[inspection]
threshold_low = 3.0
"#;

    fn with_line(prefix: &str, replacement: &str) -> String {
        let mut found = false;
        let out: Vec<String> = BASE
            .lines()
            .map(|l| {
                if l.starts_with(prefix) {
                    found = true;
                    replacement.to_string()
                } else {
                    l.to_string()
                }
            })
            .collect();
        assert!(found, "test setup: no line starts with {prefix:?}");
        out.join("\n")
    }

    fn parse(text: &str) -> Result<Profile, ProfileError> {
        Profile::from_toml_str(text, Path::new(PATH))
    }

    /// Asserts `text` fails validation on `key`; returns the message.
    fn invalid_key(text: &str, key: &str) -> String {
        match parse(text) {
            Err(e @ ProfileError::Invalid { .. }) => {
                assert_eq!(e.key(), Some(key), "wrong key in: {e}");
                let msg = e.to_string();
                assert!(
                    msg.starts_with(PATH),
                    "message does not name the file: {msg}"
                );
                msg
            }
            Err(e) => panic!("expected invalid `{key}`, got: {e}"),
            Ok(_) => panic!("expected invalid `{key}`, but it parsed:\n{text}"),
        }
    }

    #[test]
    fn shipped_profiles_parse_with_the_right_counts() {
        for (name, leds, rot, cam, roi, st, mat) in [
            (
                "default",
                20,
                24,
                384,
                [64, 64, 256, 256],
                SampleType::F16,
                "brushed-steel",
            ),
            (
                "quick",
                10,
                8,
                192,
                [32, 32, 128, 128],
                SampleType::F16,
                "coated-plastic",
            ),
            (
                "line-512",
                20,
                36,
                768,
                [128, 128, 512, 512],
                SampleType::U16,
                "brushed-steel",
            ),
        ] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("profiles/{name}.toml"));
            let p = Profile::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(p.name, name);
            assert_eq!(p.source.as_deref(), Some(path.as_path()));
            assert_eq!((p.led_count(), p.rotary_count()), (leds, rot), "{name}");
            assert_eq!(p.situation_count(), leds * rot, "{name}");
            assert_eq!(p.rig.camera_px, [cam, cam], "{name}");
            assert_eq!(p.rig.roi.to_array(), roi, "{name}");
            assert_eq!(p.acquisition.sample_type, st, "{name}");
            assert_eq!(p.acquisition.channels, 1, "{name}");
            assert_eq!(p.sim.material, mat, "{name}");
            assert_eq!(p.inspection.threshold_high, 6.0, "{name}");
            let (table, _) = p.situation_table();
            assert_eq!(table.len(), leds * rot, "{name}");
            assert!(
                table.grid().is_some(),
                "{name}: situations do not form a grid"
            );

            let b = Profile::builtin(name).unwrap_or_else(|| panic!("builtin {name} missing"));
            assert_eq!(
                b,
                Profile { source: None, ..p },
                "{name}: builtin differs from file"
            );
        }
        let d = Profile::builtin("default").expect("default");
        assert_eq!(d.rig.led_theta_deg[19], 2.25 + 4.5 * 19.0);
        assert_eq!(d.rig.rotary_deg[23], 345.0);
        assert!(Profile::builtin("nope").is_none());
    }

    #[test]
    fn inspection_keys_of_compare() {
        let p = parse(BASE).expect("valid");
        let i = &p.inspection;
        assert_eq!(
            (i.score_rank, i.saturation_level, i.dark_sigma),
            (2, 0.98, 3.0)
        );
        assert_eq!((i.closing_radius_px, i.max_invalid_fraction), (1, 0.001));
        assert_eq!(i.min_scored_fraction, 0.5);
        assert!(i.max_count_per_class.is_empty());
        let text = format!(
            "{BASE}score_rank = 1\nsaturation_level = 0.9\ndark_sigma = 0\nclosing_radius_px = 0\n\
             max_invalid_fraction = 0.5\nmin_scored_fraction = 0.9\n[inspection.max_count_per_class]\nscratch = 0\nstain = 3\n"
        );
        let p = parse(&text).expect("valid");
        let i = &p.inspection;
        assert_eq!((i.score_rank, i.closing_radius_px), (1, 0));
        assert_eq!(
            (i.saturation_level, i.dark_sigma, i.max_invalid_fraction),
            (0.9, 0.0, 0.5)
        );
        assert_eq!(i.min_scored_fraction, 0.9);
        assert_eq!(i.max_count_per_class.get("scratch"), Some(0));
        assert_eq!(i.max_count_per_class.get("stain"), Some(3));
        assert_eq!(i.max_count_per_class.get("dent"), None);
        assert_eq!(parse(&p.to_toml_string()).expect("round trip"), p);
        for (line, key) in [
            ("score_rank = 0", "inspection.score_rank"),
            ("score_rank = 9", "inspection.score_rank"),
            ("saturation_level = 1.5", "inspection.saturation_level"),
            ("dark_sigma = -1", "inspection.dark_sigma"),
            ("closing_radius_px = 20", "inspection.closing_radius_px"),
            (
                "max_invalid_fraction = 2",
                "inspection.max_invalid_fraction",
            ),
            (
                "min_scored_fraction = 1.5",
                "inspection.min_scored_fraction",
            ),
            (
                "min_scored_fraction = -0.1",
                "inspection.min_scored_fraction",
            ),
            (
                "[inspection.max_count_per_class]\ndent = -1",
                "inspection.max_count_per_class.dent",
            ),
        ] {
            invalid_key(&format!("{BASE}{line}\n"), key);
        }
        assert!(matches!(
            parse(&format!(
                "{BASE}[inspection.max_count_per_class]\nscratches = 1\n"
            )),
            Err(ProfileError::Parse { .. })
        ));
    }

    #[test]
    fn round_trips_through_toml() {
        for name in BUILTIN_NAMES {
            let p = Profile::builtin(name).expect("builtin");
            let text = p.to_toml_string();
            let q = parse(&text).unwrap_or_else(|e| panic!("{name}: {e}\n{text}"));
            assert_eq!(q, p, "{name}: round trip differs:\n{text}");
        }
        // Uneven angles take the list form and survive too.
        let p = parse(&with_line(
            "led_theta_deg",
            "led_theta_deg = [1.1, 7.3, 44.444444444444, 89.99]",
        ))
        .expect("valid");
        let q = parse(&p.to_toml_string()).expect("round trip");
        assert_eq!(q, p);
    }

    #[test]
    fn defaults_fill_optional_keys() {
        let text = r#"
[rig]
led_theta_deg = { first = 2.25, step = 4.5, count = 20 }
rotary_deg = { first = 0, step = 15, count = 24 }
arc_radius_mm = 200
camera_px = [384, 384]
mm_per_px = 0.05
"#;
        let p = Profile::from_toml_str(text, Path::new("dir/minimal.toml")).expect("valid");
        assert_eq!(p.name, "minimal", "name defaults to the file stem");
        assert_eq!(p.rig.kind, RigKind::Sim);
        assert_eq!(p.rig.rotation_center_px, [191.5, 191.5]);
        // Largest centred square surviving 45°: side 270 (271 would poke out).
        assert_eq!(p.rig.roi.to_array(), [57, 57, 270, 270]);
        assert!(
            roi_leaves_image(p.rig.roi, [384, 384], [191.5, 191.5], &p.rig.rotary_deg).is_none()
        );
        let bigger = Roi::from_array([56, 56, 272, 272]);
        assert!(roi_leaves_image(bigger, [384, 384], [191.5, 191.5], &p.rig.rotary_deg).is_some());
        assert_eq!(p.acquisition.sample_type, SampleType::F16);
        assert_eq!(p.acquisition.resample, Resample::Bilinear);
        assert_eq!((p.acquisition.channels, p.acquisition.bit_depth), (1, 12));
        assert_eq!(p.sim.material, "brushed-steel");
        assert!(p.sim.noise);
        assert_eq!(
            (p.inspection.threshold_high, p.inspection.threshold_low),
            (6.0, 3.0)
        );
        assert_eq!(p.inspection.max_defect_count, 0);
    }

    #[test]
    fn default_roi_without_rotation_is_the_whole_image() {
        let roi = default_roi([100, 60], [49.5, 29.5], &[0.0]).expect("fits");
        assert_eq!(roi.to_array(), [20, 0, 60, 60]);
        let roi = default_roi([100, 60], [49.5, 29.5], &[0.0, 180.0]).expect("fits");
        assert_eq!(
            roi.to_array(),
            [20, 0, 60, 60],
            "180° maps the centred square onto itself"
        );
        assert!(default_roi([10, 10], [0.3, 0.0], &[0.0, 270.0]).is_none());
    }

    #[test]
    fn unknown_key_is_a_parse_error_with_position() {
        let text = with_line("mm_per_px", "mm_per_px = 0.1\nfrobnicate = 1");
        match parse(&text) {
            Err(ProfileError::Parse { message, .. }) => {
                assert!(message.contains("frobnicate"), "{message}");
                assert!(message.contains("line 11, column 1"), "{message}");
                assert!(message.contains("[rig]"), "{message}");
            }
            other => panic!("expected a parse error, got {other:?}"),
        }
        let text = with_line(
            "rotary_deg",
            "rotary_deg = { first = 0.0, stp = 90.0, count = 4 }",
        );
        match parse(&text) {
            Err(ProfileError::Parse { message, .. }) => {
                assert!(message.contains("stp"), "{message}")
            }
            other => panic!("expected a parse error, got {other:?}"),
        }
        match parse(&format!("{BASE}\n[extra]\nx = 1\n")) {
            Err(ProfileError::Parse { message, .. }) => {
                assert!(message.contains("extra"), "{message}")
            }
            other => panic!("expected a parse error, got {other:?}"),
        }
    }

    #[test]
    fn bad_values_name_their_key() {
        let led = |v: &str| with_line("led_theta_deg", &format!("led_theta_deg = {v}"));
        let rot = |v: &str| with_line("rotary_deg", &format!("rotary_deg = {v}"));
        let msg = invalid_key(&led("[10.0, 5.0, 20.0]"), "rig.led_theta_deg[1]");
        assert!(msg.contains("(5)") && msg.contains("increasing"), "{msg}");
        let msg = invalid_key(&led("[10.0, 95.0]"), "rig.led_theta_deg[1]");
        assert!(msg.contains("(95)"), "{msg}");
        invalid_key(&led("[0.0, 10.0]"), "rig.led_theta_deg[0]");
        invalid_key(&led("[]"), "rig.led_theta_deg");
        invalid_key(
            &led("{ first = 2.25, step = 4.5, count = 0 }"),
            "rig.led_theta_deg.count",
        );
        invalid_key(
            &led("{ first = 2.25, step = 0.0, count = 3 }"),
            "rig.led_theta_deg.step",
        );
        invalid_key(
            &led("{ first = 2.25, step = 4.5, count = 30 }"),
            "rig.led_theta_deg[20]",
        );
        let msg = invalid_key(&rot("[0.0, 90.0, 360.0]"), "rig.rotary_deg[2]");
        assert!(msg.contains("(360)"), "{msg}");
        invalid_key(&rot("[-10.0, 90.0]"), "rig.rotary_deg[0]");
        invalid_key(
            &rot("{ first = 0.0, step = -90.0, count = 4 }"),
            "rig.rotary_deg.step",
        );

        let msg = invalid_key(
            &with_line("roi_px", "roi_px = [40, 40, 32, 32]"),
            "rig.roi_px",
        );
        assert!(
            msg.contains("[40, 40, 32, 32]") && msg.contains("inside the 64x64"),
            "{msg}"
        );
        invalid_key(&with_line("roi_px", "roi_px = [0, 0, 0, 10]"), "rig.roi_px");
        // Fits unrotated, but not turned by 45° (a centred square maps onto
        // itself at multiples of 90°).
        let rotated =
            with_line("roi_px", "roi_px = [4, 4, 56, 56]").replace("step = 90.0", "step = 45.0");
        let msg = invalid_key(&rotated, "rig.roi_px");
        assert!(msg.contains("rotary 45°"), "{msg}");
        // Turning about an off-centre rotation centre pushes it out at 90°.
        let off_centre = with_line(
            "roi_px",
            "roi_px = [10, 10, 50, 50]\nrotation_center_px = [20.0, 20.0]",
        );
        let msg = invalid_key(&off_centre, "rig.roi_px");
        assert!(msg.contains("rotary 90°"), "{msg}");

        invalid_key(
            &with_line("camera_px", "camera_px = [0, 64]"),
            "rig.camera_px",
        );
        invalid_key(
            &with_line("camera_px", "camera_px = [20000, 64]"),
            "rig.camera_px",
        );
        invalid_key(&with_line("mm_per_px", "mm_per_px = 0.0"), "rig.mm_per_px");
        invalid_key(&with_line("mm_per_px", "mm_per_px = nan"), "rig.mm_per_px");
        invalid_key(
            &with_line("arc_radius_mm", "arc_radius_mm = -1.0"),
            "rig.arc_radius_mm",
        );
        invalid_key(
            &with_line(
                "mm_per_px",
                "mm_per_px = 0.1\nrotation_center_px = [70.0, 10.0]",
            ),
            "rig.rotation_center_px",
        );
        invalid_key(
            &with_line("mm_per_px", "mm_per_px = 0.1\nkind = \"usb\""),
            "rig.kind",
        );

        let msg = invalid_key(
            &with_line("channels", "channels = 2"),
            "acquisition.channels",
        );
        assert!(msg.contains("(2)"), "{msg}");
        let msg = invalid_key(
            &with_line("sample_type", "sample_type = \"u12\""),
            "acquisition.sample_type",
        );
        assert!(msg.contains("\"u12\""), "{msg}");
        invalid_key(
            &with_line("channels", "channels = 1\nbit_depth = 20"),
            "acquisition.bit_depth",
        );
        invalid_key(
            &with_line("channels", "channels = 1\nexposure_s = 0"),
            "acquisition.exposure_s",
        );
        invalid_key(
            &with_line("channels", "channels = 1\nread_noise_e = -1"),
            "acquisition.read_noise_e",
        );
        invalid_key(
            &with_line("channels", "channels = 1\nresample = \"lanczos\""),
            "acquisition.resample",
        );

        let msg = invalid_key(
            &with_line("material", "material = \"granite\""),
            "sim.material",
        );
        assert!(
            msg.contains("\"granite\"") && msg.contains("brushed-steel"),
            "{msg}"
        );
        invalid_key(
            &with_line("material", "material = \"turned-metal\"\nled_drift = -0.1"),
            "sim.led_drift",
        );
        let msg = invalid_key(
            &with_line(
                "material",
                "material = \"turned-metal\"\npart_variation = -1.0",
            ),
            "sim.part_variation",
        );
        assert!(msg.contains("[0, 4]"), "{msg}");

        let msg = invalid_key(
            &with_line("threshold_low", "threshold_low = 7.0"),
            "inspection.threshold_low",
        );
        assert!(msg.contains("threshold_high (6)"), "{msg}");
        invalid_key(
            &with_line(
                "threshold_low",
                "threshold_low = 3.0\nmax_defect_count = -1",
            ),
            "inspection.max_defect_count",
        );
        invalid_key(&with_line("name", "name = \"  \""), "profile.name");
    }

    #[test]
    fn wrong_types_are_parse_errors() {
        invalid_key(
            &with_line("camera_px", "camera_px = [64, 64, 3]"),
            "rig.camera_px",
        );
        invalid_key(&with_line("roi_px", "roi_px = [1, 2, 3]"), "rig.roi_px");
        invalid_key(
            &with_line("mm_per_px", "mm_per_px = 0.1\nrotation_center_px = [1.0]"),
            "rig.rotation_center_px",
        );
        for (prefix, line) in [
            ("camera_px", "camera_px = \"64x64\""),
            ("led_theta_deg", "led_theta_deg = \"all\""),
            ("led_theta_deg", "led_theta_deg = [10.0, \"x\"]"),
        ] {
            match parse(&with_line(prefix, line)) {
                Err(ProfileError::Parse { message, .. }) => {
                    assert!(message.contains("line "), "{line}: {message}")
                }
                other => panic!("{line}: expected a parse error, got {other:?}"),
            }
        }
        match parse("[profile]\nname = \"x\"\n") {
            Err(ProfileError::Parse { message, .. }) => {
                assert!(message.contains("rig"), "{message}")
            }
            other => panic!("expected missing [rig], got {other:?}"),
        }
    }

    #[test]
    fn resolve_finds_files_local_profiles_and_builtins() {
        // Tests run in the crate root, which has ./profiles/.
        let p = Profile::resolve("quick").expect("quick");
        assert_eq!(p.source.as_deref(), Some(Path::new("profiles/quick.toml")));
        let p = Profile::resolve("line-512.toml").expect("line-512.toml");
        assert_eq!(p.name, "line-512");

        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("mine.toml");
        std::fs::write(&file, BASE).expect("write");
        let arg = file.to_str().expect("utf-8 temp path");
        let p = Profile::resolve(arg).expect("explicit path");
        assert_eq!(
            (p.name.as_str(), p.source.as_deref()),
            ("t", Some(file.as_path()))
        );

        for arg in ["no-such-profile", "nowhere/default.toml", ""] {
            match Profile::resolve(arg) {
                Err(e @ ProfileError::NotFound { .. }) => {
                    assert!(e.to_string().starts_with(arg), "{e}")
                }
                other => panic!("{arg:?}: expected not found, got {other:?}"),
            }
        }
        match Profile::load(&dir.path().join("absent.toml")) {
            Err(ProfileError::Io { path, .. }) => assert!(path.ends_with("absent.toml")),
            other => panic!("expected an io error, got {other:?}"),
        }
    }

    #[test]
    fn capture_geometry_matches_the_rig() {
        let p = Profile::builtin("quick").expect("quick");
        let g = p.capture_geometry("A-1");
        assert_eq!(g.camera_px, [192, 192]);
        assert_eq!(g.roi_px, [32, 32, 128, 128]);
        assert_eq!(g.rotation_center_px, [95.5, 95.5]);
        assert_eq!(g.part_id, "A-1");
    }
}
