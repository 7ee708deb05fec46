//! Evidence across the lighting situations: how a pixel's whole angular
//! response differs from the golden mean, judged against how the golden
//! parts' responses differ from each other.
//!
//! The per-situation score (`deviation::pixel_z`, the `score_rank`-th
//! largest |z|) sees a change that is large in a few situations: a scratch's
//! new highlight, a dent's tilted lobe. A change that is small in every
//! situation but present in all of them (a stain: a few per cent less
//! albedo; a dull coating: a broader, dimmer lobe) never reaches the
//! threshold in any one situation, and the largest |z| over 10⁶ values of a
//! good part is 5-7 anyway. Good parts differ in a structured way too: a
//! change of albedo scales a pixel's whole response, so the per-situation
//! z-scores of a good part move together; a diagonal (per-situation) model
//! cannot tell that from a stain.
//!
//! So, per pixel p, with d_i = sample_i / gain_i − mean_i and the golden
//! spread σ_i of every scored situation i (weights w_i = 1 / σ_i²):
//!
//! - the **albedo coefficient** a = Σ w d m / Σ w m², the relative change
//!   of the pixel's whole response (the weighted least-squares fit of
//!   d ≈ a·m: the rank-one structure of an albedo change);
//! - the **residual energy** q = (Σ w d² − a² Σ w m²) / (n − 1), the mean
//!   squared z per situation that the albedo fit does not explain.
//!
//! Their null distribution is learned from the golden parts, each scored
//! leave-one-out against the model of the others (as the threshold
//! calibration does): per pixel the sums Σ a², Σ q, Σ q² and the number of
//! parts ([`CoherentNull`], `coherent.abtf` in the golden model). A few
//! parts cannot pin a pixel's own variance, so each per-pixel moment is
//! shrunk toward the pool over a (2R+1)² neighbourhood:
//!
//!   v̂(p) = (S(p) + k · S̄_pool(p)) / (n(p) + k),
//!
//! with S the pixel's sum over its n parts and S̄_pool the neighbourhood's
//! sum per part (k = [`PRIOR_PARTS`]). Where pixels are alike (the usual
//! case within one material) v̂ is unbiased and behaves like a variance with
//! n + k·(pool size) degrees of freedom, so the z below has nearly normal
//! tails even with 2-4 parts; where a pixel truly varies more than its
//! neighbours, v̂ is biased toward the pool by k / (n + k) (2 parts: 67 %,
//! 4: 50 %, 10: 29 %), which the per-situation score still covers. With one
//! part there is nothing to learn and no coherent score.
//!
//! The coherent score of a pixel is |a| / √v̂_a (q's moments are stored
//! for diagnosis, not scored: see [`score`]).
//!
//! # The smoothed per-situation score
//!
//! A stain, a dull coating or a shallow dent covers tens to hundreds of
//! pixels and moves each pixel's z by 1-3 in many situations; the texture
//! of good parts moves single pixels. So per situation the signed z is
//! also summed over a (2r+1)² window and divided by √(scored pixels)
//! ([`smoothed_z`], radii [`SMOOTH_RADII_PX`]): unit variance if the z were
//! independent. They are not (a part's own albedo field, thread meander and
//! misregistration are smooth), so each plane's smoothed z is divided by
//! its RMS over the golden parts scored leave-one-out (`golden.json` →
//! `smooth_scale`, per radius and plane), and per radius the score is the
//! `score_rank`-th largest over the situations, like the plain score. The
//! anomaly score of a pixel is the largest of the plain, coherent and
//! smoothed scores; the threshold calibration sees the same maximum, so
//! the false-reject rate still holds.

use rayon::prelude::*;

/// Prior weight (in parts) of the neighbourhood pool.
pub const PRIOR_PARTS: f64 = 4.0;
/// Radius (pixels) of the pooling neighbourhood.
pub const POOL_RADIUS_PX: usize = 8;
/// Fewest scored situations for a pixel's coherent statistics.
pub const MIN_SITUATIONS: u32 = 4;
/// Channels of the stored null (`coherent.abtf`): Σ a², Σ q, Σ q², parts.
pub const NULL_CHANNELS: usize = 4;

/// Per-pixel sums over the scored situations of one part.
#[derive(Debug, Clone)]
pub struct CoherentAccum {
    s_dm: Vec<f64>,
    s_mm: Vec<f64>,
    s_dd: Vec<f64>,
    n: Vec<u32>,
}

/// One pixel's coherent statistics (NaN where too few situations were
/// scored).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoherentStat {
    /// Relative change of the whole response (albedo coefficient).
    pub a: f32,
    /// Mean squared z per situation left after the albedo fit.
    pub q: f32,
}

impl CoherentStat {
    pub const NONE: Self = Self {
        a: f32::NAN,
        q: f32::NAN,
    };

    pub fn is_scored(&self) -> bool {
        self.a.is_finite() && self.q.is_finite()
    }
}

impl CoherentAccum {
    pub fn new(pixels: usize) -> Self {
        Self {
            s_dm: vec![0.0; pixels],
            s_mm: vec![0.0; pixels],
            s_dd: vec![0.0; pixels],
            n: vec![0; pixels],
        }
    }

    pub fn pixels(&self) -> usize {
        self.n.len()
    }

    /// Add one scored value of pixel `p`: `d` = sample / gain − mean, `m`
    /// the golden mean, `sd` the golden spread (> 0).
    #[inline]
    pub fn push(&mut self, p: usize, d: f32, m: f32, sd: f32) {
        let w = 1.0 / (f64::from(sd) * f64::from(sd));
        let (d, m) = (f64::from(d), f64::from(m));
        self.s_dm[p] += w * d * m;
        self.s_mm[p] += w * m * m;
        self.s_dd[p] += w * d * d;
        self.n[p] += 1;
    }

    /// Add the other accumulator's sums (same size).
    pub fn merge(&mut self, other: &CoherentAccum) {
        for p in 0..self.pixels().min(other.pixels()) {
            self.s_dm[p] += other.s_dm[p];
            self.s_mm[p] += other.s_mm[p];
            self.s_dd[p] += other.s_dd[p];
            self.n[p] += other.n[p];
        }
    }

    /// The statistics of every pixel.
    pub fn stats(&self) -> Vec<CoherentStat> {
        (0..self.pixels())
            .map(|p| {
                let n = self.n[p];
                if n < MIN_SITUATIONS || !(self.s_mm[p] > 0.0) {
                    return CoherentStat::NONE;
                }
                let a = self.s_dm[p] / self.s_mm[p];
                let resid = (self.s_dd[p] - a * self.s_dm[p]).max(0.0);
                let q = resid / f64::from(n - 1);
                if a.is_finite() && q.is_finite() {
                    CoherentStat {
                        a: a as f32,
                        q: q as f32,
                    }
                } else {
                    CoherentStat::NONE
                }
            })
            .collect()
    }
}

/// The golden parts' coherent statistics, per pixel: Σ a², Σ q, Σ q² and
/// the number of parts (interleaved, [`NULL_CHANNELS`] per pixel).
#[derive(Debug, Clone, PartialEq)]
pub struct CoherentNull {
    pub width: usize,
    pub height: usize,
    pub sums: Vec<f32>,
}

/// Why stored null statistics are refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NullError {
    #[error("{got} values for {width}x{height} pixels ({NULL_CHANNELS} per pixel expected)")]
    Size {
        got: usize,
        width: usize,
        height: usize,
    },
    #[error("pixel ({u}, {v}): {what}")]
    Value { u: usize, v: usize, what: String },
}

impl CoherentNull {
    /// No parts yet.
    pub fn empty(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            sums: vec![0.0; width * height * NULL_CHANNELS],
        }
    }

    /// Stored sums, checked: finite, non-negative, part counts whole.
    pub fn from_sums(width: usize, height: usize, sums: Vec<f32>) -> Result<Self, NullError> {
        if sums.len() != width * height * NULL_CHANNELS {
            return Err(NullError::Size {
                got: sums.len(),
                width,
                height,
            });
        }
        for (p, s) in sums.chunks_exact(NULL_CHANNELS).enumerate() {
            let bad = if s.iter().any(|v| !v.is_finite() || *v < 0.0) {
                Some(format!("sums {s:?} (must be finite and non-negative)"))
            } else if s[3].fract() != 0.0 {
                Some(format!("part count {} is not a whole number", s[3]))
            } else if s[3] == 0.0 && s[..3].iter().any(|&v| v != 0.0) {
                Some("sums without parts".to_string())
            } else {
                None
            };
            if let Some(what) = bad {
                return Err(NullError::Value {
                    u: p % width.max(1),
                    v: p / width.max(1),
                    what,
                });
            }
        }
        Ok(Self {
            width,
            height,
            sums,
        })
    }

    /// Add one part's statistics.
    pub fn add(&mut self, stats: &[CoherentStat]) {
        for (s, st) in self.sums.chunks_exact_mut(NULL_CHANNELS).zip(stats) {
            if st.is_scored() {
                let (a, q) = (f64::from(st.a), f64::from(st.q));
                s[0] = (f64::from(s[0]) + a * a) as f32;
                s[1] = (f64::from(s[1]) + q) as f32;
                s[2] = (f64::from(s[2]) + q * q) as f32;
                s[3] += 1.0;
            }
        }
    }

    /// These sums less one part's statistics (a leave-one-out null).
    pub fn without(&self, stats: &[CoherentStat]) -> Self {
        let mut out = self.clone();
        for (s, st) in out.sums.chunks_exact_mut(NULL_CHANNELS).zip(stats) {
            if st.is_scored() && s[3] >= 1.0 {
                let (a, q) = (f64::from(st.a), f64::from(st.q));
                s[0] = (f64::from(s[0]) - a * a).max(0.0) as f32;
                s[1] = (f64::from(s[1]) - q).max(0.0) as f32;
                s[2] = (f64::from(s[2]) - q * q).max(0.0) as f32;
                s[3] -= 1.0;
                if s[3] == 0.0 {
                    s[..3].fill(0.0);
                }
            }
        }
        out
    }

    /// The largest number of parts at any pixel.
    pub fn parts(&self) -> u32 {
        self.sums
            .chunks_exact(NULL_CHANNELS)
            .map(|s| s[3] as u32)
            .max()
            .unwrap_or(0)
    }

    /// The shrunk null moments per pixel: (v_a, μ_q, σ_q); NaN where no
    /// part (and no neighbour) was scored.
    pub fn moments(&self) -> Vec<[f32; 3]> {
        let (w, h) = (self.width, self.height);
        let ch = |c: usize| -> Vec<f64> {
            self.sums
                .chunks_exact(NULL_CHANNELS)
                .map(|s| f64::from(s[c]))
                .collect()
        };
        let (sa, sq, sq2, n) = (ch(0), ch(1), ch(2), ch(3));
        let (pa, pq, pq2, pn) = (
            box_sum(&sa, w, h, POOL_RADIUS_PX),
            box_sum(&sq, w, h, POOL_RADIUS_PX),
            box_sum(&sq2, w, h, POOL_RADIUS_PX),
            box_sum(&n, w, h, POOL_RADIUS_PX),
        );
        (0..w * h)
            .into_par_iter()
            .map(|p| {
                if pn[p] <= 0.0 {
                    return [f32::NAN; 3];
                }
                let k = PRIOR_PARTS;
                let denom = n[p] + k;
                let shrink = |s: f64, pool: f64| (s + k * pool / pn[p]) / denom;
                // A pixel that varies more than its neighbourhood keeps its
                // own variance (the shrinkage only lifts low estimates).
                let own = if n[p] > 0.0 { sa[p] / n[p] } else { 0.0 };
                let va = shrink(sa[p], pa[p]).max(own);
                let mq = shrink(sq[p], pq[p]);
                let m2q = shrink(sq2[p], pq2[p]);
                // Parts behind the pixel's estimate (its own and the pool's).
                let parts = (pn[p] / ((2 * POOL_RADIUS_PX + 1).pow(2) as f64)).max(1.0);
                // The sample is scored against the mean of all parts, the
                // leave-one-out statistics against the mean of the others:
                // (1 + 1/n) / (1 + 1/(n − 1)).
                let va = if parts >= 2.0 {
                    va * (parts * parts - 1.0) / (parts * parts)
                } else {
                    va
                };
                let var_q = (m2q - mq * mq).max(0.0);
                [va as f32, mq as f32, var_q.sqrt() as f32]
            })
            .collect()
    }

    /// The coherent score of every pixel of a sample (0 where it has no
    /// statistics or the null has none).
    pub fn scores(&self, stats: &[CoherentStat]) -> Vec<f32> {
        let moments = self.moments();
        stats
            .par_iter()
            .zip(&moments)
            .map(|(st, &[va, _, _])| score(st, va))
            .collect()
    }
}

/// The coherent score of one pixel from its statistics and null moments:
/// |a| / √v̂_a. (μ̂_q and σ̂_q are stored and reported, not scored: on
/// textured parts the residual energy of a good part is heavy-tailed, a
/// part's own brushing groove reaches q = 9 against a pooled mean of 0.4,
/// so a Gaussian scale for it fires on good parts; the smoothed
/// per-situation score covers such changes instead.)
#[inline]
pub fn score(st: &CoherentStat, va: f32) -> f32 {
    if !st.is_scored() || !(va > 0.0) {
        return 0.0;
    }
    super::deviation::clamp_z(st.a.abs() / va.sqrt())
}

/// Add every scorable value of one warped plane (the values
/// `deviation::pixel_z` would score, channel by channel) to `acc`.
/// `warped`, `mean`, `spread` are interleaved with `channels`.
#[allow(clippy::too_many_arguments, reason = "one plane's inputs")]
pub fn push_plane(
    acc: &mut CoherentAccum,
    warped: &[f32],
    valid: &[bool],
    inside: Option<&[bool]>,
    mean: &[f32],
    spread: &[f32],
    channels: usize,
    inv_gain: f32,
    lim: &super::deviation::ScoreLimits,
) {
    let ch = channels.max(1);
    for p in 0..valid.len().min(acc.pixels()) {
        if !valid[p] || inside.is_some_and(|i| !i[p]) {
            continue;
        }
        for k in p * ch..(p + 1) * ch {
            let (s, m, sd) = (warped[k], mean[k], spread[k]);
            // As pixel_z: NaN compares false and is never scored.
            if !s.is_finite() || m.is_nan() || m >= lim.saturated || m < lim.dark {
                continue;
            }
            if sd.is_nan() || sd <= 0.0 {
                continue;
            }
            let d = s * inv_gain - m;
            if s >= lim.saturated && d <= 0.0 {
                continue;
            }
            acc.push(p, d, m, sd);
        }
    }
}

/// Radii (pixels) of the windows of the smoothed per-situation score (3×3
/// and 9×9), one score per radius.
pub const SMOOTH_RADII_PX: [usize; 2] = [1, 4];

/// The signed z of every pixel of one plane (NaN where not scored), as
/// `deviation::pixel_z` scores it.
#[allow(clippy::too_many_arguments, reason = "one plane's inputs")]
pub fn z_plane(
    warped: &[f32],
    valid: &[bool],
    inside: Option<&[bool]>,
    mean: &[f32],
    spread: &[f32],
    channels: usize,
    inv_gain: f32,
    lim: &super::deviation::ScoreLimits,
    out: &mut Vec<f32>,
) {
    let ch = channels.max(1);
    out.clear();
    out.extend((0..valid.len()).map(|p| {
        if !valid[p] || inside.is_some_and(|i| !i[p]) {
            return f32::NAN;
        }
        let r = p * ch..(p + 1) * ch;
        super::deviation::pixel_z(
            &warped[r.clone()],
            &mean[r.clone()],
            &spread[r],
            inv_gain,
            lim,
        )
        .unwrap_or(f32::NAN)
    }));
}

/// Subtract from a z plane (NaN = not scored) its robust affine trend
/// c₀ + c_x·x + c_y·y: a smooth gain field (near-field light falling off
/// across the part, a part placed elsewhere under it) moves every pixel's
/// z a little the same way and would add up in a smoothed window; a local
/// defect does not fit a plane and stays. Least squares reweighted with
/// Tukey's biweight (c = 4.685 × the MAD), 5 rounds.
pub fn detrend_affine(z: &mut [f32], w: usize, h: usize) {
    let pts: Vec<(f64, f64, f64)> = (0..w * h)
        .filter(|&p| z[p].is_finite())
        .map(|p| {
            (
                (p % w) as f64 / w.max(1) as f64 - 0.5,
                (p / w) as f64 / h.max(1) as f64 - 0.5,
                f64::from(z[p]),
            )
        })
        .collect();
    if pts.len() < 16 {
        return;
    }
    let mut c = [0f64; 3];
    let mut wts = vec![1f64; pts.len()];
    for _ in 0..5 {
        // Normal equations of the weighted fit.
        let mut a = [[0f64; 3]; 3];
        let mut b = [0f64; 3];
        for (&(x, y, v), &wt) in pts.iter().zip(&wts) {
            let r = [1.0, x, y];
            for i in 0..3 {
                for j in 0..3 {
                    a[i][j] += wt * r[i] * r[j];
                }
                b[i] += wt * r[i] * v;
            }
        }
        let Some(sol) = solve3(a, b) else { return };
        c = sol;
        let mut res: Vec<f64> = pts
            .iter()
            .map(|&(x, y, v)| (v - c[0] - c[1] * x - c[2] * y).abs())
            .collect();
        let mut sorted = res.clone();
        let mid = sorted.len() / 2;
        let mad = *sorted.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
        let k = 4.685 * (mad / 0.6745).max(1e-6);
        for (wt, r) in wts.iter_mut().zip(res.iter_mut()) {
            let u = *r / k;
            *wt = if u < 1.0 { (1.0 - u * u).powi(2) } else { 0.0 };
        }
    }
    for p in 0..w * h {
        if z[p].is_finite() {
            let x = (p % w) as f64 / w.max(1) as f64 - 0.5;
            let y = (p / w) as f64 / h.max(1) as f64 - 0.5;
            z[p] -= (c[0] + c[1] * x + c[2] * y) as f32;
        }
    }
}

/// The solution of a 3×3 system (Cramer's rule); `None` when singular.
fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    if !(d.abs() > 1e-12) {
        return None;
    }
    let mut out = [0f64; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        *o = det(m) / d;
    }
    Some(out)
}

/// What each z is clipped to before it enters a smoothing window.
pub const SMOOTH_CLIP_Z: f32 = 3.0;

/// The window sum of the scored z (clipped to ±[`SMOOTH_CLIP_Z`]) of a
/// plane over √(scored count):
/// unit variance where the z are independent unit normals. NaN where
/// fewer than half the window's pixels were scored or the pixel itself
/// was not.
pub fn smoothed_z(z: &[f32], w: usize, h: usize, r: usize, out: &mut Vec<f32>) {
    // Each z clipped to ±SMOOTH_CLIP_Z: the window gathers faint evidence
    // from many pixels; a strong defect (a scratch at z 45) must not spread
    // into its neighbourhood (it has its plain score).
    let vals: Vec<f64> = z
        .iter()
        .map(|&v| {
            if v.is_finite() {
                f64::from(v.clamp(-SMOOTH_CLIP_Z, SMOOTH_CLIP_Z))
            } else {
                0.0
            }
        })
        .collect();
    let cnt: Vec<f64> = z
        .iter()
        .map(|&v| if v.is_finite() { 1.0 } else { 0.0 })
        .collect();
    let sum = box_sum(&vals, w, h, r);
    let n = box_sum(&cnt, w, h, r);
    let min = ((2 * r + 1) * (2 * r + 1)) as f64 / 2.0;
    let big = std::env::var("ABTF_SURROUND")
        .ok()
        .and_then(|v| v.parse::<usize>().ok());
    let (bsum, bn) = match big {
        Some(k) => (
            box_sum(&vals, w, h, k * r + k),
            box_sum(&cnt, w, h, k * r + k),
        ),
        None => (Vec::new(), Vec::new()),
    };
    out.clear();
    out.extend((0..w * h).map(|p| {
        if z[p].is_finite() && n[p] >= min {
            if big.is_some() && bn[p] > n[p] {
                // Local excess over the surround (a difference of boxes).
                let inner = sum[p] / n[p];
                let outer = (bsum[p] - sum[p]) / (bn[p] - n[p]);
                ((inner - outer) * n[p].sqrt()) as f32
            } else {
                (sum[p] / n[p].sqrt()) as f32
            }
        } else {
            f32::NAN
        }
    }));
}

/// Sum of `v` over the (2r+1)² window around every pixel (clipped at the
/// borders).
fn box_sum(v: &[f64], w: usize, h: usize, r: usize) -> Vec<f64> {
    // Integral image with a zero row and column.
    let mut sat = vec![0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += v[y * w + x];
            sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + row;
        }
    }
    let mut out = vec![0f64; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            out[y * w + x] =
                sat[y1 * (w + 1) + x1] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0]
                    + sat[y0 * (w + 1) + x0];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// A pixel whose response is `scale` × the mean plus unit-σ noise.
    fn part_stats(
        rng: &mut Xoshiro256PlusPlus,
        pixels: usize,
        mean: &[f32],
        albedo_sd: f64,
        stain: Option<(usize, f64)>,
    ) -> Vec<CoherentStat> {
        let noise = Normal::new(0.0, 1.0).unwrap();
        let alb = Normal::new(0.0, albedo_sd).unwrap();
        let mut acc = CoherentAccum::new(pixels);
        for p in 0..pixels {
            let mut a = alb.sample(rng);
            if let Some((q, s)) = stain
                && q == p
            {
                a += s;
            }
            for &m in mean {
                let d = a as f32 * m + noise.sample(rng) as f32;
                acc.push(p, d, m, 1.0);
            }
        }
        acc.stats()
    }

    #[test]
    fn the_albedo_fit_recovers_a_scaled_response() {
        let mut acc = CoherentAccum::new(1);
        let mean = [10.0f32, 20.0, 5.0, 40.0, 8.0];
        for &m in &mean {
            acc.push(0, 0.03 * m, m, 0.5);
        }
        let st = acc.stats()[0];
        assert!((st.a - 0.03).abs() < 1e-6, "{st:?}");
        assert!(st.q.abs() < 1e-6, "a pure scale leaves no residual: {st:?}");
        // Too few situations: no statistics.
        let mut few = CoherentAccum::new(1);
        few.push(0, 1.0, 1.0, 1.0);
        assert!(!few.stats()[0].is_scored());
    }

    #[test]
    fn good_parts_score_low_and_a_faint_albedo_change_stands_out() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let (w, h) = (24, 24);
        let pixels = w * h;
        // 40 situations, responses 2-30 σ: a 3 % albedo change is 0.06-0.9 σ
        // per situation, under any per-situation threshold.
        let mean: Vec<f32> = (0..40).map(|i| 2.0 + (i % 8) as f32 * 4.0).collect();
        let sd = 0.01;
        let mut null = CoherentNull::empty(w, h);
        for _ in 0..4 {
            null.add(&part_stats(&mut rng, pixels, &mean, sd, None));
        }
        assert_eq!(null.parts(), 4);
        let good = part_stats(&mut rng, pixels, &mean, sd, None);
        let s = null.scores(&good);
        let max_good = s.iter().copied().fold(0.0, f32::max);
        assert!(max_good < 5.5, "good part max {max_good}");
        // Stained pixels, one at a time: 8 σ of the albedo spread. A
        // pixel whose own 4-part estimate came out high scores lower (the
        // shrinkage never lowers a pixel's own variance), so judge the
        // median over several.
        let mut hits: Vec<f32> = [100, 180, 300, 420, 500]
            .iter()
            .map(|&p| {
                let bad = part_stats(&mut rng, pixels, &mean, sd, Some((p, 0.08)));
                null.scores(&bad)[p]
            })
            .collect();
        hits.sort_by(f32::total_cmp);
        assert!(hits[2] > 5.5, "stained pixels {hits:?}");
        // Its largest per-situation |z| is small.
        let zmax = mean.iter().map(|&m| 0.08 * m + 3.0).fold(0.0f32, f32::max);
        assert!(zmax < 6.0);
    }

    #[test]
    fn a_pattern_the_albedo_does_not_explain_stays_in_q() {
        let mean: Vec<f32> = (0..30).map(|i| 5.0 + i as f32).collect();
        // ±2 σ alternating over the situations: mean zero, no albedo.
        let mut acc = CoherentAccum::new(1);
        for (i, &m) in mean.iter().enumerate() {
            acc.push(0, if i % 2 == 0 { 2.0 } else { -2.0 }, m, 1.0);
        }
        let st = acc.stats()[0];
        assert!(st.a.abs() < 0.01, "{st:?}");
        assert!((st.q - 4.0).abs() < 0.3, "{st:?}");
    }

    #[test]
    fn smoothing_keeps_unit_variance_and_lifts_a_faint_patch() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let (w, h) = (64, 64);
        let mut z: Vec<f32> = (0..w * h).map(|_| noise.sample(&mut rng) as f32).collect();
        let mut out = Vec::new();
        smoothed_z(&z, w, h, 2, &mut out);
        let inner: Vec<f32> = (0..w * h)
            .filter(|&p| (4..60).contains(&(p % w)) && (4..60).contains(&(p / w)))
            .map(|p| out[p])
            .collect();
        let var = inner.iter().map(|v| v * v).sum::<f32>() / inner.len() as f32;
        // About 125 independent windows: ±0.13 of sampling error.
        assert!((var - 1.0).abs() < 0.3, "variance {var}");
        // A 9×9 patch 1.5 σ up: 7.5 σ in its 5×5 windows.
        for y in 20..29 {
            for x in 20..29 {
                z[y * w + x] += 1.5;
            }
        }
        z[0] = f32::NAN;
        smoothed_z(&z, w, h, 2, &mut out);
        assert!(out[24 * w + 24] > 5.5, "{}", out[24 * w + 24]);
        assert!(out[0].is_nan(), "an unscored pixel has no smoothed score");
        // Edges: fewer pixels, still about unit variance, never NaN inside.
        assert!(out[3 * w + 3].is_finite());
    }

    #[test]
    fn leave_one_out_removes_exactly_one_part() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let mean: Vec<f32> = (0..10).map(|i| 1.0 + i as f32).collect();
        let a = part_stats(&mut rng, 9, &mean, 0.02, None);
        let b = part_stats(&mut rng, 9, &mean, 0.02, None);
        let mut only_a = CoherentNull::empty(3, 3);
        only_a.add(&a);
        let mut both = only_a.clone();
        both.add(&b);
        let back = both.without(&b);
        for (x, y) in back.sums.iter().zip(&only_a.sums) {
            assert!((x - y).abs() <= 1e-6 * y.abs().max(1e-3), "{x} vs {y}");
        }
        assert_eq!(CoherentNull::empty(3, 3).moments()[0][0].is_nan(), true);
    }

    #[test]
    fn stored_sums_are_checked() {
        assert!(CoherentNull::from_sums(2, 2, vec![0.0; 15]).is_err());
        let mut s = vec![0.0; 16];
        s[0] = f32::NAN;
        s[3] = 1.0;
        assert!(matches!(
            CoherentNull::from_sums(2, 2, s),
            Err(NullError::Value { u: 0, v: 0, .. })
        ));
        let mut s = vec![0.0; 16];
        s[4] = 1.0; // sums without parts
        assert!(CoherentNull::from_sums(2, 2, s).is_err());
        let mut s = vec![0.0; 16];
        s[7] = 1.5;
        assert!(CoherentNull::from_sums(2, 2, s).is_err());
        let mut s = vec![0.0; 16];
        s[0] = 1e-4;
        s[3] = 2.0;
        assert!(CoherentNull::from_sums(2, 2, s).is_ok());
    }
}
