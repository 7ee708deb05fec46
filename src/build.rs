//! Build an ABTF from a [`FrameSource`]: back-rotate every frame about the
//! rotation centre, crop to the ROI, normalize by intensity and exposure and
//! write one plane per situation. Streaming and parallel over situations.
//!
//! Why it is shaped this way: a scan holds hundreds of frames of several
//! megapixels, more than should ever sit in memory at once, and every plane
//! depends on exactly one frame. So the build first works out, from the frame
//! descriptions alone, which situation each plane is ([`BuildPlan`]), then
//! rayon workers each load one frame, resample it into a reusable plane
//! buffer, hand it to the positional [`AbtfWriter`] and drop the frame. Peak
//! memory is about threads × (frame + plane). Any failure aborts the build;
//! the writer's temporary file is then removed, so no partial ABTF appears.
//!
//! Situations (DESIGN.md conventions): a rig frame at LED angle θ and
//! turntable angle R is lit, in the part's tangent frame, from
//! φ = (α − R) mod 360 with α the arc azimuth; a dome frame's camera-frame
//! direction is the tangent-frame direction (no turntable). When the θ × φ
//! set is a complete product the planes are stored φ-major, both axes
//! ascending, which is the grid layout of [`SituationTable`]; otherwise the
//! frame order is kept.
//!
//! Normalization: plane = frame / (intensity_c × exposure_s), so planes of
//! different exposures and LED strengths are comparable radiance. For integer
//! sample types the stored value is `plane / value_scale`, and `value_scale`
//! is chosen so that the largest value a frame can produce, full scale 1.0
//! divided by the smallest intensity × exposure of the capture, maps to the
//! integer maximum (255 or 65535): no in-range reading ever clips. (Float
//! frames above 1.0 would clip in integer files; store f16/f32 for those.)
//!
//! Range of f16: it stores values up to 65504 and nothing above (the writer
//! clamps). A full-scale reading of the most amplified plane is `max_gain`
//! = 1 / (intensity × exposure), above 65504 for exposures below about
//! 15 µs. Such a build is refused before any frame is read
//! ([`BuildError::SampleRange`]): a clipped highlight stored as 65504 would
//! be 27 % low (at 10 µs), and inspection cannot tell it from a real value,
//! so a bright defect on it would read as no deviation. u16 (scaled to full
//! scale) or f32 hold such captures; so does a longer exposure. With the
//! refusal, a full-scale reading never clips in any sample type, and
//! `compare`'s saturation limit (`saturation_level` × gain ≤ 65504) lies at
//! or below any clipped f16 value. What can still clip is a float frame
//! above full scale (or below 0 in integer files): those samples are
//! counted per build ([`BuildReport::clipped_samples`], and
//! [`BuildReport::warning`] for the command line), never silent.

use crate::abtf::{AbtfError, AbtfHeader, AbtfWriter, F16_MAX, Metadata, SampleType};
use crate::lighting::{Situation, SituationTable, rig_phi_deg};
use crate::resample::{BackRotation, Resample, ResampleError, back_rotate};
use crate::rig::{FrameLight, FrameSource, RigError};
use glam::DVec3;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

/// Metadata key (in `extra`) of what the build knew about the acquisition:
/// per plane the factor from a reading (fraction of full scale) to the
/// stored value, whether exposures and intensities were given, and the
/// sensor the rig declared. Inspection derives its saturation and dark
/// limits and its noise model from it (`docs/abtf-format.md`).
pub const ACQUISITION_KEY: &str = "acquisition";
/// Metadata key of the resolved profile's TOML text, when a profile was
/// used: the golden model takes its settings from it, never by name.
pub const PROFILE_TOML_KEY: &str = "profile_toml";

/// Two situations closer than this (degrees, or unit-vector components) are one.
const SAME_SITUATION_TOL: f64 = 1e-6;

/// How to build.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildOptions {
    pub sample_type: SampleType,
    pub resample: Resample,
    /// Stored in the metadata (`profile`).
    pub profile_name: String,
    /// Merged into the metadata's `extra` (after the build's own keys).
    pub extra_metadata: serde_json::Map<String, serde_json::Value>,
}

impl BuildOptions {
    /// The profile's storage and back-rotation, its name, and its resolved
    /// text in the metadata ([`PROFILE_TOML_KEY`]), so that a golden model
    /// built from the part takes its settings from the file, not by name.
    pub fn from_profile(profile: &crate::profile::Profile) -> Self {
        let mut extra_metadata = serde_json::Map::new();
        extra_metadata.insert(
            PROFILE_TOML_KEY.into(),
            serde_json::Value::String(profile.to_toml_string()),
        );
        Self {
            sample_type: profile.acquisition.sample_type,
            resample: profile.acquisition.resample,
            profile_name: profile.name.clone(),
            extra_metadata,
        }
    }
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            sample_type: SampleType::F32,
            resample: Resample::Bilinear,
            profile_name: String::new(),
            extra_metadata: serde_json::Map::new(),
        }
    }
}

/// What a build produced.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildReport {
    pub path: PathBuf,
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub situations: usize,
    /// (number of θ, number of φ) when the situations form a grid.
    pub grid: Option<(usize, usize)>,
    /// Size of the written file.
    pub bytes: u64,
    /// Wall time of the whole build.
    pub seconds: f64,
    /// Finite samples outside the range of the sample type, stored clamped
    /// (f16: |v| > 65504; u8/u16: below 0 or above full scale, i.e. float
    /// frames outside [0, 1]); see the module docs.
    pub clipped_samples: u64,
    /// Planes holding at least one clipped sample.
    pub clipped_planes: usize,
    /// Non-finite samples the writer replaced (NaN → 0, ±∞ → ±max).
    pub nonfinite_samples: u64,
}

impl BuildReport {
    /// A one-line warning when samples were clipped or replaced, else
    /// `None`.
    pub fn warning(&self) -> Option<String> {
        let mut parts = Vec::new();
        if self.clipped_samples > 0 {
            parts.push(format!(
                "{} samples in {} of {} situations lie outside the range of the sample type and were stored clipped (inspection cannot tell them from real values; store f32, or check the capture for values above full scale)",
                self.clipped_samples, self.clipped_planes, self.situations
            ));
        }
        if self.nonfinite_samples > 0 {
            parts.push(format!(
                "{} non-finite samples (NaN or infinity) were stored as 0 or the largest value",
                self.nonfinite_samples
            ));
        }
        (!parts.is_empty()).then(|| format!("{}: {}", self.path.display(), parts.join("; ")))
    }
}

/// Why a build failed; names the frame at fault where there is one.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("frame {label}: {source}")]
    Frame { label: String, source: RigError },
    #[error("frame {label}: {message}")]
    BadFrame { label: String, message: String },
    #[error(
        "frame {label}: image is {got:?} (width, height, channels), the capture geometry says {expected:?}"
    )]
    FrameShape {
        label: String,
        expected: [u32; 3],
        got: [u32; 3],
    },
    #[error(
        "frames {first} and {second} are the same lighting situation (theta {theta_deg} deg, phi {phi_deg} deg)"
    )]
    DuplicateSituation {
        first: String,
        second: String,
        theta_deg: f64,
        phi_deg: f64,
    },
    #[error("frame {label}: {source}")]
    Resample {
        label: String,
        source: ResampleError,
    },
    #[error("frame {label}: {source}")]
    Write { label: String, source: AbtfError },
    #[error("{0}")]
    Abtf(#[from] AbtfError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("invalid capture: {0}")]
    Invalid(String),
    #[error(
        "{sample_type} cannot store this capture: a full-scale reading of frame {label} is {max_value} (1 / (intensity x exposure)), above the largest {sample_type} value {limit}; store u16 or f32, or lengthen the exposure"
    )]
    SampleRange {
        label: String,
        sample_type: &'static str,
        max_value: f64,
        limit: f64,
    },
}

/// Which frame makes each plane and how: everything about a build that
/// follows from the frame descriptions, before any pixel is read.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildPlan {
    /// The situations in plane order.
    pub table: SituationTable,
    /// `frame_of_plane[plane]` is the source frame index.
    pub frame_of_plane: Vec<usize>,
    /// Per plane: the back-rotation of its frame.
    pub rotations: Vec<BackRotation>,
    /// Per plane and channel (up to 3; more channels reuse the last):
    /// 1 / (intensity × exposure).
    pub gains: Vec<[f32; 3]>,
    /// Largest gain over all planes and channels: the normalized value of a
    /// full-scale (1.0) reading in the most amplified plane.
    pub max_gain: f64,
}

impl BuildPlan {
    /// Work out the plane order, back-rotations and normalization of `source`.
    pub fn new(source: &dyn FrameSource) -> Result<Self, BuildError> {
        let geom = source.geometry();
        let frames = source.frames();
        if frames.is_empty() {
            return Err(BuildError::Invalid(format!(
                "{} delivers no frames",
                source.describe()
            )));
        }
        let [_, _, rw, rh] = geom.roi_px;
        if rw == 0 || rh == 0 {
            return Err(BuildError::Invalid(format!(
                "roi {:?} has zero size",
                geom.roi_px
            )));
        }
        if geom.channels == 0 {
            return Err(BuildError::Invalid("zero channels".into()));
        }
        if !geom.rotation_center_px.iter().all(|v| v.is_finite())
            || !geom.arc_azimuth_deg.is_finite()
        {
            return Err(BuildError::Invalid(format!(
                "rotation centre {:?} / arc azimuth {} not finite",
                geom.rotation_center_px, geom.arc_azimuth_deg
            )));
        }

        let mut situations = Vec::with_capacity(frames.len());
        let mut gains = Vec::with_capacity(frames.len());
        let mut rotary = Vec::with_capacity(frames.len());
        for f in frames {
            let bad = |message: String| BuildError::BadFrame {
                label: f.label.clone(),
                message,
            };
            let (s, r) = match f.light {
                FrameLight::Rig {
                    theta_deg,
                    rotary_deg,
                } => {
                    if !(0.0..=90.0).contains(&theta_deg) || !rotary_deg.is_finite() {
                        return Err(bad(format!(
                            "theta {theta_deg} deg outside [0, 90] or rotary {rotary_deg} deg not finite"
                        )));
                    }
                    let phi = rig_phi_deg(geom.arc_azimuth_deg, rotary_deg);
                    (Situation::from_angles(theta_deg, phi), rotary_deg)
                }
                FrameLight::Dome { dir } => {
                    let s = Situation::from_dir(DVec3::from_array(dir)).ok_or_else(|| {
                        bad(format!("light direction {dir:?} is zero or not finite"))
                    })?;
                    (s, 0.0)
                }
            };
            let intensity = f.intensity.unwrap_or([1.0; 3]);
            let exposure = f.exposure_s.unwrap_or(1.0);
            if !intensity
                .iter()
                .chain([&exposure])
                .all(|v| v.is_finite() && *v > 0.0)
            {
                return Err(bad(format!(
                    "intensity {intensity:?} and exposure {exposure} s must be > 0"
                )));
            }
            let gain = if geom.channels == 1 {
                // One channel: the mean strength of the light.
                [(3.0 / (intensity.iter().sum::<f64>() * exposure)) as f32; 3]
            } else {
                intensity.map(|i| (1.0 / (i * exposure)) as f32)
            };
            situations.push(s);
            gains.push(gain);
            rotary.push(r);
        }
        check_duplicates(frames, &situations)?;

        let order = grid_order(&situations).unwrap_or_else(|| (0..frames.len()).collect());
        let max_gain = gains
            .iter()
            .flat_map(|g| g[..geom.channels.min(3) as usize].iter())
            .fold(0.0f64, |m, &g| m.max(f64::from(g)));
        Ok(Self {
            table: SituationTable::new(order.iter().map(|&i| situations[i]).collect()),
            rotations: order
                .iter()
                .map(|&i| BackRotation {
                    center_px: geom.rotation_center_px,
                    rotary_deg: rotary[i],
                    roi_px: geom.roi_px,
                })
                .collect(),
            gains: order.iter().map(|&i| gains[i]).collect(),
            frame_of_plane: order,
            max_gain,
        })
    }

    pub fn len(&self) -> usize {
        self.frame_of_plane.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frame_of_plane.is_empty()
    }

    /// Refuse `sample_type` when it cannot hold a full-scale reading of
    /// every plane (f16 above 65504; see the module docs). The error names
    /// the most amplified frame.
    pub fn check_sample_type(
        &self,
        source: &dyn FrameSource,
        sample_type: SampleType,
    ) -> Result<(), BuildError> {
        let limit = match sample_type {
            SampleType::F16 => f64::from(F16_MAX),
            // Integer types are scaled to max_gain; f32 holds any gain.
            SampleType::U8 | SampleType::U16 | SampleType::F32 => return Ok(()),
        };
        if self.max_gain <= limit {
            return Ok(());
        }
        let plane = (0..self.len())
            .max_by(|&a, &b| {
                let g = |p: usize| self.gains[p].iter().copied().fold(0f32, f32::max);
                g(a).total_cmp(&g(b))
            })
            .unwrap_or(0);
        let label = self
            .frame_of_plane
            .get(plane)
            .and_then(|&f| source.frames().get(f))
            .map_or_else(|| format!("of plane {plane}"), |f| f.label.clone());
        Err(BuildError::SampleRange {
            label,
            sample_type: sample_type.name(),
            max_value: self.max_gain,
            limit,
        })
    }

    /// `value_scale` of the header for `sample_type` (see module docs).
    pub fn value_scale(&self, sample_type: SampleType) -> f32 {
        let full = self.max_gain.max(f64::MIN_POSITIVE);
        match sample_type {
            SampleType::U8 => (full / 255.0) as f32,
            SampleType::U16 => (full / 65535.0) as f32,
            SampleType::F16 | SampleType::F32 => 1.0,
        }
    }

    /// Load the frame of `plane`, back-rotate it with `method` and normalize
    /// it into `out` (`roi_w × roi_h × channels`). The frame is dropped on return.
    pub fn render_plane(
        &self,
        source: &dyn FrameSource,
        plane: usize,
        method: Resample,
        out: &mut [f32],
    ) -> Result<(), BuildError> {
        let (Some(&frame_index), Some(rotation), Some(&gain)) = (
            self.frame_of_plane.get(plane),
            self.rotations.get(plane),
            self.gains.get(plane),
        ) else {
            return Err(BuildError::Invalid(format!(
                "plane {plane} out of range ({} planes)",
                self.len()
            )));
        };
        let label = || source.frames()[frame_index].label.clone();
        let geom = source.geometry();
        let frame = source.load(frame_index).map_err(|e| BuildError::Frame {
            label: label(),
            source: e,
        })?;
        let expected = [geom.camera_px[0], geom.camera_px[1], geom.channels];
        let got = [frame.width, frame.height, frame.channels];
        if got != expected || frame.data.len() != frame.pixel_count() * frame.channels as usize {
            return Err(BuildError::FrameShape {
                label: label(),
                expected,
                got,
            });
        }
        back_rotate(&frame, rotation, method, out).map_err(|e| BuildError::Resample {
            label: label(),
            source: e,
        })?;
        let ch = geom.channels as usize;
        if gain.iter().all(|&g| g == 1.0) {
            return Ok(());
        }
        for px in out.chunks_exact_mut(ch) {
            for (k, v) in px.iter_mut().enumerate() {
                *v *= gain[k.min(2)];
            }
        }
        Ok(())
    }
}

/// What an ABTF's metadata says about its acquisition ([`ACQUISITION_KEY`]),
/// as read back; ABTFs written before it have none.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct AcquisitionRecord {
    /// Per plane and channel: stored value = reading × gain (a reading is a
    /// fraction of full scale), i.e. 1 / (intensity × exposure).
    pub plane_gain: Vec<Vec<f32>>,
    #[serde(default)]
    pub exposure_given: bool,
    #[serde(default)]
    pub exposures_s: Vec<f64>,
    #[serde(default)]
    pub intensity_given: bool,
    #[serde(default)]
    pub sensor: Option<crate::rig::DeclaredSensor>,
}

impl AcquisitionRecord {
    /// The record of `header`, if it has one that fits its planes and
    /// channels (a record that does not fit is ignored, as if absent).
    pub fn of(header: &AbtfHeader) -> Option<Self> {
        let v = header.metadata.extra.get(ACQUISITION_KEY)?;
        let r: Self = serde_json::from_value(v.clone()).ok()?;
        let ch = (header.channels as usize).clamp(1, 3);
        let fits = r.plane_gain.len() == header.situations.len()
            && r.plane_gain
                .iter()
                .all(|g| g.len() == ch && g.iter().all(|&x| x.is_finite() && x > 0.0));
        fits.then_some(r)
    }

    /// The gain of `plane` for channel `k` (channels beyond the record's
    /// use its last).
    pub fn gain(&self, plane: usize, k: usize) -> f32 {
        let g = &self.plane_gain[plane];
        g[k.min(g.len() - 1)]
    }
}

/// The `acquisition` metadata record of a build (see [`ACQUISITION_KEY`]).
fn acquisition_record(source: &dyn FrameSource, plan: &BuildPlan) -> serde_json::Value {
    let frames = source.frames();
    let ch = (source.geometry().channels as usize).clamp(1, 3);
    let gains: Vec<Vec<f32>> = plan.gains.iter().map(|g| g[..ch].to_vec()).collect();
    serde_json::json!({
        "plane_gain": gains,
        "exposure_given": frames.iter().any(|f| f.exposure_s.is_some()),
        "exposures_s": distinct_exposures(frames),
        "intensity_given": frames.iter().any(|f| f.intensity.is_some()),
        "sensor": source.sensor(),
    })
}

/// The distinct exposure times of the frames (ascending; empty when none
/// is given).
fn distinct_exposures(frames: &[crate::rig::FrameInfo]) -> Vec<f64> {
    let mut e: Vec<f64> = frames.iter().filter_map(|f| f.exposure_s).collect();
    e.sort_by(f64::total_cmp);
    e.dedup_by(|a, b| (*a - *b).abs() <= 1e-12 * b.abs());
    e
}

/// Frames lit from the same situation cannot be told apart in an ABTF.
fn check_duplicates(
    frames: &[crate::rig::FrameInfo],
    situations: &[Situation],
) -> Result<(), BuildError> {
    for j in 0..situations.len() {
        for i in 0..j {
            let (a, b) = (&situations[i], &situations[j]);
            let same = match (frames[i].light, frames[j].light) {
                // Rig frames are labelled by (θ, φ) even at the zenith.
                (FrameLight::Rig { .. }, FrameLight::Rig { .. }) => {
                    (a.theta_deg - b.theta_deg).abs() <= SAME_SITUATION_TOL
                        && angle_between_deg(a.phi_deg, b.phi_deg) <= SAME_SITUATION_TOL
                }
                _ => (a.dir - b.dir).abs().max_element() <= SAME_SITUATION_TOL,
            };
            if same {
                return Err(BuildError::DuplicateSituation {
                    first: frames[i].label.clone(),
                    second: frames[j].label.clone(),
                    theta_deg: b.theta_deg,
                    phi_deg: b.phi_deg,
                });
            }
        }
    }
    Ok(())
}

fn angle_between_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// Sorted distinct values (within the tolerance).
fn distinct(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v.dedup_by(|b, a| (*b - *a).abs() <= SAME_SITUATION_TOL);
    v
}

fn position(levels: &[f64], x: f64) -> Option<usize> {
    levels
        .iter()
        .position(|&l| (l - x).abs() <= SAME_SITUATION_TOL)
}

/// If the (distinct) situations are a complete θ × φ product, the frame
/// indices in φ-major order, both ascending.
fn grid_order(s: &[Situation]) -> Option<Vec<usize>> {
    let thetas = distinct(s.iter().map(|x| x.theta_deg).collect());
    let phis = distinct(s.iter().map(|x| x.phi_deg).collect());
    if thetas.len() * phis.len() != s.len() {
        return None;
    }
    let mut keyed = Vec::with_capacity(s.len());
    for (i, x) in s.iter().enumerate() {
        let it = position(&thetas, x.theta_deg)?;
        let ip = position(&phis, x.phi_deg)?;
        keyed.push((ip * thetas.len() + it, i));
    }
    keyed.sort_unstable();
    // Distinct situations and n_θ × n_φ of them: every key once means complete.
    if keyed.iter().enumerate().any(|(k, &(key, _))| key != k) {
        return None;
    }
    Some(keyed.into_iter().map(|(_, i)| i).collect())
}

/// Build `out` from `source`. See the module docs for order, normalization
/// and streaming; the file appears only if every plane was written.
pub fn build_abtf(
    source: &dyn FrameSource,
    opts: &BuildOptions,
    out: &Path,
) -> Result<BuildReport, BuildError> {
    let start = Instant::now();
    let geom = source.geometry();
    let plan = BuildPlan::new(source)?;
    plan.check_sample_type(source, opts.sample_type)?;
    let value_scale = plan.value_scale(opts.sample_type);
    let [_, _, width, height] = geom.roi_px;

    let mut extra = serde_json::Map::new();
    extra.insert(
        "build".into(),
        serde_json::json!({
            "sample_type": opts.sample_type.name(),
            "resample": opts.resample,
            "camera_px": geom.camera_px,
            "rotation_center_px": geom.rotation_center_px,
            "arc_azimuth_deg": geom.arc_azimuth_deg,
            "roi_px": geom.roi_px,
            "value_scale": value_scale,
            "plane_order": if plan.table.grid().is_some() { "grid" } else { "frames" },
        }),
    );
    extra.insert(ACQUISITION_KEY.into(), acquisition_record(source, &plan));
    for (k, v) in &opts.extra_metadata {
        extra.insert(k.clone(), v.clone());
    }
    let header = AbtfHeader {
        width,
        height,
        channels: geom.channels,
        sample_type: opts.sample_type,
        value_scale,
        mm_per_px: geom.mm_per_px,
        situations: plan.table.clone(),
        metadata: Metadata {
            part_id: geom.part_id.clone(),
            profile: opts.profile_name.clone(),
            created_utc: chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
            rig: source.describe(),
            extra,
        },
    };
    let grid = plan
        .table
        .grid()
        .map(|g| (g.thetas_deg.len(), g.phis_deg.len()));
    let writer = AbtfWriter::create(out, header)?;
    let plane_len = width as usize * height as usize * geom.channels as usize;
    let clipped_samples = AtomicU64::new(0);
    let clipped_planes = AtomicUsize::new(0);
    (0..plan.len()).into_par_iter().try_for_each_init(
        || vec![0.0f32; plane_len],
        |buf, plane| {
            plan.render_plane(source, plane, opts.resample, buf)?;
            let clipped = count_clipped(buf, opts.sample_type, value_scale);
            if clipped > 0 {
                clipped_samples.fetch_add(clipped, Ordering::Relaxed);
                clipped_planes.fetch_add(1, Ordering::Relaxed);
            }
            writer
                .write_plane(plane, buf)
                .map_err(|e| BuildError::Write {
                    label: source.frames()[plan.frame_of_plane[plane]].label.clone(),
                    source: e,
                })
        },
    )?;
    let nonfinite_samples = writer.nonfinite_replaced();
    writer.finish()?;
    let bytes = std::fs::metadata(out)
        .map_err(|e| BuildError::Io {
            path: out.to_path_buf(),
            source: e,
        })?
        .len();
    Ok(BuildReport {
        path: out.to_path_buf(),
        width,
        height,
        channels: geom.channels,
        situations: plan.len(),
        grid,
        bytes,
        seconds: start.elapsed().as_secs_f64(),
        clipped_samples: clipped_samples.into_inner(),
        clipped_planes: clipped_planes.into_inner(),
        nonfinite_samples,
    })
}

/// Finite samples of `plane` that `sample_type` stores clamped: f16 above
/// ±65504; u8/u16 where `round(v / value_scale)` leaves [0, max] (the
/// writer's own arithmetic). Non-finite values are the writer's to count.
fn count_clipped(plane: &[f32], sample_type: SampleType, value_scale: f32) -> u64 {
    let int_max = match sample_type {
        SampleType::F32 => return 0,
        SampleType::F16 => {
            return plane
                .iter()
                .filter(|v| v.is_finite() && v.abs() > F16_MAX)
                .count() as u64;
        }
        SampleType::U8 => 255.0,
        SampleType::U16 => 65535.0,
    };
    plane
        .iter()
        .filter(|v| {
            let q = (**v / value_scale).round();
            v.is_finite() && !(0.0..=int_max).contains(&q)
        })
        .count() as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_buf::ImageF32;
    use crate::rig::{CaptureGeometry, FrameInfo};

    /// Frames of constant value `value` (0.5 unless set), described by
    /// `lights`.
    struct Const {
        geom: CaptureGeometry,
        frames: Vec<FrameInfo>,
        value: f32,
    }

    impl Const {
        fn new(lights: Vec<FrameLight>, alpha: f64) -> Self {
            Self {
                geom: CaptureGeometry {
                    camera_px: [8, 6],
                    channels: 3,
                    rotation_center_px: [3.5, 2.5],
                    arc_azimuth_deg: alpha,
                    roi_px: [1, 1, 6, 4],
                    mm_per_px: 0.1,
                    part_id: "t".into(),
                },
                frames: lights
                    .into_iter()
                    .enumerate()
                    .map(|(i, light)| FrameInfo {
                        label: format!("f{i}"),
                        light,
                        intensity: None,
                        exposure_s: None,
                    })
                    .collect(),
                value: 0.5,
            }
        }
    }

    impl FrameSource for Const {
        fn geometry(&self) -> &CaptureGeometry {
            &self.geom
        }
        fn frames(&self) -> &[FrameInfo] {
            &self.frames
        }
        fn load(&self, _: usize) -> Result<ImageF32, RigError> {
            let mut img = ImageF32::new(8, 6, 3);
            img.data.fill(self.value);
            Ok(img)
        }
        fn describe(&self) -> String {
            "const".into()
        }
    }

    fn rig(theta_deg: f64, rotary_deg: f64) -> FrameLight {
        FrameLight::Rig {
            theta_deg,
            rotary_deg,
        }
    }

    #[test]
    fn complete_rig_product_is_ordered_phi_major() {
        // α = 30: φ = 30 − R; rotaries 0, 90, 270 give φ 30, 300, 120.
        let mut lights = Vec::new();
        for r in [0.0, 90.0, 270.0] {
            for t in [60.0, 20.0] {
                lights.push(rig(t, r));
            }
        }
        let src = Const::new(lights, 30.0);
        let plan = BuildPlan::new(&src).unwrap();
        let grid = plan.table.grid().expect("a 2 x 3 grid");
        assert_eq!(grid.thetas_deg, vec![20.0, 60.0]);
        assert_eq!(grid.phis_deg, vec![30.0, 120.0, 300.0]);
        // Plane 0 = (θ 20, φ 30) = frame 1 (R 0, θ 20); plane 2 = (20, 120) = R 270.
        assert_eq!(plan.frame_of_plane, vec![1, 0, 5, 4, 3, 2]);
        for (p, &f) in plan.frame_of_plane.iter().enumerate() {
            let FrameLight::Rig { rotary_deg, .. } = src.frames[f].light else {
                unreachable!()
            };
            assert_eq!(plan.rotations[p].rotary_deg, rotary_deg, "plane {p}");
        }
    }

    #[test]
    fn incomplete_product_keeps_frame_order() {
        let src = Const::new(vec![rig(60.0, 0.0), rig(20.0, 0.0), rig(20.0, 90.0)], 0.0);
        let plan = BuildPlan::new(&src).unwrap();
        assert!(plan.table.grid().is_none());
        assert_eq!(plan.frame_of_plane, vec![0, 1, 2]);
        let s = plan.table.situations();
        assert!(
            (s[2].phi_deg - 270.0).abs() < 1e-12,
            "φ = α − R: got {}",
            s[2].phi_deg
        );
    }

    #[test]
    fn duplicate_situations_name_both_frames() {
        // R = 10 and R = 370 are the same turntable position.
        let src = Const::new(vec![rig(20.0, 10.0), rig(40.0, 0.0), rig(20.0, 370.0)], 0.0);
        let err = BuildPlan::new(&src).unwrap_err().to_string();
        assert!(err.contains("f0") && err.contains("f2"), "{err}");
        let d = FrameLight::Dome {
            dir: [0.0, 0.6, 0.8],
        };
        let src = Const::new(vec![d, d], 0.0);
        let err = BuildPlan::new(&src).unwrap_err().to_string();
        assert!(err.contains("f0") && err.contains("f1"), "{err}");
    }

    #[test]
    fn dome_direction_is_the_tangent_direction() {
        let src = Const::new(
            vec![FrameLight::Dome {
                dir: [0.0, 0.6, 0.8],
            }],
            45.0,
        );
        let plan = BuildPlan::new(&src).unwrap();
        let s = plan.table.situations()[0];
        assert!((s.phi_deg - 90.0).abs() < 1e-9, "φ {}", s.phi_deg);
        assert!((s.theta_deg - 0.6f64.asin().to_degrees()).abs() < 1e-9);
        assert_eq!(plan.rotations[0].rotary_deg, 0.0);
    }

    #[test]
    fn gains_divide_by_intensity_and_exposure() {
        let mut src = Const::new(vec![rig(20.0, 0.0), rig(40.0, 0.0)], 0.0);
        src.frames[0].intensity = Some([2.0, 4.0, 0.5]);
        src.frames[0].exposure_s = Some(0.5);
        src.frames[1].exposure_s = Some(2.0);
        let plan = BuildPlan::new(&src).unwrap();
        assert_eq!(plan.gains[0], [1.0, 0.5, 4.0]);
        assert_eq!(plan.gains[1], [0.5; 3]);
        assert_eq!(plan.max_gain, 4.0);
        assert_eq!(plan.value_scale(SampleType::U16), (4.0 / 65535.0) as f32);
        assert_eq!(plan.value_scale(SampleType::F32), 1.0);
        let mut out = vec![0.0; 6 * 4 * 3];
        plan.render_plane(&src, 0, Resample::Bilinear, &mut out)
            .unwrap();
        assert_eq!(&out[..3], &[0.5, 0.25, 2.0]);
    }

    #[test]
    fn bad_frames_are_rejected() {
        let src = Const::new(vec![rig(95.0, 0.0)], 0.0);
        assert!(matches!(
            BuildPlan::new(&src),
            Err(BuildError::BadFrame { .. })
        ));
        let mut src = Const::new(vec![rig(10.0, 0.0)], 0.0);
        src.frames[0].exposure_s = Some(0.0);
        assert!(matches!(
            BuildPlan::new(&src),
            Err(BuildError::BadFrame { .. })
        ));
        let src = Const::new(vec![FrameLight::Dome { dir: [0.0; 3] }], 0.0);
        assert!(matches!(
            BuildPlan::new(&src),
            Err(BuildError::BadFrame { .. })
        ));
    }

    #[test]
    fn f16_is_refused_when_a_full_scale_reading_exceeds_its_range() {
        let dir = tempfile::tempdir().unwrap();
        let mut src = Const::new(vec![rig(20.0, 0.0), rig(40.0, 0.0)], 0.0);
        // 10 µs: a full-scale reading is 1e5 > 65504.
        src.frames[1].exposure_s = Some(1e-5);
        let out = dir.path().join("a.abtf");
        let opts = |sample_type| BuildOptions {
            sample_type,
            ..BuildOptions::default()
        };
        match build_abtf(&src, &opts(SampleType::F16), &out) {
            Err(e @ BuildError::SampleRange { .. }) => {
                let msg = e.to_string();
                assert!(
                    msg.contains("f1") && msg.contains("f16") && msg.contains("u16 or f32"),
                    "{msg}"
                );
            }
            other => panic!("f16 at 10 µs: expected a range error, got {other:?}"),
        }
        assert!(!out.exists(), "a refused build left {}", out.display());
        for st in [SampleType::U8, SampleType::U16, SampleType::F32] {
            let r = build_abtf(&src, &opts(st), &out).unwrap();
            assert_eq!(r.clipped_samples, 0, "{}", st.name());
            std::fs::remove_file(&out).unwrap();
        }
        // 20 µs: 5e4 fits f16.
        src.frames[1].exposure_s = Some(2e-5);
        let r = build_abtf(&src, &opts(SampleType::F16), &out).unwrap();
        assert_eq!((r.clipped_samples, r.warning()), (0, None));
    }

    #[test]
    fn samples_outside_the_type_range_are_counted_and_warned() {
        let dir = tempfile::tempdir().unwrap();
        let mut src = Const::new(vec![rig(20.0, 0.0), rig(40.0, 0.0)], 0.0);
        let samples = 2 * 6 * 4 * 3;
        let build = |src: &Const, st: SampleType, name: &str| {
            let opts = BuildOptions {
                sample_type: st,
                ..BuildOptions::default()
            };
            build_abtf(src, &opts, &dir.path().join(name)).unwrap()
        };
        // An HDR frame at twice full scale: u8/u16 (scaled to full scale)
        // clip every sample, f16 and f32 hold it.
        src.value = 2.0;
        for (st, clipped) in [
            (SampleType::U8, samples),
            (SampleType::U16, samples),
            (SampleType::F16, 0),
            (SampleType::F32, 0),
        ] {
            let r = build(&src, st, &format!("hdr-{}.abtf", st.name()));
            assert_eq!(r.clipped_samples, clipped, "{}", st.name());
            assert_eq!(r.clipped_planes, if clipped > 0 { 2 } else { 0 });
            assert_eq!(r.warning().is_some(), clipped > 0, "{}", st.name());
        }
        // Above the f16 range (with a gain of 1, which f16 accepts).
        src.value = 7e4;
        let r = build(&src, SampleType::F16, "big-f16.abtf");
        assert_eq!(r.clipped_samples, samples);
        let w = r.warning().unwrap();
        assert!(
            w.contains("2 of 2 situations") && w.contains("clipped"),
            "{w}"
        );
        // Negative readings clip to 0 in integer files.
        src.value = -0.5;
        assert_eq!(
            build(&src, SampleType::U8, "neg.abtf").clipped_samples,
            samples
        );
        // Non-finite readings are the writer's count.
        src.value = f32::NAN;
        let r = build(&src, SampleType::F32, "nan.abtf");
        assert_eq!((r.clipped_samples, r.nonfinite_samples), (0, samples));
        assert!(r.warning().unwrap().contains("non-finite"));
    }

    #[test]
    fn count_clipped_uses_the_writers_rounding() {
        // u8 with scale 1/255: 255.4 rounds to 255 (kept), 255.5 to 256.
        let scale = 1.0 / 255.0;
        let v = [255.4 * scale, 255.5 * scale, -0.4 * scale, -0.6 * scale];
        assert_eq!(count_clipped(&v, SampleType::U8, scale), 2);
        let f = [F16_MAX, 65_505.0, -7e4, f32::INFINITY, f32::NAN, 1.0];
        assert_eq!(count_clipped(&f, SampleType::F16, 1.0), 2);
        assert_eq!(count_clipped(&f, SampleType::F32, 1.0), 0);
    }
}
