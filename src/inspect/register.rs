//! Rigid sub-pixel registration of a sample image to a golden image.
//!
//! Why: a part is never put on the turntable exactly where the golden part
//! was (a shift of several pixels, a rotation of a few degrees), and the
//! inspection compares golden and sample ABTFs pixel by pixel and situation by
//! situation. A residual misalignment of a few tenths of a pixel on a sharp
//! edge already looks like damage, so the placement error must be found to
//! about 0.1 px and 0.05° and then removed from every plane of the sample
//! ([`warp_rigid`]). A part that cannot be registered (wrong part, empty
//! turntable) must stop the inspection with a clear reason rather than produce
//! a bogus transform that would turn into a wall of false defects.
//!
//! # Convention
//!
//! [`Rigid`] is named destination-from-source (DESIGN.md): the registration
//! result is `golden_from_sample`, which maps a sample pixel s to the golden
//! pixel g that shows the same part point:
//!
//! g = c + M(R)(s − c) + (dx, dy),  M(R) = [[cos R, sin R], [−sin R, cos R]],
//!
//! with c = ((w − 1)/2, (h − 1)/2) the image centre, in pixel coordinates
//! (x right, y down, pixel (i, j) centred at (i, j)). M is the turntable matrix
//! of DESIGN.md, so a positive R turns the picture counter-clockwise on screen:
//! a point right of the centre moves up. The real rotation centre of the
//! turntable lies near, not at, c; a rotation about any other point is the same
//! rotation about c plus a shift, so nothing is lost by fixing c.
//!
//! # Method
//!
//! 1. Representation: channels are averaged to one plane and non-finite
//!    pixels are masked out. Each image is normalized to zero mean and unit
//!    variance over its valid pixels, and the gain and offset between them are
//!    re-fitted on the current overlap at every iteration, so a global
//!    brightness change (LED drift) does not bias the geometry.
//!    [`Representation::GradientMagnitude`] registers gradient magnitudes
//!    instead, which also ignores smooth shading differences.
//! 2. Gaussian pyramid: 5-tap binomial blur (normalized over valid pixels),
//!    decimation by two keeping even pixels (so level-l pixel i sits at
//!    full-resolution 2^l·i), down to a top level of at least 24 px.
//! 3. Coarse search at the top level: normalized correlation at every whole
//!    top-level pixel shift within ±`max_shift_px` and at rotations spaced so
//!    that the image corners move at most half a top-level pixel between
//!    neighbours, over ±`max_rotation_deg`. The three best local maxima are
//!    refined at the top level and the best one goes on, so a texture with a
//!    near-repeat does not capture the estimate.
//! 4. Inverse-compositional Gauss–Newton (Baker & Matthews 2004, "Lucas-Kanade
//!    20 years on") on (R, dx, dy), level by level, with Catmull-Rom bicubic
//!    sampling of the sample; the template (golden) gradients and Jacobian are
//!    computed once per level. Pixels whose sample position falls outside the
//!    sample, or next to a masked pixel, get zero weight. Robustness by IRLS:
//!    Huber weights (k = 1.345 σ) on the coarser levels, Tukey's biweight
//!    (c = 4.685 σ) at the finest, with σ = 1.4826 · median |residual|.
//!    A defect that covers a few percent of the image then carries no weight
//!    in the final estimate.
//!
//! # Failure
//!
//! [`register`] returns a [`RegisterError`] rather than a transform when the
//! images differ in size or are too small, when an image is (nearly) uniform,
//! when the final normalized correlation of the intensities is below
//! `min_ncc`, when the estimate lies outside the search bounds, when the
//! images overlap too little after alignment, or when the texture does not
//! constrain all three parameters (1-D stripes). It never returns NaN and
//! never panics on bad input.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::image_buf::ImageF32;
use crate::inspect::angular::AngularEstimate;
pub use crate::profile::Resample;
use crate::resample::ResampleError;

/// Images smaller than this (either side) are refused: too few pixels to tell
/// a shift from noise.
const MIN_SIDE: u32 = 16;
/// The pyramid stops before a level's shorter side drops below this.
const TOP_MIN_SIDE: usize = 24;
/// Number of coarse-search maxima refined at the top level.
const CANDIDATES: usize = 3;
/// Floor of the robust residual scale, in units of the golden's standard
/// deviation: below it the residual is interpolation error, not noise, and a
/// smaller scale would let Tukey's weights reject good pixels.
const MIN_SIGMA: f64 = 0.01;
/// Gauss–Newton stops when no image point moves by more than this (pixels of
/// the level).
const STEP_TOL_PX: f64 = 1e-3;
/// Sample positions this far outside the hull of the pixel centres still
/// count as inside (rounding of the affine stepping).
const EDGE_EPS: f64 = 1e-6;

// ---------------------------------------------------------------------------
// Rigid transform
// ---------------------------------------------------------------------------

/// A rigid transform about the image centre c, destination-from-source:
/// p' = c + M(R)(p − c) + (dx, dy), M(R) = [[cos R, sin R], [−sin R, cos R]]
/// in pixel coordinates (x right, y down). Positive `rotation_deg` is
/// counter-clockwise on screen, as the turntable convention of DESIGN.md.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rigid {
    /// Shift along image x (right), pixels.
    pub dx_px: f64,
    /// Shift along image y (down), pixels.
    pub dy_px: f64,
    /// Rotation about the image centre, degrees, counter-clockwise on screen.
    pub rotation_deg: f64,
}

impl Default for Rigid {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Rigid {
    /// The transform that maps every pixel to itself.
    pub const IDENTITY: Rigid = Rigid {
        dx_px: 0.0,
        dy_px: 0.0,
        rotation_deg: 0.0,
    };

    pub fn new(dx_px: f64, dy_px: f64, rotation_deg: f64) -> Self {
        Self {
            dx_px,
            dy_px,
            rotation_deg,
        }
    }

    /// The centre c = ((w − 1)/2, (h − 1)/2) every [`Rigid`] of a w × h image
    /// turns about.
    pub fn image_center(width: u32, height: u32) -> [f64; 2] {
        [
            (f64::from(width) - 1.0) / 2.0,
            (f64::from(height) - 1.0) / 2.0,
        ]
    }

    /// (cos R, sin R).
    fn cos_sin(&self) -> (f64, f64) {
        let (s, c) = self.rotation_deg.to_radians().sin_cos();
        (c, s)
    }

    /// M(R) as rows: [[cos R, sin R], [−sin R, cos R]].
    pub fn matrix(&self) -> [[f64; 2]; 2] {
        let (c, s) = self.cos_sin();
        [[c, s], [-s, c]]
    }

    /// p' = c + M(R)(p − c) + (dx, dy).
    pub fn apply(&self, c: [f64; 2], p: [f64; 2]) -> [f64; 2] {
        let (cos, sin) = self.cos_sin();
        let (ux, uy) = (p[0] - c[0], p[1] - c[1]);
        [
            c[0] + cos * ux + sin * uy + self.dx_px,
            c[1] - sin * ux + cos * uy + self.dy_px,
        ]
    }

    /// The inverse about the same centre: `golden_from_sample.inverse()` is
    /// `sample_from_golden`. R' = −R, t' = −M(−R) t.
    pub fn inverse(&self) -> Rigid {
        let (cos, sin) = self.cos_sin();
        // M(−R) = [[cos, −sin], [sin, cos]].
        let (tx, ty) = (self.dx_px, self.dy_px);
        Rigid {
            dx_px: -(cos * tx - sin * ty),
            dy_px: -(sin * tx + cos * ty),
            rotation_deg: -self.rotation_deg,
        }
    }

    /// `self ∘ inner`: apply `inner` first, then `self` (both about the same
    /// centre), e.g. `golden_from_sample.compose(&sample_from_x)` is
    /// `golden_from_x`. R = R_self + R_inner, t = M(R_self) t_inner + t_self.
    pub fn compose(&self, inner: &Rigid) -> Rigid {
        let (cos, sin) = self.cos_sin();
        let (tx, ty) = (inner.dx_px, inner.dy_px);
        Rigid {
            dx_px: cos * tx + sin * ty + self.dx_px,
            dy_px: -sin * tx + cos * ty + self.dy_px,
            rotation_deg: self.rotation_deg + inner.rotation_deg,
        }
    }

    /// The largest distance, over the four corners of a `width` × `height`
    /// image, between where `self` and `other` send a corner: a one-number
    /// size of the difference between two transforms, in pixels.
    pub fn max_corner_distance(&self, other: &Rigid, width: u32, height: u32) -> f64 {
        let c = Self::image_center(width, height);
        let (xm, ym) = (
            f64::from(width.max(1)) - 1.0,
            f64::from(height.max(1)) - 1.0,
        );
        [[0.0, 0.0], [xm, 0.0], [0.0, ym], [xm, ym]]
            .iter()
            .map(|&p| {
                let a = self.apply(c, p);
                let b = other.apply(c, p);
                (a[0] - b[0]).hypot(a[1] - b[1])
            })
            .fold(0.0, f64::max)
    }
}

// ---------------------------------------------------------------------------
// Options, results, errors
// ---------------------------------------------------------------------------

/// What the registration aligns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Representation {
    /// Normalized intensity (gain and offset re-fitted every iteration).
    Intensity,
    /// Gradient magnitude of the lightly smoothed intensity: ignores offsets
    /// and smooth shading, at the cost of some noise.
    GradientMagnitude,
    /// ln(v − min + ε), ε = [`LOG_EPS`] × (mean − min): compresses bright
    /// highlights, so that the darker texture weighs as much as they do;
    /// invariant to a gain and an offset like the intensity.
    LogIntensity,
}

/// ε of [`Representation::LogIntensity`], relative to the image's mean
/// above its minimum.
pub const LOG_EPS: f64 = 0.05;

/// Search bounds, acceptance thresholds and method switches of [`register`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisterOptions {
    /// Largest |dx| and |dy| searched and accepted, pixels.
    pub max_shift_px: f64,
    /// Largest |rotation| searched and accepted, degrees.
    pub max_rotation_deg: f64,
    /// Smallest normalized correlation of the aligned intensities accepted.
    /// Measured on the synthetic tests: a matching part with 2-4 % noise
    /// scores 0.998-1.0, with a bright defect on 1.6 % of the image 0.86; an
    /// unrelated texture 0.21, an empty turntable with sensor noise 0.02.
    pub min_ncc: f64,
    /// Smallest fraction of golden pixels that must see a valid sample pixel
    /// after alignment (and the smallest fraction of finite pixels per image).
    pub min_overlap: f64,
    /// Most pyramid levels (the pyramid also stops before a level's shorter
    /// side drops below 24 px).
    pub max_levels: u32,
    /// Most Gauss–Newton iterations per level and robust phase.
    pub max_iterations: u32,
    pub representation: Representation,
    /// Huber, then Tukey weights (IRLS) so defects do not pull the estimate.
    pub robust: bool,
    /// Smallest ratio of the smallest to the largest eigenvalue of the
    /// Gauss–Newton Hessian (rotation scaled to pixels at the RMS radius)
    /// accepted. The Hessian is the cross Hessian of golden and aligned sample
    /// gradients, so noise does not count as texture. Measured: fBm 0.59-0.84,
    /// brushed streaks (32 px along, 3 px across) 0.017, perfect stripes
    /// 2.5e-5 (2 % noise) to 1e-4 (5 % noise).
    pub min_conditioning: f64,
    /// Below this [`RegistrationResult::rotation_conditioning`] the image
    /// does not pin the rotation, and [`register_with_angular`] asks the
    /// angular response (`inspect::angular`) instead.
    #[serde(default = "default_min_rotation_conditioning")]
    pub min_rotation_conditioning: f64,
    /// Smallest normalized correlation (the larger of plain and trimmed)
    /// accepted when the rotation comes from a confident angular estimate:
    /// the images then only have to fix the shift, and part-to-part
    /// micro-texture that the golden does not share lowers the correlation
    /// of a good part; an unrelated part has no confident angular estimate
    /// in the first place (its response does not match).
    #[serde(default = "default_min_ncc_angular")]
    pub min_ncc_angular: f64,
    /// Below this correlation (the larger of plain and trimmed) the image's
    /// rotation is in doubt whatever its conditioning: most of the image
    /// is then texture the parts do not share, and chance alignments of it
    /// pick the rotation. Measured on a symmetric ring under per-part
    /// brushing: plain 0.55, trimmed 0.79, rotation conditioning 0.18 at a
    /// rotation 7.6° off; matching parts with shared texture score
    /// 0.998-1.0, a bright defect on 1.6 % of the image 0.86 plain, a
    /// coating fault over a quarter of it 0.99 trimmed.
    #[serde(default = "default_min_ncc_trusted")]
    pub min_ncc_trusted: f64,
}

fn default_min_ncc_trusted() -> f64 {
    RegisterOptions::default().min_ncc_trusted
}

fn default_min_rotation_conditioning() -> f64 {
    RegisterOptions::default().min_rotation_conditioning
}

fn default_min_ncc_angular() -> f64 {
    RegisterOptions::default().min_ncc_angular
}

impl Default for RegisterOptions {
    fn default() -> Self {
        Self {
            max_shift_px: 16.0,
            max_rotation_deg: 5.0,
            min_ncc: 0.5,
            min_overlap: 0.5,
            max_levels: 6,
            max_iterations: 50,
            representation: Representation::Intensity,
            robust: true,
            min_conditioning: 1e-3,
            min_rotation_conditioning: 0.05,
            min_ncc_angular: 0.3,
            min_ncc_trusted: 0.9,
        }
    }
}

impl RegisterOptions {
    /// Bounds for parts scanned with `profile`: reference and sample are each
    /// placed within the profile's placement tolerance
    /// (`sim.placement_shift_px`, `sim.placement_rotation_deg`), so they can
    /// differ by twice it; a margin on top, never less than the defaults.
    pub fn for_profile(profile: &crate::profile::Profile) -> Self {
        let d = Self::default();
        Self {
            max_shift_px: d
                .max_shift_px
                .max(2.0 * profile.sim.placement_shift_px + 4.0),
            max_rotation_deg: d
                .max_rotation_deg
                .max(2.0 * profile.sim.placement_rotation_deg + 1.0)
                .min(45.0),
            ..d
        }
    }

    fn validate(&self) -> Result<(), RegisterError> {
        let bad = |name: &'static str, value: f64, why: &'static str| {
            Err(RegisterError::BadOption { name, value, why })
        };
        if !(self.max_shift_px.is_finite() && self.max_shift_px >= 0.0) {
            return bad("max_shift_px", self.max_shift_px, "must be finite and >= 0");
        }
        if !(self.max_rotation_deg.is_finite() && (0.0..=45.0).contains(&self.max_rotation_deg)) {
            return bad(
                "max_rotation_deg",
                self.max_rotation_deg,
                "must lie in [0, 45]",
            );
        }
        if !(self.min_ncc.is_finite() && (-1.0..=1.0).contains(&self.min_ncc)) {
            return bad("min_ncc", self.min_ncc, "must lie in [-1, 1]");
        }
        if !(self.min_overlap.is_finite() && self.min_overlap > 0.0 && self.min_overlap <= 1.0) {
            return bad("min_overlap", self.min_overlap, "must lie in (0, 1]");
        }
        if self.max_levels == 0 {
            return bad("max_levels", 0.0, "must be at least 1");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", 0.0, "must be at least 1");
        }
        if !(self.min_conditioning.is_finite() && self.min_conditioning >= 0.0) {
            return bad(
                "min_conditioning",
                self.min_conditioning,
                "must be finite and >= 0",
            );
        }
        if !(self.min_rotation_conditioning.is_finite() && self.min_rotation_conditioning >= 0.0) {
            return bad(
                "min_rotation_conditioning",
                self.min_rotation_conditioning,
                "must be finite and >= 0",
            );
        }
        if !(self.min_ncc_angular.is_finite() && (-1.0..=1.0).contains(&self.min_ncc_angular)) {
            return bad(
                "min_ncc_angular",
                self.min_ncc_angular,
                "must lie in [-1, 1]",
            );
        }
        Ok(())
    }
}

/// The outcome of a successful [`register`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationResult {
    /// Maps sample pixels to golden pixels (see [`Rigid`]).
    pub golden_from_sample: Rigid,
    /// RMS over the overlap of the difference of the two aligned intensity
    /// images, each normalized to zero mean and unit variance over the
    /// overlap: 0 for a perfect match, √2 for unrelated images. Equals
    /// √(2 (1 − ncc)).
    pub residual: f64,
    /// Normalized cross-correlation of the aligned intensities over the
    /// overlap (plain, unweighted; a defect lowers it slightly).
    pub ncc: f64,
    /// The same over the [`TRIM_KEEP`] of the overlap that agrees best with
    /// a linear fit (a defect's pixels are left out): what acceptance
    /// checks against `min_ncc` (with the plain one; the larger counts).
    pub trimmed_ncc: f64,
    /// Gauss–Newton iterations over all levels and candidates.
    pub iterations: u32,
    /// Fraction of golden pixels that see a valid sample pixel after alignment.
    pub overlap_fraction: f64,
    /// Conditioning of the final Hessian (see
    /// [`RegisterOptions::min_conditioning`]; of the shift alone when the
    /// rotation was fixed from the angular response).
    pub conditioning: f64,
    /// How well the image pins the rotation: the rotation's information
    /// left once the shift is solved (Schur complement of the cross
    /// Hessian, rotation as displacement at the RMS radius) over the mean
    /// information per shift axis. About 1 for texture shared in every
    /// direction, near 0 for a rotationally symmetric design under texture
    /// that differs from part to part.
    #[serde(default)]
    pub rotation_conditioning: f64,
    /// Where the rotation came from.
    #[serde(default)]
    pub rotation_source: RotationSource,
    /// The angular estimate, when one was made ([`register_with_angular`]
    /// makes it only where the image's rotation is in doubt).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angular: Option<AngularEstimate>,
}

/// The source of [`RegistrationResult`]'s rotation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationSource {
    /// Image registration (rotation, shift together).
    #[default]
    Image,
    /// The φ-shift of the angular response; the shift from the image at that
    /// rotation.
    Angular,
}

impl RotationSource {
    pub fn name(self) -> &'static str {
        match self {
            RotationSource::Image => "image",
            RotationSource::Angular => "angular",
        }
    }
}

/// Why a sample could not be registered to a golden image.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegisterError {
    #[error(
        "cannot register sample to golden: sizes differ (golden {golden_width}x{golden_height}, sample {sample_width}x{sample_height})"
    )]
    SizeMismatch {
        golden_width: u32,
        golden_height: u32,
        sample_width: u32,
        sample_height: u32,
    },
    #[error(
        "cannot register sample to golden: the {which} image holds {got} samples, {width}x{height}x{channels} needs {expected}"
    )]
    BadBuffer {
        which: &'static str,
        width: u32,
        height: u32,
        channels: u32,
        expected: usize,
        got: usize,
    },
    #[error(
        "cannot register sample to golden: images are {width}x{height}, registration needs at least {min}x{min} pixels"
    )]
    TooSmall { width: u32, height: u32, min: u32 },
    #[error(
        "cannot register sample to golden: only {:.1}% of the {which} image is finite, need {:.1}%",
        100.0 * fraction,
        100.0 * min
    )]
    Missing {
        which: &'static str,
        fraction: f64,
        min: f64,
    },
    #[error(
        "cannot register sample to golden: the {which} image has no texture (standard deviation {std:.3e} around mean {mean:.3e}; empty turntable?)"
    )]
    NoTexture {
        which: &'static str,
        std: f64,
        mean: f64,
    },
    #[error(
        "cannot register sample to golden: best normalized correlation {ncc:.2} is below {min_ncc} (wrong part or empty turntable?)"
    )]
    LowCorrelation { ncc: f64, min_ncc: f64 },
    #[error(
        "cannot register sample to golden: the estimate (dx {dx_px:.2} px, dy {dy_px:.2} px, rotation {rotation_deg:.3} deg) lies outside the search bounds (±{max_shift_px} px, ±{max_rotation_deg} deg; part misplaced beyond the allowed range?)"
    )]
    OutOfBounds {
        dx_px: f64,
        dy_px: f64,
        rotation_deg: f64,
        max_shift_px: f64,
        max_rotation_deg: f64,
    },
    #[error(
        "cannot register sample to golden: the aligned images overlap on {:.1}% of the golden image, need {:.1}%",
        100.0 * fraction,
        100.0 * min
    )]
    SmallOverlap { fraction: f64, min: f64 },
    #[error(
        "cannot register sample to golden: the texture constrains the transform poorly (conditioning {ratio:.1e} is below {min:.1e}; stripes without features along them?)"
    )]
    Degenerate { ratio: f64, min: f64 },
    #[error(
        "cannot register sample to golden: the iteration lost the overlap at pyramid level {level} (wrong part or empty turntable?)"
    )]
    Diverged { level: usize },
    #[error("cannot register sample to golden: option {name} = {value} is invalid ({why})")]
    BadOption {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
}

// ---------------------------------------------------------------------------
// Registration
// ---------------------------------------------------------------------------

/// Find `golden_from_sample` (see the module docs for method and failures).
///
/// Both images must have the same size; any channel count (channels are
/// averaged); non-finite pixels are treated as missing.
pub fn register(
    golden: &ImageF32,
    sample: &ImageF32,
    opts: &RegisterOptions,
) -> Result<RegistrationResult, RegisterError> {
    register_impl(golden, sample, opts, None)
}

/// [`register`] with the rotation fixed at `rotation_deg`: only the shift is
/// searched and refined, and acceptance is on
/// [`RegisterOptions::min_ncc_angular`]. For a rotation known from elsewhere
/// (the angular response, [`register_with_angular`]).
pub fn register_at_rotation(
    golden: &ImageF32,
    sample: &ImageF32,
    opts: &RegisterOptions,
    rotation_deg: f64,
) -> Result<RegistrationResult, RegisterError> {
    if !rotation_deg.is_finite() {
        return Err(RegisterError::BadOption {
            name: "rotation_deg",
            value: rotation_deg,
            why: "must be finite",
        });
    }
    register_impl(golden, sample, opts, Some(rotation_deg))
}

fn register_impl(
    golden: &ImageF32,
    sample: &ImageF32,
    opts: &RegisterOptions,
    fixed_rotation: Option<f64>,
) -> Result<RegistrationResult, RegisterError> {
    opts.validate()?;
    check_buffer("golden", golden)?;
    check_buffer("sample", sample)?;
    if (golden.width, golden.height) != (sample.width, sample.height) {
        return Err(RegisterError::SizeMismatch {
            golden_width: golden.width,
            golden_height: golden.height,
            sample_width: sample.width,
            sample_height: sample.height,
        });
    }
    if golden.width.min(golden.height) < MIN_SIDE {
        return Err(RegisterError::TooSmall {
            width: golden.width,
            height: golden.height,
            min: MIN_SIDE,
        });
    }
    let g0 = Plane::from_image(golden);
    let s0 = Plane::from_image(sample);
    let g_stats = checked_stats("golden", &g0, opts.min_overlap)?;
    let s_stats = checked_stats("sample", &s0, opts.min_overlap)?;
    let (gr, sr) = match opts.representation {
        Representation::Intensity => (g0.normalized(&g_stats), s0.normalized(&s_stats)),
        Representation::GradientMagnitude => {
            let gg = g0.normalized(&g_stats).gradient_magnitude();
            let sg = s0.normalized(&s_stats).gradient_magnitude();
            let gs = checked_stats("golden", &gg, 0.0)?;
            let ss = checked_stats("sample", &sg, 0.0)?;
            (gg.normalized(&gs), sg.normalized(&ss))
        }
        Representation::LogIntensity => {
            let gl = g0.log_compressed();
            let sl = s0.log_compressed();
            let gs = checked_stats("golden", &gl, 0.0)?;
            let ss = checked_stats("sample", &sl, 0.0)?;
            (gl.normalized(&gs), sl.normalized(&ss))
        }
    };

    let levels = level_count(gr.w, gr.h, opts.max_levels);
    let mut gp = vec![gr];
    let mut sp = vec![sr];
    for l in 1..levels {
        let g = gp[l - 1].downsample();
        let s = sp[l - 1].downsample();
        gp.push(g);
        sp.push(s);
    }
    let c_full = Rigid::image_center(golden.width, golden.height);
    let top = levels - 1;
    let mut iterations = 0u32;

    // Coarse search, then refine the best few maxima at the top level.
    let top_scale = (1u64 << top) as f64;
    let top_samp = Sampler::new(&sp[top]);
    let candidates = coarse_search(&gp[top], &top_samp, top_scale, c_full, opts, fixed_rotation);
    let fix = fixed_rotation.is_some();
    if candidates.is_empty() {
        return Err(RegisterError::SmallOverlap {
            fraction: 0.0,
            min: opts.min_overlap,
        });
    }
    let mut scratch = Scratch::default();
    let top_setup = LkSetup::new(&gp[top], top_scale, c_full);
    let robust_coarse = if opts.robust {
        Robust::Huber
    } else {
        Robust::LeastSquares
    };
    let mut best: Option<(f64, Rigid)> = None;
    let mut best_search_ncc = f64::NEG_INFINITY;
    for (score, gfs) in &candidates {
        best_search_ncc = best_search_ncc.max(*score);
        let mut sfg = gfs.inverse();
        match lk_refine(
            &top_setup,
            &top_samp,
            &mut sfg,
            robust_coarse,
            opts.max_iterations,
            fix,
            &mut scratch,
        ) {
            Ok(out) => {
                iterations += out.iterations;
                let map = LevelMap::new(&sfg, c_full, top_scale);
                // Judged like the final acceptance: a large defect must not
                // make the wrong candidate look better.
                let (plain, _) = ncc_eval(&gp[top], &top_samp, &map);
                let trimmed = trimmed_ncc(&gp[top], &top_samp, &map, TRIM_KEEP);
                let ncc = if trimmed.is_nan() {
                    plain
                } else {
                    plain.max(trimmed)
                };
                if best.is_none_or(|(b, _)| ncc > b) {
                    best = Some((ncc, sfg));
                }
            }
            Err(it) => iterations += it,
        }
    }
    let min_ncc = if fix {
        opts.min_ncc_angular
    } else {
        opts.min_ncc
    };
    let Some((_, mut sfg)) = best else {
        return Err(low_or_diverged(best_search_ncc, min_ncc, top));
    };

    // Down the pyramid with Huber weights; at the finest level the estimate
    // from the level above is within a few hundredths of a pixel, close
    // enough for Tukey's redescending weights straight away.
    for l in (0..top).rev() {
        let scale = (1u64 << l) as f64;
        let setup = LkSetup::new(&gp[l], scale, c_full);
        let samp = Sampler::new(&sp[l]);
        let phases: &[Robust] = match (opts.robust, l) {
            (false, _) => &[Robust::LeastSquares],
            (true, 0) => &[Robust::Tukey],
            (true, _) => &[Robust::Huber],
        };
        for &phase in phases {
            let out = lk_refine(
                &setup,
                &samp,
                &mut sfg,
                phase,
                opts.max_iterations,
                fix,
                &mut scratch,
            )
            .map_err(|_| low_or_diverged(best_search_ncc, min_ncc, l))?;
            iterations += out.iterations;
        }
    }
    if levels == 1 {
        // Single-level pyramid: the top level was the finest; add its final
        // phase (this also leaves the chosen candidate's weights in scratch).
        let phase = if opts.robust {
            Robust::Tukey
        } else {
            Robust::LeastSquares
        };
        let out = lk_refine(
            &top_setup,
            &top_samp,
            &mut sfg,
            phase,
            opts.max_iterations,
            fix,
            &mut scratch,
        )
        .map_err(|_| low_or_diverged(best_search_ncc, min_ncc, 0))?;
        iterations += out.iterations;
    }
    let cond = if levels == 1 {
        cross_conditioning(&top_setup, &top_samp, &sfg, &scratch.weight)
    } else {
        let setup = LkSetup::new(&gp[0], 1.0, c_full);
        cross_conditioning(&setup, &Sampler::new(&sp[0]), &sfg, &scratch.weight)
    };
    // With the rotation fixed only the shift has to be pinned.
    let conditioning = if fix { cond.shift } else { cond.full };

    // Judge on the plain intensities at full resolution.
    let golden_from_sample = sfg.inverse();
    if !(golden_from_sample.dx_px.is_finite()
        && golden_from_sample.dy_px.is_finite()
        && golden_from_sample.rotation_deg.is_finite())
    {
        return Err(RegisterError::Diverged { level: 0 });
    }
    let s_int = Sampler::new(&s0);
    let final_map = LevelMap::new(&sfg, c_full, 1.0);
    let (ncc, n) = ncc_eval(&g0, &s_int, &final_map);
    let overlap_fraction = n as f64 / g0.v.len() as f64;
    // Accept on the trimmed correlation: a large defect (a coating fault
    // over a quarter of the view) must fail inspection, not registration,
    // while a wrong part or an empty turntable correlates nowhere.
    let trimmed = trimmed_ncc(&g0, &s_int, &final_map, TRIM_KEEP);
    let accept = if trimmed.is_nan() {
        ncc
    } else {
        ncc.max(trimmed)
    };
    if accept.is_nan() || accept < min_ncc {
        return Err(RegisterError::LowCorrelation {
            ncc: if accept.is_finite() { accept } else { 0.0 },
            min_ncc,
        });
    }
    // Degenerate first: a texture along one direction slides anywhere
    // along it, and saying so is more useful than where it slid to.
    if conditioning.is_nan() || conditioning < opts.min_conditioning {
        return Err(RegisterError::Degenerate {
            ratio: if conditioning.is_finite() {
                conditioning
            } else {
                0.0
            },
            min: opts.min_conditioning,
        });
    }
    if golden_from_sample.dx_px.abs() > opts.max_shift_px
        || golden_from_sample.dy_px.abs() > opts.max_shift_px
        || golden_from_sample.rotation_deg.abs() > opts.max_rotation_deg
    {
        return Err(RegisterError::OutOfBounds {
            dx_px: golden_from_sample.dx_px,
            dy_px: golden_from_sample.dy_px,
            rotation_deg: golden_from_sample.rotation_deg,
            max_shift_px: opts.max_shift_px,
            max_rotation_deg: opts.max_rotation_deg,
        });
    }
    if overlap_fraction < opts.min_overlap {
        return Err(RegisterError::SmallOverlap {
            fraction: overlap_fraction,
            min: opts.min_overlap,
        });
    }
    Ok(RegistrationResult {
        golden_from_sample,
        residual: (2.0 * (1.0 - ncc)).max(0.0).sqrt(),
        ncc,
        trimmed_ncc: trimmed,
        iterations,
        overlap_fraction,
        conditioning,
        rotation_conditioning: cond.rotation,
        rotation_source: RotationSource::Image,
        angular: None,
    })
}

/// The image's and the angular rotation agree when they differ by at most
/// this, degrees. Not scaled by the angular standard error: where this is
/// asked the image's rotation is in doubt, and the angular errors measured
/// (0.004-0.24°) lie well below their standard errors (0.4-1.4°), so a
/// tolerance of a standard error kept image rotations 0.6° off.
pub const AGREE_DEG: f64 = 0.1;

/// [`register`], with the rotation taken from the angular response where
/// the image cannot be trusted with it.
///
/// The image registration runs first. Its rotation is in doubt when its
/// [`RegistrationResult::rotation_conditioning`] is below
/// [`RegisterOptions::min_rotation_conditioning`] (a rotationally symmetric
/// design), when its correlation is below
/// [`RegisterOptions::min_ncc_trusted`] (texture the parts do not share),
/// or when it failed in a way
/// a wrong rotation causes (low correlation, degenerate, diverged, out of
/// bounds). Only then is `angular(hint)` asked (hint: the image's rotation,
/// when it has one; `inspect::angular::estimate_rotation` takes it to pick
/// among ambiguous maxima). With a confident estimate:
///
/// - if the image's rotation agrees with it (within [`AGREE_DEG`]), the
///   image result is kept;
/// - otherwise the rotation is fixed at the estimate and the shift is
///   searched and refined from the image ([`register_at_rotation`],
///   accepted at [`RegisterOptions::min_ncc_angular`]);
///   [`RegistrationResult::rotation_source`] says
///   [`RotationSource::Angular`]. Should that fail too, the image's own
///   result (or error) stands.
///
/// Without a confident estimate the image's result or error is returned
/// unchanged (with the estimate attached when one was made), so a wrong part
/// still fails on its correlation.
pub fn register_with_angular<F>(
    golden: &ImageF32,
    sample: &ImageF32,
    opts: &RegisterOptions,
    angular: F,
) -> Result<RegistrationResult, RegisterError>
where
    F: FnOnce(Option<f64>) -> Option<AngularEstimate>,
{
    let image = register(golden, sample, opts);
    let in_doubt = match &image {
        Ok(r) => {
            let ncc = if r.trimmed_ncc.is_nan() {
                r.ncc
            } else {
                r.ncc.max(r.trimmed_ncc)
            };
            !(r.rotation_conditioning >= opts.min_rotation_conditioning
                && ncc >= opts.min_ncc_trusted)
        }
        Err(
            RegisterError::LowCorrelation { .. }
            | RegisterError::Degenerate { .. }
            | RegisterError::Diverged { .. }
            | RegisterError::OutOfBounds { .. },
        ) => true,
        Err(_) => false,
    };
    if !in_doubt {
        return image;
    }
    let hint = image
        .as_ref()
        .ok()
        .map(|r| r.golden_from_sample.rotation_deg);
    let Some(est) = angular(hint) else {
        return image;
    };
    let attach = |mut r: RegistrationResult| {
        r.angular = Some(est);
        r
    };
    if !est.confident {
        return image.map(attach);
    }
    if let Ok(r) = &image {
        if (r.golden_from_sample.rotation_deg - est.rotation_deg).abs() <= AGREE_DEG {
            return Ok(attach(r.clone()));
        }
    }
    match register_at_rotation(golden, sample, opts, est.rotation_deg) {
        Ok(mut r) => {
            r.rotation_source = RotationSource::Angular;
            Ok(attach(r))
        }
        Err(_) => image.map(attach),
    }
}

/// The error for a search that lost its way: low correlation when even the
/// coarse search found little, otherwise a divergence at `level`.
fn low_or_diverged(search_ncc: f64, min_ncc: f64, level: usize) -> RegisterError {
    if search_ncc.is_finite() && search_ncc < min_ncc {
        RegisterError::LowCorrelation {
            ncc: search_ncc,
            min_ncc,
        }
    } else {
        RegisterError::Diverged { level }
    }
}

fn check_buffer(which: &'static str, img: &ImageF32) -> Result<(), RegisterError> {
    let expected = img.pixel_count() * img.channels as usize;
    if img.data.len() != expected || img.channels == 0 {
        return Err(RegisterError::BadBuffer {
            which,
            width: img.width,
            height: img.height,
            channels: img.channels,
            expected,
            got: img.data.len(),
        });
    }
    Ok(())
}

/// Number of pyramid levels: halve while the shorter side stays >= 24 px.
fn level_count(w: usize, h: usize, max_levels: u32) -> usize {
    let (mut w, mut h, mut n) = (w, h, 1usize);
    while (n as u64) < u64::from(max_levels) {
        let (w2, h2) = (w.div_ceil(2), h.div_ceil(2));
        if w2.min(h2) < TOP_MIN_SIDE {
            break;
        }
        (w, h, n) = (w2, h2, n + 1);
    }
    n
}

// ---------------------------------------------------------------------------
// Planes and pyramids
// ---------------------------------------------------------------------------

/// One channel with a validity mask; masked values are kept at 0 (the mean
/// after normalization) so interpolation near holes stays bounded.
#[derive(Debug, Clone)]
struct Plane {
    w: usize,
    h: usize,
    v: Vec<f32>,
    ok: Vec<bool>,
}

#[derive(Debug, Clone, Copy)]
struct Stats {
    mean: f64,
    std: f64,
}

impl Plane {
    fn from_image(img: &ImageF32) -> Plane {
        let ch = img.channels.max(1) as usize;
        let inv = 1.0 / ch as f64;
        let mut v = Vec::with_capacity(img.pixel_count());
        let mut ok = Vec::with_capacity(img.pixel_count());
        for px in img.data.chunks_exact(ch) {
            let s = px.iter().map(|&a| f64::from(a)).sum::<f64>() * inv;
            let good = s.is_finite() && (s as f32).is_finite();
            v.push(if good { s as f32 } else { 0.0 });
            ok.push(good);
        }
        Plane {
            w: img.width as usize,
            h: img.height as usize,
            v,
            ok,
        }
    }

    /// (valid count, mean, standard deviation) over valid pixels, two-pass.
    fn stats(&self) -> (usize, Stats) {
        let mut n = 0usize;
        let mut sum = 0.0;
        for (&v, &ok) in self.v.iter().zip(&self.ok) {
            if ok {
                n += 1;
                sum += f64::from(v);
            }
        }
        if n == 0 {
            return (
                0,
                Stats {
                    mean: 0.0,
                    std: 0.0,
                },
            );
        }
        let mean = sum / n as f64;
        let mut ss = 0.0;
        for (&v, &ok) in self.v.iter().zip(&self.ok) {
            if ok {
                let d = f64::from(v) - mean;
                ss += d * d;
            }
        }
        (
            n,
            Stats {
                mean,
                std: (ss / n as f64).sqrt(),
            },
        )
    }

    fn normalized(&self, s: &Stats) -> Plane {
        let inv = 1.0 / s.std;
        let v = self
            .v
            .iter()
            .zip(&self.ok)
            .map(|(&v, &ok)| {
                if ok {
                    ((f64::from(v) - s.mean) * inv) as f32
                } else {
                    0.0
                }
            })
            .collect();
        Plane {
            w: self.w,
            h: self.h,
            v,
            ok: self.ok.clone(),
        }
    }

    /// ln(v − min + ε) over valid pixels ([`Representation::LogIntensity`]).
    fn log_compressed(&self) -> Plane {
        let (mut lo, mut sum, mut n) = (f64::INFINITY, 0.0f64, 0usize);
        for (&v, &ok) in self.v.iter().zip(&self.ok) {
            if ok {
                lo = lo.min(f64::from(v));
                sum += f64::from(v);
                n += 1;
            }
        }
        let mean = if n > 0 { sum / n as f64 } else { 0.0 };
        let eps = (LOG_EPS * (mean - lo)).max(f64::MIN_POSITIVE);
        let v = self
            .v
            .iter()
            .zip(&self.ok)
            .map(|(&v, &ok)| {
                if ok {
                    ((f64::from(v) - lo).max(0.0) + eps).ln() as f32
                } else {
                    0.0
                }
            })
            .collect();
        Plane {
            w: self.w,
            h: self.h,
            v,
            ok: self.ok.clone(),
        }
    }

    /// Masked 5-tap binomial blur, then keep even pixels: level pixel i sits
    /// at finer pixel 2i. A coarse pixel is valid when at least 90 % of the
    /// kernel weight inside the image falls on valid pixels. Separable: the
    /// horizontal pass keeps Σk·m·v and Σk·m per (row, even column), the
    /// vertical pass combines them; the in-image kernel weight factors too.
    fn downsample(&self) -> Plane {
        const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
        let (w, h) = (self.w, self.h);
        let (w2, h2) = (w.div_ceil(2), h.div_ceil(2));
        // In-image kernel weight at output index i of a side of length n.
        let inside = |i2: usize, n: usize| -> f32 {
            K.iter()
                .enumerate()
                .filter(|&(d, _)| (2 * i2 + d).checked_sub(2).is_some_and(|p| p < n))
                .map(|(_, &k)| k)
                .sum()
        };
        let mut hv = vec![0.0f32; w2 * h];
        let mut hm = vec![0.0f32; w2 * h];
        for y in 0..h {
            let (row_v, row_m) = (&self.v[y * w..y * w + w], &self.ok[y * w..y * w + w]);
            for x2 in 0..w2 {
                let (mut sv, mut sm) = (0.0f32, 0.0f32);
                for (d, &k) in K.iter().enumerate() {
                    if let Some(x) = (2 * x2 + d).checked_sub(2).filter(|&x| x < w)
                        && row_m[x]
                    {
                        sv += k * row_v[x];
                        sm += k;
                    }
                }
                hv[y * w2 + x2] = sv;
                hm[y * w2 + x2] = sm;
            }
        }
        let kin_x: Vec<f32> = (0..w2).map(|x2| inside(x2, w)).collect();
        let mut v = vec![0.0f32; w2 * h2];
        let mut ok = vec![false; w2 * h2];
        for y2 in 0..h2 {
            let kin_y = inside(y2, h);
            for x2 in 0..w2 {
                let (mut sv, mut sm) = (0.0f32, 0.0f32);
                for (d, &k) in K.iter().enumerate() {
                    if let Some(y) = (2 * y2 + d).checked_sub(2).filter(|&y| y < h) {
                        sv += k * hv[y * w2 + x2];
                        sm += k * hm[y * w2 + x2];
                    }
                }
                let o = y2 * w2 + x2;
                if sm > 0.0 {
                    v[o] = sv / sm;
                }
                ok[o] = sm >= 0.9 * kin_x[x2] * kin_y;
            }
        }
        Plane {
            w: w2,
            h: h2,
            v,
            ok,
        }
    }

    /// |∇| of the 3×3-binomial-smoothed plane (central differences); pixels
    /// whose 5×5 neighbourhood is not entirely valid, and the border, are
    /// masked.
    fn gradient_magnitude(&self) -> Plane {
        let (w, h) = (self.w, self.h);
        let mut sm = vec![0.0f32; w * h];
        let mut sok = vec![false; w * h];
        const K: [f32; 3] = [0.25, 0.5, 0.25];
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let mut acc = 0.0;
                let mut all = true;
                for (dy, &ky) in K.iter().enumerate() {
                    for (dx, &kx) in K.iter().enumerate() {
                        let i = (y + dy - 1) * w + (x + dx - 1);
                        all &= self.ok[i];
                        acc += kx * ky * self.v[i];
                    }
                }
                sm[y * w + x] = acc;
                sok[y * w + x] = all;
            }
        }
        let mut v = vec![0.0f32; w * h];
        let mut ok = vec![false; w * h];
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let i = y * w + x;
                if sok[i] && sok[i - 1] && sok[i + 1] && sok[i - w] && sok[i + w] {
                    let gx = 0.5 * (sm[i + 1] - sm[i - 1]);
                    let gy = 0.5 * (sm[i + w] - sm[i - w]);
                    v[i] = gx.hypot(gy);
                    ok[i] = true;
                }
            }
        }
        Plane { w, h, v, ok }
    }
}

/// Stats of a plane with the "enough valid pixels" and "has texture" checks.
fn checked_stats(
    which: &'static str,
    p: &Plane,
    min_fraction: f64,
) -> Result<Stats, RegisterError> {
    let (n, s) = p.stats();
    let fraction = n as f64 / p.v.len().max(1) as f64;
    if n == 0 || fraction < min_fraction {
        return Err(RegisterError::Missing {
            which,
            fraction,
            min: min_fraction,
        });
    }
    // Relative test: linear radiance may be tiny in absolute terms. A uniform
    // image gives exactly 0; f32 rounding of a constant stays far below 1e-6.
    if s.std.is_nan() || s.std <= 1e-6 * s.mean.abs() || s.std < 1e-30 {
        return Err(RegisterError::NoTexture {
            which,
            std: s.std,
            mean: s.mean,
        });
    }
    Ok(s)
}

// ---------------------------------------------------------------------------
// Sampling
// ---------------------------------------------------------------------------

use crate::resample::catmull_rom;

/// Bicubic sampling of a masked plane: a position is usable when it lies in
/// the hull of the pixel centres and all 16 taps (clamped to the edge) are
/// valid, so masked pixels never leak into a sample.
struct Sampler<'a> {
    w: usize,
    h: usize,
    v: &'a [f32],
    /// Per floor cell (ix, iy): all taps valid.
    cell_ok: Vec<bool>,
    xmax: f64,
    ymax: f64,
}

impl<'a> Sampler<'a> {
    fn new(p: &'a Plane) -> Self {
        let (w, h) = (p.w, p.h);
        let cell_ok = if p.ok.iter().all(|&o| o) {
            vec![true; w * h]
        } else {
            // A pixel blocks every cell whose 4×4 taps (clamped) include it:
            // cells ix ∈ [x − 2, x + 1] (plus clamped ones at the edges).
            let mut c = vec![true; w * h];
            for y in 0..h {
                for x in 0..w {
                    if p.ok[y * w + x] {
                        continue;
                    }
                    // Taps of cell i are i − 1 ..= i + 2 clamped to the
                    // image, so pixel x is read by cells x − 2 ..= x + 1
                    // (clamped taps at either edge fall in the same range).
                    let (ylo, yhi) = (y.saturating_sub(2), (y + 1).min(h - 1));
                    let (xlo, xhi) = (x.saturating_sub(2), (x + 1).min(w - 1));
                    for cy in ylo..=yhi {
                        c[cy * w + xlo..=cy * w + xhi].fill(false);
                    }
                }
            }
            c
        };
        Self {
            w,
            h,
            v: &p.v,
            cell_ok,
            xmax: (w as f64 - 1.0).max(0.0),
            ymax: (h as f64 - 1.0).max(0.0),
        }
    }

    /// Floor cell and fractions of a usable position.
    #[inline(always)]
    fn cell(&self, x: f64, y: f64) -> Option<(usize, usize, f32, f32)> {
        if !(x >= 0.0 && x <= self.xmax && y >= 0.0 && y <= self.ymax) {
            return None;
        }
        // x, y >= 0 here, so truncation is floor (and, unlike f64::floor on
        // the baseline x86-64 target, a single instruction).
        let (ix, iy) = (x as usize, y as usize);
        if !self.cell_ok[iy * self.w + ix] {
            return None;
        }
        Some((ix, iy, (x - ix as f64) as f32, (y - iy as f64) as f32))
    }

    /// Catmull-Rom bicubic sample, or None outside / next to a masked pixel.
    #[inline(always)]
    fn at(&self, x: f64, y: f64) -> Option<f32> {
        let (ix, iy, tx, ty) = self.cell(x, y)?;
        let (w, h) = (self.w, self.h);
        let wx = catmull_rom(tx);
        let wy = catmull_rom(ty);
        let tap_row =
            |row: &[f32]| wx[0] * row[0] + wx[1] * row[1] + wx[2] * row[2] + wx[3] * row[3];
        if ix >= 1 && ix + 2 < w && iy >= 1 && iy + 2 < h {
            // Interior: four contiguous taps per row, no clamping.
            let base = (iy - 1) * w + ix - 1;
            let mut acc = 0.0f32;
            for (r, &wr) in wy.iter().enumerate() {
                let o = base + r * w;
                acc += wr * tap_row(&self.v[o..o + 4]);
            }
            return Some(acc);
        }
        let cols = [
            ix.saturating_sub(1),
            ix,
            (ix + 1).min(w - 1),
            (ix + 2).min(w - 1),
        ];
        let rows = [
            iy.saturating_sub(1),
            iy,
            (iy + 1).min(h - 1),
            (iy + 2).min(h - 1),
        ];
        let mut acc = 0.0f32;
        for (&r, &wr) in rows.iter().zip(&wy) {
            let row = &self.v[r * w..r * w + w];
            acc += wr * tap_row(&[row[cols[0]], row[cols[1]], row[cols[2]], row[cols[3]]]);
        }
        Some(acc)
    }

    /// Bilinear sample (same usability test as [`Sampler::at`]): the coarse
    /// search only ranks grid points, so the cheaper kernel suffices.
    #[inline(always)]
    fn at_linear(&self, x: f64, y: f64) -> Option<f32> {
        let (ix, iy, tx, ty) = self.cell(x, y)?;
        let (w, h) = (self.w, self.h);
        let (x1, y1) = ((ix + 1).min(w - 1), (iy + 1).min(h - 1));
        let v = self.v;
        let top = v[iy * w + ix] + tx * (v[iy * w + x1] - v[iy * w + ix]);
        let bottom = v[y1 * w + ix] + tx * (v[y1 * w + x1] - v[y1 * w + ix]);
        Some(top + ty * (bottom - top))
    }
}

/// A full-resolution `sample_from_golden` seen at one pyramid level: level
/// pixel x maps to level position c_l + M(R)(x − c_l) + t/s, c_l = c/s.
#[derive(Debug, Clone, Copy)]
struct LevelMap {
    c: [f64; 2],
    cos: f64,
    sin: f64,
    t: [f64; 2],
}

impl LevelMap {
    fn new(sfg: &Rigid, c_full: [f64; 2], scale: f64) -> Self {
        let (cos, sin) = sfg.cos_sin();
        Self {
            c: [c_full[0] / scale, c_full[1] / scale],
            cos,
            sin,
            t: [sfg.dx_px / scale, sfg.dy_px / scale],
        }
    }

    /// Position of level pixel (0, y); along a row it advances by (cos, −sin).
    #[inline(always)]
    fn row_start(&self, y: f64) -> [f64; 2] {
        let (ux, uy) = (-self.c[0], y - self.c[1]);
        [
            self.c[0] + self.cos * ux + self.sin * uy + self.t[0],
            self.c[1] - self.sin * ux + self.cos * uy + self.t[1],
        ]
    }
}

/// Plain NCC between `tmpl` and the sample through `map`, over the pixels
/// where both are valid: (ncc, count). NaN-free: returns (−1, n) when either
/// side is flat over the overlap.
fn ncc_eval(tmpl: &Plane, samp: &Sampler<'_>, map: &LevelMap) -> (f64, usize) {
    ncc_eval_with(tmpl, map, |x, y| samp.at(x, y))
}

/// [`ncc_eval`] with the sampling kernel as a parameter.
#[inline(always)]
fn ncc_eval_with<F>(tmpl: &Plane, map: &LevelMap, sample: F) -> (f64, usize)
where
    F: Fn(f64, f64) -> Option<f32>,
{
    let mut acc = NccAcc::default();
    for y in 0..tmpl.h {
        let [x0, y0] = map.row_start(y as f64);
        let row = y * tmpl.w;
        for x in 0..tmpl.w {
            if !tmpl.ok[row + x] {
                continue;
            }
            let t = x as f64;
            if let Some(s) = sample(x0 + t * map.cos, y0 - t * map.sin) {
                acc.add(f64::from(tmpl.v[row + x]), f64::from(s));
            }
        }
    }
    (acc.ncc(), acc.n)
}

/// Fraction of the overlap the trimmed correlation keeps.
pub const TRIM_KEEP: f64 = 0.6;

/// NCC over the `keep` fraction of the overlap whose residuals from the
/// least-squares fit `s ≈ a·t + b` are smallest. Selecting by residual only
/// raises the correlation of images that are related: for unrelated ones
/// the fit is flat (a ≈ 0) and the kept pixels are those where the sample is
/// near its mean, which says nothing about the template. NaN when fewer
/// than two pixels overlap.
fn trimmed_ncc(tmpl: &Plane, samp: &Sampler<'_>, map: &LevelMap, keep: f64) -> f64 {
    let mut pairs: Vec<(f32, f32)> = Vec::with_capacity(tmpl.v.len());
    for y in 0..tmpl.h {
        let [x0, y0] = map.row_start(y as f64);
        let row = y * tmpl.w;
        for x in 0..tmpl.w {
            if !tmpl.ok[row + x] {
                continue;
            }
            let t = x as f64;
            if let Some(s) = samp.at(x0 + t * map.cos, y0 - t * map.sin) {
                pairs.push((tmpl.v[row + x], s));
            }
        }
    }
    if pairs.len() < 2 {
        return f64::NAN;
    }
    let mut all = NccAcc::default();
    for &(t, s) in &pairs {
        all.add(f64::from(t), f64::from(s));
    }
    let n = all.n as f64;
    let vt = all.stt - all.st * all.st / n;
    if vt.is_nan() || vt <= 0.0 {
        return f64::NAN;
    }
    let a = (all.sts - all.st * all.ss / n) / vt;
    let b = (all.ss - a * all.st) / n;
    let mut res: Vec<f32> = pairs
        .iter()
        .map(|&(t, s)| (f64::from(s) - a * f64::from(t) - b).abs() as f32)
        .collect();
    let k = ((pairs.len() as f64 * keep).ceil() as usize).clamp(2, pairs.len());
    let (_, &mut cut, _) = res.select_nth_unstable_by(k - 1, f32::total_cmp);
    let mut kept = NccAcc::default();
    for &(t, s) in &pairs {
        let r = (f64::from(s) - a * f64::from(t) - b).abs() as f32;
        if r <= cut && kept.n < k {
            kept.add(f64::from(t), f64::from(s));
        }
    }
    kept.ncc()
}

#[derive(Default)]
struct NccAcc {
    n: usize,
    st: f64,
    ss: f64,
    stt: f64,
    sss: f64,
    sts: f64,
}

impl NccAcc {
    #[inline(always)]
    fn add(&mut self, t: f64, s: f64) {
        self.n += 1;
        self.st += t;
        self.ss += s;
        self.stt += t * t;
        self.sss += s * s;
        self.sts += t * s;
    }

    fn ncc(&self) -> f64 {
        if self.n < 2 {
            return -1.0;
        }
        let n = self.n as f64;
        let vt = self.stt - self.st * self.st / n;
        let vs = self.sss - self.ss * self.ss / n;
        let cov = self.sts - self.st * self.ss / n;
        let den = (vt * vs).sqrt();
        if den > 0.0 && den.is_finite() {
            (cov / den).clamp(-1.0, 1.0)
        } else {
            -1.0
        }
    }
}

// ---------------------------------------------------------------------------
// Coarse search
// ---------------------------------------------------------------------------

/// NCC over a grid of (rotation, whole top-level-pixel shift) within the
/// bounds; returns up to [`CANDIDATES`] local maxima as (score,
/// golden_from_sample), best first.
fn coarse_search(
    tmpl: &Plane,
    samp: &Sampler<'_>,
    scale: f64,
    c_full: [f64; 2],
    opts: &RegisterOptions,
    fixed_rotation: Option<f64>,
) -> Vec<(f64, Rigid)> {
    // Rotation step: the farthest pixel moves by 0.5 top-level px.
    let r_top = 0.5 * ((tmpl.w as f64 - 1.0).hypot(tmpl.h as f64 - 1.0)).max(1.0);
    let step = (0.5 / r_top).to_degrees();
    let nr = if opts.max_rotation_deg > 0.0 && fixed_rotation.is_none() {
        (2.0 * opts.max_rotation_deg / step).ceil() as usize + 1
    } else {
        1
    };
    let rot_at = |i: usize| {
        if let Some(r) = fixed_rotation {
            r
        } else if nr == 1 {
            0.0
        } else {
            -opts.max_rotation_deg + 2.0 * opts.max_rotation_deg * i as f64 / (nr - 1) as f64
        }
    };
    // Shifts beyond half the image leave less than the required overlap.
    let k_cap = (tmpl.w.max(tmpl.h) / 2 + 1) as f64;
    let k = (opts.max_shift_px / scale).ceil().min(k_cap) as i64;
    let ns = (2 * k + 1) as usize;
    let min_n = tmpl.v.len() / 4;
    let scores: Vec<f64> = (0..nr * ns * ns)
        .into_par_iter()
        .map(|idx| {
            let (ir, rem) = (idx / (ns * ns), idx % (ns * ns));
            let (iy, ix) = (rem / ns, rem % ns);
            let gfs = Rigid::new(
                (ix as i64 - k) as f64 * scale,
                (iy as i64 - k) as f64 * scale,
                rot_at(ir),
            );
            let map = LevelMap::new(&gfs.inverse(), c_full, scale);
            let (ncc, n) = ncc_eval_with(tmpl, &map, |x, y| samp.at_linear(x, y));
            if n >= min_n && ncc.is_finite() {
                ncc
            } else {
                f64::NEG_INFINITY
            }
        })
        .collect();
    let at = |ir: i64, iy: i64, ix: i64| -> f64 {
        if ir < 0 || iy < 0 || ix < 0 || ir >= nr as i64 || iy >= ns as i64 || ix >= ns as i64 {
            f64::NEG_INFINITY
        } else {
            scores[(ir as usize * ns + iy as usize) * ns + ix as usize]
        }
    };
    let mut maxima = Vec::new();
    for ir in 0..nr as i64 {
        for iy in 0..ns as i64 {
            for ix in 0..ns as i64 {
                let s = at(ir, iy, ix);
                if s == f64::NEG_INFINITY {
                    continue;
                }
                let mut is_max = true;
                'n: for dr in -1..=1 {
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            if (dr, dy, dx) != (0, 0, 0) && at(ir + dr, iy + dy, ix + dx) > s {
                                is_max = false;
                                break 'n;
                            }
                        }
                    }
                }
                if is_max {
                    let gfs = Rigid::new(
                        (ix - k) as f64 * scale,
                        (iy - k) as f64 * scale,
                        rot_at(ir as usize),
                    );
                    maxima.push((s, gfs));
                }
            }
        }
    }
    maxima.sort_by(|a, b| b.0.total_cmp(&a.0));
    maxima.truncate(CANDIDATES);
    maxima
}

// ---------------------------------------------------------------------------
// Inverse-compositional Gauss–Newton
// ---------------------------------------------------------------------------

/// Per-level template data, computed once (the point of the inverse
/// compositional form): Jacobian rows J = [∇T·∂W/∂R, Tx, Ty] with
/// ∂W/∂R = (d_y, −d_x), d = x − c_l (M'(0) = [[0, 1], [−1, 0]]).
struct LkSetup<'a> {
    tmpl: &'a Plane,
    scale: f64,
    c_full: [f64; 2],
    usable: Vec<bool>,
    jac: Vec<[f32; 3]>,
    n_usable: usize,
    /// RMS distance of usable pixels from the centre (level px).
    r_rms: f64,
    /// Largest distance of a pixel from the centre (level px).
    r_max: f64,
}

impl<'a> LkSetup<'a> {
    fn new(t: &'a Plane, scale: f64, c_full: [f64; 2]) -> Self {
        let (w, h) = (t.w, t.h);
        let c = [c_full[0] / scale, c_full[1] / scale];
        let mut usable = vec![false; w * h];
        let mut jac = vec![[0.0f32; 3]; w * h];
        let (mut n, mut r2) = (0usize, 0.0f64);
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let i = y * w + x;
                if !(t.ok[i] && t.ok[i - 1] && t.ok[i + 1] && t.ok[i - w] && t.ok[i + w]) {
                    continue;
                }
                let gx = 0.5 * (t.v[i + 1] - t.v[i - 1]);
                let gy = 0.5 * (t.v[i + w] - t.v[i - w]);
                let dx = (x as f64 - c[0]) as f32;
                let dy = (y as f64 - c[1]) as f32;
                jac[i] = [gx * dy - gy * dx, gx, gy];
                usable[i] = true;
                n += 1;
                r2 += f64::from(dx * dx + dy * dy);
            }
        }
        let r_max = (w as f64).hypot(h as f64) / 2.0;
        Self {
            tmpl: t,
            scale,
            c_full,
            usable,
            jac,
            n_usable: n,
            r_rms: if n > 0 { (r2 / n as f64).sqrt() } else { 1.0 },
            r_max,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Robust {
    LeastSquares,
    Huber,
    Tukey,
}

impl Robust {
    #[inline(always)]
    fn weight(self, e: f32, sigma: f32) -> f32 {
        match self {
            Robust::LeastSquares => 1.0,
            Robust::Huber => {
                let k = 1.345 * sigma;
                let a = e.abs();
                if a <= k { 1.0 } else { k / a }
            }
            Robust::Tukey => {
                let u = e / (4.685 * sigma);
                if u.abs() < 1.0 {
                    let q = 1.0 - u * u;
                    q * q
                } else {
                    0.0
                }
            }
        }
    }
}

#[derive(Default)]
struct Scratch {
    warped: Vec<f32>,
    valid: Vec<bool>,
    weight: Vec<f32>,
    abs: Vec<f32>,
}

struct LkOut {
    iterations: u32,
}

/// Refine `sfg` (full-resolution sample_from_golden) at one level. Returns the
/// iterations spent, or the iterations spent before the overlap was lost.
fn lk_refine(
    setup: &LkSetup<'_>,
    samp: &Sampler<'_>,
    sfg: &mut Rigid,
    robust: Robust,
    max_iter: u32,
    fix_rotation: bool,
    sc: &mut Scratch,
) -> Result<LkOut, u32> {
    let t = setup.tmpl;
    let n_px = t.w * t.h;
    sc.warped.clear();
    sc.warped.resize(n_px, 0.0);
    sc.valid.clear();
    sc.valid.resize(n_px, false);
    sc.weight.clear();
    sc.weight.resize(n_px, 1.0);
    let min_valid = (setup.n_usable / 10).max(16);
    let mut it = 0u32;
    while it < max_iter {
        it += 1;
        // Warp the sample into the template frame.
        let map = LevelMap::new(sfg, setup.c_full, setup.scale);
        let mut n_valid = 0usize;
        for y in 1..t.h.saturating_sub(1) {
            let [x0, y0] = map.row_start(y as f64);
            for x in 1..t.w.saturating_sub(1) {
                let i = y * t.w + x;
                sc.valid[i] = false;
                if !setup.usable[i] {
                    continue;
                }
                let xf = x as f64;
                if let Some(s) = samp.at(x0 + xf * map.cos, y0 - xf * map.sin) {
                    sc.warped[i] = s;
                    sc.valid[i] = true;
                    n_valid += 1;
                }
            }
        }
        if n_valid < min_valid {
            return Err(it);
        }
        // Gain and offset: match weighted mean and standard deviation of the
        // warped sample to the template's over the current overlap.
        let (mut sw, mut st, mut ss, mut stt, mut sss) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
        for i in 0..n_px {
            if sc.valid[i] {
                let w = f64::from(sc.weight[i]);
                let (tv, sv) = (f64::from(t.v[i]), f64::from(sc.warped[i]));
                sw += w;
                st += w * tv;
                ss += w * sv;
                stt += w * tv * tv;
                sss += w * sv * sv;
            }
        }
        if sw.is_nan() || sw <= 0.0 {
            return Err(it);
        }
        let (mt, ms) = (st / sw, ss / sw);
        let vt = (stt / sw - mt * mt).max(0.0);
        let vs = (sss / sw - ms * ms).max(0.0);
        if !(vs > 0.0 && vt > 0.0) {
            return Err(it);
        }
        let gain = (vt / vs).sqrt();
        let offset = mt - gain * ms;
        // Residuals e = gain·I(W(x; p)) + offset − T(x), and their robust scale.
        sc.abs.clear();
        for i in 0..n_px {
            if sc.valid[i] {
                let e = (gain * f64::from(sc.warped[i]) + offset - f64::from(t.v[i])) as f32;
                sc.warped[i] = e;
                sc.abs.push(e.abs());
            }
        }
        let sigma = if robust == Robust::LeastSquares {
            1.0
        } else {
            let mid = sc.abs.len() / 2;
            let (_, med, _) = sc.abs.select_nth_unstable_by(mid, f32::total_cmp);
            (1.4826 * f64::from(*med)).max(MIN_SIGMA * vt.sqrt()) as f32
        };
        // IRLS normal equations.
        let mut h = [[0.0f64; 3]; 3];
        let mut g = [0.0f64; 3];
        for i in 0..n_px {
            if !sc.valid[i] {
                continue;
            }
            let e = sc.warped[i];
            let w = robust.weight(e, sigma);
            sc.weight[i] = w;
            if w == 0.0 {
                continue;
            }
            let j = setup.jac[i].map(f64::from);
            let (w, e) = (f64::from(w), f64::from(e));
            for a in 0..3 {
                let wja = w * j[a];
                g[a] += wja * e;
                for b in a..3 {
                    h[a][b] += wja * j[b];
                }
            }
        }
        h[1][0] = h[0][1];
        h[2][0] = h[0][2];
        h[2][1] = h[1][2];
        if fix_rotation {
            // Shift only: the rotation row and column become the identity.
            let d00 = h[0][0].abs().max(1.0);
            h[0] = [d00, 0.0, 0.0];
            h[1][0] = 0.0;
            h[2][0] = 0.0;
            g[0] = 0.0;
        }
        let Some(d) = solve3(&h, &g) else {
            return Err(it);
        };
        // W(p) ← W(p) ∘ W(Δp)⁻¹.
        let delta = Rigid::new(d[1] * setup.scale, d[2] * setup.scale, d[0].to_degrees());
        let next = sfg.compose(&delta.inverse());
        if !(next.dx_px.is_finite() && next.dy_px.is_finite() && next.rotation_deg.is_finite()) {
            return Err(it);
        }
        *sfg = next;
        let moved = d[1].hypot(d[2]) + d[0].abs() * setup.r_max;
        if moved < STEP_TOL_PX {
            break;
        }
    }
    Ok(LkOut { iterations: it })
}

/// How well the texture pins all three parameters, from the cross Hessian
/// ½ Σ w (J_Tᵀ J_S + J_Sᵀ J_T), J_T from the golden gradients and J_S from
/// the gradients of the aligned sample. The Gauss–Newton Hessian J_Tᵀ J_T
/// alone counts the golden's noise gradients as information (along perfect
/// stripes it would still look well conditioned); golden and sample noise are
/// independent, so in the cross Hessian only texture both share survives.
/// `weight` are the robust weights of the last iteration at this level.
fn cross_conditioning(
    setup: &LkSetup<'_>,
    samp: &Sampler<'_>,
    sfg: &Rigid,
    weight: &[f32],
) -> Conditioning {
    let t = setup.tmpl;
    let (w, h) = (t.w, t.h);
    let map = LevelMap::new(sfg, setup.c_full, setup.scale);
    let mut warped = vec![f32::NAN; w * h];
    for y in 0..h {
        let [x0, y0] = map.row_start(y as f64);
        for x in 0..w {
            let xf = x as f64;
            if let Some(s) = samp.at(x0 + xf * map.cos, y0 - xf * map.sin) {
                warped[y * w + x] = s;
            }
        }
    }
    let c = [setup.c_full[0] / setup.scale, setup.c_full[1] / setup.scale];
    let mut hx = [[0.0f64; 3]; 3];
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let i = y * w + x;
            let (l, r, u, d) = (warped[i - 1], warped[i + 1], warped[i - w], warped[i + w]);
            if !setup.usable[i] || warped[i].is_nan() || [l, r, u, d].iter().any(|v| v.is_nan()) {
                continue;
            }
            let wt = f64::from(weight.get(i).copied().unwrap_or(0.0));
            if wt == 0.0 {
                continue;
            }
            let (gx, gy) = (0.5 * f64::from(r - l), 0.5 * f64::from(d - u));
            let (dx, dy) = (x as f64 - c[0], y as f64 - c[1]);
            let js = [gx * dy - gy * dx, gx, gy];
            let jt = setup.jac[i].map(f64::from);
            for a in 0..3 {
                for b in 0..3 {
                    hx[a][b] += 0.5 * wt * (jt[a] * js[b] + js[a] * jt[b]);
                }
            }
        }
    }
    Conditioning {
        full: conditioning(&hx, setup.r_rms),
        rotation: rotation_conditioning(&hx, setup.r_rms),
        shift: shift_conditioning(&hx),
    }
}

/// The conditioning measures of one cross Hessian.
struct Conditioning {
    /// λ_min / λ_max of all three parameters ([`conditioning`]).
    full: f64,
    /// [`rotation_conditioning`].
    rotation: f64,
    /// λ_min / λ_max of the shift block.
    shift: f64,
}

/// The rotation's information once the shift is solved for, h_RR −
/// h_Rt h_tt⁻¹ h_tR (rotation scaled to displacement at the RMS radius),
/// over the mean information per shift axis, trace(h_tt)/2; clamped to
/// [0, ∞), 0 when the shift block is singular.
fn rotation_conditioning(h: &[[f64; 3]; 3], r_rms: f64) -> f64 {
    let s = 1.0 / r_rms.max(1e-9);
    let hrr = h[0][0] * s * s;
    let hrt = [h[0][1] * s, h[0][2] * s];
    let (a, b, d) = (h[1][1], h[1][2], h[2][2]);
    let det = a * d - b * b;
    let tr = a + d;
    if !(det > 0.0 && tr > 0.0 && det.is_finite()) {
        return 0.0;
    }
    // hrt · [[d, −b], [−b, a]] / det · hrt
    let q = (hrt[0] * (d * hrt[0] - b * hrt[1]) + hrt[1] * (a * hrt[1] - b * hrt[0])) / det;
    let r = (hrr - q) / (0.5 * tr);
    if r.is_finite() { r.max(0.0) } else { 0.0 }
}

/// λ_min / λ_max of the 2×2 shift block of the Hessian.
fn shift_conditioning(h: &[[f64; 3]; 3]) -> f64 {
    let (a, b, d) = (h[1][1], h[1][2], h[2][2]);
    let mean = 0.5 * (a + d);
    let rad = (0.25 * (a - d) * (a - d) + b * b).sqrt();
    let (lo, hi) = (mean - rad, mean + rad);
    if hi > 0.0 && hi.is_finite() {
        (lo / hi).max(0.0)
    } else {
        0.0
    }
}

/// Solve the symmetric 3×3 system h·x = g (Gaussian elimination with partial
/// pivoting); None when singular relative to its scale.
fn solve3(h: &[[f64; 3]; 3], g: &[f64; 3]) -> Option<[f64; 3]> {
    let mut a = [
        [h[0][0], h[0][1], h[0][2], g[0]],
        [h[1][0], h[1][1], h[1][2], g[1]],
        [h[2][0], h[2][1], h[2][2], g[2]],
    ];
    let scale = h.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    for col in 0..3 {
        let piv = (col..3).max_by(|&r, &s| a[r][col].abs().total_cmp(&a[s][col].abs()))?;
        a.swap(col, piv);
        let p = a[col][col];
        if p.is_nan() || p.abs() <= 1e-12 * scale {
            return None;
        }
        for r in col + 1..3 {
            let f = a[r][col] / p;
            let pivot_row = a[col];
            for (v, &pv) in a[r].iter_mut().zip(&pivot_row).skip(col) {
                *v -= f * pv;
            }
        }
    }
    let mut x = [0.0; 3];
    for r in (0..3).rev() {
        let mut s = a[r][3];
        for c in r + 1..3 {
            s -= a[r][c] * x[c];
        }
        x[r] = s / a[r][r];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// λ_min / λ_max of the Hessian with the rotation expressed as the
/// displacement at the RMS radius (so all three parameters are in pixels).
fn conditioning(h: &[[f64; 3]; 3], r_rms: f64) -> f64 {
    let s = [1.0 / r_rms.max(1e-9), 1.0, 1.0];
    let mut m = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            m[a][b] = h[a][b] * s[a] * s[b];
        }
    }
    let ev = sym3_eigenvalues(m);
    let max = ev.iter().fold(0.0f64, |a, &b| a.max(b));
    let min = ev.iter().fold(f64::INFINITY, |a, &b| a.min(b));
    if max > 0.0 && max.is_finite() {
        (min / max).max(0.0)
    } else {
        0.0
    }
}

/// Eigenvalues of a symmetric 3×3 matrix by cyclic Jacobi rotations.
fn sym3_eigenvalues(mut a: [[f64; 3]; 3]) -> [f64; 3] {
    for _ in 0..32 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        let diag = a[0][0].abs() + a[1][1].abs() + a[2][2].abs();
        if off.is_nan() || off <= 1e-15 * diag {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q] == 0.0 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // A ← Jᵀ A J with the rotation in the (p, q) plane.
            for row in a.iter_mut() {
                let (akp, akq) = (row[p], row[q]);
                row[p] = c * akp - s * akq;
                row[q] = s * akp + c * akq;
            }
            let (rp, rq) = (a[p], a[q]);
            a[p] = std::array::from_fn(|k| c * rp[k] - s * rq[k]);
            a[q] = std::array::from_fn(|k| s * rp[k] + c * rq[k]);
        }
    }
    [a[0][0], a[1][1], a[2][2]]
}

// ---------------------------------------------------------------------------
// Warping
// ---------------------------------------------------------------------------

/// Warp `sample` into the golden frame: golden pixel g takes the sample at
/// `golden_from_sample.inverse()` applied to g (same size, any channel count).
/// Golden pixels whose source lies outside the hull of the sample's pixel
/// centres, or whose value is not finite, are NaN; see [`warp_rigid_into`]
/// for a reusable buffer and a validity mask.
pub fn warp_rigid(
    sample: &ImageF32,
    golden_from_sample: &Rigid,
    method: Resample,
) -> Result<ImageF32, ResampleError> {
    let mut out = ImageF32::new(0, 0, 0);
    let mut valid = Vec::new();
    warp_rigid_into(sample, golden_from_sample, method, &mut out, &mut valid)?;
    Ok(out)
}

/// [`warp_rigid`] into a reusable `out` (resized to the sample's size and
/// channel count, keeping its allocation) and a per-pixel `valid` mask
/// (true where all channels are finite and the source lies inside the
/// sample); invalid pixels are NaN in every channel. Returns the number of
/// valid pixels. Positions advance along a row by the first column of
/// M(−R), multiplied rather than accumulated so long rows do not drift;
/// large images run rows in parallel.
pub fn warp_rigid_into(
    sample: &ImageF32,
    golden_from_sample: &Rigid,
    method: Resample,
    out: &mut ImageF32,
    valid: &mut Vec<bool>,
) -> Result<usize, ResampleError> {
    let ch = sample.channels as usize;
    let n = sample.pixel_count();
    if n == 0 || ch == 0 {
        return Err(ResampleError::Empty);
    }
    if sample.data.len() != n * ch {
        return Err(ResampleError::BufferLength {
            expected: n * ch,
            got: sample.data.len(),
        });
    }
    out.width = sample.width;
    out.height = sample.height;
    out.channels = sample.channels;
    out.data.resize(n * ch, 0.0);
    valid.clear();
    valid.resize(n, false);
    let c = Rigid::image_center(sample.width, sample.height);
    let map = LevelMap::new(&golden_from_sample.inverse(), c, 1.0);
    let src = Src {
        data: &sample.data,
        w: sample.width as usize,
        h: sample.height as usize,
        ch,
    };
    Ok(match ch {
        1 => warp_dispatch::<1>(&src, &map, method, out, valid),
        3 => warp_dispatch::<3>(&src, &map, method, out, valid),
        4 => warp_dispatch::<4>(&src, &map, method, out, valid),
        _ => warp_dispatch::<0>(&src, &map, method, out, valid),
    })
}

/// The interleaved source image of a warp.
struct Src<'a> {
    data: &'a [f32],
    w: usize,
    h: usize,
    ch: usize,
}

fn warp_dispatch<const C: usize>(
    src: &Src<'_>,
    map: &LevelMap,
    method: Resample,
    out: &mut ImageF32,
    valid: &mut [bool],
) -> usize {
    match method {
        Resample::Nearest => warp_rows::<C, _>(src, map, out, valid, nearest_px::<C>),
        Resample::Bilinear => warp_rows::<C, _>(src, map, out, valid, bilinear_px::<C>),
        Resample::Bicubic => warp_rows::<C, _>(src, map, out, valid, bicubic_px::<C>),
    }
}

/// Rows in parallel above this many pixels (below it the thread hand-off
/// costs more than it saves).
const PAR_MIN_PIXELS: usize = 1 << 15;

fn warp_rows<const C: usize, K>(
    src: &Src<'_>,
    map: &LevelMap,
    out: &mut ImageF32,
    valid: &mut [bool],
    kernel: K,
) -> usize
where
    K: Fn(&Src<'_>, f64, f64, &mut [f32]) + Sync,
{
    let (w, ch) = (src.w, src.ch);
    let (xmax, ymax) = (src.w as f64 - 1.0, src.h as f64 - 1.0);
    let row = |(y, (orow, vrow)): (usize, (&mut [f32], &mut [bool]))| -> usize {
        let [x0, y0] = map.row_start(y as f64);
        let mut count = 0;
        for (x, (px, ok)) in orow.chunks_exact_mut(ch).zip(vrow.iter_mut()).enumerate() {
            let t = x as f64;
            let (sx, sy) = (x0 + t * map.cos, y0 - t * map.sin);
            let inside = sx >= -EDGE_EPS
                && sx <= xmax + EDGE_EPS
                && sy >= -EDGE_EPS
                && sy <= ymax + EDGE_EPS;
            if inside {
                kernel(src, sx.clamp(0.0, xmax), sy.clamp(0.0, ymax), px);
                *ok = px.iter().all(|v| v.is_finite());
            } else {
                *ok = false;
            }
            if *ok {
                count += 1;
            } else {
                px.fill(f32::NAN);
            }
        }
        count
    };
    if src.w * src.h >= PAR_MIN_PIXELS {
        out.data
            .par_chunks_exact_mut(w * ch)
            .zip(valid.par_chunks_exact_mut(w))
            .enumerate()
            .map(row)
            .sum()
    } else {
        out.data
            .chunks_exact_mut(w * ch)
            .zip(valid.chunks_exact_mut(w))
            .enumerate()
            .map(row)
            .sum()
    }
}

#[inline(always)]
fn nearest_px<const C: usize>(src: &Src<'_>, x: f64, y: f64, out: &mut [f32]) {
    let ch = if C == 0 { src.ch } else { C };
    // Round half up: a position exactly between two pixels is deterministic.
    // x, y >= 0 (clamped by the caller): truncation is floor.
    let ix = ((x + 0.5) as usize).min(src.w - 1);
    let iy = ((y + 0.5) as usize).min(src.h - 1);
    let a = (iy * src.w + ix) * ch;
    out[..ch].copy_from_slice(&src.data[a..a + ch]);
}

#[inline(always)]
fn bilinear_px<const C: usize>(src: &Src<'_>, x: f64, y: f64, out: &mut [f32]) {
    let ch = if C == 0 { src.ch } else { C };
    // x, y >= 0 (clamped by the caller): truncation is floor.
    let (ix, iy) = (x as usize, y as usize);
    let (tx, ty) = ((x - ix as f64) as f32, (y - iy as f64) as f32);
    let (x1, y1) = ((ix + 1).min(src.w - 1), (iy + 1).min(src.h - 1));
    let at = |xx: usize, yy: usize| (yy * src.w + xx) * ch;
    let (a, b, c, d) = (at(ix, iy), at(x1, iy), at(ix, y1), at(x1, y1));
    let s = src.data;
    for k in 0..ch {
        let top = s[a + k] + tx * (s[b + k] - s[a + k]);
        let bottom = s[c + k] + tx * (s[d + k] - s[c + k]);
        out[k] = top + ty * (bottom - top);
    }
}

#[inline(always)]
fn bicubic_px<const C: usize>(src: &Src<'_>, x: f64, y: f64, out: &mut [f32]) {
    let ch = if C == 0 { src.ch } else { C };
    // x, y >= 0 (clamped by the caller): truncation is floor.
    let (ix, iy) = (x as usize, y as usize);
    let wx = catmull_rom((x - ix as f64) as f32);
    let wy = catmull_rom((y - iy as f64) as f32);
    let cols = [
        ix.saturating_sub(1),
        ix,
        (ix + 1).min(src.w - 1),
        (ix + 2).min(src.w - 1),
    ];
    let rows = [
        iy.saturating_sub(1),
        iy,
        (iy + 1).min(src.h - 1),
        (iy + 2).min(src.h - 1),
    ];
    let out = &mut out[..ch];
    out.fill(0.0);
    for (&r, &wr) in rows.iter().zip(&wy) {
        for (&c, &wc) in cols.iter().zip(&wx) {
            let w = wr * wc;
            let a = (r * src.w + c) * ch;
            for (o, &v) in out.iter_mut().zip(&src.data[a..a + ch]) {
                *o += w * v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// The placement requirement: recover the transform within these.
    const TOL_PX: f64 = 0.1;
    const TOL_DEG: f64 = 0.05;

    /// A hash of a lattice point to [−1, 1].
    fn hash(ix: i64, iy: i64, seed: u64) -> f64 {
        let mut h = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
            ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
        h ^= h >> 33;
        h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
        h ^= h >> 33;
        h = h.wrapping_mul(0xC4CE_B9FE_1A85_EC53);
        h ^= h >> 33;
        (h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }

    /// Value noise with quintic fade: C² and evaluated analytically anywhere,
    /// so a transformed sample is exact, with no resampling in the truth.
    fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
        let (fx, fy) = (x.floor(), y.floor());
        let (tx, ty) = (x - fx, y - fy);
        let fade = |t: f64| t * t * t * (t * (6.0 * t - 15.0) + 10.0);
        let (u, v) = (fade(tx), fade(ty));
        let (ix, iy) = (fx as i64, fy as i64);
        let a = hash(ix, iy, seed);
        let b = hash(ix + 1, iy, seed);
        let c = hash(ix, iy + 1, seed);
        let d = hash(ix + 1, iy + 1, seed);
        let top = a + u * (b - a);
        let bottom = c + u * (d - c);
        top + v * (bottom - top)
    }

    #[derive(Debug, Clone, Copy)]
    enum Kind {
        /// Isotropic fBm (wavelengths 32 to 4 px) plus sharp-edged disks.
        Fbm,
        /// Streaks along `angle_deg`: 32 px and 20 px along, 3 px and 2 px across.
        Brushed { angle_deg: f64 },
        /// Perfect 1-D stripes across `angle_deg`: no information along them.
        Stripes { angle_deg: f64 },
    }

    struct Texture {
        kind: Kind,
        seed: u64,
        /// x, y, radius, amplitude.
        disks: Vec<[f64; 4]>,
    }

    impl Texture {
        fn new(kind: Kind, seed: u64, extent: f64) -> Self {
            let disks = match kind {
                Kind::Fbm => {
                    let count = (extent * extent / 1600.0) as i64;
                    (0..count)
                        .map(|i| {
                            let r = |k: i64| 0.5 + 0.5 * hash(i, k, seed ^ 0xD15C);
                            [
                                r(0) * extent,
                                r(1) * extent,
                                3.0 + 9.0 * r(2),
                                1.2 * hash(i, 3, seed ^ 0xD15C),
                            ]
                        })
                        .collect()
                }
                _ => Vec::new(),
            };
            Self { kind, seed, disks }
        }

        fn eval(&self, x: f64, y: f64) -> f64 {
            let s = self.seed;
            match self.kind {
                Kind::Fbm => {
                    let mut f = 0.0;
                    for (k, (lambda, amp)) in [(32.0, 1.0), (16.0, 0.7), (8.0, 0.5), (4.0, 0.35)]
                        .into_iter()
                        .enumerate()
                    {
                        f += amp * value_noise(x / lambda, y / lambda, s + k as u64);
                    }
                    for &[cx, cy, r, a] in &self.disks {
                        let d = (x - cx).hypot(y - cy);
                        if d < r + 6.0 {
                            // An edge about a pixel wide: sharp but band-limited.
                            f += a * 0.5 * (1.0 - ((d - r) / 0.7).tanh());
                        }
                    }
                    f
                }
                Kind::Brushed { angle_deg } => {
                    let (sn, cs) = angle_deg.to_radians().sin_cos();
                    let (u, v) = (x * cs + y * sn, -x * sn + y * cs);
                    value_noise(u / 32.0, v / 3.0, s) + 0.6 * value_noise(u / 20.0, v / 2.0, s + 1)
                }
                Kind::Stripes { angle_deg } => {
                    let (sn, cs) = angle_deg.to_radians().sin_cos();
                    let u = x * cs + y * sn;
                    (u / 3.0).sin() + 0.5 * (u / 1.7 + 1.0).sin()
                }
            }
        }
    }

    #[derive(Debug, Clone, Copy)]
    struct Scene {
        gain: f64,
        offset: f64,
        noise: f64,
        golden_noise: f64,
        /// x, y, radius, amplitude of a bright blob in sample pixels.
        defect: Option<[f64; 4]>,
        seed: u64,
    }

    const SCENE: Scene = Scene {
        gain: 1.1,
        offset: 0.05,
        noise: 0.02,
        golden_noise: 0.01,
        defect: None,
        seed: 7,
    };

    /// The golden crop: golden pixel g shows texture point g + o, o = n/4
    /// (the texture spans 1.5 n).
    fn golden(tex: &Texture, n: u32, scene: &Scene) -> ImageF32 {
        render(
            tex,
            n,
            &Rigid::IDENTITY,
            &Scene {
                gain: 1.0,
                offset: 0.0,
                noise: scene.golden_noise,
                defect: None,
                seed: scene.seed ^ 0x60D,
                ..*scene
            },
        )
    }

    /// The sample: sample pixel s shows the part point golden shows at
    /// g = golden_from_sample(s), evaluated exactly.
    fn render(tex: &Texture, n: u32, golden_from_sample: &Rigid, scene: &Scene) -> ImageF32 {
        let mut img = ImageF32::new(n, n, 1);
        let c = Rigid::image_center(n, n);
        let o = f64::from(n) / 4.0;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(scene.seed);
        let normal = Normal::new(0.0, 1.0).unwrap();
        for y in 0..n {
            for x in 0..n {
                let s = [f64::from(x), f64::from(y)];
                let g = golden_from_sample.apply(c, s);
                let mut v = tex.eval(g[0] + o, g[1] + o);
                if let Some([dx, dy, r, a]) = scene.defect {
                    let d = (s[0] - dx).hypot(s[1] - dy);
                    v += a * 0.5 * (1.0 - ((d - r) / 1.0).tanh());
                }
                let noise = scene.noise * normal.sample(&mut rng);
                img.data[(y * n + x) as usize] = (scene.gain * v + scene.offset + noise) as f32;
            }
        }
        img
    }

    fn errors(got: &Rigid, want: &Rigid) -> (f64, f64) {
        (
            (got.dx_px - want.dx_px)
                .abs()
                .max((got.dy_px - want.dy_px).abs()),
            (got.rotation_deg - want.rotation_deg).abs(),
        )
    }

    /// The corners of the requirement box plus interior points.
    fn transform_grid(extra: usize, seed: u64) -> Vec<Rigid> {
        let mut ts = Vec::new();
        for r in [-3.0, 0.0, 3.0] {
            for dy in [-8.0, 0.0, 8.0] {
                for dx in [-8.0, 0.0, 8.0] {
                    ts.push(Rigid::new(dx, dy, r));
                }
            }
        }
        for i in 0..extra as i64 {
            let u = |k: i64| hash(i, k, seed);
            ts.push(Rigid::new(8.0 * u(0), 8.0 * u(1), 3.0 * u(2)));
        }
        ts
    }

    /// Register every transform; assert the tolerance; return the worst errors.
    fn check_transforms(
        label: &str,
        tex: &Texture,
        n: u32,
        transforms: &[Rigid],
        scene: &Scene,
        opts: &RegisterOptions,
    ) -> (f64, f64) {
        let g = golden(tex, n, scene);
        let (mut worst_px, mut worst_deg) = (0.0f64, 0.0f64);
        let mut min_ncc = 1.0f64;
        let mut min_cond = f64::INFINITY;
        for (i, truth) in transforms.iter().enumerate() {
            let s = render(
                tex,
                n,
                truth,
                &Scene {
                    seed: scene.seed + i as u64,
                    ..*scene
                },
            );
            let res = register(&g, &s, opts)
                .unwrap_or_else(|e| panic!("{label} {n}² case {i} truth {truth:?}: {e}"));
            let (ep, ed) = errors(&res.golden_from_sample, truth);
            assert!(
                ep <= TOL_PX && ed <= TOL_DEG,
                "{label} {n}² case {i}: truth {truth:?}, got {:?} (errors {ep:.4} px, {ed:.4} deg)",
                res.golden_from_sample
            );
            worst_px = worst_px.max(ep);
            worst_deg = worst_deg.max(ed);
            min_ncc = min_ncc.min(res.ncc);
            min_cond = min_cond.min(res.conditioning);
        }
        println!(
            "{label} {n}²: {} transforms, max error {worst_px:.4} px, {worst_deg:.4} deg, min ncc {min_ncc:.3}, min conditioning {min_cond:.2e}",
            transforms.len()
        );
        (worst_px, worst_deg)
    }

    #[test]
    fn positive_rotation_is_counter_clockwise_on_screen() {
        let c = [10.0, 10.0];
        let p = Rigid::new(0.0, 0.0, 90.0).apply(c, [15.0, 10.0]);
        assert!(
            (p[0] - 10.0).abs() < 1e-12 && (p[1] - 5.0).abs() < 1e-12,
            "a point right of the centre must move up, got {p:?}"
        );
        let m = Rigid::new(0.0, 0.0, 30.0).matrix();
        let (s, co) = 30f64.to_radians().sin_cos();
        assert_eq!(m, [[co, s], [-s, co]]);
    }

    #[test]
    fn inverse_and_compose_round_trip() {
        let c = [63.5, 40.0];
        let a = Rigid::new(3.2, -1.7, 2.5);
        let b = Rigid::new(-0.4, 5.1, -7.0);
        for p in [[0.0, 0.0], [127.0, 80.0], [12.3, 70.1]] {
            let q = a.inverse().apply(c, a.apply(c, p));
            assert!(
                (q[0] - p[0]).abs() < 1e-9 && (q[1] - p[1]).abs() < 1e-9,
                "{p:?} -> {q:?}"
            );
            let ab = a.compose(&b).apply(c, p);
            let seq = a.apply(c, b.apply(c, p));
            assert!(
                (ab[0] - seq[0]).abs() < 1e-9 && (ab[1] - seq[1]).abs() < 1e-9,
                "compose at {p:?}: {ab:?} vs {seq:?}"
            );
        }
        let id = a.compose(&a.inverse());
        assert!(
            id.max_corner_distance(&Rigid::IDENTITY, 128, 81) < 1e-9,
            "{id:?}"
        );
    }

    #[test]
    fn registers_fbm_over_the_placement_range_128() {
        let n = 128;
        let tex = Texture::new(Kind::Fbm, 11, 1.5 * f64::from(n));
        check_transforms(
            "fbm",
            &tex,
            n,
            &transform_grid(8, 3),
            &SCENE,
            &RegisterOptions::default(),
        );
    }

    #[test]
    fn registers_fbm_corners_256() {
        let n = 256;
        let tex = Texture::new(Kind::Fbm, 12, 1.5 * f64::from(n));
        let ts: Vec<Rigid> = transform_grid(2, 4)
            .into_iter()
            .filter(|t| t.dx_px.abs() == 8.0 && t.dy_px.abs() == 8.0 || t.dx_px.fract() != 0.0)
            .collect();
        check_transforms("fbm", &tex, n, &ts, &SCENE, &RegisterOptions::default());
    }

    #[test]
    fn registers_non_square_odd_sizes() {
        // Odd sides exercise the level mapping (level pixel i ↔ 2^l·i) and a
        // centre off the pixel lattice in one axis only.
        let (w, h) = (161u32, 98u32);
        let tex = Texture::new(Kind::Fbm, 13, 260.0);
        let c = Rigid::image_center(w, h);
        let o = f64::from(w) / 4.0;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
        let normal = Normal::new(0.0, 0.02).unwrap();
        let mut draw = |t: &Rigid, gain: f64| {
            let mut img = ImageF32::new(w, h, 1);
            for y in 0..h {
                for x in 0..w {
                    let p = t.apply(c, [f64::from(x), f64::from(y)]);
                    let v = gain * tex.eval(p[0] + o, p[1] + o) + normal.sample(&mut rng);
                    img.data[(y * w + x) as usize] = v as f32;
                }
            }
            img
        };
        let g = draw(&Rigid::IDENTITY, 1.0);
        let (mut worst_px, mut worst_deg) = (0.0f64, 0.0f64);
        for truth in [
            Rigid::new(8.0, -8.0, 3.0),
            Rigid::new(-6.5, 3.25, -2.75),
            Rigid::new(0.4, 7.9, 0.0),
        ] {
            let s = draw(&truth, 1.08);
            let res = register(&g, &s, &RegisterOptions::default())
                .unwrap_or_else(|e| panic!("{w}x{h} truth {truth:?}: {e}"));
            let (ep, ed) = errors(&res.golden_from_sample, &truth);
            assert!(
                ep <= TOL_PX && ed <= TOL_DEG,
                "{w}x{h}: truth {truth:?}, got {:?}",
                res.golden_from_sample
            );
            worst_px = worst_px.max(ep);
            worst_deg = worst_deg.max(ed);
        }
        println!("fbm {w}x{h}: max error {worst_px:.4} px, {worst_deg:.4} deg");
    }

    #[test]
    fn registers_brushed_texture() {
        let n = 128;
        let tex = Texture::new(Kind::Brushed { angle_deg: 20.0 }, 21, 1.5 * f64::from(n));
        check_transforms(
            "brushed",
            &tex,
            n,
            &transform_grid(4, 5),
            &SCENE,
            &RegisterOptions::default(),
        );
        let tex = Texture::new(Kind::Brushed { angle_deg: 0.0 }, 22, 384.0);
        let ts = [Rigid::new(8.0, -8.0, 3.0), Rigid::new(-5.3, 6.1, -2.2)];
        check_transforms(
            "brushed",
            &tex,
            256,
            &ts,
            &SCENE,
            &RegisterOptions::default(),
        );
    }

    #[test]
    fn gain_noise_and_gradient_representation() {
        let n = 128;
        let tex = Texture::new(Kind::Fbm, 31, 192.0);
        let ts = [Rigid::new(7.5, -6.25, 2.8), Rigid::new(-8.0, 8.0, -3.0)];
        let dim = Scene {
            gain: 0.9,
            offset: -0.1,
            noise: 0.04,
            ..SCENE
        };
        check_transforms(
            "fbm dim, noisy",
            &tex,
            n,
            &ts,
            &dim,
            &RegisterOptions::default(),
        );
        let opts = RegisterOptions {
            representation: Representation::GradientMagnitude,
            ..RegisterOptions::default()
        };
        check_transforms("fbm gradient", &tex, n, &ts, &SCENE, &opts);
        // Log-compressed: gain and offset invariant too.
        let opts = RegisterOptions {
            representation: Representation::LogIntensity,
            ..RegisterOptions::default()
        };
        check_transforms("fbm log, dim, noisy", &tex, n, &ts, &dim, &opts);
    }

    #[test]
    fn defect_blob_does_not_move_the_estimate() {
        let n = 256;
        let tex = Texture::new(Kind::Fbm, 41, 384.0);
        let g = golden(&tex, n, &SCENE);
        let truth = Rigid::new(6.3, -4.7, 2.1);
        // Radius 18 px: 1.56 % of the image, three texture deviations bright.
        let area = std::f64::consts::PI * 18.0 * 18.0 / f64::from(n * n);
        let blob = Scene {
            defect: Some([90.0, 160.0, 18.0, 3.0]),
            ..SCENE
        };
        let clean = register(
            &g,
            &render(&tex, n, &truth, &SCENE),
            &RegisterOptions::default(),
        )
        .unwrap();
        let dented = register(
            &g,
            &render(&tex, n, &truth, &blob),
            &RegisterOptions::default(),
        )
        .unwrap();
        let (ep, ed) = errors(&dented.golden_from_sample, &truth);
        let (cp, cd) = errors(&clean.golden_from_sample, &truth);
        println!(
            "defect {:.2}% of image: errors {ep:.4} px {ed:.4} deg (clean {cp:.4} px {cd:.4} deg), ncc {:.3}",
            100.0 * area,
            dented.ncc
        );
        assert!(
            ep <= TOL_PX && ed <= TOL_DEG,
            "with a defect: truth {truth:?}, got {:?}",
            dented.golden_from_sample
        );
        let moved = dented
            .golden_from_sample
            .max_corner_distance(&clean.golden_from_sample, n, n);
        assert!(
            moved < 0.05,
            "the defect moved the estimate by {moved:.4} px at the corners"
        );
        // Without IRLS the same defect pulls harder: the robust path matters.
        let ls = register(
            &g,
            &render(&tex, n, &truth, &blob),
            &RegisterOptions {
                robust: false,
                ..RegisterOptions::default()
            },
        )
        .unwrap();
        let ls_moved = ls
            .golden_from_sample
            .max_corner_distance(&clean.golden_from_sample, n, n);
        println!(
            "least squares: the defect moves the estimate by {ls_moved:.4} px, robust {moved:.4} px"
        );
    }

    #[test]
    fn wrong_part_is_rejected() {
        let n = 128;
        let g = golden(&Texture::new(Kind::Fbm, 51, 192.0), n, &SCENE);
        let other = Texture::new(Kind::Fbm, 52, 192.0);
        let s = render(&other, n, &Rigid::new(2.0, 1.0, 1.0), &SCENE);
        match register(&g, &s, &RegisterOptions::default()) {
            Err(e @ RegisterError::LowCorrelation { ncc, .. }) => {
                println!("wrong part: {e}");
                assert!(ncc < 0.5, "ncc {ncc}");
            }
            other => panic!("expected a low-correlation error, got {other:?}"),
        }
        // A brushed part against an fBm golden.
        let s = render(
            &Texture::new(Kind::Brushed { angle_deg: 10.0 }, 53, 192.0),
            n,
            &Rigid::IDENTITY,
            &SCENE,
        );
        assert!(
            matches!(
                register(&g, &s, &RegisterOptions::default()),
                Err(RegisterError::LowCorrelation { .. })
            ),
            "brushed sample against fbm golden must fail"
        );
    }

    #[test]
    fn empty_turntable_is_rejected() {
        let n = 128;
        let g = golden(&Texture::new(Kind::Fbm, 61, 192.0), n, &SCENE);
        let mut flat = ImageF32::new(n, n, 1);
        flat.data.fill(0.3);
        let e = register(&g, &flat, &RegisterOptions::default()).unwrap_err();
        assert!(
            matches!(
                e,
                RegisterError::NoTexture {
                    which: "sample",
                    ..
                }
            ),
            "uniform sample: {e}"
        );
        println!("uniform: {e}");
        let zero = ImageF32::new(n, n, 1);
        let e = register(&zero, &zero, &RegisterOptions::default()).unwrap_err();
        assert!(
            matches!(
                e,
                RegisterError::NoTexture {
                    which: "golden",
                    ..
                }
            ),
            "all zero: {e}"
        );
        // An empty turntable seen through sensor noise has "texture", but no match.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let normal = Normal::new(0.3, 0.01).unwrap();
        let noisy = ImageF32 {
            data: (0..n * n).map(|_| normal.sample(&mut rng) as f32).collect(),
            ..flat
        };
        let e = register(&g, &noisy, &RegisterOptions::default()).unwrap_err();
        println!("noisy empty: {e}");
        assert!(
            matches!(e, RegisterError::LowCorrelation { .. }),
            "noisy empty turntable: {e}"
        );
    }

    #[test]
    fn bad_inputs_give_errors_not_panics() {
        let tex = Texture::new(Kind::Fbm, 71, 192.0);
        let g = golden(&tex, 128, &SCENE);
        let s = render(&tex, 96, &Rigid::IDENTITY, &SCENE);
        let e = register(&g, &s, &RegisterOptions::default()).unwrap_err();
        assert!(matches!(e, RegisterError::SizeMismatch { .. }), "{e}");
        assert!(
            e.to_string().contains("128x128") && e.to_string().contains("96x96"),
            "{e}"
        );
        let one = ImageF32::new(1, 1, 1);
        let e = register(&one, &one, &RegisterOptions::default()).unwrap_err();
        assert!(matches!(e, RegisterError::TooSmall { .. }), "{e}");
        let empty = ImageF32::new(0, 0, 1);
        assert!(register(&empty, &empty, &RegisterOptions::default()).is_err());
        let mut short = g.clone();
        short.data.pop();
        let e = register(&short, &g, &RegisterOptions::default()).unwrap_err();
        assert!(
            matches!(
                e,
                RegisterError::BadBuffer {
                    which: "golden",
                    ..
                }
            ),
            "{e}"
        );
        let mut nan = g.clone();
        nan.data.fill(f32::NAN);
        let e = register(&g, &nan, &RegisterOptions::default()).unwrap_err();
        assert!(
            matches!(
                e,
                RegisterError::Missing {
                    which: "sample",
                    ..
                }
            ),
            "{e}"
        );
        let bad = RegisterOptions {
            max_shift_px: f64::NAN,
            ..RegisterOptions::default()
        };
        let e = register(&g, &g, &bad).unwrap_err();
        assert!(
            matches!(
                e,
                RegisterError::BadOption {
                    name: "max_shift_px",
                    ..
                }
            ),
            "{e}"
        );
        // 16×16 is the smallest size accepted; it must not panic either way.
        let tiny_tex = Texture::new(Kind::Fbm, 72, 24.0);
        let tg = golden(&tiny_tex, 16, &SCENE);
        let ts = render(&tiny_tex, 16, &Rigid::new(1.0, 0.0, 0.0), &SCENE);
        let r = register(&tg, &ts, &RegisterOptions::default());
        if let Ok(r) = &r {
            assert!(r.ncc.is_finite() && r.residual.is_finite(), "{r:?}");
        }
    }

    #[test]
    fn nan_pixels_are_masked() {
        let n = 128;
        let tex = Texture::new(Kind::Fbm, 81, 192.0);
        let g = golden(&tex, n, &SCENE);
        let truth = Rigid::new(-4.4, 3.3, -1.5);
        let mut s = render(&tex, n, &truth, &SCENE);
        for x in 0..n {
            s.data[(40 * n + x) as usize] = f32::NAN; // a dead row
        }
        for i in (0..s.data.len()).step_by(97) {
            s.data[i] = f32::INFINITY;
        }
        let res = register(&g, &s, &RegisterOptions::default()).unwrap();
        let (ep, ed) = errors(&res.golden_from_sample, &truth);
        assert!(
            ep <= TOL_PX && ed <= TOL_DEG,
            "got {:?}, truth {truth:?}",
            res.golden_from_sample
        );
        assert!(res.ncc.is_finite() && res.overlap_fraction > 0.5, "{res:?}");
    }

    #[test]
    fn placement_beyond_the_bounds_is_an_error() {
        let n = 128;
        let tex = Texture::new(Kind::Fbm, 91, 192.0);
        let g = golden(&tex, n, &SCENE);
        let s = render(&tex, n, &Rigid::new(12.0, 0.0, 1.0), &SCENE);
        let opts = RegisterOptions {
            max_shift_px: 6.0,
            ..RegisterOptions::default()
        };
        let e = register(&g, &s, &opts).unwrap_err();
        println!("beyond bounds: {e}");
        assert!(
            matches!(
                e,
                RegisterError::OutOfBounds { .. } | RegisterError::LowCorrelation { .. }
            ),
            "{e}"
        );
        let s = render(&tex, n, &Rigid::new(0.0, 0.0, 4.0), &SCENE);
        let opts = RegisterOptions {
            max_rotation_deg: 2.0,
            ..RegisterOptions::default()
        };
        let e = register(&g, &s, &opts).unwrap_err();
        println!("beyond rotation bounds: {e}");
        assert!(matches!(e, RegisterError::OutOfBounds { .. }), "{e}");
    }

    #[test]
    fn stripes_are_degenerate() {
        let n = 128;
        let tex = Texture::new(Kind::Stripes { angle_deg: 30.0 }, 0, 192.0);
        let g = golden(&tex, n, &SCENE);
        let s = render(&tex, n, &Rigid::new(2.0, 1.0, 0.5), &SCENE);
        let e = register(&g, &s, &RegisterOptions::default()).unwrap_err();
        println!("stripes: {e}");
        assert!(matches!(e, RegisterError::Degenerate { .. }), "{e}");
        // More noise in both must not pass for texture along the stripes.
        let noisy = Scene {
            noise: 0.05,
            golden_noise: 0.05,
            ..SCENE
        };
        let g = golden(&tex, n, &noisy);
        let s = render(&tex, n, &Rigid::new(-3.0, 2.0, -1.0), &noisy);
        let e = register(&g, &s, &RegisterOptions::default()).unwrap_err();
        println!("noisy stripes: {e}");
        assert!(matches!(e, RegisterError::Degenerate { .. }), "{e}");
    }

    #[test]
    fn warp_round_trip_reproduces_golden() {
        let n = 128;
        let tex = Texture::new(Kind::Fbm, 101, 192.0);
        let clean = Scene {
            noise: 0.0,
            golden_noise: 0.0,
            gain: 1.0,
            offset: 0.0,
            ..SCENE
        };
        let g = golden(&tex, n, &clean);
        let truth = Rigid::new(5.5, -7.25, 2.5);
        let s = render(&tex, n, &truth, &clean);
        let (_, gs) = Plane::from_image(&g).stats();
        for (method, tol) in [(Resample::Bilinear, 0.06), (Resample::Bicubic, 0.02)] {
            let w = warp_rigid(&s, &truth, method).unwrap();
            let (mut n_ok, mut ss, mut worst) = (0usize, 0.0f64, (0.0f64, 0usize));
            for (i, (&a, &b)) in w.data.iter().zip(&g.data).enumerate() {
                if a.is_finite() {
                    n_ok += 1;
                    let d = f64::from(a - b);
                    ss += d * d;
                    if d.abs() > worst.0 {
                        worst = (d.abs(), i);
                    }
                }
            }
            let rms = (ss / n_ok as f64).sqrt() / gs.std;
            println!(
                "round trip {method:?}: rms {rms:.4} of the golden std, worst {:.4} at pixel ({}, {}), {n_ok} valid",
                worst.0,
                worst.1 % n as usize,
                worst.1 / n as usize
            );
            assert!(rms < tol, "{method:?}: rms {rms:.4} of the golden std");
            assert!(
                n_ok > (n * n) as usize * 3 / 4,
                "{method:?}: only {n_ok} valid pixels"
            );
        }
    }

    #[test]
    fn warp_identity_is_exact_and_mask_marks_outside() {
        let mut img = ImageF32::new(9, 7, 3);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = ((i * 31) % 17) as f32;
        }
        for m in [Resample::Nearest, Resample::Bilinear, Resample::Bicubic] {
            let w = warp_rigid(&img, &Rigid::IDENTITY, m).unwrap();
            assert_eq!(w.data, img.data, "{m:?} identity");
            // An integer shift by +2 px: golden x takes sample x − 2.
            let mut out = ImageF32::new(0, 0, 0);
            let mut valid = Vec::new();
            let count =
                warp_rigid_into(&img, &Rigid::new(2.0, 0.0, 0.0), m, &mut out, &mut valid).unwrap();
            assert_eq!(count, 7 * 7, "{m:?} valid count");
            for y in 0..7u32 {
                for x in 0..9u32 {
                    let got = out.pixel(x, y);
                    if x < 2 {
                        assert!(
                            !valid[(y * 9 + x) as usize] && got.iter().all(|v| v.is_nan()),
                            "{m:?} ({x}, {y})"
                        );
                    } else {
                        assert!(valid[(y * 9 + x) as usize], "{m:?} ({x}, {y})");
                        let want = img.pixel(x - 2, y);
                        for k in 0..3 {
                            assert!(
                                (got[k] - want[k]).abs() < 1e-5,
                                "{m:?} ({x}, {y}) ch {k}: {} vs {}",
                                got[k],
                                want[k]
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn warp_generic_channels_match_single_channel() {
        let n = 40u32;
        let mut img = ImageF32::new(n, n, 2);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = ((i * 37) % 101) as f32 / 101.0;
        }
        let t = Rigid::new(1.3, -2.2, 7.0);
        for m in [Resample::Nearest, Resample::Bilinear, Resample::Bicubic] {
            let w2 = warp_rigid(&img, &t, m).unwrap();
            for k in 0..2 {
                let plane = ImageF32 {
                    width: n,
                    height: n,
                    channels: 1,
                    data: img.data.iter().skip(k).step_by(2).copied().collect(),
                };
                let w1 = warp_rigid(&plane, &t, m).unwrap();
                for (i, &a) in w1.data.iter().enumerate() {
                    let b = w2.data[i * 2 + k];
                    assert!(
                        a == b || (a.is_nan() && b.is_nan()),
                        "{m:?} pixel {i} ch {k}: {a} vs {b}"
                    );
                }
            }
        }
        let bad = ImageF32 {
            width: 3,
            height: 3,
            channels: 1,
            data: vec![0.0; 4],
        };
        assert!(warp_rigid(&bad, &t, Resample::Bilinear).is_err());
    }

    /// `cargo test --release --lib inspect::register::tests::timing -- --ignored --nocapture`
    /// Prints min and median over repetitions (the minimum is the least
    /// disturbed by other load on the machine). No timed assertion.
    #[test]
    #[ignore = "timing; run in release"]
    fn timing_register_256() {
        fn min_median(mut v: Vec<f64>) -> (f64, f64) {
            v.sort_by(f64::total_cmp);
            (v[0] * 1e3, v[v.len() / 2] * 1e3)
        }
        let time = |f: &mut dyn FnMut()| -> Vec<f64> {
            (0..30)
                .map(|_| {
                    let t0 = std::time::Instant::now();
                    f();
                    t0.elapsed().as_secs_f64()
                })
                .collect()
        };
        let n = 256;
        let tex = Texture::new(Kind::Fbm, 111, 384.0);
        let g = golden(&tex, n, &SCENE);
        let truth = Rigid::new(7.3, -5.1, 2.7);
        let s = render(&tex, n, &truth, &SCENE);
        let opts = RegisterOptions::default();
        let res = register(&g, &s, &opts).unwrap();
        let (lo, med) = min_median(time(&mut || {
            std::hint::black_box(register(&g, &s, &opts).unwrap());
        }));
        println!(
            "register 256²: min {lo:.2} ms, median {med:.2} ms per call, {} iterations",
            res.iterations
        );
        let mut out = ImageF32::new(0, 0, 0);
        let mut valid = Vec::new();
        let s3 = ImageF32 {
            channels: 3,
            data: s.data.iter().flat_map(|&v| [v, v, v]).collect(),
            ..s.clone()
        };
        for (label, img) in [("x1", &s), ("x3", &s3)] {
            for m in [Resample::Bilinear, Resample::Bicubic] {
                let (lo, med) = min_median(time(&mut || {
                    warp_rigid_into(img, &truth, m, &mut out, &mut valid).unwrap();
                }));
                println!("warp 256² {label} {m:?}: min {lo:.3} ms, median {med:.3} ms");
            }
        }
    }
}
