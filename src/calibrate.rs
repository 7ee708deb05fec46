//! Rig calibration (`abtf-inspect calibrate`): the turntable's rotation
//! centre from a scan, and light directions from a chrome-sphere capture.
//!
//! # Rotation centre
//!
//! Why it matters: the builder back-rotates every frame about the rotation
//! centre c; a centre off by e pixels shifts the plane at turntable angle R
//! by (M(−R) − I)·e, up to 2e at 180°, so the planes of one part no longer
//! line up and every edge looks like damage.
//!
//! Method: back-rotate every turntable step's frame about the current guess
//! c into the largest square that stays inside the image, and register
//! neighbouring steps to each other with [`crate::inspect::register()`]
//! (sub-pixel, robust). With the true centre c + e, back-rotation about c
//! shows the part point p at p − N_k e, N_k = I − M(−R_k), so plane j is
//! plane i shifted by d = (M(−R_i) − M(−R_j)) e. Each A = M(−R_i) − M(−R_j)
//! is a scaled rotation with AᵀA = 4 sin²((R_j − R_i)/2) I, so the
//! least-squares e is Σ Aᵀ d / Σ 4 sin²((R_j − R_i)/2). The estimate is
//! iterated (c ← c + e) until it moves by less than 0.005 px, so the final
//! registrations are near zero shift where resampling is most accurate.
//!
//! Which frames: under one LED the shading of a textured part changes as it
//! turns (a bump lit from the left is lit from the right half a turn later),
//! which biases the registration; so by default the frames are the
//! [`shading_compensated`] combination of the two LEDs nearest the zenith,
//! which for a Lambertian part leaves albedo × n_z, a pattern that turns
//! with the part. Neighbouring steps are registered (not every pair), since
//! gloss and the LEDs' finite distance still change with the turn. Result:
//! `rotation_center_px` in `capture.toml`.
//!
//! # Light directions from a chrome sphere
//!
//! A mirror sphere seen by an orthographic camera looking straight down
//! (view v = (0, 0, 1), camera frame x right, y up) shows each light as a
//! highlight where the surface normal n bisects v and the light: l =
//! reflect(v, n) = 2 (n·v) n − v. The sphere is found from its mask (a
//! least-squares circle through the mask's edge, at half-pixel edge
//! positions); the highlight is the weighted centroid of the bright blob
//! around the brightest pixel inside the sphere (a connected component, so a
//! lens flare elsewhere does not pull it); at pixel (x, y) the normal is
//! ((x − cx)/r, −(y − cy)/r, √(1 − ·)). Result: an RTI `.lp` file or a
//! `capture.csv` in dome form.

use crate::image_buf::ImageF32;
use crate::inspect::register::{RegisterOptions, Representation, register};
use crate::profile::{Profile, Resample, default_roi, roi_leaves_image};
use crate::resample::{BackRotation, back_rotate};
use crate::rig::folder::{
    CAPTURE_CSV, CAPTURE_TOML, FolderRig, capture_table, load_image_linear, read_capture_toml_of,
};
use crate::rig::{FrameInfo, FrameLight, FrameSource, RigError};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The centre iteration stops once the estimate moves by less than this (px).
const CENTER_CONVERGED_PX: f64 = 0.005;
/// Most centre iterations.
const CENTER_MAX_ITERATIONS: u32 = 6;
/// Smallest Σ 4 sin²(ΔR/2) over the registered pairs accepted: steps of
/// less than about 20° constrain the centre too weakly.
const MIN_ANGLE_SPREAD: f64 = 0.12;
/// Smallest normalized correlation accepted for a pair of turntable steps.
const MIN_PAIR_NCC: f64 = 0.3;
/// An estimate whose pairs disagree by more than this RMS (px) is rejected
/// and, when the LED was chosen automatically, the next LED is tried.
pub const MAX_RMS_RESIDUAL_PX: f64 = 0.5;
/// The highlight blob: pixels at least this fraction of the brightest.
const HIGHLIGHT_LEVEL: f32 = 0.5;
/// The highlight is searched inside this fraction of the sphere's radius
/// (the rim reflects grazing light and the background).
const HIGHLIGHT_RADIUS: f64 = 0.97;

/// Why a calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error(transparent)]
    Rig(#[from] RigError),
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{what}: {why}")]
    Invalid { what: String, why: String },
    #[error("turntable step {rotary_deg}° could not be registered to {reference_deg}°: {err}")]
    Register {
        rotary_deg: f64,
        reference_deg: f64,
        err: crate::inspect::register::RegisterError,
    },
}

fn invalid(what: impl Into<String>, why: impl Into<String>) -> CalibrateError {
    CalibrateError::Invalid {
        what: what.into(),
        why: why.into(),
    }
}

// ---------------------------------------------------------------------------
// Rotation centre

/// One image of the centre fit: a turntable angle and the raw camera frame.
#[derive(Debug, Clone)]
pub struct RotaryFrame {
    pub rotary_deg: f64,
    pub image: ImageF32,
}

/// How the rotation centre is estimated.
#[derive(Debug, Clone, PartialEq)]
pub struct CenterOptions {
    /// Largest distance of the true centre from the starting guess, pixels.
    pub max_offset_px: f64,
    /// What the registration aligns; gradient magnitude ignores the smooth
    /// light fall-off that is fixed to the rig and does not turn with the part.
    pub representation: Representation,
    /// Which turntable steps are registered to each other.
    pub pairs: Pairs,
}

/// Which pairs of turntable steps the centre fit registers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pairs {
    /// Neighbouring steps only: frames of one LED, whose shading changes
    /// as the part turns under it.
    Neighbours,
    /// Every pair: frames that do not change with the turn (the
    /// shading-free combination of two LEDs), where far-apart steps
    /// constrain the centre most.
    All,
}

impl Default for CenterOptions {
    fn default() -> Self {
        Self {
            max_offset_px: 16.0,
            representation: Representation::GradientMagnitude,
            pairs: Pairs::Neighbours,
        }
    }
}

/// One registered pair of turntable steps of the final iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct CenterStep {
    /// The reference step (registration golden).
    pub from_deg: f64,
    /// The registered step (registration sample).
    pub rotary_deg: f64,
    /// Shift of this back-rotated plane relative to the reference (px).
    pub shift_px: [f64; 2],
    /// Shift left once the estimated centre is accounted for (px).
    pub residual_px: [f64; 2],
    /// Rotation the registration found (ideally 0: the rotary angles are right).
    pub rotation_deg: f64,
    pub ncc: f64,
}

/// The estimated rotation centre.
#[derive(Debug, Clone, PartialEq)]
pub struct CenterEstimate {
    pub center_px: [f64; 2],
    /// The guess it started from.
    pub start_px: [f64; 2],
    /// RMS of the pairs' residual shifts (px): how well one centre explains
    /// all of them.
    pub rms_residual_px: f64,
    pub iterations: u32,
    /// Pairs of the final iteration.
    pub steps: Vec<CenterStep>,
}

/// M(R) v = [[cos R, sin R], [−sin R, cos R]] v.
fn m_rot(r_deg: f64, v: [f64; 2]) -> [f64; 2] {
    let (s, c) = r_deg.to_radians().sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
}

/// A e = (M(−R_i) − M(−R_j)) e: the shift of plane j against plane i for a
/// centre error e.
fn a_apply(ri: f64, rj: f64, e: [f64; 2]) -> [f64; 2] {
    let a = m_rot(-ri, e);
    let b = m_rot(-rj, e);
    [a[0] - b[0], a[1] - b[1]]
}

/// Aᵀ d = (M(R_i) − M(R_j)) d.
fn a_transpose_apply(ri: f64, rj: f64, d: [f64; 2]) -> [f64; 2] {
    let a = m_rot(ri, d);
    let b = m_rot(rj, d);
    [a[0] - b[0], a[1] - b[1]]
}

/// AᵀA = 4 sin²((R_j − R_i)/2) I.
fn a_gain(ri: f64, rj: f64) -> f64 {
    let s = ((rj - ri).to_radians() / 2.0).sin();
    4.0 * s * s
}

/// The pairs registered: neighbouring turntable steps (in angle order, and
/// the last to the first when the steps go round), because under one LED
/// the shading of a textured part changes with the turn, and only planes a
/// small turn apart still look alike.
fn neighbour_pairs(rotaries: &[f64]) -> Vec<(usize, usize)> {
    let n = rotaries.len();
    let mut pairs: Vec<(usize, usize)> = (1..n).map(|k| (k - 1, k)).collect();
    if n >= 3 {
        let gap = (rotaries[0] - rotaries[n - 1]).rem_euclid(360.0);
        let largest = (1..n)
            .map(|k| rotaries[k] - rotaries[k - 1])
            .fold(0.0, f64::max);
        if gap <= largest + 1e-9 {
            pairs.push((n - 1, 0));
        }
    }
    pairs
}

/// Estimate the rotation centre from frames of one LED at several turntable
/// angles (at least two, spanning enough angle), starting from `start_px`.
pub fn estimate_rotation_center(
    frames: &[RotaryFrame],
    start_px: [f64; 2],
    opts: &CenterOptions,
) -> Result<CenterEstimate, CalibrateError> {
    let Some(first) = frames.first() else {
        return Err(invalid("rotation centre", "no frames"));
    };
    let (w, h, ch) = (first.image.width, first.image.height, first.image.channels);
    for f in frames {
        if (f.image.width, f.image.height, f.image.channels) != (w, h, ch) {
            return Err(invalid(
                format!("frame at rotary {}°", f.rotary_deg),
                format!(
                    "is {}x{}x{}, the first is {w}x{h}x{ch}",
                    f.image.width, f.image.height, f.image.channels
                ),
            ));
        }
        if !f.rotary_deg.is_finite() {
            return Err(invalid(
                "rotary angle",
                format!("{} is not finite", f.rotary_deg),
            ));
        }
    }
    if !(opts.max_offset_px.is_finite() && opts.max_offset_px > 0.0) {
        return Err(invalid(
            "max_offset_px",
            format!("{} must be > 0", opts.max_offset_px),
        ));
    }
    let mut order: Vec<usize> = (0..frames.len()).collect();
    order.sort_by(|&a, &b| {
        frames[a]
            .rotary_deg
            .rem_euclid(360.0)
            .total_cmp(&frames[b].rotary_deg.rem_euclid(360.0))
    });
    let frames: Vec<&RotaryFrame> = order.iter().map(|&i| &frames[i]).collect();
    let rotaries: Vec<f64> = frames
        .iter()
        .map(|f| f.rotary_deg.rem_euclid(360.0))
        .collect();
    let pairs = match opts.pairs {
        Pairs::Neighbours => neighbour_pairs(&rotaries),
        Pairs::All => (0..rotaries.len())
            .flat_map(|i| (i + 1..rotaries.len()).map(move |j| (i, j)))
            .collect(),
    };
    let spread: f64 = pairs
        .iter()
        .map(|&(i, j)| a_gain(rotaries[i], rotaries[j]))
        .sum();
    if spread < MIN_ANGLE_SPREAD {
        return Err(invalid(
            "rotation centre",
            format!(
                "the turntable angles {rotaries:?} span too little rotation to locate the centre (need steps of about 20° or more)"
            ),
        ));
    }
    let robust = RegisterOptions {
        max_shift_px: 2.0 * opts.max_offset_px + 2.0,
        max_rotation_deg: 2.0,
        // The planes are of one part under lights that differ by the turn;
        // the agreement of all pairs (the residual) is the real check.
        min_ncc: MIN_PAIR_NCC,
        representation: opts.representation,
        ..RegisterOptions::default()
    };
    let plain = RegisterOptions {
        robust: false,
        ..robust.clone()
    };

    let mut c = start_px;
    let mut iterations = 0;
    loop {
        iterations += 1;
        let roi = default_roi([w, h], c, &rotaries).ok_or_else(|| {
            invalid(
                "rotation centre",
                format!("the guess {c:?} leaves no region inside the {w}x{h} image at every angle"),
            )
        })?;
        let planes: Vec<ImageF32> = frames
            .par_iter()
            .map(|f| {
                let mut out = ImageF32::new(roi.width, roi.height, ch);
                let rot = BackRotation {
                    center_px: c,
                    rotary_deg: f.rotary_deg,
                    roi_px: roi.to_array(),
                };
                back_rotate(&f.image, &rot, Resample::Bicubic, &mut out.data)
                    .map(|()| out)
                    .map_err(|e| {
                        invalid(format!("frame at rotary {}°", f.rotary_deg), e.to_string())
                    })
            })
            .collect::<Result<_, _>>()?;
        let regs: Vec<_> = pairs
            .par_iter()
            .map(|&(i, j)| {
                // The robust weights can run away on images with large flat
                // areas (their residual scale is ~0); then plain least squares.
                register(&planes[i], &planes[j], &robust)
                    .or_else(|_| register(&planes[i], &planes[j], &plain))
                    .map_err(|err| CalibrateError::Register {
                        rotary_deg: rotaries[j],
                        reference_deg: rotaries[i],
                        err,
                    })
            })
            .collect::<Result<_, _>>()?;
        let mut num = [0.0f64; 2];
        for (r, &(i, j)) in regs.iter().zip(&pairs) {
            let t = &r.golden_from_sample;
            let at = a_transpose_apply(rotaries[i], rotaries[j], [t.dx_px, t.dy_px]);
            num[0] += at[0];
            num[1] += at[1];
        }
        let e = [num[0] / spread, num[1] / spread];
        c = [c[0] + e[0], c[1] + e[1]];
        let moved = e[0].hypot(e[1]);
        let off = (c[0] - start_px[0]).hypot(c[1] - start_px[1]);
        // NaN counts as too far.
        if off.is_nan() || off > opts.max_offset_px {
            return Err(invalid(
                "rotation centre",
                format!(
                    "the estimate {c:?} lies {off:.1} px from the guess {start_px:?}, beyond max_offset_px = {}",
                    opts.max_offset_px
                ),
            ));
        }
        if moved < CENTER_CONVERGED_PX || iterations >= CENTER_MAX_ITERATIONS {
            let steps: Vec<CenterStep> = regs
                .iter()
                .zip(&pairs)
                .map(|(r, &(i, j))| {
                    let t = &r.golden_from_sample;
                    let fit = a_apply(rotaries[i], rotaries[j], e);
                    CenterStep {
                        from_deg: rotaries[i],
                        rotary_deg: rotaries[j],
                        shift_px: [t.dx_px, t.dy_px],
                        residual_px: [t.dx_px - fit[0], t.dy_px - fit[1]],
                        rotation_deg: t.rotation_deg,
                        ncc: r.ncc,
                    }
                })
                .collect();
            let rms = (steps
                .iter()
                .map(|s| s.residual_px[0].powi(2) + s.residual_px[1].powi(2))
                .sum::<f64>()
                / steps.len().max(1) as f64)
                .sqrt();
            return Ok(CenterEstimate {
                center_px: c,
                start_px,
                rms_residual_px: rms,
                iterations,
                steps,
            });
        }
    }
}

/// The frames a rotation centre was estimated from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CenterSource {
    /// One LED's frames.
    Led { theta_deg: f64 },
    /// The shading-compensated combination of two LEDs' frames
    /// ([`shading_compensated`]).
    Combined { theta1_deg: f64, theta2_deg: f64 },
}

impl std::fmt::Display for CenterSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CenterSource::Led { theta_deg } => write!(f, "the θ {theta_deg}° frames"),
            CenterSource::Combined {
                theta1_deg,
                theta2_deg,
            } => write!(
                f,
                "the shading-compensated θ {theta1_deg}° and {theta2_deg}° frames"
            ),
        }
    }
}

/// sin θ₂ · I(θ₁) − sin θ₁ · I(θ₂) of two frames at one turntable angle.
///
/// Why: a Lambertian point lit by a distant LED on the arc (azimuth α in
/// the camera frame) reads E ρ/π (cos θ n_z + sin θ n_α), n_α the normal's
/// component toward the arc. The n_α term is what changes as the part
/// turns under the light (bumps lit from the other side look inverted),
/// and the combination cancels it, leaving E ρ/π sin(θ₂ − θ₁) n_z, which
/// turns with the part. (LED drift, the LEDs' finite distance and gloss
/// leave a remainder; measured on the virtual rig it cuts the centre error
/// on textured materials from 0.2-0.3 px to 0.03-0.05 px.)
pub fn shading_compensated(
    i1: &ImageF32,
    theta1_deg: f64,
    i2: &ImageF32,
    theta2_deg: f64,
) -> Result<ImageF32, CalibrateError> {
    if (i1.width, i1.height, i1.channels) != (i2.width, i2.height, i2.channels) {
        return Err(invalid(
            "shading-compensated frame",
            format!("the θ {theta1_deg}° and θ {theta2_deg}° frames differ in size"),
        ));
    }
    let s1 = theta1_deg.to_radians().sin() as f32;
    let s2 = theta2_deg.to_radians().sin() as f32;
    let mut out = i1.clone();
    for (o, (a, b)) in out.data.iter_mut().zip(i1.data.iter().zip(&i2.data)) {
        *o = s2 * a - s1 * b;
    }
    Ok(out)
}

/// The rotation centre of a rig-form capture folder. With `theta_deg`, from
/// the frames of the LED nearest it; by default first from the
/// shading-compensated combination of the two LEDs nearest the zenith, then
/// from each LED alone, from the zenith down (a shiny part saturates under
/// the top LEDs); the first estimate whose pairs agree within
/// [`MAX_RMS_RESIDUAL_PX`] is taken. The guess is the folder's own centre
/// (capture.toml, else the profile, else the image centre).
pub fn rotation_center_of_folder(
    dir: &Path,
    profile: Option<&Profile>,
    theta_deg: Option<f64>,
    opts: &CenterOptions,
) -> Result<(CenterEstimate, CenterSource), CalibrateError> {
    let rig = FolderRig::open(dir, profile)?;
    let rig_frames: Vec<(usize, f64, f64)> = rig
        .frames()
        .iter()
        .enumerate()
        .filter_map(|(i, f)| match f.light {
            FrameLight::Rig {
                theta_deg,
                rotary_deg,
            } => Some((i, theta_deg, rotary_deg)),
            FrameLight::Dome { .. } => None,
        })
        .collect();
    if rig_frames.is_empty() {
        return Err(invalid(
            dir.display().to_string(),
            "is a dome capture (no turntable): the rotation centre needs the rig form",
        ));
    }
    let mut thetas: Vec<f64> = Vec::new();
    for f in &rig_frames {
        if !thetas.iter().any(|t| (t - f.1).abs() < 1e-6) {
            thetas.push(f.1);
        }
    }
    thetas.sort_by(f64::total_cmp);
    let mut sources: Vec<CenterSource> = Vec::new();
    match theta_deg {
        Some(want) => {
            let nearest = thetas
                .iter()
                .copied()
                .min_by(|a, b| (a - want).abs().total_cmp(&(b - want).abs()))
                .unwrap_or(want);
            sources.push(CenterSource::Led { theta_deg: nearest });
        }
        None => {
            if thetas.len() >= 2 {
                sources.push(CenterSource::Combined {
                    theta1_deg: thetas[0],
                    theta2_deg: thetas[1],
                });
            }
            sources.extend(thetas.iter().map(|&t| CenterSource::Led { theta_deg: t }));
        }
    }
    // (rotary, frame index) of one LED, by rotary angle.
    let of_led = |theta: f64| -> BTreeMap<u64, (f64, usize)> {
        rig_frames
            .iter()
            .filter(|f| (f.1 - theta).abs() < 1e-6)
            .map(|f| (f.2.to_bits(), (f.2, f.0)))
            .collect()
    };
    let start = rig.geometry().rotation_center_px;
    let attempt = |source: CenterSource| -> Result<CenterEstimate, CalibrateError> {
        let frames: Vec<RotaryFrame> = match source {
            CenterSource::Led { theta_deg } => of_led(theta_deg)
                .into_values()
                .collect::<Vec<_>>()
                .par_iter()
                .map(|&(rotary_deg, i)| rig.load(i).map(|image| RotaryFrame { rotary_deg, image }))
                .collect::<Result<_, _>>()?,
            CenterSource::Combined {
                theta1_deg,
                theta2_deg,
            } => {
                let a = of_led(theta1_deg);
                let b = of_led(theta2_deg);
                let both: Vec<(f64, usize, usize)> = a
                    .iter()
                    .filter_map(|(k, &(r, i))| b.get(k).map(|&(_, j)| (r, i, j)))
                    .collect();
                both.par_iter()
                    .map(|&(rotary_deg, i, j)| {
                        let image = shading_compensated(
                            &rig.load(i)?,
                            theta1_deg,
                            &rig.load(j)?,
                            theta2_deg,
                        )?;
                        Ok(RotaryFrame { rotary_deg, image })
                    })
                    .collect::<Result<_, CalibrateError>>()?
            }
        };
        if frames.len() < 2 {
            return Err(invalid(
                dir.display().to_string(),
                format!("{source} cover only one turntable angle"),
            ));
        }
        let est = estimate_rotation_center(&frames, start, opts)?;
        if est.rms_residual_px > MAX_RMS_RESIDUAL_PX {
            return Err(invalid(
                source.to_string(),
                format!(
                    "the turntable pairs disagree (RMS residual {:.2} px > {MAX_RMS_RESIDUAL_PX} px)",
                    est.rms_residual_px
                ),
            ));
        }
        Ok(est)
    };
    let mut first_err = None;
    for &source in &sources {
        match attempt(source) {
            Ok(est) => return Ok((est, source)),
            Err(e) if sources.len() == 1 => return Err(e),
            Err(e) => {
                first_err.get_or_insert(invalid(
                    dir.display().to_string(),
                    format!(
                        "no frames locate the centre (tried the LEDs θ {thetas:?} alone and the top two combined); from {source}: {e} (a matte, textured calibration part works best)"
                    ),
                ));
            }
        }
    }
    Err(first_err.unwrap_or_else(|| invalid(dir.display().to_string(), "holds no frames")))
}

/// Set `rotation_center_px` in the folder's capture.toml (other keys kept;
/// comments are not). Returns a warning when the folder's explicit
/// `roi_px` would leave the image about the new centre.
pub fn write_rotation_center(
    dir: &Path,
    center_px: [f64; 2],
) -> Result<Option<String>, CalibrateError> {
    let mut t = read_capture_toml_of(dir)?;
    t.rotation_center_px = Some(center_px);
    let path = dir.join(CAPTURE_TOML);
    let text =
        toml::to_string(&t).map_err(|e| invalid(path.display().to_string(), e.to_string()))?;
    crate::fsutil::write_atomic(&path, text.as_bytes()).map_err(|err| CalibrateError::Io {
        path: path.clone(),
        err,
    })?;
    let mut warning = None;
    if let Some(roi) = t.roi_px {
        if let Ok(rig) = FolderRig::open(dir, None) {
            let rotaries: Vec<f64> = rig
                .frames()
                .iter()
                .filter_map(|f| match f.light {
                    FrameLight::Rig { rotary_deg, .. } => Some(rotary_deg),
                    FrameLight::Dome { .. } => None,
                })
                .collect();
            let roi = crate::profile::Roi::from_array(roi);
            if let Some((r, q, _)) =
                roi_leaves_image(roi, rig.geometry().camera_px, center_px, &rotaries)
            {
                warning = Some(format!(
                    "{}: roi_px corner ({}, {}) leaves the image at rotary {r}° about the new centre; shrink roi_px or remove it for the largest one that fits",
                    path.display(),
                    q[0],
                    q[1]
                ));
            }
        }
    }
    Ok(warning)
}

// ---------------------------------------------------------------------------
// Chrome sphere

/// A sphere's outline in the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub center_px: [f64; 2],
    pub radius_px: f64,
    /// RMS distance of the edge points from the fitted circle (px).
    pub fit_rms_px: f64,
    pub edge_points: usize,
}

/// Fit a circle to the edge of a mask (non-zero = sphere): edge points at
/// the midpoints between each inside pixel and its outside 4-neighbours
/// (pixels at the image border are not edges), then the algebraic
/// least-squares circle (Kåsa): x² + y² + D x + E y + F = 0.
pub fn fit_sphere(mask: &image::GrayImage) -> Result<Sphere, CalibrateError> {
    let (w, h) = mask.dimensions();
    let inside = |x: i64, y: i64| {
        x >= 0
            && y >= 0
            && x < i64::from(w)
            && y < i64::from(h)
            && mask.get_pixel(x as u32, y as u32).0[0] > 127
    };
    let mut pts = Vec::new();
    for y in 0..i64::from(h) {
        for x in 0..i64::from(w) {
            if !inside(x, y) {
                continue;
            }
            for (dx, dy) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
                let (nx, ny) = (x + dx, y + dy);
                let in_image = nx >= 0 && ny >= 0 && nx < i64::from(w) && ny < i64::from(h);
                if in_image && !inside(nx, ny) {
                    pts.push([x as f64 + 0.5 * dx as f64, y as f64 + 0.5 * dy as f64]);
                }
            }
        }
    }
    if pts.len() < 16 {
        return Err(invalid(
            "sphere mask",
            format!("has only {} edge points; is it empty?", pts.len()),
        ));
    }
    // Normal equations of [x y 1]·[D E F]ᵀ = −(x² + y²), centred for conditioning.
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p[0]).sum::<f64>() / n;
    let my = pts.iter().map(|p| p[1]).sum::<f64>() / n;
    let mut m = [[0.0f64; 3]; 3];
    let mut b = [0.0f64; 3];
    for p in &pts {
        let (x, y) = (p[0] - mx, p[1] - my);
        let row = [x, y, 1.0];
        let rhs = -(x * x + y * y);
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += row[i] * row[j];
            }
            b[i] += row[i] * rhs;
        }
    }
    let sol = solve3(m, b)
        .ok_or_else(|| invalid("sphere mask", "edge points are degenerate (a line?)"))?;
    let (cx, cy) = (-sol[0] / 2.0, -sol[1] / 2.0);
    let r2 = cx * cx + cy * cy - sol[2];
    if !(r2.is_finite() && r2 > 4.0) {
        return Err(invalid("sphere mask", "its edge does not fit a circle"));
    }
    let r = r2.sqrt();
    let rms = (pts
        .iter()
        .map(|p| ((p[0] - mx - cx).hypot(p[1] - my - cy) - r).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Ok(Sphere {
        center_px: [cx + mx, cy + my],
        radius_px: r,
        fit_rms_px: rms,
        edge_points: pts.len(),
    })
}

/// Solve a 3×3 system by Gaussian elimination with partial pivoting.
fn solve3(mut m: [[f64; 3]; 3], mut b: [f64; 3]) -> Option<[f64; 3]> {
    for col in 0..3 {
        let p = (col..3).max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))?;
        if m[p][col].abs() < 1e-12 {
            return None;
        }
        m.swap(col, p);
        b.swap(col, p);
        let pivot = m[col];
        for r in col + 1..3 {
            let f = m[r][col] / pivot[col];
            for (x, p) in m[r].iter_mut().zip(pivot).skip(col) {
                *x -= f * p;
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = [0.0; 3];
    for r in (0..3).rev() {
        let s: f64 = (r + 1..3).map(|k| m[r][k] * x[k]).sum();
        x[r] = (b[r] - s) / m[r][r];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// A specular highlight on the sphere.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Highlight {
    /// Weighted centroid of the blob (px).
    pub px: [f64; 2],
    /// Pixels in the blob.
    pub pixels: usize,
    /// Brightest value (linear, channel mean).
    pub peak: f32,
}

/// The highlight of one image: the connected blob of pixels at least half
/// as bright as the brightest pixel inside the sphere, around that pixel;
/// its centroid weighted by brightness above the half level.
pub fn find_highlight(img: &ImageF32, sphere: &Sphere) -> Result<Highlight, CalibrateError> {
    let (w, h) = (img.width as usize, img.height as usize);
    let ch = img.channels.max(1) as usize;
    let lum: Vec<f32> = img
        .data
        .chunks_exact(ch)
        .map(|p| p.iter().sum::<f32>() / ch as f32)
        .collect();
    let [cx, cy] = sphere.center_px;
    let rr = (HIGHLIGHT_RADIUS * sphere.radius_px).powi(2);
    let on = |x: usize, y: usize| (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2) <= rr;
    let mut best: Option<(usize, f32)> = None;
    let mut sum = 0.0f64;
    let mut count = 0usize;
    for y in 0..h {
        for x in 0..w {
            if on(x, y) {
                let v = lum[y * w + x];
                if v.is_finite() {
                    sum += f64::from(v);
                    count += 1;
                    if best.is_none_or(|(_, b)| v > b) {
                        best = Some((y * w + x, v));
                    }
                }
            }
        }
    }
    let Some((seed, peak)) = best else {
        return Err(invalid("highlight", "the sphere lies outside the image"));
    };
    let mean = sum / count.max(1) as f64;
    if !(peak > 0.0 && f64::from(peak) > 4.0 * mean) {
        return Err(invalid(
            "highlight",
            format!(
                "none found: the brightest pixel on the sphere ({peak:.4}) is not well above its mean ({mean:.4})"
            ),
        ));
    }
    let level = HIGHLIGHT_LEVEL * peak;
    let mut seen = vec![false; w * h];
    let mut stack = vec![seed];
    seen[seed] = true;
    let (mut sw, mut sx, mut sy, mut n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    while let Some(i) = stack.pop() {
        let (x, y) = (i % w, i / w);
        // The blob's pixels at the level itself carry a tiny weight, so a
        // flat (saturated) blob is weighted by area.
        let wgt = f64::from(lum[i] - level) + 1e-6;
        sw += wgt;
        sx += wgt * x as f64;
        sy += wgt * y as f64;
        n += 1;
        for dy in -1i64..=1 {
            for dx in -1i64..=1 {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                if !seen[j] && on(nx as usize, ny as usize) && lum[j] >= level {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
    }
    Ok(Highlight {
        px: [sx / sw, sy / sw],
        pixels: n,
        peak,
    })
}

/// The light direction (camera frame, unit) whose mirror reflection off the
/// sphere at image point `px` reaches an orthographic camera looking down:
/// l = 2 (n·v) n − v with v = (0, 0, 1).
pub fn reflect_light(sphere: &Sphere, px: [f64; 2]) -> [f64; 3] {
    let nx = (px[0] - sphere.center_px[0]) / sphere.radius_px;
    let ny = -(px[1] - sphere.center_px[1]) / sphere.radius_px;
    let len2 = nx * nx + ny * ny;
    let (nx, ny, nz) = if len2 >= 1.0 {
        let l = len2.sqrt();
        (nx / l, ny / l, 0.0)
    } else {
        (nx, ny, (1.0 - len2).sqrt())
    };
    [2.0 * nz * nx, 2.0 * nz * ny, 2.0 * nz * nz - 1.0]
}

/// The angle between two directions, degrees.
pub fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    let nb = b.iter().map(|x| x * x).sum::<f64>().sqrt();
    (dot / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees()
}

/// One calibrated light.
#[derive(Debug, Clone, PartialEq)]
pub struct LightEstimate {
    /// The chrome image.
    pub file: String,
    pub highlight: Highlight,
    /// Unit direction, camera frame.
    pub dir: [f64; 3],
    /// The folder's own direction for this image, if it lists one.
    pub reference: Option<[f64; 3]>,
}

impl LightEstimate {
    /// Angle to the reference direction, degrees.
    pub fn error_deg(&self) -> Option<f64> {
        self.reference.map(|r| angle_deg(self.dir, r))
    }
}

/// Light directions of a chrome-sphere capture.
#[derive(Debug, Clone, PartialEq)]
pub struct LightCalibration {
    pub sphere: Sphere,
    pub lights: Vec<LightEstimate>,
}

/// A chrome image: its name, path and the folder's direction for it.
type ChromeImage = (String, PathBuf, Option<[f64; 3]>);

/// The images of a chrome folder, in the order of its table (capture.csv or
/// `.lp`, whose directions become the references), else every image file
/// but the mask, sorted by name.
fn chrome_images(dir: &Path, mask: &Path) -> Result<Vec<ChromeImage>, CalibrateError> {
    if let Ok(rig) = FolderRig::open(dir, None) {
        return Ok(rig
            .frames()
            .iter()
            .zip(rig.files())
            .map(|(f, p)| {
                let reference = match f.light {
                    FrameLight::Dome { dir } => Some(dir),
                    FrameLight::Rig { .. } => None,
                };
                (f.label.clone(), p.clone(), reference)
            })
            .collect());
    }
    let mask = std::fs::canonicalize(mask).unwrap_or_else(|_| mask.to_path_buf());
    let rd = std::fs::read_dir(dir).map_err(|err| CalibrateError::Io {
        path: dir.to_path_buf(),
        err,
    })?;
    let mut out = Vec::new();
    for e in rd.flatten() {
        let p = e.path();
        let img = p.extension().is_some_and(|x| {
            ["png", "tif", "tiff", "tga", "jpg", "jpeg"]
                .iter()
                .any(|k| x.eq_ignore_ascii_case(k))
        });
        let is_mask = std::fs::canonicalize(&p).is_ok_and(|c| c == mask);
        if img && !is_mask && p.is_file() {
            let name = e.file_name().to_string_lossy().into_owned();
            out.push((name, p, None));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    if out.is_empty() {
        return Err(invalid(dir.display().to_string(), "holds no images"));
    }
    Ok(out)
}

/// Calibrate the lights of a chrome-sphere folder; the mask defaults to
/// `mask.png` in the folder.
pub fn calibrate_lights(
    dir: &Path,
    mask: Option<&Path>,
) -> Result<LightCalibration, CalibrateError> {
    let default_mask = dir.join("mask.png");
    let mask_path = mask.unwrap_or(&default_mask);
    let mask_img = image::open(mask_path)
        .map_err(|e| {
            invalid(
                mask_path.display().to_string(),
                format!("cannot read the sphere mask: {e}"),
            )
        })?
        .to_luma8();
    let sphere = fit_sphere(&mask_img)
        .map_err(|e| invalid(mask_path.display().to_string(), e.to_string()))?;
    let images = chrome_images(dir, mask_path)?;
    let lights = images
        .par_iter()
        .map(|(name, path, reference)| {
            let img = load_image_linear(path, None)?;
            if (img.width, img.height) != mask_img.dimensions() {
                return Err(invalid(
                    path.display().to_string(),
                    format!(
                        "is {}x{}, the mask is {}x{}",
                        img.width,
                        img.height,
                        mask_img.width(),
                        mask_img.height()
                    ),
                ));
            }
            let highlight = find_highlight(&img, &sphere)
                .map_err(|e| invalid(path.display().to_string(), e.to_string()))?;
            Ok(LightEstimate {
                file: name.clone(),
                dir: reflect_light(&sphere, highlight.px),
                highlight,
                reference: *reference,
            })
        })
        .collect::<Result<Vec<_>, CalibrateError>>()?;
    Ok(LightCalibration { sphere, lights })
}

/// The image names of a capture folder's table, in order (for writing the
/// lights of the objects captured on the same dome).
pub fn table_names(dir: &Path) -> Result<Vec<String>, CalibrateError> {
    let rig = FolderRig::open(dir, None)?;
    Ok(rig.frames().iter().map(|f| f.label.clone()).collect())
}

/// Write `names[i]` lit from `dirs[i]`: an RTI `.lp` file when `path` ends
/// in `.lp`, else a `capture.csv` in dome form.
pub fn write_lights(
    path: &Path,
    names: &[String],
    dirs: &[[f64; 3]],
) -> Result<(), CalibrateError> {
    if names.len() != dirs.len() {
        return Err(invalid(
            path.display().to_string(),
            format!("{} names for {} lights", names.len(), dirs.len()),
        ));
    }
    let bytes = if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("lp"))
    {
        let mut s = format!("{}\n", names.len());
        for (n, d) in names.iter().zip(dirs) {
            s += &format!("{n} {:.6} {:.6} {:.6}\n", d[0], d[1], d[2]);
        }
        s.into_bytes()
    } else {
        let frames: Vec<FrameInfo> = dirs
            .iter()
            .map(|&dir| FrameInfo {
                label: String::new(),
                light: FrameLight::Dome { dir },
                intensity: None,
                exposure_s: None,
            })
            .collect();
        let rows: Vec<(&str, &FrameInfo)> = names.iter().map(String::as_str).zip(&frames).collect();
        capture_table(path, &rows)?
    };
    crate::fsutil::write_atomic(path, &bytes).map_err(|err| CalibrateError::Io {
        path: path.to_path_buf(),
        err,
    })
}

// ---------------------------------------------------------------------------
// CLI

/// `abtf-inspect calibrate`.
#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    pub what: CalibrateCommand,
}

#[derive(clap::Subcommand, Debug)]
pub enum CalibrateCommand {
    /// The turntable's rotation centre from a rig-form capture folder.
    Center {
        /// A rig-form capture folder of a part turned on the turntable.
        capture_dir: PathBuf,
        /// Profile for geometry defaults (when the folder has no capture.toml).
        #[arg(long)]
        profile: Option<String>,
        /// LED polar angle whose frames are registered (default: the LED nearest the zenith).
        #[arg(long)]
        theta: Option<f64>,
        /// Largest expected distance of the true centre from the folder's current one, px.
        #[arg(long, default_value_t = 16.0)]
        max_offset_px: f64,
        /// Write the estimate into the folder's capture.toml (rotation_center_px).
        #[arg(long)]
        write: bool,
    },
    /// Light directions from a chrome-sphere capture (dome form).
    Lights {
        /// A dome-form capture folder of a chrome sphere.
        chrome_dir: PathBuf,
        /// Sphere mask (white = sphere); default: mask.png in the folder.
        #[arg(long)]
        mask: Option<PathBuf>,
        /// Write the lights: FILE.lp (RTI) or FILE.csv (capture.csv, dome form).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Name the lights after this capture folder's images (same dome, same order).
        #[arg(long)]
        names_from: Option<PathBuf>,
        /// Reference lights to compare with (.lp or a capture folder; default: the chrome folder's own table).
        #[arg(long)]
        compare: Option<PathBuf>,
    },
}

/// Directions of a reference `.lp` file or capture folder, in table order.
fn reference_dirs(path: &Path) -> Result<Vec<[f64; 3]>, CalibrateError> {
    if path.is_file() {
        let text = std::fs::read_to_string(path).map_err(|err| CalibrateError::Io {
            path: path.to_path_buf(),
            err,
        })?;
        return parse_lp_dirs(&text).map_err(|why| invalid(path.display().to_string(), why));
    }
    let rig = FolderRig::open(path, None)?;
    rig.frames()
        .iter()
        .map(|f| match f.light {
            FrameLight::Dome { dir } => Ok(dir),
            FrameLight::Rig { .. } => {
                Err(invalid(path.display().to_string(), "is not a dome capture"))
            }
        })
        .collect()
}

/// The unit directions of an `.lp` text (`N`, then `file x y z` lines).
fn parse_lp_dirs(text: &str) -> Result<Vec<[f64; 3]>, String> {
    let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
    let n: usize = lines
        .next()
        .and_then(|l| l.parse().ok())
        .ok_or("first line is not a light count")?;
    let mut out = Vec::with_capacity(n);
    for l in lines {
        let t: Vec<&str> = l.split_whitespace().collect();
        if t.len() < 4 {
            return Err(format!("`{l}` is not `file x y z`"));
        }
        let mut v = [0.0f64; 3];
        for (k, s) in t[t.len() - 3..].iter().enumerate() {
            v[k] = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
        }
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if !(len.is_finite() && len > 0.0) {
            return Err(format!("`{l}`: zero or non-finite vector"));
        }
        out.push(v.map(|c| c / len));
    }
    if out.len() != n {
        return Err(format!("announces {n} lights, lists {}", out.len()));
    }
    Ok(out)
}

/// Run `abtf-inspect calibrate ...`, printing the results.
pub fn run_cli(args: &CalibrateArgs) -> anyhow::Result<()> {
    match &args.what {
        CalibrateCommand::Center {
            capture_dir,
            profile,
            theta,
            max_offset_px,
            write,
        } => {
            let profile = profile.as_deref().map(Profile::resolve).transpose()?;
            let opts = CenterOptions {
                max_offset_px: *max_offset_px,
                ..CenterOptions::default()
            };
            let (est, source) =
                rotation_center_of_folder(capture_dir, profile.as_ref(), *theta, &opts)?;
            println!(
                "rotation centre of {}: [{:.3}, {:.3}] px (was [{:.3}, {:.3}]), from {source}, {} registered pairs of turntable steps; RMS residual {:.3} px",
                capture_dir.display(),
                est.center_px[0],
                est.center_px[1],
                est.start_px[0],
                est.start_px[1],
                est.steps.len(),
                est.rms_residual_px
            );
            for s in &est.steps {
                println!(
                    "  rotary {:>7.2}° against {:>7.2}°: shift ({:+.3}, {:+.3}) px, residual ({:+.3}, {:+.3}) px, rotation {:+.3}°, ncc {:.3}",
                    s.rotary_deg,
                    s.from_deg,
                    s.shift_px[0],
                    s.shift_px[1],
                    s.residual_px[0],
                    s.residual_px[1],
                    s.rotation_deg,
                    s.ncc
                );
            }
            if *write {
                let warning = write_rotation_center(capture_dir, est.center_px)?;
                println!(
                    "wrote rotation_center_px to {}",
                    capture_dir.join(CAPTURE_TOML).display()
                );
                if let Some(w) = warning {
                    eprintln!("warning: {w}");
                }
            } else {
                println!(
                    "(pass --write to store it in {}, or set rig.rotation_center_px in the profile)",
                    capture_dir.join(CAPTURE_TOML).display()
                );
            }
            Ok(())
        }
        CalibrateCommand::Lights {
            chrome_dir,
            mask,
            out,
            names_from,
            compare,
        } => {
            let mut cal = calibrate_lights(chrome_dir, mask.as_deref())?;
            if let Some(c) = compare {
                let refs = reference_dirs(c)?;
                if refs.len() != cal.lights.len() {
                    anyhow::bail!(
                        "{} lists {} lights, {} has {} images",
                        c.display(),
                        refs.len(),
                        chrome_dir.display(),
                        cal.lights.len()
                    );
                }
                for (l, r) in cal.lights.iter_mut().zip(refs) {
                    l.reference = Some(r);
                }
            }
            let s = &cal.sphere;
            println!(
                "sphere: centre ({:.2}, {:.2}) px, radius {:.2} px (circle fit RMS {:.2} px over {} edge points)",
                s.center_px[0], s.center_px[1], s.radius_px, s.fit_rms_px, s.edge_points
            );
            let mut errs = Vec::new();
            for l in &cal.lights {
                let (theta, phi) = theta_phi(l.dir);
                let err = l
                    .error_deg()
                    .map(|e| {
                        errs.push(e);
                        format!(", {e:.2}° from the reference")
                    })
                    .unwrap_or_default();
                println!(
                    "  {}: highlight ({:.1}, {:.1}) px ({} px), light ({:+.4}, {:+.4}, {:+.4}), θ {theta:.1}° φ {phi:.1}°{err}",
                    l.file,
                    l.highlight.px[0],
                    l.highlight.px[1],
                    l.highlight.pixels,
                    l.dir[0],
                    l.dir[1],
                    l.dir[2]
                );
            }
            if !errs.is_empty() {
                let mean = errs.iter().sum::<f64>() / errs.len() as f64;
                let max = errs.iter().copied().fold(0.0, f64::max);
                println!(
                    "angular error: mean {mean:.2}°, max {max:.2}° over {} lights",
                    errs.len()
                );
            }
            if let Some(out) = out {
                let names = match names_from {
                    Some(d) => table_names(d)?,
                    None => cal.lights.iter().map(|l| l.file.clone()).collect(),
                };
                let dirs: Vec<[f64; 3]> = cal.lights.iter().map(|l| l.dir).collect();
                write_lights(out, &names, &dirs)?;
                println!("wrote {} lights to {}", dirs.len(), out.display());
                if out.file_name().is_some_and(|n| n == CAPTURE_CSV) {
                    println!("  (a capture folder's table: build it with `abtf-inspect build`)");
                }
            }
            Ok(())
        }
    }
}

/// θ (from the normal) and φ (counter-clockwise from +x) of a direction, degrees.
fn theta_phi(d: [f64; 3]) -> (f64, f64) {
    let theta = d[2].clamp(-1.0, 1.0).acos().to_degrees();
    let phi = d[1].atan2(d[0]).to_degrees().rem_euclid(360.0);
    (theta, phi)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The chrome sphere of samples/psm-chrome (real photographs).
    fn chrome_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/psm-chrome")
    }

    #[test]
    fn reflection_of_the_sphere_top_is_the_view() {
        let s = Sphere {
            center_px: [10.0, 10.0],
            radius_px: 5.0,
            fit_rms_px: 0.0,
            edge_points: 0,
        };
        let l = reflect_light(&s, [10.0, 10.0]);
        assert!(angle_deg(l, [0.0, 0.0, 1.0]) < 1e-9, "{l:?}");
        // A normal 22.5° toward +x (image right) reflects light from 45°.
        let x = 10.0 + 5.0 * 22.5f64.to_radians().sin();
        let l = reflect_light(&s, [x, 10.0]);
        let want = [45f64.to_radians().sin(), 0.0, 45f64.to_radians().cos()];
        assert!(angle_deg(l, want) < 1e-9, "{l:?}");
        // Image up (smaller y) is camera +y.
        let l = reflect_light(&s, [10.0, 8.0]);
        assert!(l[1] > 0.0 && l[0].abs() < 1e-12, "{l:?}");
    }

    #[test]
    fn circle_fit_of_a_drawn_disc() {
        let (cx, cy, r) = (41.3, 37.8, 23.6);
        let mask = image::GrayImage::from_fn(90, 80, |x, y| {
            let d = (f64::from(x) - cx).hypot(f64::from(y) - cy);
            image::Luma([if d <= r { 255 } else { 0 }])
        });
        let s = fit_sphere(&mask).unwrap();
        assert!(
            (s.center_px[0] - cx).abs() < 0.1 && (s.center_px[1] - cy).abs() < 0.1,
            "centre {:?}, want ({cx}, {cy})",
            s.center_px
        );
        assert!(
            (s.radius_px - r).abs() < 0.3,
            "radius {}, want {r}",
            s.radius_px
        );
        assert!(fit_sphere(&image::GrayImage::new(10, 10)).is_err());
    }

    /// A rendered mirror sphere lit by small lights at known directions:
    /// the method itself, without the reference's own error.
    #[test]
    fn rendered_mirror_sphere_gives_back_its_lights() {
        let (cx, cy, r) = (60.4, 55.7, 41.3);
        let (w, h) = (128u32, 112u32);
        let mask = image::GrayImage::from_fn(w, h, |x, y| {
            let d = (f64::from(x) - cx).hypot(f64::from(y) - cy);
            image::Luma([if d <= r { 255 } else { 0 }])
        });
        let sphere = fit_sphere(&mask).unwrap();
        for (theta, phi) in [(0.0f64, 0.0f64), (20.0, 30.0), (40.0, 135.0), (55.0, 250.0)] {
            let (st, ct) = theta.to_radians().sin_cos();
            let (sp, cp) = phi.to_radians().sin_cos();
            let l = [st * cp, st * sp, ct];
            let mut img = ImageF32::new(w, h, 1);
            for y in 0..h {
                for x in 0..w {
                    let p = [f64::from(x), f64::from(y)];
                    let inside = (p[0] - cx).hypot(p[1] - cy) < r;
                    let s = Sphere {
                        center_px: [cx, cy],
                        radius_px: r,
                        fit_rms_px: 0.0,
                        edge_points: 0,
                    };
                    // A light 3° across (Gaussian), on a dim sphere.
                    let v = if inside {
                        let a = angle_deg(reflect_light(&s, p), l);
                        0.02 + (-(a / 3.0).powi(2)).exp()
                    } else {
                        0.0
                    };
                    let i = img.index(x, y);
                    img.data[i] = v as f32;
                }
            }
            let hl = find_highlight(&img, &sphere).unwrap();
            let got = reflect_light(&sphere, hl.px);
            let e = angle_deg(got, l);
            assert!(
                e < 0.5,
                "light θ {theta}° φ {phi}°: estimated {got:?}, {e:.3}° off"
            );
        }
    }

    /// On the real chrome sphere the directions differ from the shipped
    /// chrome.lp (which psm-cat's cat.lp repeats) by 1.2°-8.5°, mean 3.1°
    /// (measured; see docs/rigs.md): the shipped directions put several
    /// highlights up to 9 px beside the visible blob, so this bounds the
    /// agreement rather than the method (the rendered test does that).
    #[test]
    fn chrome_sphere_lights_are_near_the_shipped_lp() {
        let cal = calibrate_lights(&chrome_dir(), None).unwrap();
        assert_eq!(cal.lights.len(), 12);
        let s = cal.sphere;
        assert!(
            (s.center_px[0] - 253.3).abs() < 1.0 && (s.center_px[1] - 147.8).abs() < 1.0,
            "sphere {s:?}"
        );
        let mut sum = 0.0;
        for l in &cal.lights {
            let e = l.error_deg().expect("reference from capture.csv");
            sum += e;
            assert!(
                e < 10.0,
                "{}: {e:.2}° from chrome.lp ({:?} vs {:?})",
                l.file,
                l.dir,
                l.reference
            );
        }
        let mean = sum / 12.0;
        assert!(mean < 4.0, "mean angular error {mean:.2}°");
        let refs = reference_dirs(&chrome_dir().join("chrome.lp")).unwrap();
        assert_eq!(refs.len(), 12);
    }

    #[test]
    fn lights_write_as_lp_and_dome_csv() {
        let tmp = tempfile::tempdir().unwrap();
        let names = vec!["a.png".to_string(), "b c.png".to_string()];
        let dirs = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]];
        let lp = tmp.path().join("x.lp");
        write_lights(&lp, &names, &dirs).unwrap();
        let back = parse_lp_dirs(&std::fs::read_to_string(&lp).unwrap()).unwrap();
        assert!(angle_deg(back[1], dirs[1]) < 1e-4);
        let csv = tmp.path().join(CAPTURE_CSV);
        write_lights(&csv, &names, &dirs).unwrap();
        let text = std::fs::read_to_string(&csv).unwrap();
        assert!(text.starts_with("file,light_x,light_y,light_z\n"), "{text}");
        assert!(text.contains("b c.png,0.6,0,0.8"), "{text}");
    }

    /// The virtual rig with its turntable axis off the image centre: the
    /// centre is found from the frames alone, starting at the image centre.
    #[test]
    fn rotation_center_of_an_off_centre_virtual_rig() {
        use crate::rig::sim::SimRig;
        let text = include_str!("../profiles/quick.toml")
            .replace(
                "rotation_center_px = [95.5, 95.5]",
                "rotation_center_px = [98.3, 92.6]",
            )
            .replace("roi_px = [32, 32, 128, 128]", "roi_px = [40, 30, 112, 112]");
        let profile = Profile::from_toml_str(&text, Path::new("off-centre.toml")).unwrap();
        let truth = profile.rig.rotation_center_px;
        let sim = SimRig::new(&profile, "C-1", 5, vec![]).unwrap();
        // LED 0 (θ 4.5°) at every turntable step.
        let frames: Vec<RotaryFrame> = (0..profile.rotary_count())
            .map(|r| {
                let i = sim.frame_index(0, r).unwrap();
                RotaryFrame {
                    rotary_deg: profile.rig.rotary_deg[r],
                    image: sim.load(i).unwrap(),
                }
            })
            .collect();
        let start = [95.5, 95.5];
        let est = estimate_rotation_center(&frames, start, &CenterOptions::default()).unwrap();
        let err = (est.center_px[0] - truth[0]).hypot(est.center_px[1] - truth[1]);
        assert!(
            err < 0.15 && est.rms_residual_px < 0.2,
            "estimated {:?}, true {truth:?}: {err:.3} px off (steps {:?})",
            est.center_px,
            est.steps
        );
        // Too little rotation is refused.
        let e = estimate_rotation_center(&frames[..1], start, &CenterOptions::default());
        assert!(e.is_err());
        let small: Vec<RotaryFrame> = frames[..2]
            .iter()
            .cloned()
            .map(|mut f| {
                f.rotary_deg /= 10.0;
                f
            })
            .collect();
        let e = estimate_rotation_center(&small, start, &CenterOptions::default());
        assert!(
            e.err()
                .is_some_and(|e| e.to_string().contains("too little rotation"))
        );
    }

    #[test]
    fn rotation_center_of_the_conformance_capture() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/rig-conformance");
        let (est, source) =
            rotation_center_of_folder(&dir, None, None, &CenterOptions::default()).unwrap();
        assert_eq!(
            source,
            CenterSource::Combined {
                theta1_deg: 10.0,
                theta2_deg: 40.0
            }
        );
        let err = (est.center_px[0] - 47.5).hypot(est.center_px[1] - 47.5);
        assert!(
            err < 0.1,
            "estimated {:?}, the folder was made about [47.5, 47.5]",
            est.center_px
        );
    }

    /// Relative RMS residual of a Lambertian (photometric-stereo) fit of
    /// the psm-cat images, inside the mask, over pixels neither shadowed
    /// nor saturated in any image: a check of a light set that does not
    /// depend on the chrome sphere. Prints only.
    fn lambertian_residual(dir: &Path, lights: &[[f64; 3]]) -> (f64, usize) {
        let rig = FolderRig::open(dir, None).unwrap();
        let imgs: Vec<ImageF32> = (0..rig.frames().len())
            .map(|i| rig.load(i).unwrap())
            .collect();
        let mask = image::open(dir.join("mask.png")).unwrap().to_luma8();
        let (w, ch) = (imgs[0].width as usize, imgs[0].channels as usize);
        let mut m = [[0.0f64; 3]; 3];
        for l in lights {
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] += l[i] * l[j];
                }
            }
        }
        let (mut num, mut den, mut n) = (0.0, 0.0, 0usize);
        for (x, y, p) in mask.enumerate_pixels() {
            if p.0[0] < 128 {
                continue;
            }
            let k = (y as usize * w + x as usize) * ch;
            let v: Vec<f64> = imgs
                .iter()
                .map(|im| {
                    im.data[k..k + ch]
                        .iter()
                        .map(|&a| f64::from(a))
                        .sum::<f64>()
                        / ch as f64
                })
                .collect();
            if v.iter().any(|&a| !(0.02..=0.95).contains(&a)) {
                continue;
            }
            let mut b = [0.0; 3];
            for (l, &a) in lights.iter().zip(&v) {
                for i in 0..3 {
                    b[i] += l[i] * a;
                }
            }
            let g = solve3(m, b).unwrap();
            for (l, &a) in lights.iter().zip(&v) {
                num += (a - (l[0] * g[0] + l[1] * g[1] + l[2] * g[2])).powi(2);
                den += a * a;
            }
            n += 1;
        }
        ((num / den).sqrt(), n)
    }

    #[test]
    #[ignore = "measurement: prints the Lambertian fit residual of psm-cat under both light sets"]
    fn measure_cat_lights_consistency() {
        let cal = calibrate_lights(&chrome_dir(), None).unwrap();
        let cat = Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/psm-cat");
        let ours: Vec<[f64; 3]> = cal.lights.iter().map(|l| l.dir).collect();
        let shipped = reference_dirs(&cat.join("cat.lp")).unwrap();
        let (a, n) = lambertian_residual(&cat, &shipped);
        let (b, _) = lambertian_residual(&cat, &ours);
        println!(
            "psm-cat Lambertian fit over {n} px: relative RMS residual {a:.4} with cat.lp, {b:.4} with the chrome-sphere lights"
        );
        for k in 0..ours.len() {
            let mut mixed = shipped.clone();
            mixed[k] = ours[k];
            let (c, _) = lambertian_residual(&cat, &mixed);
            println!(
                "  light {k:2}: {:.2}° apart; residual {c:.4} with only this one from the sphere",
                angle_deg(ours[k], shipped[k])
            );
        }
    }
}
