//! Deviation of a sample from the golden model, per pixel and per lighting
//! situation, and its aggregation over situations.
//!
//! Why a z-score: the golden model gives, per pixel, channel and situation,
//! the mean `m` of good parts and their scatter (M2 and the count, with a
//! noise floor, `docs/golden-format.md`), from which [`SpreadModel`] makes
//! the spread `σ` a new good part is expected to show. The signed
//!
//! ```text
//! z = (s / g − m) / σ
//! ```
//!
//! with `s` the sample warped into the golden frame and `g` the situation's
//! gain ([`super::normalize`]), is in the same units everywhere: a bright
//! highlight and a dark shadow are judged by how unusual they are for good
//! parts, not by their absolute level. Channels are combined by the largest
//! |z|, keeping its sign.
//!
//! Not every value can be judged. A value is *not scored* (and counted) when
//!
//! - the golden pixel's source lies outside the sample (`outside`), or the
//!   sample value, or one its bilinear warp used, is NaN or infinite
//!   (`non_finite`);
//! - the golden mean is saturated (reading ≥ `saturation_level`): the model
//!   holds clipped statistics (`saturated`);
//! - the sample is saturated and does not read brighter than the model: a
//!   clipped reading is only a lower bound of the true value, so it proves a
//!   bright deviation (z > 0 is kept, as a lower bound) but says nothing
//!   about a dark one (`saturated`);
//! - the golden mean is below `dark_sigma` sensor σ at zero signal: no light
//!   reaches the camera there and the noise model, not the part, decides z
//!   (`dark`).
//!
//! Aggregation: per pixel the `rank` largest |z| (sorted), the signed z and
//! situation of the largest, the sum of |z|, the number of scored situations
//! and the number of situations with |z| above the low threshold; per
//! situation the largest and the mean |z| and the counts of unscored values.
//! Workers accumulate independently and are merged, so the result does not
//! depend on the order of the situations.

use crate::golden::NoiseModel;
use crate::inspect::Rigid;
use crate::profile::Resample;

/// Pooling windows tried, smallest first (radius in pixels; the window is
/// (2r + 1)², clipped at the image border).
pub const POOL_RADII: [usize; 4] = [2, 4, 8, 16];
/// A pooling window must hold at least this many degrees of freedom
/// (Σ (n − 1) over its pixels) to be used.
pub const MIN_POOL_DOF: f64 = 16.0;
/// Windows tried for the *full-coverage* pooled variance of a pixel that
/// fewer golden parts cover than the model holds (radius in pixels).
pub const FULL_POOL_RADII: [usize; 5] = [4, 8, 16, 32, 64];

/// The spread the z-score divides by, from the golden statistics.
///
/// Why not the golden's own per-pixel spread alone: with a few good parts
/// the per-pixel sample variance has n − 1 = 2 degrees of freedom, so it is
/// often far below the truth by chance, and z = (x − m)/s is Student-t
/// distributed with 2 d.o.f.: |z| > 6 happens at ~3 % of the pixels in
/// every situation, not at 1 in 10⁹. Near the border of the golden frame
/// fewer parts cover a pixel (n = 1: no variance at all, only the noise
/// floor), and materials whose good parts vary more than the floor there
/// (brushed metal highlights, textile at grazing light) light up the edges.
/// So the variance is also *pooled* over a window around the pixel,
/// `Σ M2 / Σ (n − 1)` (the smallest window of [`POOL_RADII`] with at least
/// [`MIN_POOL_DOF`] degrees of freedom; none for a one-part model), and
///
/// ```text
/// σ² = max(s²_pixel, s²_pooled, floor²(m)) · (1 + 1/n)
/// ```
///
/// The maximum keeps a pixel whose own variance is genuinely high (a thread
/// edge, a highlight border) from being judged by its calmer neighbours;
/// `(1 + 1/n)` is the predictive variance of a new part given a mean of n
/// parts (the mean's own error).
///
/// Where fewer parts cover a pixel than the model holds (the frame's edge,
/// beyond some parts' placements), its neighbours' variance is that of the
/// same few parts, which can be far below the variance of all of them: good
/// parts laid across the placement tolerance differ most between the
/// extremes, and an edge covered only by the parts near one extreme looked
/// twice as deviant as the interior (the default demo's damaged part: mean
/// score 3.1 along the bottom edge against 1.6, a false 1.1 mm² region).
/// Such a pixel also takes `s²_full`, the variance pooled over the nearest
/// window ([`FULL_POOL_RADII`], at least [`MIN_POOL_DOF`]) of pixels that
/// every part covers, into the maximum. Pixels every part covers are
/// unchanged.
#[derive(Debug, Clone)]
pub struct SpreadModel {
    w: usize,
    h: usize,
    ch: usize,
    /// Per pixel: 1 / (n − 1) (0 for n < 2), 1 + 1/n, and 1 / Σ (n − 1) over
    /// its pooling window (0: no pooled estimate).
    inv_nm1: Vec<f32>,
    predictive: Vec<f32>,
    inv_dof: Vec<f64>,
    /// Summed-area-table indices of the window corners (x0y0, x1y0, x0y1,
    /// x1y1), per pixel.
    corners: Vec<[u32; 4]>,
    /// Pixels every part covers (count = the largest count); empty when
    /// every pixel is such or the model has fewer than two parts.
    full: Vec<bool>,
    /// Per pixel covered by fewer parts: 1 / Σ (n − 1) over its
    /// full-coverage window (0: none) and that window's corners.
    inv_dof_full: Vec<f64>,
    corners_full: Vec<[u32; 4]>,
    /// The golden floor variance as `a + b·max(x, 0) + c·x²` (see
    /// [`floor_coefficients`]).
    floor: [f64; 3],
}

/// Standard deviation of the residual misregistration, golden pixels: the
/// spread gets σ²·|∇m|² so that edges and fine texture, where a tenth of a
/// pixel changes the value, do not fire (`docs/golden-format.md`).
pub const MISREGISTRATION_PX: f64 = 0.15;

/// σ²_reg·|∇m|² of channel `k` at pixel `p` of a `w` × `h` plane of `ch`
/// interleaved channels read through `get(sample index)`: central
/// differences inside, one-sided at the border; 0 where not finite.
#[inline]
pub fn misregistration_var_at(
    get: impl Fn(usize) -> f32,
    w: usize,
    h: usize,
    ch: usize,
    p: usize,
    k: usize,
) -> f32 {
    let (x, y) = (p % w, p / w);
    let at = |x: usize, y: usize| get((y * w + x) * ch + k);
    let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
    let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
    let gx = if x1 > x0 {
        (at(x1, y) - at(x0, y)) / (x1 - x0) as f32
    } else {
        0.0
    };
    let gy = if y1 > y0 {
        (at(x, y1) - at(x, y0)) / (y1 - y0) as f32
    } else {
        0.0
    };
    let s2 = (MISREGISTRATION_PX * MISREGISTRATION_PX) as f32;
    let v = s2 * (gx * gx + gy * gy);
    if v.is_finite() { v } else { 0.0 }
}

/// [`misregistration_var_at`] of every sample of `mean` (rows of `width`
/// pixels) into `out`.
pub fn misregistration_variance(mean: &[f32], width: usize, ch: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(mean.len(), 0.0);
    let w = width.max(1);
    let h = mean.len() / (w * ch).max(1);
    for p in 0..w * h {
        for k in 0..ch {
            out[p * ch + k] = misregistration_var_at(|j| mean[j], w, h, ch, p, k);
        }
    }
}

/// Summed-area table of `(w + 1) × (h + 1)` for `f(pixel)`.
fn integral(w: usize, h: usize, f: impl Fn(usize) -> f64, out: &mut Vec<f64>) {
    out.clear();
    out.resize((w + 1) * (h + 1), 0.0);
    integral_into(w, h, f, out);
}

/// [`integral`] into `out` (`(w + 1) × (h + 1)` values, zero in its first
/// row and column).
fn integral_into(w: usize, h: usize, f: impl Fn(usize) -> f64, out: &mut [f64]) {
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += f(y * w + x);
            out[(y + 1) * (w + 1) + x + 1] = out[y * (w + 1) + x + 1] + row;
        }
    }
}

/// The floor variance `NoiseModel::variance(x)` of `docs/golden-format.md`
/// as the coefficients of `a + b·max(x, 0) + c·x²`: shot noise is linear in
/// the (non-negative) signal, read noise and quantization are constant, the
/// relative floor is quadratic.
pub fn floor_coefficients(noise: &NoiseModel) -> [f64; 3] {
    let e = noise.exposure_s;
    let fw = noise.full_well_e;
    let read = noise.read_noise_e / fw;
    let q = noise.dn();
    let a = (read * read + q * q / 12.0) / (e * e) + noise.storage_step * noise.storage_step / 12.0;
    let b = 1.0 / (fw * e);
    let c = noise.relative_floor * noise.relative_floor;
    [a, b, c]
}

impl SpreadModel {
    /// `count` per pixel (row-major `width × height`), `channels` per pixel.
    pub fn new(count: &[u32], width: u32, height: u32, channels: usize, noise: NoiseModel) -> Self {
        let (w, h) = (width as usize, height as usize);
        let mut sat = Vec::new();
        integral(w, h, |p| f64::from(count[p].saturating_sub(1)), &mut sat);
        let n = w * h;
        let mut inv_dof = vec![0.0; n];
        let mut corners = vec![[0u32; 4]; n];
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                for &r in &POOL_RADII {
                    let c = window_corners(w, h, x, y, r);
                    let d = box_sum(&sat, c);
                    if d >= MIN_POOL_DOF {
                        inv_dof[p] = 1.0 / d;
                        corners[p] = c;
                        break;
                    }
                }
            }
        }
        // Full-coverage pools for the pixels fewer parts cover.
        let n_max = count.iter().copied().max().unwrap_or(0);
        let partial = n_max >= 2 && count.iter().any(|&c| c > 0 && c < n_max);
        let (mut full, mut inv_dof_full, mut corners_full) = (Vec::new(), Vec::new(), Vec::new());
        if partial {
            full = count.iter().map(|&c| c == n_max).collect();
            let mut sat_full = Vec::new();
            let dof = f64::from(n_max - 1);
            integral(w, h, |p| if full[p] { dof } else { 0.0 }, &mut sat_full);
            inv_dof_full = vec![0.0; n];
            corners_full = vec![[0u32; 4]; n];
            for y in 0..h {
                for x in 0..w {
                    let p = y * w + x;
                    if full[p] || count[p] == 0 {
                        continue;
                    }
                    for &r in &FULL_POOL_RADII {
                        let c = window_corners(w, h, x, y, r);
                        let d = box_sum(&sat_full, c);
                        if d >= MIN_POOL_DOF {
                            inv_dof_full[p] = 1.0 / d;
                            corners_full[p] = c;
                            break;
                        }
                    }
                }
            }
        }
        Self {
            w,
            h,
            ch: channels,
            full,
            inv_dof_full,
            corners_full,
            inv_nm1: count
                .iter()
                .map(|&n| if n < 2 { 0.0 } else { 1.0 / (n - 1) as f32 })
                .collect(),
            predictive: count.iter().map(|&n| 1.0 + 1.0 / n.max(1) as f32).collect(),
            inv_dof,
            corners,
            floor: floor_coefficients(&noise),
        }
    }

    /// The summed-area tables of channel `k` of an M2 plane (interleaved),
    /// read through `m2(sample index)`: of every pixel's M2, then (when some
    /// pixels are covered by fewer parts) of the M2 of the pixels every part
    /// covers.
    pub fn m2_table(&self, k: usize, m2: impl Fn(usize) -> f32, out: &mut Vec<f64>) {
        let ch = self.ch;
        integral(self.w, self.h, |p| f64::from(m2(p * ch + k)), out);
        if !self.full.is_empty() {
            let sat = out.len();
            out.resize(2 * sat, 0.0);
            let full = &self.full;
            let masked = |p: usize| {
                if full[p] {
                    f64::from(m2(p * ch + k))
                } else {
                    0.0
                }
            };
            integral_into(self.w, self.h, masked, &mut out[sat..]);
        }
    }

    /// The spread of pixel `p` (one channel) from its mean, its M2 and the
    /// channel's [`Self::m2_table`].
    #[inline]
    pub fn spread_at(&self, p: usize, mean: f32, m2: f32, table: &[f64]) -> f32 {
        self.spread_at_with(p, mean, m2, table, self.floor, 0.0)
    }

    /// [`Self::spread_at`] with the floor coefficients `floor` (of
    /// `a + b·max(x, 0) + c·x²`, e.g. a fitted noise model scaled to the
    /// plane) and `extra` variance added before the predictive factor (the
    /// misregistration term).
    #[inline]
    pub fn spread_at_with(
        &self,
        p: usize,
        mean: f32,
        m2: f32,
        table: &[f64],
        floor: [f64; 3],
        extra: f32,
    ) -> f32 {
        let sat = (self.w + 1) * (self.h + 1);
        let mut pooled =
            (box_sum(&table[..sat], self.corners[p]) * self.inv_dof[p]).max(0.0) as f32;
        if let Some(&inv) = self.inv_dof_full.get(p)
            && inv > 0.0
        {
            let full = (box_sum(&table[sat..], self.corners_full[p]) * inv).max(0.0) as f32;
            pooled = pooled.max(full);
        }
        let local = (m2 * self.inv_nm1[p]).max(0.0);
        let [a, b, c] = floor;
        let x = f64::from(mean);
        let floor = (a + b * x.max(0.0) + c * x * x) as f32;
        ((local.max(floor).max(pooled) + extra.max(0.0)) * self.predictive[p]).sqrt()
    }

    /// [`Self::spread_plane`] with per-channel floor coefficients and an
    /// extra variance per sample (see [`Self::spread_at_with`]).
    pub fn spread_plane_with(
        &self,
        mean: &[f32],
        m2: &[f32],
        out: &mut [f32],
        table: &mut Vec<f64>,
        floors: &[[f64; 3]],
        extra: &[f32],
    ) {
        let ch = self.ch;
        for k in 0..ch {
            self.m2_table(k, |i| m2[i], table);
            let floor = floors.get(k).copied().unwrap_or(self.floor);
            for p in 0..self.w * self.h {
                let i = p * ch + k;
                out[i] = self.spread_at_with(
                    p,
                    mean[i],
                    m2[i],
                    table,
                    floor,
                    extra.get(i).copied().unwrap_or(0.0),
                );
            }
        }
    }

    /// The spread of a whole plane from its mean and M2 (interleaved);
    /// `table` holds a summed-area table between calls.
    pub fn spread_plane(&self, mean: &[f32], m2: &[f32], out: &mut [f32], table: &mut Vec<f64>) {
        let ch = self.ch;
        for k in 0..ch {
            self.m2_table(k, |i| m2[i], table);
            for p in 0..self.w * self.h {
                let i = p * ch + k;
                out[i] = self.spread_at(p, mean[i], m2[i], table);
            }
        }
    }
}

/// Summed-area-table indices of the corners of the window of radius `r`
/// around (x, y), clipped to the image.
fn window_corners(w: usize, h: usize, x: usize, y: usize, r: usize) -> [u32; 4] {
    let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
    let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
    let s = w + 1;
    [y0 * s + x0, y0 * s + x1, y1 * s + x0, y1 * s + x1].map(|i| i as u32)
}

/// The sum over a window from a summed-area table.
#[inline]
fn box_sum(sat: &[f64], c: [u32; 4]) -> f64 {
    sat[c[3] as usize] - sat[c[1] as usize] - sat[c[2] as usize] + sat[c[0] as usize]
}

/// Why a value was not scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Unscored {
    /// The golden pixel's source lies outside the sample.
    Outside,
    /// The sample value (or a neighbour the warp used) is NaN or infinite.
    NonFinite,
    /// The golden mean, or the sample without a bright deviation, is at or
    /// above the saturation level.
    Saturated,
    /// The golden mean is below the dark limit.
    Dark,
}

/// Scoring limits in ABTF value units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreLimits {
    /// Values at or above this are saturated (`saturation_level / exposure_s`).
    pub saturated: f32,
    /// Golden means below this are too dark to score.
    pub dark: f32,
}

/// Scoring limits per situation (plane order): each plane's gain maps full
/// scale and the noise floor to other stored values when exposures or light
/// intensities differ between situations.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneLimits(pub Vec<ScoreLimits>);

impl PlaneLimits {
    /// The same limits for `n` planes.
    pub fn uniform(lim: ScoreLimits, n: usize) -> Self {
        Self(vec![lim; n.max(1)])
    }

    /// The limits of plane `i` (the last for an index beyond the table).
    #[inline]
    pub fn at(&self, i: usize) -> &ScoreLimits {
        &self.0[i.min(self.0.len() - 1)]
    }
}

/// Largest |z| a comparison stores: a z beyond it (a stored spread far
/// below the noise floor, such as a subnormal one in a patched
/// `spread.abtf`, or a huge finite sample) is clamped to ±this, so that the
/// anomaly map, the per-situation largest score and `summary.json` stay
/// finite, and the per-pixel f32 sums of |z| over thousands of situations
/// cannot overflow. Far above any threshold and above what `anomaly.png`
/// holds (655.35): no real score reaches it.
pub const MAX_ABS_Z: f32 = 1e6;

/// `z` clamped into [−[`MAX_ABS_Z`], [`MAX_ABS_Z`]]; NaN stays NaN (it is
/// never scored).
#[inline(always)]
pub fn clamp_z(z: f32) -> f32 {
    z.clamp(-MAX_ABS_Z, MAX_ABS_Z)
}

/// The signed z of one pixel (all channels), or why it is not scored.
/// `s`, `m`, `sd`: sample (warped, finite), golden mean and spread of the
/// pixel's channels; `inv_gain` = 1 / gain.
#[inline]
pub fn pixel_z(
    s: &[f32],
    m: &[f32],
    sd: &[f32],
    inv_gain: f32,
    lim: &ScoreLimits,
) -> Result<f32, Unscored> {
    let mut best: Option<f32> = None;
    let mut reason = Unscored::Dark;
    for ((&s, &m), &sd) in s.iter().zip(m).zip(sd) {
        if !s.is_finite() {
            return Err(Unscored::NonFinite);
        }
        // NaN compares false: a NaN mean is never scored.
        if m.is_nan() || m >= lim.saturated {
            reason = Unscored::Saturated;
            continue;
        }
        if m < lim.dark || sd.is_nan() || sd <= 0.0 {
            continue;
        }
        let z = clamp_z((s * inv_gain - m) / sd);
        if s >= lim.saturated && z <= 0.0 {
            reason = Unscored::Saturated;
            continue;
        }
        if best.is_none_or(|b| z.abs() > b.abs()) {
            best = Some(z);
        }
    }
    best.ok_or(reason)
}

/// Per-situation results of the scoring pass.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SituationScore {
    /// Gain sample ≈ gain × golden (1.0 when not estimated).
    pub gain: f64,
    /// Pixels × channels the gain's median was taken over (0: not estimated).
    pub gain_samples: usize,
    /// The gain was implausible (see `compare`): the situation was not scored.
    pub rejected: bool,
    /// Largest |z| over the scored pixels (0 when none).
    pub max_score: f32,
    /// Sum of |z| over the scored pixels.
    pub sum_score: f64,
    /// Scored pixels.
    pub scored_px: u64,
    pub outside_px: u64,
    pub non_finite_px: u64,
    pub saturated_px: u64,
    pub dark_px: u64,
    /// Non-finite stored values (samples, not pixels) in this plane.
    pub non_finite_values: u64,
    /// Defect pixels whose |z| exceeds the low threshold here (second pass).
    pub defect_px: u64,
    /// How the situation was scored.
    pub pass: ScorePass,
}

/// How a situation was scored (`inspection.situations`, `coarse_to_fine`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ScorePass {
    /// Every pixel (the default; the coarse pass of coarse-to-fine).
    #[default]
    Full,
    /// Only the pixels of suspicious tiles (the fine pass).
    Tiles,
    /// Not scored: not in the selected subset.
    Skipped,
}

impl SituationScore {
    /// Mean |z| over the scored pixels (0 when none).
    pub fn mean_score(&self) -> f64 {
        if self.scored_px == 0 {
            0.0
        } else {
            self.sum_score / self.scored_px as f64
        }
    }

    fn count(&mut self, r: Unscored) {
        match r {
            Unscored::Outside => self.outside_px += 1,
            Unscored::NonFinite => self.non_finite_px += 1,
            Unscored::Saturated => self.saturated_px += 1,
            Unscored::Dark => self.dark_px += 1,
        }
    }
}

/// Per-pixel aggregates over situations.
#[derive(Debug, Clone)]
pub struct PixelAccum {
    rank: usize,
    /// `rank` largest |z| per pixel, descending (0 where fewer were scored).
    top: Vec<f32>,
    /// Signed z of the largest |z|.
    signed_max: Vec<f32>,
    /// Situation of the largest |z| (u32::MAX when none).
    arg_max: Vec<u32>,
    sum_abs: Vec<f32>,
    scored: Vec<u32>,
    over_low: Vec<u32>,
}

impl PixelAccum {
    pub fn new(pixels: usize, rank: usize) -> Self {
        let rank = rank.max(1);
        Self {
            rank,
            top: vec![0.0; pixels * rank],
            signed_max: vec![0.0; pixels],
            arg_max: vec![u32::MAX; pixels],
            sum_abs: vec![0.0; pixels],
            scored: vec![0; pixels],
            over_low: vec![0; pixels],
        }
    }

    pub fn pixels(&self) -> usize {
        self.scored.len()
    }

    /// The aggregate of rank 2 from its structure-of-arrays form (the fused
    /// pass, [`super::fused`]).
    pub fn from_rank2(a: super::fused::Rank2Accum) -> Self {
        let top = a
            .top0
            .iter()
            .zip(&a.top1)
            .flat_map(|(&t0, &t1)| [t0, t1])
            .collect();
        Self {
            rank: 2,
            top,
            signed_max: a.signed_max,
            arg_max: a.arg_max,
            sum_abs: a.sum_abs,
            scored: a.scored,
            over_low: a.over_low,
        }
    }

    /// Add the scored value `z` of pixel `p` in `situation`.
    #[inline]
    pub fn push(&mut self, p: usize, z: f32, situation: u32, low: f32) {
        let a = z.abs();
        self.sum_abs[p] += a;
        self.scored[p] += 1;
        if a > low {
            self.over_low[p] += 1;
        }
        let top = &mut self.top[p * self.rank..(p + 1) * self.rank];
        if a <= top[self.rank - 1] && self.scored[p] > self.rank as u32 {
            return;
        }
        // Insertion into the short descending list.
        let mut i = self.rank - 1;
        while i > 0 && top[i - 1] < a {
            top[i] = top[i - 1];
            i -= 1;
        }
        top[i] = a;
        if i == 0 || self.arg_max[p] == u32::MAX {
            self.signed_max[p] = z;
            self.arg_max[p] = situation;
        }
    }

    /// Merge another worker's aggregates (same size and rank).
    pub fn merge(&mut self, other: &PixelAccum) {
        let r = self.rank;
        let mut buf = vec![0f32; 2 * r];
        for p in 0..self.pixels() {
            let (a, b) = (
                &self.top[p * r..(p + 1) * r],
                &other.top[p * r..(p + 1) * r],
            );
            if other.scored[p] > 0 {
                buf[..r].copy_from_slice(a);
                buf[r..].copy_from_slice(b);
                buf.sort_unstable_by(|x, y| y.total_cmp(x));
                self.top[p * r..(p + 1) * r].copy_from_slice(&buf[..r]);
                let theirs_bigger = self.scored[p] == 0
                    || other.signed_max[p].abs() > self.signed_max[p].abs()
                    || (other.signed_max[p].abs() == self.signed_max[p].abs()
                        && other.arg_max[p] < self.arg_max[p]);
                if theirs_bigger {
                    self.signed_max[p] = other.signed_max[p];
                    self.arg_max[p] = other.arg_max[p];
                }
            }
            self.sum_abs[p] += other.sum_abs[p];
            self.scored[p] += other.scored[p];
            self.over_low[p] += other.over_low[p];
        }
    }

    /// The anomaly score of every pixel: its `rank`-th largest |z|, or the
    /// smallest of them where fewer situations were scored (0 where none).
    pub fn scores(&self) -> Vec<f32> {
        let r = self.rank;
        (0..self.pixels())
            .map(|p| {
                let n = (self.scored[p] as usize).min(r);
                if n == 0 { 0.0 } else { self.top[p * r + n - 1] }
            })
            .collect()
    }

    /// Scored situations per pixel.
    pub fn scored_counts(&self) -> &[u32] {
        &self.scored
    }

    /// Largest |z| per pixel.
    pub fn max_abs(&self) -> Vec<f32> {
        (0..self.pixels())
            .map(|p| self.top[p * self.rank])
            .collect()
    }

    pub fn signed_max(&self) -> &[f32] {
        &self.signed_max
    }

    pub fn arg_max(&self) -> &[u32] {
        &self.arg_max
    }

    /// Mean |z| per pixel over its scored situations.
    pub fn mean_abs(&self) -> Vec<f32> {
        self.sum_abs
            .iter()
            .zip(&self.scored)
            .map(|(&s, &n)| if n == 0 { 0.0 } else { s / n as f32 })
            .collect()
    }

    /// Scored situations per pixel.
    pub fn scored(&self) -> &[u32] {
        &self.scored
    }

    /// Situations with |z| above the low threshold, per pixel.
    pub fn over_low(&self) -> &[u32] {
        &self.over_low
    }
}

/// Score one warped plane into the accumulators. `warped`, `mean`, `spread`
/// are interleaved with `channels`; `valid` is the warp's mask and `inside`
/// the geometric coverage (so an invalid pixel inside is a non-finite one).
#[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
pub fn score_plane(
    situation: u32,
    warped: &[f32],
    valid: &[bool],
    inside: &[bool],
    mean: &[f32],
    spread: &[f32],
    channels: usize,
    inv_gain: f32,
    lim: &ScoreLimits,
    low: f32,
    acc: &mut PixelAccum,
    stats: &mut SituationScore,
) {
    let ch = channels;
    if ch == 1 {
        return score_plane_mono(
            situation, warped, valid, inside, mean, spread, inv_gain, lim, low, acc, stats,
        );
    }
    for p in 0..valid.len() {
        if !inside[p] {
            stats.count(Unscored::Outside);
            continue;
        }
        if !valid[p] {
            stats.count(Unscored::NonFinite);
            continue;
        }
        let r = p * ch..(p + 1) * ch;
        match pixel_z(
            &warped[r.clone()],
            &mean[r.clone()],
            &spread[r],
            inv_gain,
            lim,
        ) {
            Ok(z) => {
                let a = z.abs();
                stats.scored_px += 1;
                stats.sum_score += f64::from(a);
                if a > stats.max_score {
                    stats.max_score = a;
                }
                acc.push(p, z, situation, low);
            }
            Err(reason) => stats.count(reason),
        }
    }
}

/// [`score_plane`] for one channel: [`pixel_z`] written out, the hot loop
/// of an inspection.
#[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
fn score_plane_mono(
    situation: u32,
    warped: &[f32],
    valid: &[bool],
    inside: &[bool],
    mean: &[f32],
    spread: &[f32],
    inv_gain: f32,
    lim: &ScoreLimits,
    low: f32,
    acc: &mut PixelAccum,
    stats: &mut SituationScore,
) {
    let (mut outside, mut non_finite, mut saturated, mut dark) = (0u64, 0u64, 0u64, 0u64);
    let (mut scored, mut sum, mut max) = (0u64, 0f64, stats.max_score);
    let n = valid.len();
    let (warped, mean, spread, inside) = (&warped[..n], &mean[..n], &spread[..n], &inside[..n]);
    if acc.rank == 2 && acc.pixels() == n {
        // The common case (score_rank 2), with the accumulator's update
        // inlined over slices of known length: no bounds checks in the loop.
        let PixelAccum {
            top,
            signed_max,
            arg_max,
            sum_abs,
            scored: n_scored,
            over_low,
            ..
        } = acc;
        let (top, signed_max, arg_max) =
            (&mut top[..2 * n], &mut signed_max[..n], &mut arg_max[..n]);
        let (sum_abs, n_scored, over_low) =
            (&mut sum_abs[..n], &mut n_scored[..n], &mut over_low[..n]);
        for p in 0..n {
            if !inside[p] {
                outside += 1;
                continue;
            }
            if !valid[p] {
                non_finite += 1;
                continue;
            }
            let (s, m, sd) = (warped[p], mean[p], spread[p]);
            if m.is_nan() || m >= lim.saturated {
                saturated += 1;
                continue;
            }
            if m < lim.dark || sd.is_nan() || sd <= 0.0 {
                dark += 1;
                continue;
            }
            let z = clamp_z((s * inv_gain - m) / sd);
            if s >= lim.saturated && z <= 0.0 {
                saturated += 1;
                continue;
            }
            let a = z.abs();
            scored += 1;
            sum += f64::from(a);
            max = max.max(a);
            // PixelAccum::push for rank 2.
            sum_abs[p] += a;
            let k = n_scored[p] + 1;
            n_scored[p] = k;
            over_low[p] += u32::from(a > low);
            let (t0, t1) = (top[2 * p], top[2 * p + 1]);
            if a <= t1 && k > 2 {
                continue;
            }
            if t0 < a {
                top[2 * p + 1] = t0;
                top[2 * p] = a;
                signed_max[p] = z;
                arg_max[p] = situation;
            } else {
                top[2 * p + 1] = a;
                if arg_max[p] == u32::MAX {
                    signed_max[p] = z;
                    arg_max[p] = situation;
                }
            }
        }
        stats.outside_px += outside;
        stats.non_finite_px += non_finite;
        stats.saturated_px += saturated;
        stats.dark_px += dark;
        stats.scored_px += scored;
        stats.sum_score += sum;
        stats.max_score = max;
        return;
    }
    for p in 0..n {
        if !inside[p] {
            outside += 1;
            continue;
        }
        if !valid[p] {
            non_finite += 1;
            continue;
        }
        let (s, m, sd) = (warped[p], mean[p], spread[p]);
        if m.is_nan() || m >= lim.saturated {
            saturated += 1;
            continue;
        }
        if m < lim.dark || sd.is_nan() || sd <= 0.0 {
            dark += 1;
            continue;
        }
        let z = clamp_z((s * inv_gain - m) / sd);
        if s >= lim.saturated && z <= 0.0 {
            saturated += 1;
            continue;
        }
        let a = z.abs();
        scored += 1;
        sum += f64::from(a);
        max = max.max(a);
        acc.push(p, z, situation, low);
    }
    stats.outside_px += outside;
    stats.non_finite_px += non_finite;
    stats.saturated_px += saturated;
    stats.dark_px += dark;
    stats.scored_px += scored;
    stats.sum_score += sum;
    stats.max_score = max;
}

/// Where golden pixel (x, y) samples the sample, and the sample there: the
/// same arithmetic as [`crate::inspect::warp_rigid_into`], for the few pixels
/// of the second pass (defect pixels only), so both passes see the same z.
#[derive(Debug, Clone, Copy)]
pub struct PointWarp {
    c: [f64; 2],
    cos: f64,
    sin: f64,
    t: [f64; 2],
    xmax: f64,
    ymax: f64,
    w: usize,
    h: usize,
    method: Resample,
}

/// Positions this far outside the hull of pixel centres still count as
/// inside (the warp's own tolerance).
const EDGE_EPS: f64 = 1e-6;

impl PointWarp {
    pub fn new(golden_from_sample: &Rigid, width: u32, height: u32, method: Resample) -> Self {
        let sfg = golden_from_sample.inverse();
        let m = sfg.matrix();
        Self {
            c: Rigid::image_center(width, height),
            cos: m[0][0],
            sin: m[0][1],
            t: [sfg.dx_px, sfg.dy_px],
            xmax: f64::from(width) - 1.0,
            ymax: f64::from(height) - 1.0,
            w: width as usize,
            h: height as usize,
            method,
        }
    }

    /// The sample position of golden pixel (x, y), if inside the sample.
    #[inline]
    pub fn source(&self, x: usize, y: usize) -> Option<(f64, f64)> {
        let (ux, uy) = (-self.c[0], y as f64 - self.c[1]);
        let x0 = self.c[0] + self.cos * ux + self.sin * uy + self.t[0];
        let y0 = self.c[1] - self.sin * ux + self.cos * uy + self.t[1];
        let t = x as f64;
        let (sx, sy) = (x0 + t * self.cos, y0 - t * self.sin);
        let inside = sx >= -EDGE_EPS
            && sx <= self.xmax + EDGE_EPS
            && sy >= -EDGE_EPS
            && sy <= self.ymax + EDGE_EPS;
        inside.then(|| (sx.clamp(0.0, self.xmax), sy.clamp(0.0, self.ymax)))
    }

    /// The warped value of channel `k` of golden pixel (x, y) from a plane
    /// read through `get(sample index)`; `None` outside. Non-finite values
    /// propagate (the caller treats them as not scored). Nearest and
    /// bilinear reproduce the warp exactly; bicubic falls back to bilinear
    /// (the second pass only averages responses).
    #[inline]
    pub fn sample(
        &self,
        x: usize,
        y: usize,
        k: usize,
        ch: usize,
        get: impl Fn(usize) -> f32,
    ) -> Option<f32> {
        Some(self.taps(x, y)?.value(|i| get(i * ch + k)))
    }

    /// Where [`Self::sample`] reads for golden pixel (x, y): pixel indices
    /// of the sample and weights; `None` outside.
    #[inline]
    pub fn taps(&self, x: usize, y: usize) -> Option<PointTaps> {
        let (sx, sy) = self.source(x, y)?;
        let at = |xx: usize, yy: usize| (yy * self.w + xx) as u32;
        if self.method == Resample::Nearest {
            let ix = ((sx + 0.5) as usize).min(self.w - 1);
            let iy = ((sy + 0.5) as usize).min(self.h - 1);
            return Some(PointTaps::Nearest(at(ix, iy)));
        }
        let (ix, iy) = (sx as usize, sy as usize);
        let (tx, ty) = ((sx - ix as f64) as f32, (sy - iy as f64) as f32);
        let (x1, y1) = ((ix + 1).min(self.w - 1), (iy + 1).min(self.h - 1));
        Some(PointTaps::Bilinear {
            a: at(ix, iy),
            b: at(x1, iy),
            c: at(ix, y1),
            d: at(x1, y1),
            tx,
            ty,
        })
    }
}

/// The sample pixels and weights of one golden pixel ([`PointWarp::taps`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PointTaps {
    Nearest(u32),
    Bilinear {
        a: u32,
        b: u32,
        c: u32,
        d: u32,
        tx: f32,
        ty: f32,
    },
}

impl PointTaps {
    /// The value from `get(sample pixel index)`: the warp's arithmetic.
    #[inline]
    pub fn value(&self, get: impl Fn(usize) -> f32) -> f32 {
        match *self {
            Self::Nearest(i) => get(i as usize),
            Self::Bilinear { a, b, c, d, tx, ty } => {
                let (a, b, c, d) = (
                    get(a as usize),
                    get(b as usize),
                    get(c as usize),
                    get(d as usize),
                );
                let top = a + tx * (b - a);
                let bottom = c + tx * (d - c);
                top + ty * (bottom - top)
            }
        }
    }

    /// The smallest and largest sample pixel index it reads.
    pub fn span(&self) -> (u32, u32) {
        match *self {
            Self::Nearest(i) => (i, i),
            Self::Bilinear { a, d, .. } => (a, d),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_buf::ImageF32;
    use crate::inspect::warp_rigid_into;

    const LIM: ScoreLimits = ScoreLimits {
        saturated: 98.0,
        dark: 0.1,
    };

    #[test]
    fn the_rank_two_fast_path_equals_push() {
        // score_plane's inlined rank-2 update against PixelAccum::push,
        // over several planes with ties, zeros and unscored pixels.
        let n = 257;
        let mean: Vec<f32> = (0..n).map(|p| 20.0 + (p % 13) as f32).collect();
        let spread = vec![1.0f32; n];
        let inside: Vec<bool> = (0..n).map(|p| p % 17 != 0).collect();
        let valid: Vec<bool> = (0..n).map(|p| inside[p] && p % 23 != 0).collect();
        let mut fast = PixelAccum::new(n, 2);
        let mut slow = PixelAccum::new(n, 2);
        let mut stats = SituationScore::default();
        for plane in 0..9u32 {
            let warped: Vec<f32> = (0..n)
                .map(|p| {
                    let h = (p as u32).wrapping_mul(2654435761).wrapping_add(plane * 97) % 11;
                    mean[p] + h as f32 - 5.0
                })
                .collect();
            score_plane(
                plane, &warped, &valid, &inside, &mean, &spread, 1, 1.0, &LIM, 2.5, &mut fast,
                &mut stats,
            );
            for p in 0..n {
                if valid[p] {
                    let z = pixel_z(&warped[p..=p], &mean[p..=p], &spread[p..=p], 1.0, &LIM);
                    if let Ok(z) = z {
                        slow.push(p, z, plane, 2.5);
                    }
                }
            }
        }
        assert_eq!(fast.top, slow.top, "top scores");
        assert_eq!(fast.signed_max, slow.signed_max, "signed maxima");
        assert_eq!(fast.arg_max, slow.arg_max, "arg max");
        assert_eq!(fast.sum_abs, slow.sum_abs, "sums");
        assert_eq!(fast.scored, slow.scored, "counts");
        assert_eq!(fast.over_low, slow.over_low, "over low");
    }

    #[test]
    fn z_is_signed_and_gain_corrected() {
        // A spread far below any noise floor: clamped, finite.
        for sd in [1e-45f32, f32::MIN_POSITIVE] {
            assert_eq!(
                pixel_z(&[55.0], &[50.0], &[sd], 1.0, &LIM),
                Ok(MAX_ABS_Z),
                "sd {sd:e}"
            );
            assert_eq!(
                pixel_z(&[45.0], &[50.0], &[sd], 1.0, &LIM),
                Ok(-MAX_ABS_Z),
                "sd {sd:e}"
            );
        }
        let z = pixel_z(&[55.0], &[50.0], &[1.0], 1.0, &LIM);
        assert_eq!(z, Ok(5.0));
        let z = pixel_z(&[55.0], &[50.0], &[1.0], 1.0 / 1.1, &LIM).unwrap();
        assert!(z.abs() < 1e-5, "a 10 % gain is cancelled: z = {z}");
        let z = pixel_z(&[40.0], &[50.0], &[2.0], 1.0, &LIM);
        assert_eq!(z, Ok(-5.0));
    }

    #[test]
    fn channels_combine_by_largest_magnitude_keeping_sign() {
        let z = pixel_z(&[51.0, 44.0, 52.0], &[50.0; 3], &[1.0; 3], 1.0, &LIM);
        assert_eq!(z, Ok(-6.0));
    }

    #[test]
    fn unreliable_values_are_not_scored() {
        assert_eq!(
            pixel_z(&[50.0], &[0.05], &[1.0], 1.0, &LIM),
            Err(Unscored::Dark)
        );
        assert_eq!(
            pixel_z(&[99.0], &[98.5], &[1.0], 1.0, &LIM),
            Err(Unscored::Saturated),
            "a saturated golden mean"
        );
        assert_eq!(
            pixel_z(&[98.0], &[99.0 - 5.0], &[1.0], 1.0, &LIM),
            Ok(4.0),
            "a clipped sample brighter than the model is a lower bound"
        );
        assert_eq!(
            pixel_z(&[98.0], &[97.0], &[0.1], 1.0 / 1.2, &LIM),
            Err(Unscored::Saturated),
            "a clipped sample reading darker than the model proves nothing"
        );
        assert_eq!(
            pixel_z(&[f32::NAN], &[50.0], &[1.0], 1.0, &LIM),
            Err(Unscored::NonFinite)
        );
    }

    #[test]
    fn accumulators_keep_the_top_values_and_merge() {
        let zs = [1.0f32, -7.0, 3.0, 5.0, -2.0, 6.5];
        let mut one = PixelAccum::new(1, 2);
        for (i, &z) in zs.iter().enumerate() {
            one.push(0, z, i as u32, 3.0);
        }
        assert_eq!(one.scores(), vec![6.5]);
        assert_eq!(one.max_abs(), vec![7.0]);
        assert_eq!((one.signed_max()[0], one.arg_max()[0]), (-7.0, 1));
        assert_eq!(one.over_low()[0], 3);
        let (mut a, mut b) = (PixelAccum::new(1, 2), PixelAccum::new(1, 2));
        for (i, &z) in zs.iter().enumerate() {
            if i % 2 == 0 { &mut a } else { &mut b }.push(0, z, i as u32, 3.0);
        }
        a.merge(&b);
        assert_eq!(a.scores(), one.scores());
        assert_eq!(a.max_abs(), one.max_abs());
        assert_eq!(a.signed_max(), one.signed_max());
        assert_eq!(a.arg_max(), one.arg_max());
        assert_eq!(a.scored(), one.scored());
        assert_eq!(a.mean_abs(), one.mean_abs());
        let mut single = PixelAccum::new(1, 3);
        single.push(0, -4.0, 0, 3.0);
        assert_eq!(single.scores(), vec![4.0], "fewer scored than the rank");
    }

    fn noise() -> NoiseModel {
        NoiseModel {
            exposure_s: 0.01,
            full_well_e: 15000.0,
            read_noise_e: 5.0,
            bit_depth: 12,
            relative_floor: 0.02,
            storage_step: 0.0,
        }
    }

    #[test]
    fn an_edge_fewer_parts_cover_takes_the_variance_of_all_parts() {
        let (w, h) = (64u32, 32u32);
        let n = (w * h) as usize;
        // Four parts everywhere except a strip at the right that only two
        // cover, and those two agree better (variance 1) than all four do
        // (variance 9): the strip's pooled estimate is the pair's alone.
        let count: Vec<u32> = (0..n).map(|p| if p % 64 >= 56 { 2 } else { 4 }).collect();
        let m2: Vec<f32> = count
            .iter()
            .map(|&c| if c == 4 { 27.0 } else { 1.0 })
            .collect();
        let mean = vec![1.0f32; n];
        let floor = noise().variance(1.0);
        assert!(floor < 0.1, "floor {floor}");
        let model = SpreadModel::new(&count, w, h, 1, noise());
        let mut out = vec![0f32; n];
        model.spread_plane(&mean, &m2, &mut out, &mut Vec::new());
        let at = |x: usize, y: usize| out[y * 64 + x];
        // The strip: the variance of all parts, times 1 + 1/2.
        for x in [56, 60, 63] {
            let want = (9.0f32 * 1.5).sqrt();
            assert!(
                (at(x, 16) - want).abs() < 1e-4,
                "x {x}: {} vs {want}",
                at(x, 16)
            );
        }
        // The interior is unchanged: its own (= pooled) variance × 1.25.
        assert!(
            (at(20, 16) - (9.0f32 * 1.25).sqrt()).abs() < 1e-4,
            "{}",
            at(20, 16)
        );
        // A model every part covers everywhere builds no second table.
        let even = SpreadModel::new(&vec![4; n], w, h, 1, noise());
        let mut table = Vec::new();
        even.m2_table(0, |i| m2[i], &mut table);
        assert_eq!(table.len(), (w as usize + 1) * (h as usize + 1));
        // spread_at through the two tables agrees with spread_plane.
        model.m2_table(0, |i| m2[i], &mut table);
        assert_eq!(table.len(), 2 * (w as usize + 1) * (h as usize + 1));
        for p in 0..n {
            assert_eq!(
                model.spread_at(p, mean[p], m2[p], &table),
                out[p],
                "pixel {p}"
            );
        }
    }

    #[test]
    fn pooled_spread_fills_in_low_coverage_and_low_variance() {
        let (w, h) = (20u32, 10u32);
        let n = (w * h) as usize;
        // Three parts everywhere except a one-part band at the left.
        let count: Vec<u32> = (0..n).map(|p| if p % 20 < 3 { 1 } else { 3 }).collect();
        let model = SpreadModel::new(&count, w, h, 1, noise());
        let mean = vec![10.0f32; n];
        // Variance 4 (M2 = 8 over 2 d.o.f.) everywhere n = 3, except one
        // pixel whose own variance is 0 by chance and one with variance 100.
        let mut m2: Vec<f32> = count
            .iter()
            .map(|&c| if c == 3 { 8.0 } else { 0.0 })
            .collect();
        m2[5 * 20 + 10] = 0.0;
        m2[5 * 20 + 12] = 200.0;
        let mut out = vec![0f32; n];
        model.spread_plane(&mean, &m2, &mut out, &mut Vec::new());
        let floor = noise().variance(10.0);
        assert!(floor < 1.0, "floor {floor}");
        let at = |x: usize, y: usize| out[y * 20 + x];
        let pooled_ok = |v: f32, what: &str| {
            // Pooled ≈ 4 (a bit more near the high pixel), times 1 + 1/n.
            assert!(v > (4.0f32 * 4.0 / 3.0).sqrt() * 0.9, "{what}: {v}");
        };
        pooled_ok(at(10, 5), "a chance-zero pixel takes the pooled variance");
        pooled_ok(at(0, 0), "the one-part band borrows from the interior");
        assert!(
            (at(12, 5) - (100.0f32 * 4.0 / 3.0).sqrt()).abs() < 1e-3,
            "a high-variance pixel keeps its own: {}",
            at(12, 5)
        );
        let mut table = Vec::new();
        model.m2_table(0, |i| m2[i], &mut table);
        for p in 0..n {
            let direct = model.spread_at(p, mean[p], m2[p], &table);
            assert_eq!(direct, out[p], "pixel {p}");
        }
        for x in [-3.0, 0.0, 0.5, 10.0, 1000.0] {
            let [a, b, c] = floor_coefficients(&noise());
            let got = a + b * f64::max(x, 0.0) + c * x * x;
            let want = noise().variance(x);
            assert!((got - want).abs() <= 1e-12 * want, "x {x}: {got} vs {want}");
        }
        // A one-part model has no pooled estimate: the floor, times 2.
        let single = SpreadModel::new(&vec![1; n], w, h, 1, noise());
        single.spread_plane(&mean, &vec![0.0; n], &mut out, &mut Vec::new());
        assert!(
            (out[0] - (2.0 * floor).sqrt() as f32).abs() < 1e-5,
            "{}",
            out[0]
        );
    }

    #[test]
    fn point_warp_matches_the_plane_warp() {
        let (w, h) = (37u32, 29u32);
        let mut img = ImageF32::new(w, h, 2);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = ((i * 7919) % 1013) as f32 * 0.1;
        }
        for method in [Resample::Nearest, Resample::Bilinear] {
            let t = Rigid::new(1.7, -2.3, 4.0);
            let mut out = ImageF32::new(0, 0, 0);
            let mut valid = Vec::new();
            warp_rigid_into(&img, &t, method, &mut out, &mut valid).unwrap();
            let pw = PointWarp::new(&t, w, h, method);
            for y in 0..h as usize {
                for x in 0..w as usize {
                    for k in 0..2 {
                        let got = pw.sample(x, y, k, 2, |i| img.data[i]);
                        let p = y * w as usize + x;
                        let want = valid[p].then(|| out.data[p * 2 + k]);
                        assert_eq!(got, want, "{method:?} pixel ({x}, {y}) channel {k}");
                    }
                }
            }
        }
    }
}
