//! Defects: segmentation of the anomaly map, measurement, classification.
//!
//! # Segmentation
//!
//! Hysteresis (Canny's idea applied to regions): a pixel starts a defect
//! only where its score exceeds `threshold_high`, and the defect grows over
//! the 8-connected pixels above `threshold_low`. A high seed threshold keeps
//! noise out; the low one lets a defect keep its true extent, including the
//! fainter rim that a single threshold would cut off. A morphological
//! closing (square element of `closing_radius_px`, imageproc) then bridges
//! one-pixel breaks along a scratch whose response flickers with the
//! texture. There is no opening: it would erase exactly the one-pixel-wide
//! scratches the rig exists to find; isolated specks are removed by the
//! minimum area (`min_defect_area_mm2`) instead. Connected components
//! (imageproc, 8-connectivity) of the closed mask are the defects.
//!
//! # Classification
//!
//! Each kind of damage changes a different part of the reflectance, and so
//! responds to different lighting situations (the *angular response*: per
//! situation the signed mean z over the defect's pixels, the mean |z|, and
//! the *dipole*, the part of z that changes sign across the defect along the
//! light's azimuth):
//!
//! - a **scratch** is a groove: its walls tilt the normal *across* it, so it
//!   lights up (or darkens) when the light comes from across, and is nearly
//!   invisible when the light runs along it. It is elongated (principal-axis
//!   ratio ≥ [`SCRATCH_MIN_ELONGATION`]) and its response energy lies at
//!   azimuths across its direction ([`SCRATCH_MIN_CROSS`]; 0.5 is isotropic);
//! - a **dent** is a bowl: the wall facing the light gets brighter and the
//!   opposite wall darker, so the response is a dipole along the light
//!   azimuth that flips sign with the azimuth, strongest at grazing θ, while
//!   the mean over the dent nearly cancels;
//! - a **stain** changes the diffuse albedo: it responds in most situations,
//!   including with the light near the zenith, with one sign;
//! - a **coating** fault changes only the specular layer: the camera looks
//!   down, so for a flat part the mirror direction is near θ = 0 and a rough
//!   coating has a lobe around it; the response concentrates at small θ.
//!   On a metal with a wide, anisotropic lobe (brushed steel) the mirror
//!   situations themselves saturate and are not scored, and the lobe
//!   carries the specular light to the camera from lights far from the
//!   zenith: a dull spot darkens the part where the lobe lights it and
//!   brightens the lobe's tails, in most situations *except* near the
//!   zenith. That is what separates it from a stain there: an albedo change
//!   is seen best with the light near the zenith (the diffuse term goes
//!   with cos θ, and on a metal the near-zenith lobe is the light the stain
//!   darkens), so a stain keeps at least [`STAIN_MIN_NEAR_ZENITH`] of its
//!   response energy at θ ≤ [`SPECULAR_MAX_THETA_DEG`]; a broad response
//!   without that is a coating fault.
//!
//! The thresholds were set on the virtual rig; the confusion matrix they
//! give is measured in `tests/compare.rs` and reported in
//! `docs/inspection.md`.

use image::{GrayImage, Luma};
use imageproc::distance_transform::Norm;
use imageproc::region_labelling::{Connectivity, connected_components};
use serde::Serialize;

/// The classes of `defects.csv` (contract: scratch, dent, stain, coating,
/// unknown).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DefectClass {
    Scratch,
    Dent,
    Stain,
    Coating,
    Unknown,
}

impl DefectClass {
    pub const ALL: [DefectClass; 5] = [
        DefectClass::Scratch,
        DefectClass::Dent,
        DefectClass::Stain,
        DefectClass::Coating,
        DefectClass::Unknown,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DefectClass::Scratch => "scratch",
            DefectClass::Dent => "dent",
            DefectClass::Stain => "stain",
            DefectClass::Coating => "coating",
            DefectClass::Unknown => "unknown",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }
}

impl std::fmt::Display for DefectClass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A scratch has principal axes at least this far apart (ratio of the
/// standard deviations along and across, pixel-size corrected).
pub const SCRATCH_MIN_ELONGATION: f64 = 3.0;
/// A scratch has at least this fraction of its response energy weighted by
/// sin²(φ − direction): light from across it (0.5 = no preference).
pub const SCRATCH_MIN_CROSS: f64 = 0.55;
/// A dent's dipole energy is at least this fraction of its total (dipole +
/// mean) response energy.
pub const DENT_MIN_DIPOLE: f64 = 0.5;
/// Situations with θ at most this are "near the specular direction".
pub const SPECULAR_MAX_THETA_DEG: f64 = 20.0;
/// Situations with θ at least this are "grazing".
pub const GRAZING_MIN_THETA_DEG: f64 = 45.0;
/// A coating fault has at least this fraction of its response energy in
/// the near-specular situations.
pub const COATING_MIN_SPECULAR: f64 = 0.5;
/// A stain responds (mean |z| above half the low threshold) in at least this
/// fraction of the situations. Measured: stains on coated plastic and woven
/// textile 0.9-1.0, on brushed steel (almost no diffuse: the albedo change
/// shows only where the specular lobe lights the part) 0.38-0.45; quiet
/// regions below 0.3.
pub const STAIN_MIN_ACTIVE: f64 = 0.35;
/// A stain also responds with the light near the zenith: mean |z| over the
/// situations of the smallest θ at least this fraction of the low threshold.
pub const STAIN_MIN_ZENITH: f64 = 0.5;
/// A stain has at least this fraction of its response energy with
/// θ ≤ [`SPECULAR_MAX_THETA_DEG`] (about the share of those situations in
/// an evenly spaced θ table: an albedo change is seen there at least as well
/// as on average). Measured (virtual rig, quick profile, `tests/compare.rs`
/// `confusion_matrix`): stains 0.26-0.32 on brushed steel, 0.37-0.45 on
/// coated plastic and woven textile; coating faults on brushed steel, which
/// respond broadly but away from the zenith, 0.04-0.13.
pub const STAIN_MIN_NEAR_ZENITH: f64 = 0.2;

/// A region of the low-threshold mask without a seed above the high
/// threshold is still a defect when at least this many of its pixels have
/// their whole 3×3 neighbourhood above the low threshold (its *core*): a
/// faint fault that is *extended* (a thin coating fault on textile, a light
/// stain) is as sure as a bright one, because noise does not keep nine
/// neighbouring pixels above the low threshold together. Measured on the
/// virtual rig (`abtf-inspect eval`, quick profile, 60 good parts of three
/// materials): no good part has a single core pixel (the largest unseeded
/// low regions are 1-3 px wide lines along the frame edge and specks of
/// ≤ 8 px), while faint coating faults on woven textile (peaks 4.8-6.0,
/// below `threshold_high` 6) have cores of 29-44 px when mild and 100-400 px
/// when moderate. A line needs to be 3 px wide and 18 px long, clean, to
/// reach 16; the edge lines seen on good parts are ragged and narrower.
pub const EXTENDED_MIN_CORE_PX: usize = 16;

/// Longest (length over width, from the second moments) a region found by
/// the extended-region rule alone may be. Faint areal damage (coating
/// faults, stains) is a blob or a short streak; a faint band along the
/// whole part is the material's own groove (brushed steel: good parts of
/// the unseen 12-bit rig, `eval --unseen-rig`, were rejected for 89 × 5 px
/// bands with no pixel above `threshold_high`, elongation about 18). A
/// 3-px line 32 px long (elongation about 11) is still kept. Damage above
/// `threshold_high` anywhere is seeded whatever its shape.
pub const EXTENDED_MAX_ELONGATION: f64 = 12.0;

/// sqrt(λ1 / λ2) of a region's pixel covariance (moments `[n, Σx, Σy, Σxx,
/// Σyy, Σxy]`); ∞ for a straight line of pixels.
fn elongation_of(m: &[f64; 6]) -> f64 {
    let n = m[0];
    if n < 2.0 {
        return 1.0;
    }
    let (mx, my) = (m[1] / n, m[2] / n);
    // Pixels are unit squares: each adds 1/12 to its own variance.
    let sxx = m[3] / n - mx * mx + 1.0 / 12.0;
    let syy = m[4] / n - my * my + 1.0 / 12.0;
    let sxy = m[5] / n - mx * my;
    let tr = sxx + syy;
    let det = (sxx * syy - sxy * sxy).max(0.0);
    let disc = (tr * tr / 4.0 - det).max(0.0).sqrt();
    let (l1, l2) = (tr / 2.0 + disc, (tr / 2.0 - disc).max(1e-12));
    (l1 / l2).sqrt()
}

/// Fewest pixels above `high` that seed a region on evidence the plain
/// per-situation score does not hold (`segment_with_core`: the coherent and
/// smoothed scores of `inspect::coherent`). Those scores answer for damage
/// that spreads over tens to hundreds of pixels (stains, dull coatings,
/// shallow dents); a lone pixel of them is a good part's own micro-texture
/// against a null learned from a few parts (one good part of the unseen
/// 12-bit test rig, `tests/unseen_capture.rs`: one pixel at 1.3 × the
/// calibrated threshold, nothing else). A region with a plain seed, or
/// with [`EXTENDED_MIN_CORE_PX`] core pixels, is kept as before.
pub const EXTRA_SEED_MIN_PX: usize = 4;

/// One connected region of the defect mask, in golden ABTF pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    /// Row-major pixel indices, ascending.
    pub pixels: Vec<u32>,
    /// Bounding box x, y, width, height.
    pub bbox: [u32; 4],
    /// Mean pixel position (x right, y down).
    pub centroid: [f64; 2],
    /// Second central moments in the y-up frame: Sxx, Sxy, Syy (sums over
    /// pixels, not means).
    pub moments: [f64; 3],
}

impl Region {
    pub fn area_px(&self) -> usize {
        self.pixels.len()
    }

    /// Ratio of the principal standard deviations (≥ 1), each including the
    /// 1/12 px² variance of a pixel's own extent so that a one-pixel-wide
    /// line of length L has elongation ≈ L, not ∞.
    pub fn elongation(&self) -> f64 {
        let (l1, l2) = self.principal_variances();
        ((l1 + 1.0 / 12.0) / (l2 + 1.0 / 12.0)).sqrt()
    }

    /// Direction of the major axis, degrees counter-clockwise from +u with
    /// +v up (the φ convention), in [0, 180).
    pub fn orientation_deg(&self) -> f64 {
        let [sxx, sxy, syy] = self.moments;
        let a = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        a.to_degrees().rem_euclid(180.0)
    }

    /// Eigenvalues of the covariance (per pixel), largest first.
    fn principal_variances(&self) -> (f64, f64) {
        let n = self.pixels.len().max(1) as f64;
        let [sxx, sxy, syy] = self.moments.map(|m| m / n);
        let tr = sxx + syy;
        let det = sxx * syy - sxy * sxy;
        let disc = (0.25 * tr * tr - det).max(0.0).sqrt();
        let l1 = 0.5 * tr + disc;
        let l2 = (0.5 * tr - disc).max(0.0);
        (l1, l2)
    }

    fn from_pixels(pixels: Vec<u32>, width: u32) -> Self {
        let w = width as usize;
        let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0u32, 0u32);
        let (mut sx, mut sy) = (0f64, 0f64);
        for &p in &pixels {
            let (x, y) = (p % width, p / width);
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
            sx += f64::from(x);
            sy += f64::from(y);
        }
        let n = pixels.len().max(1) as f64;
        let (cx, cy) = (sx / n, sy / n);
        let mut m = [0f64; 3];
        for &p in &pixels {
            let p = p as usize;
            let dx = (p % w) as f64 - cx;
            let dy = -((p / w) as f64 - cy);
            m[0] += dx * dx;
            m[1] += dx * dy;
            m[2] += dy * dy;
        }
        Region {
            bbox: [x0, y0, x1 - x0 + 1, y1 - y0 + 1],
            centroid: [cx, cy],
            moments: m,
            pixels,
        }
    }
}

/// The defect mask (0/255) and its regions.
#[derive(Debug, Clone)]
pub struct Segmentation {
    pub mask: GrayImage,
    pub regions: Vec<Region>,
    /// Regions dropped for being smaller than the minimum area.
    pub dropped: usize,
}

/// 8-connected labels of the non-zero pixels of `mask` (0 = background).
/// imageproc 0.25's `connected_components` panics on a 1×1 image whose
/// pixel is set (union-find index assertion), so that case is labelled here.
fn label_regions(mask: &GrayImage) -> image::ImageBuffer<Luma<u32>, Vec<u32>> {
    if mask.width() == 1 && mask.height() == 1 {
        return image::ImageBuffer::from_pixel(1, 1, Luma([u32::from(mask.as_raw()[0] != 0)]));
    }
    connected_components(mask, Connectivity::Eight, Luma([0u8]))
}

/// Hysteresis, closing, components and the area filter (module docs).
/// `score` is row-major `width × height`; regions smaller than
/// `min_area_px` pixels are dropped (and cleared from the mask). A region
/// of the low mask is kept when it holds a pixel above `high` or at least
/// [`EXTENDED_MIN_CORE_PX`] core pixels (3×3 neighbourhood above `low`).
pub fn segment(
    score: &[f32],
    width: u32,
    height: u32,
    high: f32,
    low: f32,
    closing_radius: u32,
    min_area_px: f64,
) -> Segmentation {
    segment_with_core(
        score,
        None,
        width,
        height,
        high,
        low,
        closing_radius,
        min_area_px,
    )
}

/// [`segment`] with the extended-region rule judged on `core_score`
/// instead of `score` (same size): a comparison whose score also holds
/// spatially smoothed evidence (`inspect::coherent`) counts core pixels on
/// its unsmoothed per-situation score only, since a smoothed score is
/// already a sum over a neighbourhood and its extent above `low` says
/// nothing more. Pixels over `high` in `score` but not in `core_score`
/// seed a region only when it holds [`EXTRA_SEED_MIN_PX`] of them.
#[allow(
    clippy::too_many_arguments,
    reason = "segment's inputs and the core score"
)]
pub fn segment_with_core(
    score: &[f32],
    core_score: Option<&[f32]>,
    width: u32,
    height: u32,
    high: f32,
    low: f32,
    closing_radius: u32,
    min_area_px: f64,
) -> Segmentation {
    let w = width as usize;
    let over_low = GrayImage::from_fn(width, height, |x, y| {
        Luma([if score[y as usize * w + x as usize] > low {
            255
        } else {
            0
        }])
    });
    let labels = label_regions(&over_low);
    let n_labels = labels.pixels().map(|p| p[0]).max().unwrap_or(0) as usize;
    let mut seeded = vec![false; n_labels + 1];
    let core_of = core_score
        .filter(|c| c.len() == score.len())
        .unwrap_or(score);
    // Seeds on the plain score; pixels above `high` on the extra scores
    // alone seed a region only when there are enough of them.
    let mut extra = vec![0usize; n_labels + 1];
    for ((l, &s), &c) in labels.pixels().zip(score).zip(core_of) {
        if s > high {
            if c > high {
                seeded[l[0] as usize] = true;
            } else {
                extra[l[0] as usize] += 1;
            }
        }
    }
    for (s, &e) in seeded.iter_mut().zip(&extra) {
        *s |= e >= EXTRA_SEED_MIN_PX;
    }
    // Extended faint regions: count each label's core pixels (every pixel
    // of the 3×3 neighbourhood inside the image and above `low`).
    let h = height as usize;
    let mut core = vec![0usize; n_labels + 1];
    let over = |x: usize, y: usize| score[y * w + x] > low && core_of[y * w + x] > low;
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            if (y - 1..=y + 1).all(|yy| (x - 1..=x + 1).all(|xx| over(xx, yy))) {
                core[labels.get_pixel(x as u32, y as u32)[0] as usize] += 1;
            }
        }
    }
    // Second moments of each label (for its elongation).
    let mut mom = vec![[0f64; 6]; n_labels + 1]; // n, Σx, Σy, Σxx, Σyy, Σxy
    for (x, y, l) in labels.enumerate_pixels() {
        let m = &mut mom[l[0] as usize];
        let (xf, yf) = (f64::from(x), f64::from(y));
        m[0] += 1.0;
        m[1] += xf;
        m[2] += yf;
        m[3] += xf * xf;
        m[4] += yf * yf;
        m[5] += xf * yf;
    }
    for (l, (s, &c)) in seeded.iter_mut().zip(&core).enumerate() {
        if *s || c < EXTENDED_MIN_CORE_PX {
            continue;
        }
        *s = elongation_of(&mom[l]) <= EXTENDED_MAX_ELONGATION;
    }
    seeded[0] = false;
    let mut mask = GrayImage::from_fn(width, height, |x, y| {
        Luma([if seeded[labels.get_pixel(x, y)[0] as usize] {
            255
        } else {
            0
        }])
    });
    if closing_radius > 0 {
        let r = u8::try_from(closing_radius).unwrap_or(u8::MAX);
        mask = imageproc::morphology::close(&mask, Norm::LInf, r);
    }
    let labels = label_regions(&mask);
    let n_labels = labels.pixels().map(|p| p[0]).max().unwrap_or(0) as usize;
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); n_labels + 1];
    for (i, l) in labels.pixels().enumerate() {
        if l[0] > 0 {
            members[l[0] as usize].push(i as u32);
        }
    }
    let mut regions = Vec::new();
    let mut dropped = 0;
    for pixels in members.into_iter().skip(1) {
        if pixels.is_empty() {
            continue;
        }
        if (pixels.len() as f64) < min_area_px {
            for &p in &pixels {
                mask.as_mut()[p as usize] = 0;
            }
            dropped += 1;
            continue;
        }
        regions.push(Region::from_pixels(pixels, width));
    }
    Segmentation {
        mask,
        regions,
        dropped,
    }
}

/// A defect's response in one lighting situation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ResponseSample {
    pub theta_deg: f64,
    pub phi_deg: f64,
    /// Mean signed z over the defect's scored pixels.
    pub mean_z: f32,
    /// Mean |z| over the defect's scored pixels.
    pub mean_abs_z: f32,
    /// Projection of z onto the normalized ramp along the light's azimuth
    /// (z ≈ dipole · ramp, ramp of unit RMS over the defect): positive when
    /// the side toward the light is brighter. 0 near the zenith.
    pub dipole_z: f32,
    /// Defect pixels scored in this situation.
    pub scored_px: u32,
    /// Defect pixels with |z| above the low threshold in this situation.
    pub over_low_px: u32,
}

/// The numbers the class was decided on (reported in `summary.json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClassFeatures {
    pub elongation: f64,
    pub orientation_deg: f64,
    /// Fraction of the response energy (mean |z|²) weighted by
    /// sin²(φ − orientation).
    pub cross_fraction: f64,
    /// Fraction of the response energy with θ ≤ [`SPECULAR_MAX_THETA_DEG`].
    pub specular_fraction: f64,
    /// Fraction of the response energy with θ ≥ [`GRAZING_MIN_THETA_DEG`].
    pub grazing_fraction: f64,
    /// Dipole energy / (dipole + mean-z energy).
    pub dipole_fraction: f64,
    /// Fraction of situations with mean |z| above half the low threshold.
    pub active_fraction: f64,
    /// Mean |z| over the situations of the smallest θ.
    pub zenith_score: f64,
}

/// Shape and response features of a region.
pub fn features(region: &Region, response: &[ResponseSample], low: f32) -> ClassFeatures {
    let orientation = region.orientation_deg();
    let (mut e, mut cross, mut spec, mut graze) = (0f64, 0f64, 0f64, 0f64);
    let (mut e_mono, mut e_dip) = (0f64, 0f64);
    let (mut active, mut counted) = (0usize, 0usize);
    let min_theta = response
        .iter()
        .filter(|r| r.scored_px > 0)
        .map(|r| r.theta_deg)
        .fold(f64::INFINITY, f64::min);
    let (mut zen_sum, mut zen_n) = (0f64, 0usize);
    for r in response.iter().filter(|r| r.scored_px > 0) {
        counted += 1;
        let a = f64::from(r.mean_abs_z);
        let w = a * a;
        e += w;
        let s = (r.phi_deg - orientation).to_radians().sin();
        cross += w * s * s;
        if r.theta_deg <= SPECULAR_MAX_THETA_DEG {
            spec += w;
        }
        if r.theta_deg >= GRAZING_MIN_THETA_DEG {
            graze += w;
        }
        e_mono += f64::from(r.mean_z).powi(2);
        e_dip += f64::from(r.dipole_z).powi(2);
        if r.mean_abs_z > 0.5 * low {
            active += 1;
        }
        if (r.theta_deg - min_theta).abs() < 1e-9 {
            zen_sum += a;
            zen_n += 1;
        }
    }
    let frac = |x: f64, total: f64| if total > 0.0 { x / total } else { 0.0 };
    ClassFeatures {
        elongation: region.elongation(),
        orientation_deg: orientation,
        cross_fraction: frac(cross, e),
        specular_fraction: frac(spec, e),
        grazing_fraction: frac(graze, e),
        dipole_fraction: frac(e_dip, e_dip + e_mono),
        active_fraction: frac(active as f64, counted as f64),
        zenith_score: frac(zen_sum, zen_n as f64),
    }
}

/// The class from the features (module docs; first rule that holds);
/// `low` is the hysteresis low threshold.
pub fn classify(f: &ClassFeatures, low: f64) -> DefectClass {
    if f.elongation >= SCRATCH_MIN_ELONGATION && f.cross_fraction >= SCRATCH_MIN_CROSS {
        DefectClass::Scratch
    } else if f.dipole_fraction >= DENT_MIN_DIPOLE {
        DefectClass::Dent
    } else if f.specular_fraction >= COATING_MIN_SPECULAR {
        DefectClass::Coating
    } else if f.active_fraction >= STAIN_MIN_ACTIVE
        && f.zenith_score >= STAIN_MIN_ZENITH * low
        && f.specular_fraction >= STAIN_MIN_NEAR_ZENITH
    {
        DefectClass::Stain
    } else if f.active_fraction >= STAIN_MIN_ACTIVE {
        // Broad, but not an albedo change (too little near the zenith), and
        // neither a groove nor a bowl: a specular-layer fault seen through a
        // wide lobe (module docs).
        DefectClass::Coating
    } else {
        DefectClass::Unknown
    }
}

/// A defect as reported.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Defect {
    /// 1-based, in order of decreasing peak score.
    pub id: u32,
    /// Bounding box in golden ABTF pixels.
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
    pub area_px: u64,
    pub area_mm2: f64,
    pub centroid_x: f64,
    pub centroid_y: f64,
    /// Largest anomaly score over the defect's pixels.
    pub peak_score: f32,
    /// Mean anomaly score over the defect's pixels.
    pub mean_score: f32,
    /// The situation where the defect stands out most (largest mean |z|).
    pub situation: usize,
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub class: DefectClass,
    pub features: ClassFeatures,
    /// Per situation, in the golden's plane order.
    #[serde(skip)]
    pub response: Vec<ResponseSample>,
    /// Row-major pixel indices in the golden frame.
    #[serde(skip)]
    pub pixels: Vec<u32>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: u32, h: u32, f: impl Fn(u32, u32) -> f32) -> Vec<f32> {
        (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| f(x, y))
            .collect()
    }

    #[test]
    fn hysteresis_keeps_seeded_regions_only() {
        // A seeded blob with a faint rim, and an unseeded faint blob.
        let s = image(40, 20, |x, y| {
            let d1 = ((x as f32 - 10.0).powi(2) + (y as f32 - 10.0).powi(2)).sqrt();
            let d2 = ((x as f32 - 30.0).powi(2) + (y as f32 - 10.0).powi(2)).sqrt();
            if d1 < 2.0 {
                8.0
            } else if d1 < 4.0 || d2 < 3.0 {
                4.0
            } else {
                0.5
            }
        });
        let seg = segment(&s, 40, 20, 6.0, 3.0, 0, 1.0);
        assert_eq!(seg.regions.len(), 1, "{:?}", seg.regions.len());
        let r = &seg.regions[0];
        assert!((r.centroid[0] - 10.0).abs() < 0.01 && (r.centroid[1] - 10.0).abs() < 0.01);
        assert!(r.area_px() > 30, "the rim grows in: {} px", r.area_px());
        assert_eq!(seg.mask.get_pixel(30, 10)[0], 0, "unseeded blob");
        assert_eq!(seg.mask.get_pixel(10, 10)[0], 255);
        assert!(seg.mask.pixels().all(|p| p[0] == 0 || p[0] == 255));
    }

    #[test]
    fn a_lone_pixel_of_extra_evidence_seeds_nothing() {
        // Combined score: three specks over high (1, 3 and 4 pixels) and a
        // blob whose plain score is over high at one pixel.
        let plain = image(40, 20, |x, y| if (x, y) == (30, 10) { 8.0 } else { 0.5 });
        let combined = image(40, 20, |x, y| {
            let speck1 = (x, y) == (5, 5);
            let speck3 = (14..17).contains(&x) && y == 5;
            let speck4 = (5..7).contains(&x) && (14..16).contains(&y);
            let blob = (29..32).contains(&x) && (9..12).contains(&y);
            if speck1 || speck3 || speck4 || blob {
                8.0
            } else {
                0.5
            }
        });
        let seg = segment_with_core(&combined, Some(&plain), 40, 20, 6.0, 3.0, 0, 1.0);
        let at = |x, y| seg.mask.get_pixel(x, y)[0];
        assert_eq!(at(5, 5), 0, "one extra pixel");
        assert_eq!(at(15, 5), 0, "three extra pixels");
        assert_eq!(at(5, 14), 255, "{EXTRA_SEED_MIN_PX} extra pixels");
        assert_eq!(at(30, 10), 255, "plain seed");
        assert_eq!(seg.regions.len(), 2);
        // Without a plain score every pixel over high seeds, as before.
        let seg = segment(&combined, 40, 20, 6.0, 3.0, 0, 1.0);
        assert_eq!(seg.regions.len(), 4);
    }

    #[test]
    fn a_faint_band_along_the_part_is_texture() {
        // 89 × 5 px below high: a groove of brushed steel, not a defect;
        // the same band with one pixel over high is one.
        let band = |x: u32, y: u32| (3..92).contains(&x) && (54..59).contains(&y);
        let s = image(96, 96, |x, y| if band(x, y) { 4.0 } else { 0.5 });
        assert_eq!(segment(&s, 96, 96, 6.0, 3.0, 0, 2.0).regions.len(), 0);
        let s = image(96, 96, |x, y| match (x, y) {
            (50, 56) => 8.0,
            _ if band(x, y) => 4.0,
            _ => 0.5,
        });
        assert_eq!(segment(&s, 96, 96, 6.0, 3.0, 0, 2.0).regions.len(), 1);
        assert!(elongation_of(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]) == 1.0);
    }

    #[test]
    fn an_extended_faint_region_is_a_defect_without_a_seed() {
        // Below the high threshold everywhere: a faint disc of radius 5
        // (core: pixels whose 3×3 neighbourhood is inside, about 50), a
        // 3-px-wide faint line (core 1 px wide, 30 long), a shorter one
        // (core 10) and a faint 3×3 speck (core 1).
        let s = image(60, 40, |x, y| {
            let d = ((x as f32 - 12.0).powi(2) + (y as f32 - 12.0).powi(2)).sqrt();
            if d < 5.5
                || ((10..42).contains(&x) && (30..33).contains(&y))
                || ((46..58).contains(&x) && (20..23).contains(&y))
                || (50..53).contains(&x) && (5..8).contains(&y)
            {
                4.0
            } else {
                0.5
            }
        });
        let seg = segment(&s, 60, 40, 6.0, 3.0, 0, 2.0);
        let cores: Vec<[f64; 2]> = seg.regions.iter().map(|r| r.centroid).collect();
        assert_eq!(
            seg.regions.len(),
            2,
            "disc and long line, not the short line or the speck: {cores:?}"
        );
        assert_eq!(seg.mask.get_pixel(50, 21)[0], 0, "short line (core 10 px)");
        assert_eq!(seg.mask.get_pixel(12, 12)[0], 255, "disc centre");
        assert_eq!(seg.mask.get_pixel(20, 31)[0], 255, "line (core 30 px)");
        assert_eq!(seg.mask.get_pixel(51, 6)[0], 0, "speck (core 1 px)");
        // A 2-px-wide line has no core at all, however long.
        let thin = image(60, 10, |x, y| {
            if (4..6).contains(&y) && x > 2 {
                5.0
            } else {
                0.0
            }
        });
        assert!(segment(&thin, 60, 10, 6.0, 3.0, 0, 2.0).regions.is_empty());
    }

    #[test]
    fn closing_bridges_a_broken_line_and_area_filters_specks() {
        // A horizontal 1-px line with every 5th pixel missing, plus a speck.
        let s = image(40, 40, |x, y| {
            if y == 20 && x > 2 && x < 37 && x % 5 != 0 {
                7.0
            } else if x == 35 && y == 5 {
                9.0
            } else {
                0.0
            }
        });
        let open = segment(&s, 40, 40, 6.0, 3.0, 0, 2.0);
        assert!(open.regions.len() > 3, "broken: {}", open.regions.len());
        let closed = segment(&s, 40, 40, 6.0, 3.0, 1, 2.0);
        assert_eq!(closed.regions.len(), 1, "closing joins the pieces");
        assert_eq!(closed.dropped, 1, "the 1-px speck is below 2 px");
        assert_eq!(closed.mask.get_pixel(35, 5)[0], 0);
        let r = &closed.regions[0];
        assert!(r.elongation() > 10.0, "elongation {}", r.elongation());
        assert!(
            r.orientation_deg().abs() < 1e-6,
            "orientation {}",
            r.orientation_deg()
        );
        // Image y down: x == y runs down-right, i.e. −45° with y up.
        let diagonal = Region::from_pixels((0..20).map(|k| k * 20 + k).collect(), 20);
        assert!(
            (diagonal.orientation_deg() - 135.0).abs() < 1e-6,
            "orientation {}",
            diagonal.orientation_deg()
        );
    }

    fn resp(theta: f64, phi: f64, mean_z: f32, abs: f32, dip: f32) -> ResponseSample {
        ResponseSample {
            theta_deg: theta,
            phi_deg: phi,
            mean_z,
            mean_abs_z: abs,
            dipole_z: dip,
            scored_px: 10,
            over_low_px: 0,
        }
    }

    fn round_region() -> Region {
        let mut px = Vec::new();
        for y in 0..9u32 {
            for x in 0..9u32 {
                if (x as i32 - 4).pow(2) + (y as i32 - 4).pow(2) <= 16 {
                    px.push(y * 9 + x);
                }
            }
        }
        Region::from_pixels(px, 9)
    }

    #[test]
    fn classification_rules() {
        let thetas = [5.0, 15.0, 30.0, 50.0, 70.0];
        let phis = [0.0, 90.0, 180.0, 270.0];
        let all = |f: &dyn Fn(f64, f64) -> ResponseSample| -> Vec<ResponseSample> {
            thetas
                .iter()
                .flat_map(|&t| phis.iter().map(move |&p| (t, p)))
                .map(|(t, p)| f(t, p))
                .collect()
        };
        let round = round_region();
        let stain = all(&|t, p| resp(t, p, -6.0, 6.0, 0.3));
        assert_eq!(
            classify(&features(&round, &stain, 3.0), 3.0),
            DefectClass::Stain
        );
        let dent = all(&|t, p| {
            let d = if t > 40.0 { 8.0 } else { 1.0 };
            resp(t, p, 0.2, d, -d)
        });
        assert_eq!(
            classify(&features(&round, &dent, 3.0), 3.0),
            DefectClass::Dent
        );
        let coating = all(&|t, p| {
            let a = if t < 20.0 { 9.0 } else { 0.5 };
            resp(t, p, -a, a, 0.0)
        });
        assert_eq!(
            classify(&features(&round, &coating, 3.0), 3.0),
            DefectClass::Coating
        );
        // A metal's dull spot: the mirror situations (θ < 20°) saturate and
        // are not scored but the smallest-θ one at φ 0; broad response with
        // both signs away from the zenith (darker where the wide lobe lights
        // the part, φ 90/270; brighter in its tails), weak near it.
        let metal = |t: f64, p: f64, near_zenith: f32| {
            let mut r = if t < 20.0 {
                resp(t, p, -near_zenith, near_zenith, 0.0)
            } else if p == 90.0 || p == 270.0 {
                resp(t, p, -8.0, 8.0, 0.2)
            } else {
                resp(t, p, 5.0, 5.0, -0.2)
            };
            if t < 10.0 && p != 0.0 {
                r.scored_px = 0;
            }
            r
        };
        let f = features(&round, &all(&|t, p| metal(t, p, 2.5)), 3.0);
        assert!(
            f.active_fraction > 0.9 && f.zenith_score >= 1.5 && f.specular_fraction < 0.2,
            "{f:?}"
        );
        assert_eq!(classify(&f, 3.0), DefectClass::Coating, "{f:?}");
        // The same with a stain's near-zenith response is a stain.
        let near = all(&|t, p| metal(t, p, 6.0));
        assert_eq!(
            classify(&features(&round, &near, 3.0), 3.0),
            DefectClass::Stain
        );
        // A horizontal line lit from across (φ 90/270) responds, along not.
        let line = Region::from_pixels((0..30).map(|x| 5 * 30 + x).collect(), 30);
        let scratch = all(&|t, p| {
            let a = if p == 90.0 || p == 270.0 { 7.0 } else { 0.8 };
            resp(t, p, a, a, 0.0)
        });
        let f = features(&line, &scratch, 3.0);
        assert!(
            f.elongation > 20.0 && f.orientation_deg.abs() < 1e-6,
            "{f:?}"
        );
        assert_eq!(classify(&f, 3.0), DefectClass::Scratch);
        let quiet = all(&|t, p| resp(t, p, 0.1, 0.8, 0.0));
        assert_eq!(
            classify(&features(&round, &quiet, 3.0), 3.0),
            DefectClass::Unknown
        );
    }
}
