//! Rotation from the φ-shift of the angular response.
//!
//! Why: image registration finds the rotation from texture the golden and
//! the sample share. A part whose only design feature is rotationally
//! symmetric (a turned ring) and whose micro-texture differs from part to
//! part (brushing streaks) shares nothing that pins the rotation: the
//! image's rotation is then noise (degrees off) or ill-conditioned. The
//! anisotropic reflectance still turns with the part: a part turned on the
//! turntable has its highlight lobes shifted in φ in its back-rotated ABTF.
//! Where image texture cannot fix the rotation, this shift can.
//!
//! # Sign
//!
//! A sample registered with `golden_from_sample.rotation_deg = ψ` shows at
//! its own azimuth φ what the golden shows at φ + ψ (docs/inspection.md,
//! section 2a): S(θ, φ) = G(θ, φ + ψ). [`estimate_rotation`] returns that ψ,
//! so it is directly comparable with the image registration's rotation.
//!
//! # Method
//!
//! 1. **Profiles** ([`PhiProfiles`]): per situation the mean over pixels of
//!    the plane (channel mean, finite values only) with the brightest and
//!    darkest [`TRIM`] of the pixels cut. A statistic of the *set* of pixel
//!    values: where the part lies in the view (shift, rotation) does not
//!    change it, texture that differs from part to part changes it only
//!    through its statistics, and a small defect falls into the cut tails (a
//!    bright scratch would dominate a plain mean). Not the median: the
//!    golden mean averages several parts and resampling smooths them, which
//!    narrows the distribution of values and moves the median of a skewed
//!    one (a highlight) by an amount that depends on φ; a mean is linear and
//!    does not move (measured on the symmetric brushed part: per-ring errors
//!    of 0.5-3.5° with the median against a golden mean, 0.3° between two
//!    single parts).
//! 2. **Per θ ring**, the profile is divided by its mean (a gain per ring,
//!    LED drift and exposure, drops out) and fitted with a Fourier series
//!    of K = ⌊(n − 1)/2⌋ harmonics by least squares (n φ steps, at most
//!    [`MAX_HARMONIC`]; on evenly spaced φ the DFT, band-limited
//!    interpolation otherwise).
//! 3. **Shift**: the AC correlation C_r(ψ) = ⟨s̃(φ), g̃(φ + ψ)⟩ over the
//!    circle is a trigonometric polynomial in ψ, so it is evaluated for any
//!    ψ, not just whole φ steps: a coarse search of Σ_r C_r/√(N_r P_r)
//!    (N, P the AC energies of golden and sample) over the search bounds in
//!    [`COARSE_STEP_DEG`] steps, then Newton on each ring's C_r. A brushed
//!    lobe has period 180° (and a weave's 90°): the bounds (at most ±45°
//!    plus a margin) exclude the 180° alias; a second maximum nearly as high
//!    within them marks the estimate ambiguous, resolved by a hint (the
//!    image registration's rotation) when one is given.
//! 4. **Per ring** the gain a_r = C_r/N_r, the residual mean square
//!    P_r − C_r²/N_r (plus both series' own fit residuals) and the standard
//!    error of ψ_r from the Fisher information, σ_r² = σ̂²/(a_r² n D_r), D_r
//!    the mean square φ-derivative of the golden series.
//! 5. **Combination**: the rings within 3σ of the weighted median, weighted
//!    by 1/(σ_r² + τ²) (τ = [`MODEL_FLOOR_DEG`]: interpolation of a lobe
//!    narrower than the φ step is not exact, so no ring counts as perfect);
//!    the standard error is inflated by the rings' scatter where it exceeds
//!    their errors.
//!
//! # Confidence
//!
//! [`AngularEstimate::confident`] holds when the golden's response is
//! anisotropic enough ([`MIN_ANISOTROPY`], else [`Unavailable::Isotropic`]),
//! the shifted golden profiles explain most of the sample's
//! ([`MIN_FIT`]; a wrong part's response does not), the standard error is
//! at most [`MAX_STD_DEG`] and the maximum is unique within the bounds.
//! Scattered (dome-form) tables have no φ rings: not applicable
//! ([`Unavailable::NotGrid`]).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::abtf::{AbtfError, AbtfReader};
use crate::golden::{GoldenError, GoldenModel};
use crate::inspect::planes::PlaneView;
use crate::lighting::Grid;
use std::sync::OnceLock;

/// Fewest φ steps per ring: the second harmonic (a brushed lobe) and three
/// degrees of freedom left for the residual.
pub const MIN_PHI: usize = 6;
/// Most harmonics fitted per ring (features finer than 360°/64 in φ are
/// beyond any turntable step in use).
pub const MAX_HARMONIC: usize = 32;
/// Smallest RMS relative modulation of the golden's φ-profiles (AC energy of
/// the mean-normalized profile, averaged over rings, square root) that
/// carries information: a diffuse or isotropically glossy part under LED
/// drift of a percent stays below it, brushed steel is above 0.3.
pub const MIN_ANISOTROPY: f64 = 0.03;
/// Smallest fraction of the sample profiles' AC energy the shifted golden
/// profiles explain for a confident estimate.
pub const MIN_FIT: f64 = 0.8;
/// Largest standard error of a confident estimate, degrees. Generous on
/// purpose: the estimate is only asked where the image's rotation is in
/// doubt, and there it was measured 1-3° off; on the symmetric brushed
/// test part the standard errors are 0.4-1.4° (pessimistic: the errors
/// were 0.004-0.24°).
pub const MAX_STD_DEG: f64 = 1.5;
/// Model error floor per ring, degrees (see the module docs, step 5).
pub const MODEL_FLOOR_DEG: f64 = 0.05;
/// Step of the coarse search, degrees.
pub const COARSE_STEP_DEG: f64 = 0.25;
/// Margin added to the search bounds, degrees.
pub const BOUND_MARGIN_DEG: f64 = 1.0;
/// A second local maximum of the coarse objective at least this fraction of
/// the best one, more than [`AMBIGUITY_SEPARATION_DEG`] away, makes the
/// estimate ambiguous.
pub const AMBIGUITY_RATIO: f64 = 0.9;
pub const AMBIGUITY_SEPARATION_DEG: f64 = 10.0;
/// How far a ring's own maximum may lie from the joint coarse maximum,
/// degrees (farther: the ring is left out).
const REFINE_REACH_DEG: f64 = 2.0;
/// Floor of the per-sample residual (relative units): quantization and the
/// smallest LED drift; keeps a noise-free synthetic ring from an infinite
/// weight.
const SIGMA_FLOOR: f64 = 1e-3;

/// Per θ ring the φ-profile of the plane trimmed means, φ-major like the grid:
/// `values[iphi * n_theta + itheta]` (NaN where a plane has no valid pixel).
#[derive(Debug, Clone, PartialEq)]
pub struct PhiProfiles {
    pub thetas_deg: Vec<f64>,
    pub phis_deg: Vec<f64>,
    pub values: Vec<f64>,
}

/// Why there is no angular estimate (not an error: registration goes on
/// with the image alone).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Unavailable {
    #[error(
        "the situations are not a θ × φ grid (scattered dome tables have no φ rings to shift along)"
    )]
    NotGrid,
    #[error("{n} φ steps per ring are too few for an angular estimate (need {min})")]
    TooFewPhi { n: usize, min: usize },
    #[error("golden and sample situation grids differ")]
    GridMismatch,
    #[error("no θ ring has a usable φ-profile in both golden and sample")]
    NoRings,
    #[error(
        "the angular response is nearly isotropic (modulation {anisotropy:.4} below {min}): it carries no rotation"
    )]
    Isotropic { anisotropy: f64, min: f64 },
}

/// The rotation estimated from the φ-shift (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AngularEstimate {
    /// `golden_from_sample` rotation, degrees: S(φ) = G(φ + ψ).
    pub rotation_deg: f64,
    /// Its standard error, degrees.
    pub std_deg: f64,
    /// RMS relative modulation of the golden's φ-profiles ([`MIN_ANISOTROPY`]).
    pub anisotropy: f64,
    /// Fraction of the sample profiles' AC energy explained by the shifted
    /// golden profiles (1 = identical up to a gain per ring).
    pub fit: f64,
    /// Rings that entered the combination, of `rings` with usable profiles.
    pub rings_used: usize,
    pub rings: usize,
    /// A second maximum nearly as high lies within the bounds (a response
    /// with period 90°); resolved by the hint when one was given.
    pub ambiguous: bool,
    /// Whether a hint picked among ambiguous maxima.
    pub hinted: bool,
    /// All of: anisotropic, fit ≥ [`MIN_FIT`], std ≤ [`MAX_STD_DEG`],
    /// unambiguous (or resolved by a hint).
    pub confident: bool,
}

impl PhiProfiles {
    pub fn n_theta(&self) -> usize {
        self.thetas_deg.len()
    }

    pub fn n_phi(&self) -> usize {
        self.phis_deg.len()
    }

    fn at(&self, itheta: usize, iphi: usize) -> f64 {
        self.values[iphi * self.thetas_deg.len() + itheta]
    }

    /// Profiles of `grid` from its planes: `read(i, buf)` fills plane `i`
    /// (`channels` interleaved values per pixel); `mask`, when given, says
    /// which pixels count.
    pub fn from_planes<E, F>(
        grid: &Grid,
        samples_per_plane: usize,
        channels: usize,
        mask: Option<&[bool]>,
        read: F,
    ) -> Result<Self, E>
    where
        E: Send,
        F: Fn(usize, &mut [f32]) -> Result<(), E> + Sync,
    {
        let ch = channels.max(1);
        let values = (0..grid.len())
            .into_par_iter()
            .map_init(
                || (vec![0f32; samples_per_plane], Vec::new()),
                |(buf, px), i| {
                    read(i, buf)?;
                    px.clear();
                    for (p, v) in buf.chunks_exact(ch).enumerate() {
                        if mask.is_some_and(|m| !m.get(p).copied().unwrap_or(false)) {
                            continue;
                        }
                        let m = v.iter().map(|&a| f64::from(a)).sum::<f64>() / ch as f64;
                        if m.is_finite() {
                            px.push(m as f32);
                        }
                    }
                    Ok(trimmed_mean(px, TRIM))
                },
            )
            .collect::<Result<Vec<f64>, E>>()?;
        Ok(Self {
            thetas_deg: grid.thetas_deg.clone(),
            phis_deg: grid.phis_deg.clone(),
            values,
        })
    }

    /// The profiles of a part's ABTF; [`Unavailable::NotGrid`] for a
    /// scattered table.
    pub fn of_abtf(reader: &AbtfReader) -> Result<Result<Self, Unavailable>, AbtfError> {
        let h = reader.header();
        let Some(grid) = h.situations.grid() else {
            return Ok(Err(Unavailable::NotGrid));
        };
        if grid.n_phi() < MIN_PHI {
            return Ok(Err(Unavailable::TooFewPhi {
                n: grid.n_phi(),
                min: MIN_PHI,
            }));
        }
        Self::from_planes(
            grid,
            reader.samples_per_plane(),
            h.channels as usize,
            None,
            |i, buf| {
                PlaneView::open(reader, i)?.decode_into(buf);
                Ok(())
            },
        )
        .map(Ok)
    }

    /// The profiles of a golden model's mean (pixels no part covers left
    /// out).
    pub fn of_golden(golden: &GoldenModel) -> Result<Result<Self, Unavailable>, GoldenError> {
        let h = golden.header();
        let Some(grid) = h.situations.grid() else {
            return Ok(Err(Unavailable::NotGrid));
        };
        if grid.n_phi() < MIN_PHI {
            return Ok(Err(Unavailable::TooFewPhi {
                n: grid.n_phi(),
                min: MIN_PHI,
            }));
        }
        let mask: Vec<bool> = golden.valid_count().iter().map(|&c| c > 0).collect();
        Self::from_planes(
            grid,
            golden.samples_per_plane(),
            h.channels as usize,
            Some(&mask),
            |i, buf| golden.mean_plane(i, buf),
        )
        .map(Ok)
    }
}

/// The energy that harmonics beyond Nyquist fold onto harmonics 1..=K:
/// harmonic n − k lands on k. The spectrum beyond the observed one is
/// extrapolated geometrically from the peak amplitude to the largest one
/// above K (a lobe's harmonics decay about geometrically: measured on GGX
/// lobes, |F₁₀/F₂| ≈ |F₄/F₂|⁴).
fn alias_energy(c: &Series, k_max: usize, n: usize) -> f64 {
    let amp: Vec<f64> = c.a.iter().zip(&c.b).map(|(a, b)| a.hypot(*b)).collect();
    let Some((kp, ap)) = amp
        .iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))
    else {
        return 0.0;
    };
    let Some((ku, au)) = amp
        .iter()
        .copied()
        .enumerate()
        .skip(k_max.max(kp + 1))
        .max_by(|a, b| a.1.total_cmp(&b.1))
    else {
        return 0.0;
    };
    if !(ap > 0.0 && au > 0.0) {
        return 0.0;
    }
    // Per-harmonic decay (indices are k − 1 on both sides).
    let rho = (au / ap).powf(1.0 / (ku - kp) as f64).min(1.0);
    (1..=k_max)
        .map(|k| {
            let from = (n - k) as f64 - (kp + 1) as f64;
            0.5 * (ap * rho.powf(from)).powi(2)
        })
        .sum()
}

/// Harmonics used with n φ steps: K = ⌊n/4⌋ (at least 2, at most
/// [`MAX_HARMONIC`]). A lobe narrower than the φ step has harmonics beyond
/// the Nyquist limit n/2 that alias onto harmonic n − k with the opposite
/// sense of rotation, so a shift moves them the wrong way; below n/4 the
/// aliased partners (n − k > 3n/4) are the weak tail of the lobe. Measured
/// on a GGX lobe (α 0.1 / 0.3) at 30° steps: a ring 0.8° off with all
/// harmonics below Nyquist, within 0.05° with K = n/4.
fn harmonics(n: usize) -> usize {
    (n / 4).max(2).min((n - 1) / 2).min(MAX_HARMONIC)
}

/// Fraction of the pixels cut at either end of a plane's values before
/// averaging ([`PhiProfiles`]).
pub const TRIM: f64 = 0.02;

/// Mean of the values between the `trim` and 1 − `trim` quantiles; NaN
/// when empty.
fn trimmed_mean(v: &mut [f32], trim: f64) -> f64 {
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    let cut = ((n as f64 * trim) as usize).min((n - 1) / 2);
    let mid = if cut > 0 {
        v.select_nth_unstable_by(cut, f32::total_cmp);
        let rest = &mut v[cut..];
        let keep = rest.len() - cut;
        rest.select_nth_unstable_by(keep - 1, f32::total_cmp);
        &rest[..keep]
    } else {
        &v[..]
    };
    mid.iter().map(|&x| f64::from(x)).sum::<f64>() / mid.len() as f64
}

/// The rotation that aligns the sample's φ-profiles with the golden's
/// (sign and method in the module docs), searched within
/// ±(`bound_deg` + [`BOUND_MARGIN_DEG`]). `hint_deg` (the image
/// registration's rotation) picks among maxima nearly as high as each other.
pub fn estimate_rotation(
    golden: &PhiProfiles,
    sample: &PhiProfiles,
    bound_deg: f64,
    hint_deg: Option<f64>,
) -> Result<AngularEstimate, Unavailable> {
    if golden.thetas_deg != sample.thetas_deg
        || golden.phis_deg.len() != sample.phis_deg.len()
        || golden
            .phis_deg
            .iter()
            .zip(&sample.phis_deg)
            .any(|(a, b)| (a - b).abs() > 1e-6)
        || golden.values.len() != sample.values.len()
        || golden.values.len() != golden.n_theta() * golden.n_phi()
    {
        return Err(Unavailable::GridMismatch);
    }
    let n = golden.n_phi();
    if n < MIN_PHI {
        return Err(Unavailable::TooFewPhi { n, min: MIN_PHI });
    }
    let phis: Vec<f64> = golden.phis_deg.iter().map(|p| p.to_radians()).collect();
    let k_max = harmonics(n);
    let Some(basis) = FourierBasis::new(&phis, ((n - 1) / 2).min(2 * MAX_HARMONIC)) else {
        return Err(Unavailable::NoRings);
    };
    let mut rings = Vec::new();
    for it in 0..golden.n_theta() {
        let g: Vec<f64> = (0..n).map(|j| golden.at(it, j)).collect();
        let s: Vec<f64> = (0..n).map(|j| sample.at(it, j)).collect();
        if let (Some(gs), Some(ss)) = (basis.fit_normalized(&g), basis.fit_normalized(&s)) {
            rings.push(Ring::new(gs, ss, k_max, n));
        }
    }
    if rings.is_empty() {
        return Err(Unavailable::NoRings);
    }
    let anisotropy = (rings.iter().map(|r| r.n_g).sum::<f64>() / rings.len() as f64).sqrt();
    if anisotropy.is_nan() || anisotropy < MIN_ANISOTROPY {
        return Err(Unavailable::Isotropic {
            anisotropy: if anisotropy.is_finite() {
                anisotropy
            } else {
                0.0
            },
            min: MIN_ANISOTROPY,
        });
    }

    // Coarse search of the summed normalized correlation.
    let bound = bound_deg.abs().min(45.0) + BOUND_MARGIN_DEG;
    let steps = (2.0 * bound / COARSE_STEP_DEG).ceil() as usize;
    let grid: Vec<f64> = (0..=steps)
        .map(|i| -bound + 2.0 * bound * i as f64 / steps as f64)
        .collect();
    let score = |psi_deg: f64| -> f64 {
        let psi = psi_deg.to_radians();
        rings
            .iter()
            .filter(|r| r.n_g > 0.0 && r.p_s > 0.0)
            .map(|r| r.corr(psi).0 / (r.n_g * r.p_s).sqrt())
            .sum()
    };
    let scores: Vec<f64> = grid.iter().map(|&p| score(p)).collect();
    let mut maxima: Vec<(f64, f64)> = (0..scores.len())
        .filter(|&i| {
            (i == 0 || scores[i] >= scores[i - 1])
                && (i + 1 == scores.len() || scores[i] > scores[i + 1])
        })
        .map(|i| (scores[i], grid[i]))
        .collect();
    maxima.sort_by(|a, b| b.0.total_cmp(&a.0));
    let Some(&(best_score, best_at)) = maxima.first() else {
        return Err(Unavailable::NoRings);
    };
    let rivals: Vec<f64> = maxima
        .iter()
        .filter(|(s, at)| {
            *s >= AMBIGUITY_RATIO * best_score
                && best_score > 0.0
                && (at - best_at).abs() > AMBIGUITY_SEPARATION_DEG
        })
        .map(|&(_, at)| at)
        .collect();
    let ambiguous = !rivals.is_empty();
    let (start, hinted) = match hint_deg.filter(|h| h.is_finite() && ambiguous) {
        Some(h) => {
            let pick = std::iter::once(best_at)
                .chain(rivals.iter().copied())
                .min_by(|a, b| (a - h).abs().total_cmp(&(b - h).abs()))
                .unwrap_or(best_at);
            (pick, true)
        }
        None => (best_at, false),
    };

    // Per ring: Newton from the coarse maximum, gain, residual, error.
    let floor = MODEL_FLOOR_DEG.to_radians();
    let mut per_ring: Vec<(f64, f64)> = Vec::new(); // (ψ_r rad, σ_r rad)
    let (mut explained, mut energy) = (0.0, 0.0);
    for r in &rings {
        let Some(psi) = r.refine(start.to_radians(), REFINE_REACH_DEG.to_radians()) else {
            continue;
        };
        let (c, _, _) = r.corr(psi);
        if !(c > 0.0 && r.n_g > 0.0) {
            continue;
        }
        let gain = c / r.n_g;
        // White noise of variance σ² per sample puts 2K/n of it into the
        // band; ψ and the gain take two of the 2K degrees of freedom.
        let resid = (r.p_s - c * c / r.n_g).max(0.0);
        let dof = (2 * k_max) as f64 - 2.0;
        let sigma2 = (n as f64 * resid / dof).max(SIGMA_FLOOR * SIGMA_FLOOR);
        let info = gain * gain * n as f64 * r.d_g / sigma2;
        if !(info > 0.0 && info.is_finite()) {
            continue;
        }
        // Aliasing (`alias_energy`): a contamination of energy E in the
        // band moves the shift by up to √(E / D).
        let alias2 = (r.hi_g + r.hi_s / (gain * gain)) / r.d_g;
        per_ring.push((psi, (1.0 / info + alias2).sqrt()));
        explained += c * c / r.n_g;
        energy += r.p_s;
    }
    if per_ring.is_empty() {
        // The golden's response is anisotropic, the sample's matches it
        // nowhere: an estimate that nothing may use.
        return Ok(AngularEstimate {
            rotation_deg: start,
            std_deg: 180.0,
            anisotropy,
            fit: 0.0,
            rings_used: 0,
            rings: rings.len(),
            ambiguous,
            hinted,
            confident: false,
        });
    }
    // Weighted median, then the inverse-variance mean of the rings near it.
    let weight = |s: f64| 1.0 / (s * s + floor * floor);
    let mut sorted = per_ring.clone();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = sorted.iter().map(|&(_, s)| weight(s)).sum();
    let mut acc = 0.0;
    let mut med = sorted[0].0;
    for &(p, s) in &sorted {
        acc += weight(s);
        med = p;
        if acc >= 0.5 * total {
            break;
        }
    }
    let inliers: Vec<(f64, f64)> = per_ring
        .iter()
        .copied()
        .filter(|&(p, s)| (p - med).abs() <= 3.0 * (s * s + floor * floor).sqrt())
        .collect();
    let used = if inliers.is_empty() {
        vec![(med, floor)]
    } else {
        inliers
    };
    let sw: f64 = used.iter().map(|&(_, s)| weight(s)).sum();
    let psi = used.iter().map(|&(p, s)| weight(s) * p).sum::<f64>() / sw;
    let mut std = 1.0 / sw.sqrt();
    if used.len() >= 2 {
        let chi2 = used
            .iter()
            .map(|&(p, s)| weight(s) * (p - psi).powi(2))
            .sum::<f64>()
            / (used.len() - 1) as f64;
        std *= chi2.max(1.0).sqrt();
    }
    let fit = if energy > 0.0 {
        (explained / energy).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let rotation_deg = psi.to_degrees();
    let std_deg = std.to_degrees();
    let confident = fit >= MIN_FIT
        && std_deg <= MAX_STD_DEG
        && (!ambiguous || hinted)
        && rotation_deg.abs() <= bound;
    Ok(AngularEstimate {
        rotation_deg,
        std_deg,
        anisotropy,
        fit,
        rings_used: used.len(),
        rings: rings.len(),
        ambiguous,
        hinted,
        confident,
    })
}

/// Least-squares Fourier series on fixed φ samples: basis
/// [1, cos φ, sin φ, …, cos Kφ, sin Kφ], solved through the normal
/// equations once (Cholesky of the Gram matrix).
struct FourierBasis {
    k_max: usize,
    /// n × (2K + 1), row-major.
    design: Vec<f64>,
    /// Lower Cholesky factor of the Gram matrix, (2K + 1)².
    chol: Vec<f64>,
}

/// A ring's mean-normalized series: AC coefficients (a_k, b_k), k = 1..K.
struct Series {
    a: Vec<f64>,
    b: Vec<f64>,
}

impl FourierBasis {
    fn new(phis_rad: &[f64], k_max: usize) -> Option<Self> {
        let m = 2 * k_max + 1;
        let n = phis_rad.len();
        let mut design = vec![0.0; n * m];
        for (j, &p) in phis_rad.iter().enumerate() {
            let row = &mut design[j * m..(j + 1) * m];
            row[0] = 1.0;
            for k in 1..=k_max {
                let (s, c) = (k as f64 * p).sin_cos();
                row[2 * k - 1] = c;
                row[2 * k] = s;
            }
        }
        let mut gram = vec![0.0; m * m];
        for j in 0..n {
            let row = &design[j * m..(j + 1) * m];
            for a in 0..m {
                for b in 0..=a {
                    gram[a * m + b] += row[a] * row[b];
                }
            }
        }
        // Cholesky, refusing a (nearly) singular Gram matrix: φ steps too
        // uneven for K harmonics.
        let mut l = vec![0.0; m * m];
        for a in 0..m {
            for b in 0..=a {
                let mut s = gram[a * m + b];
                for k in 0..b {
                    s -= l[a * m + k] * l[b * m + k];
                }
                if a == b {
                    if s.is_nan() || s <= 1e-9 * n as f64 {
                        return None;
                    }
                    l[a * m + a] = s.sqrt();
                } else {
                    l[a * m + b] = s / l[b * m + b];
                }
            }
        }
        Some(Self {
            k_max,
            design,
            chol: l,
        })
    }

    /// The series of `values / mean(values)`; None when a value is not
    /// finite or the mean is not positive.
    fn fit_normalized(&self, values: &[f64]) -> Option<Series> {
        let n = values.len();
        if values.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        if !(mean > 0.0 && mean.is_finite()) {
            return None;
        }
        let y: Vec<f64> = values.iter().map(|v| v / mean).collect();
        let m = 2 * self.k_max + 1;
        let mut rhs = vec![0.0; m];
        for (j, &yj) in y.iter().enumerate() {
            for (r, d) in rhs.iter_mut().zip(&self.design[j * m..(j + 1) * m]) {
                *r += d * yj;
            }
        }
        let l = &self.chol;
        // L z = rhs, Lᵀ x = z.
        let mut z = vec![0.0; m];
        for a in 0..m {
            let s = rhs[a] - (0..a).map(|k| l[a * m + k] * z[k]).sum::<f64>();
            z[a] = s / l[a * m + a];
        }
        let mut x = vec![0.0; m];
        for a in (0..m).rev() {
            let s = z[a] - (a + 1..m).map(|k| l[k * m + a] * x[k]).sum::<f64>();
            x[a] = s / l[a * m + a];
        }
        let a = (1..=self.k_max).map(|k| x[2 * k - 1]).collect();
        let b = (1..=self.k_max).map(|k| x[2 * k]).collect();
        Some(Series { a, b })
    }
}

/// One θ ring's golden and sample series, with the products the shift
/// needs: C(ψ) = ½ Σ_k (u_k cos kψ + v_k sin kψ) is the AC correlation of
/// s̃(φ) and g̃(φ + ψ) over the circle.
struct Ring {
    u: Vec<f64>,
    v: Vec<f64>,
    /// AC energies (mean squares over the circle) of golden and sample.
    n_g: f64,
    p_s: f64,
    /// Mean square φ-derivative of the golden series (rad⁻²).
    d_g: f64,
    /// Estimated energy aliased onto the harmonics used (golden, sample).
    hi_g: f64,
    hi_s: f64,
}

impl Ring {
    /// Harmonics 1..=`k_max` enter the shift; the energy above them is the
    /// aliasing estimate.
    fn new(g: Series, s: Series, k_max: usize, n: usize) -> Self {
        let k_max = k_max.min(g.a.len());
        let (mut u, mut v) = (Vec::with_capacity(k_max), Vec::with_capacity(k_max));
        let (mut n_g, mut p_s, mut d_g) = (0.0, 0.0, 0.0);
        let (hi_g, hi_s) = (alias_energy(&g, k_max, n), alias_energy(&s, k_max, n));
        for k in 0..k_max {
            // g(φ + ψ): cos kφ ← a cos kψ + b sin kψ, sin kφ ← b cos kψ − a sin kψ.
            u.push(s.a[k] * g.a[k] + s.b[k] * g.b[k]);
            v.push(s.a[k] * g.b[k] - s.b[k] * g.a[k]);
            let eg = 0.5 * (g.a[k] * g.a[k] + g.b[k] * g.b[k]);
            n_g += eg;
            p_s += 0.5 * (s.a[k] * s.a[k] + s.b[k] * s.b[k]);
            d_g += ((k + 1) * (k + 1)) as f64 * eg;
        }
        Self {
            u,
            v,
            n_g,
            p_s,
            d_g,
            hi_g,
            hi_s,
        }
    }

    /// C(ψ) and its first two derivatives.
    fn corr(&self, psi: f64) -> (f64, f64, f64) {
        let (mut c, mut d1, mut d2) = (0.0, 0.0, 0.0);
        for (k0, (&u, &v)) in self.u.iter().zip(&self.v).enumerate() {
            let k = (k0 + 1) as f64;
            let (s, co) = (k * psi).sin_cos();
            c += u * co + v * s;
            d1 += k * (v * co - u * s);
            d2 -= k * k * (u * co + v * s);
        }
        (0.5 * c, 0.5 * d1, 0.5 * d2)
    }

    /// Newton's method on C from `start`, staying within ± `reach` of it;
    /// None when it leaves that range or finds no maximum.
    fn refine(&self, start: f64, reach: f64) -> Option<f64> {
        let mut psi = start;
        for _ in 0..30 {
            let (_, d1, d2) = self.corr(psi);
            if d2.is_nan() || d2 >= 0.0 {
                // Not concave here: a gradient step towards the maximum.
                let (c0, _, _) = self.corr(psi);
                let step = 0.25 * reach * d1.signum();
                let (c1, _, _) = self.corr(psi + step);
                if c1 <= c0 {
                    return None;
                }
                psi += step;
            } else {
                let step = -d1 / d2;
                psi += step.clamp(-reach, reach);
                if step.abs() < 1e-9 {
                    break;
                }
            }
            if (psi - start).abs() > reach || !psi.is_finite() {
                return None;
            }
        }
        let (_, _, d2) = self.corr(psi);
        (d2 < 0.0).then_some(psi)
    }
}

/// The rotation the golden model's mean profiles stand at: each part of a
/// model is averaged into the mean at its registered rotation less any
/// azimuth compensation it had, so the mean's lobes sit at about the mean
/// of those (the reference at 0). An estimate against the golden mean plus
/// this offset is relative to the golden frame.
pub fn golden_profile_offset_deg(golden: &GoldenModel) -> f64 {
    let r: Vec<f64> = golden
        .parts()
        .iter()
        .map(|p| p.golden_from_sample.rotation_deg - p.azimuth_compensation_deg)
        .filter(|r| r.is_finite())
        .collect();
    if r.is_empty() {
        0.0
    } else {
        r.iter().sum::<f64>() / r.len() as f64
    }
}

/// The profiles a part is compared with, computed on first use (only
/// registrations whose image rotation is in doubt need them): a reference
/// part's ABTF (golden builds) or a golden model's mean (compare, golden
/// extensions; [`golden_profile_offset_deg`] applied).
pub struct Reference<'a> {
    source: ReferenceSource<'a>,
    profiles: OnceLock<Result<PhiProfiles, Unavailable>>,
}

enum ReferenceSource<'a> {
    Abtf(&'a AbtfReader),
    Golden(&'a GoldenModel),
}

impl<'a> Reference<'a> {
    pub fn of_abtf(reader: &'a AbtfReader) -> Self {
        Self {
            source: ReferenceSource::Abtf(reader),
            profiles: OnceLock::new(),
        }
    }

    pub fn of_golden(golden: &'a GoldenModel) -> Self {
        Self {
            source: ReferenceSource::Golden(golden),
            profiles: OnceLock::new(),
        }
    }

    fn profiles(&self) -> &Result<PhiProfiles, Unavailable> {
        self.profiles.get_or_init(|| match self.source {
            // A plane that cannot be read leaves no estimate here; the
            // stages that read every plane report the error.
            ReferenceSource::Abtf(r) => {
                PhiProfiles::of_abtf(r).unwrap_or(Err(Unavailable::NoRings))
            }
            ReferenceSource::Golden(g) => {
                PhiProfiles::of_golden(g).unwrap_or(Err(Unavailable::NoRings))
            }
        })
    }

    fn offset_deg(&self) -> f64 {
        match self.source {
            ReferenceSource::Abtf(_) => 0.0,
            ReferenceSource::Golden(g) => golden_profile_offset_deg(g),
        }
    }

    /// The estimate of `sample`'s `golden_from_sample` rotation relative to
    /// this reference's frame ([`estimate_rotation`] within ±`bound_deg`),
    /// or why there is none.
    pub fn estimate(
        &self,
        sample: &AbtfReader,
        bound_deg: f64,
        hint_deg: Option<f64>,
    ) -> Result<AngularEstimate, Unavailable> {
        let reference = self.profiles().as_ref().map_err(Clone::clone)?;
        let sample = PhiProfiles::of_abtf(sample).unwrap_or(Err(Unavailable::NoRings))?;
        let offset = self.offset_deg();
        let mut e = estimate_rotation(
            reference,
            &sample,
            bound_deg + offset.abs(),
            hint_deg.map(|h| h - offset),
        )?;
        e.rotation_deg += offset;
        e.confident &= e.rotation_deg.abs() <= bound_deg.abs() + BOUND_MARGIN_DEG;
        Ok(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Profiles of a brushed-like lobe: per ring 1 + k·lobe(φ − β − ψ_true)
    /// with lobe a normalized anisotropic GGX-like term, a gain per ring and
    /// a pseudo-random relative drift per situation.
    fn lobe_profiles(
        thetas: &[f64],
        phis: &[f64],
        shift_deg: f64,
        drift: f64,
        seed: u64,
    ) -> PhiProfiles {
        let mut values = Vec::new();
        let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut rnd = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for &p in phis {
            for (i, &t) in thetas.iter().enumerate() {
                let tt = (t.to_radians() / 2.0).tan();
                let d = (p + shift_deg - 30.0).to_radians();
                let q = 1.0 + tt * tt * (d.cos().powi(2) / 0.01 + d.sin().powi(2) / 0.09);
                let v = (1.0 + i as f64) * (0.2 + 1.0 / (q * q)) * (1.0 + drift * 2.0 * rnd());
                values.push(v);
            }
        }
        PhiProfiles {
            thetas_deg: thetas.to_vec(),
            phis_deg: phis.to_vec(),
            values,
        }
    }

    fn phis(step: f64) -> Vec<f64> {
        (0..(360.0 / step) as usize)
            .map(|k| k as f64 * step)
            .collect()
    }

    #[test]
    fn recovers_the_shift_with_its_sign_between_phi_steps() {
        let thetas = [5.0, 15.0, 25.0, 35.0];
        let phis = phis(30.0);
        let golden = lobe_profiles(&thetas, &phis, 0.0, 0.0, 1);
        for psi in [-2.7, -1.1, 0.0, 0.4, 2.3] {
            // S(φ) = G(φ + ψ).
            let sample = lobe_profiles(&thetas, &phis, psi, 0.0, 2);
            let e = estimate_rotation(&golden, &sample, 5.0, None).unwrap();
            assert!(
                (e.rotation_deg - psi).abs() < 0.05,
                "ψ {psi}: estimated {e:?}"
            );
            assert!(e.confident, "ψ {psi}: {e:?}");
        }
    }

    #[test]
    fn drift_widens_the_error_and_the_estimate_says_so() {
        let thetas = [5.0, 15.0, 25.0, 35.0, 45.0, 55.0, 65.0, 75.0];
        let phis = phis(30.0);
        let golden = lobe_profiles(&thetas, &phis, 0.0, 0.01, 3);
        let mut worst: f64 = 0.0;
        for (k, psi) in [-2.5, -1.0, 0.5, 1.5, 2.9].into_iter().enumerate() {
            let sample = lobe_profiles(&thetas, &phis, psi, 0.01, 10 + k as u64);
            let e = estimate_rotation(&golden, &sample, 5.0, None).unwrap();
            let err = (e.rotation_deg - psi).abs();
            worst = worst.max(err);
            assert!(err < 4.0 * e.std_deg.max(0.05), "ψ {psi}: {e:?}");
        }
        // 1 % drift per situation on 30° steps: about 0.4° (the smooth low
        // rings carry little modulation, the sharp ones alias).
        assert!(worst < 0.6, "1 % drift: worst error {worst}");
    }

    #[test]
    fn isotropic_profiles_give_no_estimate() {
        let thetas = [15.0, 35.0, 55.0];
        let phis = phis(30.0);
        let flat = |seed: u64| {
            let mut p = lobe_profiles(&thetas, &phis, 0.0, 0.01, seed);
            // Keep only the drift: divide out the lobe.
            let clean = lobe_profiles(&thetas, &phis, 0.0, 0.0, seed);
            for (v, c) in p.values.iter_mut().zip(&clean.values) {
                *v /= c;
            }
            p
        };
        let e = estimate_rotation(&flat(1), &flat(2), 5.0, None);
        assert!(
            matches!(e, Err(Unavailable::Isotropic { .. })),
            "isotropic: {e:?}"
        );
    }

    #[test]
    fn an_unrelated_response_is_not_confident() {
        let thetas = [15.0, 35.0, 55.0];
        let phis = phis(30.0);
        let golden = lobe_profiles(&thetas, &phis, 0.0, 0.0, 1);
        // A period-90° response elsewhere: another material.
        let mut other = golden.clone();
        for (j, &p) in phis.iter().enumerate() {
            for i in 0..thetas.len() {
                other.values[j * thetas.len() + i] =
                    1.0 + 0.3 * (4.0 * (p + 17.0).to_radians()).cos();
            }
        }
        let e = estimate_rotation(&golden, &other, 5.0, None).unwrap();
        assert!(!e.confident, "{e:?}");
    }

    #[test]
    fn a_periodic_response_is_ambiguous_without_a_hint() {
        // Period 45°: maxima at 2° and 2° − 45° both lie within ±46°.
        let thetas = [25.0, 45.0];
        let phis = phis(7.5);
        let make = |shift: f64| {
            let mut values = Vec::new();
            for &p in &phis {
                for _ in &thetas {
                    values.push(1.0 + 0.3 * (8.0 * (p + shift).to_radians()).cos());
                }
            }
            PhiProfiles {
                thetas_deg: thetas.to_vec(),
                phis_deg: phis.clone(),
                values,
            }
        };
        let (g, s) = (make(0.0), make(2.0));
        let e = estimate_rotation(&g, &s, 45.0, None).unwrap();
        assert!(e.ambiguous && !e.confident, "{e:?}");
        let e = estimate_rotation(&g, &s, 45.0, Some(2.5)).unwrap();
        assert!(
            e.hinted && e.confident && (e.rotation_deg - 2.0).abs() < 0.05,
            "{e:?}"
        );
    }

    #[test]
    fn mismatched_or_short_grids_are_unavailable() {
        let g = lobe_profiles(&[15.0], &phis(90.0), 0.0, 0.0, 1);
        assert!(matches!(
            estimate_rotation(&g, &g, 5.0, None),
            Err(Unavailable::TooFewPhi { .. })
        ));
        let a = lobe_profiles(&[15.0], &phis(30.0), 0.0, 0.0, 1);
        let b = lobe_profiles(&[25.0], &phis(30.0), 0.0, 0.0, 1);
        assert_eq!(
            estimate_rotation(&a, &b, 5.0, None),
            Err(Unavailable::GridMismatch)
        );
        let mut nan = a.clone();
        nan.values.iter_mut().for_each(|v| *v = f64::NAN);
        assert_eq!(
            estimate_rotation(&a, &nan, 5.0, None),
            Err(Unavailable::NoRings)
        );
    }
}
