//! The scoring pass of one channel, fused and vectorized.
//!
//! Why: at `default.toml` a comparison scores 480 situations × 65 536
//! pixels, 31 M (pixel, situation) pairs, and the plane-at-a-time pass
//! (blend the azimuth compensation into a buffer, compute validity, the
//! envelope into the buffer, then a branchy per-pixel loop that classifies,
//! divides and updates the rank-2 aggregate) cost about 9 ns per pair,
//! eight times what streaming the bytes costs. Here one loop per plane does
//! all of it — blend, envelope, validity, the reasons a value is not scored,
//! z, the per-situation statistics and the per-pixel aggregate — without a
//! branch, over structure-of-arrays accumulators, so that the compiler
//! turns it into vector code (AVX2 where the CPU has it, chosen at run
//! time). The golden mean and spread are read in place from the stored
//! bytes when they are aligned f32 (no copy).
//!
//! The values are those of [`super::deviation::score_plane`] with the
//! accumulator of `score_rank` 2 bit for bit (same arithmetic in the same
//! order per pixel; tested), except the per-situation sum of |z|, which is
//! summed in eight f64 lanes instead of one: its last bits (the mean |z| of
//! `situations.csv`, relative 1e-15) depend on the order.

use super::compare::{CompareError, MAX_GAIN_FACTOR};
use super::deviation::{
    MAX_ABS_Z, PixelAccum, PlaneLimits, ScoreLimits, ScorePass, SituationScore, clamp_z,
};
use super::normalize::{
    GainEstimate, GainRows, MAX_GAIN_SAMPLES, MIN_GAIN_SAMPLES, MIN_RATIO_SIGNAL_FACTOR,
    estimate_gain_by, gain_rows, median, push_ratios,
};
use super::planes::{AzimuthBlend, PlaneCache, PlaneView};
use super::warp::WarpMap;
use crate::abtf::{AbtfError, AbtfReader, SampleType};
use crate::golden::GoldenModel;
use rayon::prelude::*;
use std::ops::Range;

/// The per-pixel aggregate of `score_rank` 2, one array per field.
#[derive(Debug, Clone)]
pub struct Rank2Accum {
    /// Largest and second largest |z|.
    pub top0: Vec<f32>,
    pub top1: Vec<f32>,
    /// Signed z of the largest |z| and its situation (`u32::MAX`: none).
    pub signed_max: Vec<f32>,
    pub arg_max: Vec<u32>,
    pub sum_abs: Vec<f32>,
    pub scored: Vec<u32>,
    pub over_low: Vec<u32>,
}

impl Rank2Accum {
    pub fn new(pixels: usize) -> Self {
        Self {
            top0: vec![0.0; pixels],
            top1: vec![0.0; pixels],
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

    /// The same aggregate as a [`PixelAccum`] of rank 2.
    pub fn into_pixel_accum(self) -> PixelAccum {
        PixelAccum::from_rank2(self)
    }

    /// The pixels `r` of the aggregate, for [`score_mono`] over a segment.
    fn view(&mut self, r: Range<usize>) -> Rank2View<'_> {
        Rank2View {
            top0: &mut self.top0[r.clone()],
            top1: &mut self.top1[r.clone()],
            signed_max: &mut self.signed_max[r.clone()],
            arg_max: &mut self.arg_max[r.clone()],
            sum_abs: &mut self.sum_abs[r.clone()],
            scored: &mut self.scored[r.clone()],
            over_low: &mut self.over_low[r],
        }
    }
}

/// A run of pixels of a [`Rank2Accum`] (the kernel's view of it).
struct Rank2View<'a> {
    top0: &'a mut [f32],
    top1: &'a mut [f32],
    signed_max: &'a mut [f32],
    arg_max: &'a mut [u32],
    sum_abs: &'a mut [f32],
    scored: &'a mut [u32],
    over_low: &'a mut [u32],
}

impl Rank2View<'_> {
    fn len(&self) -> usize {
        self.scored.len()
    }
}

/// One situation's inputs, all in the golden frame, one value per pixel.
pub struct MonoPlane<'a> {
    /// The first plane of the situation's recipe, warped.
    pub a: &'a [f32],
    /// The second plane and the weights (w_a, w_b) when the recipe blends
    /// two (the value is `0 + w_a·a + w_b·b`, [`super::planes::Recipe::value`]).
    pub b: Option<(&'a [f32], f32, f32)>,
    /// The situation's own plane, warped, for the envelope of a compensated
    /// situation ([`super::planes::envelope_value`]); `None`: the recipe's value is judged.
    pub plain: Option<&'a [f32]>,
    /// Golden pixels whose source lies inside the sample.
    pub inside: &'a [bool],
    /// Golden mean and spread as stored (f32; NaN and ±∞ are mapped as the
    /// ABTF reader maps them: NaN → 0, ±∞ → ±`f32::MAX`).
    pub mean: &'a [f32],
    pub spread: &'a [f32],
}

impl MonoPlane<'_> {
    /// The recipe's value at pixel `p` (before the envelope).
    #[inline(always)]
    pub fn value(&self, p: usize) -> f32 {
        match self.b {
            None => self.a[p],
            Some((b, wa, wb)) => 0.0 + wa * self.a[p] + wb * b[p],
        }
    }
}

/// What the ABTF reader makes of a stored f32: NaN → 0, ±∞ → ±`f32::MAX`.
#[inline(always)]
pub fn stored_f32(v: f32) -> f32 {
    if v.is_nan() {
        0.0
    } else {
        v.clamp(-f32::MAX, f32::MAX)
    }
}

/// Pixels per block: the sums of |z| of a block are kept on the stack and
/// added in eight f64 lanes.
const BLOCK: usize = 256;

/// Score one situation of a one-channel part into `acc` and `stats`, with
/// `gain` the situation's gain (the value compared is `s / gain`). The
/// results of `score_plane` with a rank-2 [`PixelAccum`].
#[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
pub fn score_mono(
    plane: &MonoPlane<'_>,
    situation: u32,
    gain: f64,
    lim: &ScoreLimits,
    low: f32,
    acc: &mut Rank2Accum,
    stats: &mut SituationScore,
) {
    let n = acc.pixels();
    score_mono_view(plane, situation, gain, lim, low, &mut acc.view(0..n), stats);
}

/// [`score_mono`] into a run of pixels of an aggregate.
#[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
fn score_mono_view(
    plane: &MonoPlane<'_>,
    situation: u32,
    gain: f64,
    lim: &ScoreLimits,
    low: f32,
    acc: &mut Rank2View<'_>,
    stats: &mut SituationScore,
) {
    let n = acc.len();
    assert!(
        plane.a.len() >= n
            && plane.inside.len() >= n
            && plane.mean.len() >= n
            && plane.spread.len() >= n
            && plane.b.is_none_or(|(b, _, _)| b.len() >= n)
            && plane.plain.is_none_or(|p| p.len() >= n),
        "score_mono: plane sizes"
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked above).
        unsafe { score_mono_avx2(plane, situation, gain, lim, low, acc, stats) };
        return;
    }
    dispatch(plane, situation, gain, lim, low, acc, stats);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
unsafe fn score_mono_avx2(
    plane: &MonoPlane<'_>,
    situation: u32,
    gain: f64,
    lim: &ScoreLimits,
    low: f32,
    acc: &mut Rank2View<'_>,
    stats: &mut SituationScore,
) {
    // SAFETY: AVX2 is enabled here; the sizes were checked by score_mono.
    unsafe {
        match (plane.b.is_some(), plane.plain.is_some()) {
            (false, false) => {
                avx2::body::<false, false>(plane, situation, gain, lim, low, acc, stats)
            }
            (false, true) => {
                avx2::body::<false, true>(plane, situation, gain, lim, low, acc, stats)
            }
            (true, false) => {
                avx2::body::<true, false>(plane, situation, gain, lim, low, acc, stats)
            }
            (true, true) => avx2::body::<true, true>(plane, situation, gain, lim, low, acc, stats),
        }
    }
}

/// [`body`] in AVX2 intrinsics, eight pixels at a time: the same
/// comparisons, selections and arithmetic lane by lane (the f64 sums in the
/// same eight lanes), so the results equal the portable body's bit for bit
/// (tested). The pixels after the last multiple of eight go through the
/// portable body.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
    pub(super) unsafe fn body<const TWO: bool, const ENVELOPE: bool>(
        plane: &MonoPlane<'_>,
        situation: u32,
        gain: f64,
        lim: &ScoreLimits,
        low: f32,
        acc: &mut Rank2View<'_>,
        stats: &mut SituationScore,
    ) {
        let n = acc.len();
        let n8 = n / 8 * 8;
        let inv_gain = _mm256_set1_ps((1.0 / gain) as f32);
        let gain_v = _mm256_set1_ps(gain as f32);
        let sat = _mm256_set1_ps(lim.saturated);
        let dark = _mm256_set1_ps(lim.dark);
        let low_v = _mm256_set1_ps(low);
        let zero = _mm256_setzero_ps();
        let fmax = _mm256_set1_ps(f32::MAX);
        let fmin = _mm256_set1_ps(-f32::MAX);
        let zmax = _mm256_set1_ps(MAX_ABS_Z);
        let zmin = _mm256_set1_ps(-MAX_ABS_Z);
        let inf = _mm256_set1_ps(f32::INFINITY);
        let nan = _mm256_set1_ps(f32::NAN);
        let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
        let three = _mm256_set1_epi32(3);
        let none = _mm256_set1_epi32(-1);
        let sit = _mm256_set1_epi32(situation as i32);
        let (wa, wb, bsrc) = match plane.b {
            Some((b, wa, wb)) => (_mm256_set1_ps(wa), _mm256_set1_ps(wb), b),
            None => (_mm256_set1_ps(1.0), zero, plane.a),
        };
        let plain = plane.plain.unwrap_or(plane.a);
        let (pa, pb, pp) = (plane.a.as_ptr(), bsrc.as_ptr(), plain.as_ptr());
        let (pm, psd) = (plane.mean.as_ptr(), plane.spread.as_ptr());
        let pin = plane.inside.as_ptr().cast::<u8>();
        let (t0p, t1p) = (acc.top0.as_mut_ptr(), acc.top1.as_mut_ptr());
        let (smp, argp) = (acc.signed_max.as_mut_ptr(), acc.arg_max.as_mut_ptr());
        let (sap, scp, olp) = (
            acc.sum_abs.as_mut_ptr(),
            acc.scored.as_mut_ptr(),
            acc.over_low.as_mut_ptr(),
        );
        let mut c_out = _mm256_setzero_si256();
        let mut c_nf = _mm256_setzero_si256();
        let mut c_sat = _mm256_setzero_si256();
        let mut c_dark = _mm256_setzero_si256();
        let mut c_sc = _mm256_setzero_si256();
        let mut maxb = _mm256_set1_epi32(stats.max_score.max(0.0).to_bits() as i32);
        let mut sum_lo = _mm256_setzero_pd();
        let mut sum_hi = _mm256_setzero_pd();
        // The stored golden value as the reader makes it: NaN → 0,
        // ±∞ → ±MAX.
        // Macros, not closures: a closure is a function of its own, not
        // compiled with AVX2, and not inlined.
        macro_rules! fix {
            ($x:expr) => {{
                let x = $x;
                let x = _mm256_blendv_ps(x, zero, _mm256_cmp_ps::<_CMP_UNORD_Q>(x, x));
                _mm256_min_ps(_mm256_max_ps(x, fmin), fmax)
            }};
        }
        macro_rules! finite {
            ($x:expr) => {
                _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps($x, abs_mask), inf)
            };
        }
        let mut q = 0;
        while q < n8 {
            // SAFETY: q + 8 <= n and every slice holds at least n values
            // (checked by score_mono); bool is one byte, 0 or 1.
            unsafe {
                let ins8 = _mm_loadl_epi64(pin.add(q).cast());
                let ins = _mm256_castsi256_ps(_mm256_cmpgt_epi32(
                    _mm256_cvtepu8_epi32(ins8),
                    _mm256_setzero_si256(),
                ));
                let a = _mm256_loadu_ps(pa.add(q));
                let v = if TWO {
                    let b = _mm256_loadu_ps(pb.add(q));
                    _mm256_add_ps(
                        _mm256_add_ps(zero, _mm256_mul_ps(wa, a)),
                        _mm256_mul_ps(wb, b),
                    )
                } else {
                    a
                };
                let m = fix!(_mm256_loadu_ps(pm.add(q)));
                let sd = fix!(_mm256_loadu_ps(psd.add(q)));
                let (s, valid) = if ENVELOPE {
                    let p = _mm256_loadu_ps(pp.add(q));
                    let t = _mm256_mul_ps(m, gain_v);
                    let le = _mm256_cmp_ps::<_CMP_LE_OQ>(p, v);
                    let lo = _mm256_blendv_ps(v, p, le);
                    let hi = _mm256_blendv_ps(p, v, le);
                    let e = _mm256_min_ps(_mm256_max_ps(t, lo), hi);
                    let any_nan = _mm256_add_ps(_mm256_add_ps(p, v), t);
                    let e =
                        _mm256_blendv_ps(e, nan, _mm256_cmp_ps::<_CMP_UNORD_Q>(any_nan, any_nan));
                    (e, _mm256_and_ps(finite!(v), finite!(p)))
                } else {
                    (v, finite!(v))
                };
                let sat_m = _mm256_or_ps(
                    _mm256_cmp_ps::<_CMP_UNORD_Q>(m, m),
                    _mm256_cmp_ps::<_CMP_GE_OQ>(m, sat),
                );
                let dark_m = _mm256_or_ps(
                    _mm256_or_ps(
                        _mm256_cmp_ps::<_CMP_LT_OQ>(m, dark),
                        _mm256_cmp_ps::<_CMP_UNORD_Q>(sd, sd),
                    ),
                    _mm256_cmp_ps::<_CMP_LE_OQ>(sd, zero),
                );
                // clamp_z: NaN passes (max/min return their second
                // operand when either is NaN).
                let z = _mm256_min_ps(
                    zmax,
                    _mm256_max_ps(
                        zmin,
                        _mm256_div_ps(_mm256_sub_ps(_mm256_mul_ps(s, inv_gain), m), sd),
                    ),
                );
                let sat_s = _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_GE_OQ>(s, sat),
                    _mm256_cmp_ps::<_CMP_LE_OQ>(z, zero),
                );
                let ok1 = _mm256_and_ps(ins, valid);
                let ok2 = _mm256_andnot_ps(sat_m, ok1);
                let ok3 = _mm256_andnot_ps(dark_m, ok2);
                let scored = _mm256_andnot_ps(sat_s, ok3);

                c_out = _mm256_sub_epi32(
                    c_out,
                    _mm256_castps_si256(_mm256_andnot_ps(ins, _mm256_castsi256_ps(none))),
                );
                c_nf = _mm256_sub_epi32(c_nf, _mm256_castps_si256(_mm256_andnot_ps(valid, ins)));
                c_sat = _mm256_sub_epi32(
                    _mm256_sub_epi32(c_sat, _mm256_castps_si256(_mm256_and_ps(ok1, sat_m))),
                    _mm256_castps_si256(_mm256_and_ps(ok3, sat_s)),
                );
                c_dark = _mm256_sub_epi32(c_dark, _mm256_castps_si256(_mm256_and_ps(ok2, dark_m)));
                c_sc = _mm256_sub_epi32(c_sc, _mm256_castps_si256(scored));
                let az = _mm256_and_ps(z, abs_mask);
                let am = _mm256_and_ps(az, scored);
                maxb = _mm256_max_epu32(maxb, _mm256_castps_si256(am));
                sum_lo = _mm256_add_pd(sum_lo, _mm256_cvtps_pd(_mm256_castps256_ps128(am)));
                sum_hi = _mm256_add_pd(sum_hi, _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(am)));
                _mm256_storeu_ps(sap.add(q), _mm256_add_ps(_mm256_loadu_ps(sap.add(q)), am));
                let k = _mm256_sub_epi32(
                    _mm256_loadu_si256(scp.add(q).cast()),
                    _mm256_castps_si256(scored),
                );
                _mm256_storeu_si256(scp.add(q).cast(), k);
                let over = _mm256_and_ps(scored, _mm256_cmp_ps::<_CMP_GT_OQ>(az, low_v));
                let ol = _mm256_sub_epi32(
                    _mm256_loadu_si256(olp.add(q).cast()),
                    _mm256_castps_si256(over),
                );
                _mm256_storeu_si256(olp.add(q).cast(), ol);
                let t0 = _mm256_loadu_ps(t0p.add(q));
                let t1 = _mm256_loadu_ps(t1p.add(q));
                let new0 = _mm256_and_ps(scored, _mm256_cmp_ps::<_CMP_LT_OQ>(t0, az));
                let k_le2 = _mm256_castsi256_ps(_mm256_cmpgt_epi32(three, k));
                let enter = _mm256_andnot_ps(
                    new0,
                    _mm256_and_ps(
                        scored,
                        _mm256_or_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(az, t1), k_le2),
                    ),
                );
                _mm256_storeu_ps(t0p.add(q), _mm256_blendv_ps(t0, az, new0));
                _mm256_storeu_ps(
                    t1p.add(q),
                    _mm256_blendv_ps(_mm256_blendv_ps(t1, az, enter), t0, new0),
                );
                let arg = _mm256_loadu_si256(argp.add(q).cast());
                let unset = _mm256_castsi256_ps(_mm256_cmpeq_epi32(arg, none));
                let set = _mm256_or_ps(new0, _mm256_and_ps(enter, unset));
                let sm = _mm256_loadu_ps(smp.add(q));
                _mm256_storeu_ps(smp.add(q), _mm256_blendv_ps(sm, z, set));
                _mm256_storeu_si256(
                    argp.add(q).cast(),
                    _mm256_castps_si256(_mm256_blendv_ps(
                        _mm256_castsi256_ps(arg),
                        _mm256_castsi256_ps(sit),
                        set,
                    )),
                );
            }
            q += 8;
        }
        let lanes_u32 = |v: __m256i| {
            let mut a = [0u32; 8];
            // SAFETY: 32 bytes into an array of 32 bytes.
            unsafe { _mm256_storeu_si256(a.as_mut_ptr().cast(), v) };
            a
        };
        let mut lo = [0f64; 4];
        let mut hi = [0f64; 4];
        // SAFETY: 32 bytes each into arrays of 32 bytes.
        unsafe {
            _mm256_storeu_pd(lo.as_mut_ptr(), sum_lo);
            _mm256_storeu_pd(hi.as_mut_ptr(), sum_hi);
        }
        let sum8 = |v: __m256i| -> u32 { lanes_u32(v).iter().sum() };
        let sums = [lo[0], lo[1], lo[2], lo[3], hi[0], hi[1], hi[2], hi[3]];
        let partial = Counts {
            outside: sum8(c_out),
            non_finite: sum8(c_nf),
            saturated: sum8(c_sat),
            dark: sum8(c_dark),
            scored: sum8(c_sc),
            max_bits: lanes_u32(maxb).into_iter().max().unwrap_or(0),
        };
        // The tail, and the lane sums in the portable body's order.
        super::body_range::<TWO, ENVELOPE>(
            plane, situation, gain, lim, low, acc, stats, n8, sums, partial,
        );
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
fn dispatch(
    plane: &MonoPlane<'_>,
    situation: u32,
    gain: f64,
    lim: &ScoreLimits,
    low: f32,
    acc: &mut Rank2View<'_>,
    stats: &mut SituationScore,
) {
    match (plane.b.is_some(), plane.plain.is_some()) {
        (false, false) => body::<false, false>(plane, situation, gain, lim, low, acc, stats),
        (false, true) => body::<false, true>(plane, situation, gain, lim, low, acc, stats),
        (true, false) => body::<true, false>(plane, situation, gain, lim, low, acc, stats),
        (true, true) => body::<true, true>(plane, situation, gain, lim, low, acc, stats),
    }
}

/// Per-situation counts of one block.
#[derive(Default)]
struct Counts {
    outside: u32,
    non_finite: u32,
    saturated: u32,
    dark: u32,
    scored: u32,
    /// Bits of the largest |z| (non-negative floats order like their bits).
    max_bits: u32,
}

#[inline(always)]
#[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
fn body<const TWO: bool, const ENVELOPE: bool>(
    plane: &MonoPlane<'_>,
    situation: u32,
    gain: f64,
    lim: &ScoreLimits,
    low: f32,
    acc: &mut Rank2View<'_>,
    stats: &mut SituationScore,
) {
    let init = Counts {
        max_bits: stats.max_score.max(0.0).to_bits(),
        ..Counts::default()
    };
    body_range::<TWO, ENVELOPE>(
        plane, situation, gain, lim, low, acc, stats, 0, [0.0; 8], init,
    );
}

/// [`body`] over the pixels from `from` on (a multiple of eight), after
/// the counts `total` and the lane sums `sums` of the pixels before it.
#[inline(always)]
#[allow(clippy::too_many_arguments, reason = "one plane's inputs and outputs")]
fn body_range<const TWO: bool, const ENVELOPE: bool>(
    plane: &MonoPlane<'_>,
    situation: u32,
    gain: f64,
    lim: &ScoreLimits,
    low: f32,
    acc: &mut Rank2View<'_>,
    stats: &mut SituationScore,
    from: usize,
    mut sums: [f64; 8],
    mut total: Counts,
) {
    let n = acc.len();
    let inv_gain = (1.0 / gain) as f32;
    let gain = gain as f32;
    let (sat, dark) = (lim.saturated, lim.dark);
    let (wa, wb, bsrc) = match plane.b {
        Some((b, wa, wb)) => (wa, wb, b),
        None => (1.0, 0.0, plane.a),
    };
    let plain = plane.plain.unwrap_or(plane.a);
    total.max_bits = total.max_bits.max(stats.max_score.max(0.0).to_bits());
    let mut abs_z = [0f32; BLOCK];
    let mut start = from;
    while start < n {
        let len = BLOCK.min(n - start);
        let r = start..start + len;
        let (a, b, pl) = (&plane.a[r.clone()], &bsrc[r.clone()], &plain[r.clone()]);
        let (inside, mean, spread) = (
            &plane.inside[r.clone()],
            &plane.mean[r.clone()],
            &plane.spread[r.clone()],
        );
        let top0 = &mut acc.top0[r.clone()];
        let top1 = &mut acc.top1[r.clone()];
        let smax = &mut acc.signed_max[r.clone()];
        let arg = &mut acc.arg_max[r.clone()];
        let sum_abs = &mut acc.sum_abs[r.clone()];
        let scored_n = &mut acc.scored[r.clone()];
        let over = &mut acc.over_low[r];
        let out = &mut abs_z[..len];
        let mut c = Counts::default();
        for q in 0..len {
            let ins = inside[q];
            let v = if TWO {
                0.0 + wa * a[q] + wb * b[q]
            } else {
                a[q]
            };
            let m = stored_f32(mean[q]);
            let sd = stored_f32(spread[q]);
            let (s, valid) = if ENVELOPE {
                let p = pl[q];
                (
                    envelope_branchless(p, v, m * gain),
                    v.is_finite() & p.is_finite(),
                )
            } else {
                (v, v.is_finite())
            };
            let sat_m = m.is_nan() | (m >= sat);
            let dark_m = (m < dark) | sd.is_nan() | (sd <= 0.0);
            let z = clamp_z((s * inv_gain - m) / sd);
            let sat_s = (s >= sat) & (z <= 0.0);
            let ok1 = ins & valid;
            let ok2 = ok1 & !sat_m;
            let ok3 = ok2 & !dark_m;
            let scored = ok3 & !sat_s;
            c.outside += u32::from(!ins);
            c.non_finite += u32::from(ins & !valid);
            c.saturated += u32::from(ok1 & sat_m) + u32::from(ok3 & sat_s);
            c.dark += u32::from(ok2 & dark_m);
            c.scored += u32::from(scored);
            let az = z.abs();
            // Selections as bit masks and every store unconditional, so
            // that the loop is straight-line vector code (a conditional
            // store becomes a slow masked store).
            let ms = mask(scored);
            let am = f32::from_bits(az.to_bits() & ms);
            out[q] = am;
            c.max_bits = c.max_bits.max(am.to_bits());
            // PixelAccum::push for rank 2, masked by `scored` (adding +0
            // to a non-negative sum changes nothing).
            sum_abs[q] += am;
            let k = scored_n[q] + u32::from(scored);
            scored_n[q] = k;
            over[q] += u32::from(scored & (az > low));
            let (t0, t1) = (top0[q], top1[q]);
            let new0 = scored & (t0 < az);
            let enter = scored & !new0 & ((az > t1) | (k <= 2));
            top0[q] = pick(new0, az, t0);
            top1[q] = pick(new0, t0, pick(enter, az, t1));
            let set = new0 | (enter & (arg[q] == u32::MAX));
            smax[q] = pick(set, z, smax[q]);
            let ma = mask(set);
            arg[q] = (situation & ma) | (arg[q] & !ma);
        }
        // Eight lanes: the same sum in any block split.
        for chunk in out.chunks(8) {
            for (s, &x) in sums.iter_mut().zip(chunk) {
                *s += f64::from(x);
            }
        }
        total.outside += c.outside;
        total.non_finite += c.non_finite;
        total.saturated += c.saturated;
        total.dark += c.dark;
        total.scored += c.scored;
        total.max_bits = total.max_bits.max(c.max_bits);
        start += len;
    }
    stats.outside_px += u64::from(total.outside);
    stats.non_finite_px += u64::from(total.non_finite);
    stats.saturated_px += u64::from(total.saturated);
    stats.dark_px += u64::from(total.dark);
    stats.scored_px += u64::from(total.scored);
    stats.sum_score += sums.iter().sum::<f64>();
    stats.max_score = f32::from_bits(total.max_bits);
}

/// Golden pixels per band of the second phase of [`first_pass_mono`]:
/// the band's aggregate (28 bytes per pixel), its warped planes and its
/// share of the golden planes stay in a core's L2 cache while all the
/// situations go over it.
pub const BAND_PX: usize = 16384;
/// Situations per work item of the gain phase: at least this many, and
/// about this many items per thread.
const GAIN_CHUNK_MIN: usize = 8;
const GAIN_CHUNKS_PER_THREAD: usize = 6;

/// What the one-channel first pass reads.
pub struct MonoPass<'a> {
    pub reader: &'a AbtfReader,
    pub golden: &'a GoldenModel,
    pub wmap: &'a WarpMap,
    pub blend: &'a AzimuthBlend,
    /// Judge compensated situations by the envelope.
    pub envelope: bool,
    pub lim: &'a PlaneLimits,
    pub low: f32,
    /// Non-finite stored values per sample plane.
    pub bad_per_plane: &'a [u64],
}

/// Plane `index` of a golden f32 file: the stored bytes in place when they
/// are aligned little-endian f32 (NaN and ±∞ as stored: [`score_mono`]
/// maps them as the reader does, [`stored_f32`]), else decoded into `buf`.
pub fn golden_plane<'a>(
    reader: &'a AbtfReader,
    index: usize,
    buf: &'a mut Vec<f32>,
) -> Result<&'a [f32], AbtfError> {
    let bytes = reader.plane_bytes(index)?;
    if cfg!(target_endian = "little")
        && reader.header().sample_type == SampleType::F32
        && let Ok(v) = bytemuck::try_cast_slice::<u8, f32>(bytes)
    {
        return Ok(v);
    }
    buf.resize(reader.samples_per_plane(), 0.0);
    reader.read_plane_f32(index, buf)?;
    Ok(buf)
}

/// The first scoring pass of a one-channel part with `score_rank` 2 over
/// `situations` (in [`AzimuthBlend::order`]), the model storing its spread:
/// the results of the plane-at-a-time pass (see the module docs), in two
/// phases.
///
/// 1. **Gains**, situations in parallel chunks: each sample plane decoded
///    once into a two-plane cache, the recipe's planes warped at the rows
///    of [`gain_rows`] only, blended, and the median of ratios against the
///    golden mean there.
/// 2. **Bands** of [`BAND_PX`] golden pixels in parallel: per band every
///    situation in turn — the sample rows the band's taps read decoded,
///    warped into a cache of the band's planes, and [`score_mono`] over the
///    band with the golden mean and spread read in place. The band's
///    aggregate never leaves the core's cache; a whole-frame aggregate per
///    situation would stream 28 bytes per pixel through memory 480 times.
pub fn first_pass_mono(
    pass: &MonoPass<'_>,
    situations: &[usize],
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<(PixelAccum, Vec<(usize, SituationScore)>), CompareError> {
    let h = pass.golden.header();
    let (w, height) = (h.width as usize, h.height as usize);
    let gains = gains_mono(pass, situations, gain_rows(w, height, 1), cancelled)?;
    // Bands of about BAND_PX pixels, at least two per thread.
    let threads = rayon::current_num_threads().max(1);
    let band_rows = (BAND_PX / w.max(1))
        .min(height.div_ceil(2 * threads))
        .max(1);
    let bands: Vec<Vec<Range<usize>>> = (0..height)
        .step_by(band_rows)
        .map(|y| {
            let rows = y * w..(y + band_rows).min(height) * w;
            vec![rows]
        })
        .collect();
    bands_mono(
        pass,
        situations,
        &gains,
        pass.wmap.inside(),
        false,
        &bands,
        cancelled,
    )
}

/// Phase 2 of [`first_pass_mono`] over `bands` (whole rows, ascending,
/// disjoint), scoring the golden pixels where `mask` holds (a subset of the
/// pixels inside the sample); with `mask_uncounted` the pixels it leaves
/// out are not counted as outside (the fine pass of coarse-to-fine scores
/// only its tiles), else they are. Pixels of no band are not scored.
#[allow(clippy::too_many_arguments, reason = "one pass's inputs")]
fn bands_mono(
    pass: &MonoPass<'_>,
    situations: &[usize],
    gains: &[GainEstimate],
    mask: &[bool],
    mask_uncounted: bool,
    bands: &[Vec<Range<usize>>],
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<(PixelAccum, Vec<(usize, SituationScore)>), CompareError> {
    let h = pass.golden.header();
    let n = h.width as usize * h.height as usize;
    let parts: Vec<(Rank2Accum, Vec<SituationScore>)> = bands
        .par_iter()
        .map(|band| {
            score_band(
                pass,
                situations,
                gains,
                band,
                mask,
                mask_uncounted,
                cancelled,
            )
        })
        .collect::<Result<_, _>>()?;
    // Bands in order: the aggregate is a copy, the statistics sums (the
    // same in any thread count).
    let mut acc = Rank2Accum::new(n);
    let mut stats: Vec<SituationScore> = situations
        .iter()
        .map(|&i| {
            let g = &gains[i];
            SituationScore {
                gain: g.gain,
                gain_samples: g.samples,
                rejected: !accepted(g.gain),
                non_finite_values: pass.bad_per_plane.get(i).copied().unwrap_or(0),
                ..SituationScore::default()
            }
        })
        .collect();
    for (band, (a, st)) in bands.iter().zip(parts) {
        let mut off = 0;
        for r in band {
            let o = off..off + r.len();
            off += r.len();
            let r = r.clone();
            acc.top0[r.clone()].copy_from_slice(&a.top0[o.clone()]);
            acc.top1[r.clone()].copy_from_slice(&a.top1[o.clone()]);
            acc.signed_max[r.clone()].copy_from_slice(&a.signed_max[o.clone()]);
            acc.arg_max[r.clone()].copy_from_slice(&a.arg_max[o.clone()]);
            acc.sum_abs[r.clone()].copy_from_slice(&a.sum_abs[o.clone()]);
            acc.scored[r.clone()].copy_from_slice(&a.scored[o.clone()]);
            acc.over_low[r].copy_from_slice(&a.over_low[o]);
        }
        for (s, b) in stats.iter_mut().zip(st) {
            s.outside_px += b.outside_px;
            s.non_finite_px += b.non_finite_px;
            s.saturated_px += b.saturated_px;
            s.dark_px += b.dark_px;
            s.scored_px += b.scored_px;
            s.sum_score += b.sum_score;
            s.max_score = s.max_score.max(b.max_score);
        }
    }
    Ok((
        acc.into_pixel_accum(),
        situations.iter().copied().zip(stats).collect(),
    ))
}

/// The fine pass of coarse-to-fine for a one-channel part with
/// `score_rank` 2 and a stored spread: `situations` scored at the golden
/// pixels where `mask` holds (the suspicious tiles, inside the sample)
/// only, with each situation's gain from the rows `gain` (fewer than the
/// first pass's: the fine pass's gain sample). Scoring runs the first
/// pass's fused kernel over the runs of tiles (`tile_rows` × `tile_rows`
/// pixels) that hold a masked pixel, one band per tile row, each sample
/// plane warped from its stored bytes once per band (the plane-at-a-time
/// fine pass sampled the warp pixel by pixel and estimated the gain from
/// scattered pixels: on brushed steel that made coarse-to-fine slower than
/// the full pass). The
/// values are the scalar fine pass's (the kernel's, tested bit for bit
/// against `score_plane`); the per-situation statistics count the masked
/// pixels only, as that pass did.
pub fn fine_pass_mono(
    pass: &MonoPass<'_>,
    situations: &[usize],
    gain: GainRows,
    mask: &[bool],
    tile_rows: usize,
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<(PixelAccum, Vec<(usize, SituationScore)>), CompareError> {
    let gains = gains_mono(pass, situations, gain, cancelled)?;
    let h = pass.golden.header();
    let (w, height) = (h.width as usize, h.height as usize);
    let t = tile_rows.max(1);
    // Per tile row, the runs of tiles (t × t) holding a masked pixel, as
    // pixel runs row by row; one band per tile row.
    let tiles_x = w.div_ceil(t);
    let mut bands: Vec<Vec<Range<usize>>> = Vec::new();
    for y0 in (0..height).step_by(t) {
        let y1 = (y0 + t).min(height);
        let hot: Vec<bool> = (0..tiles_x)
            .map(|tx| {
                let x = tx * t..((tx + 1) * t).min(w);
                (y0..y1).any(|y| mask[y * w + x.start..y * w + x.end].iter().any(|&m| m))
            })
            .collect();
        let mut spans = Vec::new();
        let mut tx = 0;
        while tx < tiles_x {
            if !hot[tx] {
                tx += 1;
                continue;
            }
            let start = tx;
            while tx < tiles_x && hot[tx] {
                tx += 1;
            }
            spans.push(start * t..(tx * t).min(w));
        }
        if spans.is_empty() {
            continue;
        }
        let mut band = Vec::with_capacity(spans.len() * (y1 - y0));
        for y in y0..y1 {
            for x in &spans {
                band.push(y * w + x.start..y * w + x.end);
            }
        }
        bands.push(band);
    }
    let (acc, mut stats) = bands_mono(pass, situations, &gains, mask, true, &bands, cancelled)?;
    for (_, st) in &mut stats {
        st.pass = ScorePass::Tiles;
    }
    Ok((acc, stats))
}

fn accepted(gain: f64) -> bool {
    (1.0 / MAX_GAIN_FACTOR..=MAX_GAIN_FACTOR).contains(&gain)
}

/// Whether the sample's planes can be warped straight from their stored
/// bytes: little-endian f16 on a CPU with AVX2 and F16C.
fn f16_direct(reader: &AbtfReader) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        cfg!(target_endian = "little")
            && reader.header().sample_type == SampleType::F16
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("f16c")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = reader;
        false
    }
}

/// Phase 1 of [`first_pass_mono`]: the gain of every situation of
/// `situations`, indexed by plane (situations not listed: unit gain).
fn gains_mono(
    pass: &MonoPass<'_>,
    situations: &[usize],
    rows: GainRows,
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<Vec<GainEstimate>, CompareError> {
    let h = pass.golden.header();
    let (w, height) = (h.width as usize, h.height as usize);
    let spp = w * height;
    let row_list: Vec<Range<usize>> = rows.rows().collect();
    let threads = rayon::current_num_threads().max(1);
    let chunk = situations
        .len()
        .div_ceil(threads * GAIN_CHUNKS_PER_THREAD)
        .max(GAIN_CHUNK_MIN);
    let inside = pass.wmap.inside();
    let plans: Vec<_> = row_list
        .iter()
        .map(|r| pass.wmap.plan_mono(r.clone(), 0..height))
        .collect();
    // Whole rows and every value once: the ratios in one branch-free pass
    // per row; otherwise (a frame wider than the gain's sample) the pixels
    // one by one.
    let sel: Vec<usize> = rows.pixels().collect();
    let fast_gain = rows.col_step == 1 && sel.len() <= MAX_GAIN_SAMPLES;
    let direct = f16_direct(pass.reader);
    let parts: Vec<Vec<(usize, GainEstimate)>> = situations
        .par_chunks(chunk)
        .map(|chunk| {
            let mut out = Vec::with_capacity(chunk.len());
            let mut cache = PlaneCache::new();
            let mut mean_buf = Vec::new();
            let mut scratch = Vec::new();
            // The warped gain rows of the last planes: consecutive
            // situations of a φ ring share one, so each plane's rows are
            // warped about once (the values do not depend on who asks).
            let per = row_list.len() * w;
            let mut rows_cache = PlaneCache::new();
            let mut blended = vec![0f32; per];
            for &i in chunk {
                if cancelled() {
                    return Err(CompareError::Cancelled);
                }
                let recipe = pass.blend.recipe(i);
                let lim = pass.lim.at(i);
                let floor = (lim.dark * MIN_RATIO_SIGNAL_FACTOR).max(f32::MIN_POSITIVE);
                // Warp the gain rows of each plane, then blend (the first
                // pass's order of operations). f16: warped straight from
                // the stored bytes; else decoded into a cache first.
                rows_cache.hold(recipe.planes(), per, |j, dst: &mut [f32]| {
                    if direct {
                        let bytes = pass.reader.plane_bytes(j)?;
                        for (r, plan) in plans.iter().enumerate() {
                            pass.wmap
                                .warp_planned_f16(plan, bytes, &mut dst[r * w..(r + 1) * w]);
                        }
                    } else {
                        cache.hold(&[j], spp, |j, buf: &mut [f32]| {
                            PlaneView::open(pass.reader, j).map(|v| {
                                v.decode_into(buf);
                            })
                        })?;
                        let src = cache.get(j).unwrap_or(&[]);
                        for (r, plan) in plans.iter().enumerate() {
                            pass.wmap
                                .warp_planned(plan, src, &mut dst[r * w..(r + 1) * w]);
                        }
                    }
                    Ok::<_, CompareError>(())
                })?;
                let plane = |j: usize| rows_cache.get(j).unwrap_or(&[]);
                let values: &[f32] = match (recipe.planes(), recipe.weights()) {
                    ([j], _) => plane(*j),
                    ([j, k], [wj, wk]) => {
                        for ((o, &x), &y) in blended.iter_mut().zip(plane(*j)).zip(plane(*k)) {
                            *o = 0.0 + wj * x + wk * y;
                        }
                        &blended
                    }
                    (planes, _) => {
                        // More than two planes (not made by a grid's φ
                        // ring): the recipe's fold of the warped rows.
                        let views: Vec<&[f32]> = planes.iter().map(|&j| plane(j)).collect();
                        recipe.apply(&views, &mut blended);
                        &blended
                    }
                };
                let mean = golden_plane(pass.golden.mean_reader(), i, &mut mean_buf)?;
                let g = if fast_gain {
                    scratch.clear();
                    for (r, range) in row_list.iter().enumerate() {
                        push_ratios(
                            &values[r * w..(r + 1) * w],
                            &mean[range.clone()],
                            &inside[range.clone()],
                            floor,
                            lim.saturated,
                            &mut scratch,
                        );
                    }
                    if scratch.len() < MIN_GAIN_SAMPLES {
                        GainEstimate {
                            gain: 1.0,
                            samples: 0,
                        }
                    } else {
                        GainEstimate {
                            gain: median(&mut scratch),
                            samples: scratch.len(),
                        }
                    }
                } else {
                    // The pixels of estimate_gain_frame, one by one.
                    let at = |p: usize| (p / w / rows.step) * w + p % w;
                    estimate_gain_by(
                        sel.len(),
                        1,
                        lim.dark,
                        lim.saturated,
                        &mut scratch,
                        |k| inside[sel[k]] && values[at(sel[k])].is_finite(),
                        |k| (values[at(sel[k])], stored_f32(mean[sel[k]])),
                    )
                };
                out.push((i, g));
            }
            Ok(out)
        })
        .collect::<Result<_, CompareError>>()?;
    let mut gains = vec![
        GainEstimate {
            gain: 1.0,
            samples: 0
        };
        pass.blend.len()
    ];
    for (i, g) in parts.into_iter().flatten() {
        if let Some(x) = gains.get_mut(i) {
            *x = g;
        }
    }
    Ok(gains)
}

/// Phase 2 of [`first_pass_mono`] for the golden pixels of `band`
/// (ascending disjoint runs of pixels; the first pass's bands are one run
/// of whole rows, the fine pass's the rows of its tiles): its aggregate
/// (the runs one after the other) and, per entry of `situations`, its
/// statistics.
fn score_band(
    pass: &MonoPass<'_>,
    situations: &[usize],
    gains: &[GainEstimate],
    band: &[Range<usize>],
    mask: &[bool],
    mask_uncounted: bool,
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<(Rank2Accum, Vec<SituationScore>), CompareError> {
    let h = pass.golden.header();
    let w = h.width as usize;
    let len: usize = band.iter().map(|r| r.len()).sum();
    let mut acc = Rank2Accum::new(len);
    let mut stats = vec![SituationScore::default(); situations.len()];
    // f16: warped straight from the stored bytes (plans over the whole
    // plane); else the band's source rows decoded first.
    let direct = f16_direct(pass.reader);
    let rows = if direct {
        0..h.height as usize
    } else {
        band.iter()
            .map(|r| pass.wmap.source_rows(r.clone()))
            .filter(|r| !r.is_empty())
            .reduce(|a, b| a.start.min(b.start)..a.end.max(b.end))
            .unwrap_or(0..0)
    };
    let src_start = rows.start * w;
    // Per run: its offset in the aggregate and its warp plan.
    let mut runs = Vec::with_capacity(band.len());
    let mut off = 0;
    for r in band {
        runs.push((off, r.clone(), pass.wmap.plan_mono(r.clone(), rows.clone())));
        off += r.len();
    }
    let mut decoded = vec![0f32; if direct { 0 } else { rows.len() * w }];
    let mut cache = PlaneCache::new();
    let (mut mean_buf, mut spread_buf) = (Vec::new(), Vec::new());
    let Some(spread_reader) = pass.golden.spread_reader() else {
        // The caller checks that the model stores its spread.
        return Ok((acc, stats));
    };
    // Pixels the mask leaves out that are not to count as outside.
    let uncounted = if mask_uncounted {
        band.iter()
            .map(|r| mask[r.clone()].iter().filter(|&&m| !m).count() as u64)
            .sum()
    } else {
        0
    };
    let mut need = Vec::with_capacity(4);
    let mut blended = Vec::new();
    for (&i, st) in situations.iter().zip(stats.iter_mut()) {
        if cancelled() {
            return Err(CompareError::Cancelled);
        }
        let gain = gains.get(i).map_or(1.0, |g| g.gain);
        if !accepted(gain) {
            continue;
        }
        let recipe = pass.blend.recipe(i);
        let two_values = pass.envelope && !recipe.is_single(i);
        need.clear();
        need.extend_from_slice(recipe.planes());
        if two_values && !need.contains(&i) {
            need.push(i);
        }
        cache.hold(&need, len, |j, buf: &mut [f32]| {
            if direct {
                let bytes = pass.reader.plane_bytes(j)?;
                for (off, r, plan) in &runs {
                    pass.wmap
                        .warp_planned_f16(plan, bytes, &mut buf[*off..*off + r.len()]);
                }
            } else {
                PlaneView::open(pass.reader, j)?.decode_range_into(src_start, &mut decoded);
                for (off, r, plan) in &runs {
                    pass.wmap
                        .warp_planned(plan, &decoded, &mut buf[*off..*off + r.len()]);
                }
            }
            Ok::<_, CompareError>(())
        })?;
        let plane = |j: usize| cache.get(j).unwrap_or(&[]);
        let (a, b) = match (recipe.planes(), recipe.weights()) {
            ([j], _) => (plane(*j), None),
            ([j, k], [wj, wk]) => (plane(*j), Some((plane(*k), *wj, *wk))),
            (planes, _) => {
                blended.resize(len, 0.0);
                let views: Vec<&[f32]> = planes.iter().map(|&j| plane(j)).collect();
                recipe.apply(&views, &mut blended);
                (&blended[..], None)
            }
        };
        let mean = golden_plane(pass.golden.mean_reader(), i, &mut mean_buf)?;
        let spread = golden_plane(spread_reader, i, &mut spread_buf)?;
        let plain = two_values.then(|| plane(i));
        for (off, r, _) in &runs {
            let o = *off..*off + r.len();
            let mp = MonoPlane {
                a: &a[o.clone()],
                b: b.map(|(b, wa, wb)| (&b[o.clone()], wa, wb)),
                plain: plain.map(|p| &p[o.clone()]),
                inside: &mask[r.clone()],
                mean: &mean[r.clone()],
                spread: &spread[r.clone()],
            };
            score_mono_view(
                &mp,
                i as u32,
                gain,
                pass.lim.at(i),
                pass.low,
                &mut acc.view(o),
                st,
            );
        }
        st.outside_px -= uncounted;
    }
    Ok((acc, stats))
}

/// All ones when `b`, else 0.
#[inline(always)]
fn mask(b: bool) -> u32 {
    0u32.wrapping_sub(u32::from(b))
}

/// `if b { x } else { y }` through a bit mask (no branch to turn into a
/// conditional store).
#[inline(always)]
fn pick(b: bool, x: f32, y: f32) -> f32 {
    let m = mask(b);
    f32::from_bits((x.to_bits() & m) | (y.to_bits() & !m))
}

/// [`super::planes::envelope_value`] without branches (the same value; NaN when any input
/// is NaN).
#[inline(always)]
fn envelope_branchless(plain: f32, interpolated: f32, target: f32) -> f32 {
    let le = plain <= interpolated;
    let lo = if le { plain } else { interpolated };
    let hi = if le { interpolated } else { plain };
    let v = target.max(lo).min(hi);
    if (plain + interpolated + target).is_nan() {
        f32::NAN
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inspect::deviation::score_plane;
    use crate::inspect::planes::envelope_value;

    const LIM: ScoreLimits = ScoreLimits {
        saturated: 98.0,
        dark: 0.1,
    };

    fn hash(p: usize, k: u32) -> u32 {
        (p as u32)
            .wrapping_mul(2654435761)
            .wrapping_add(k.wrapping_mul(40503))
            .rotate_left(13)
            .wrapping_mul(2246822519)
    }

    #[test]
    fn the_envelope_without_branches_is_the_envelope() {
        let vals = [
            -3.0f32,
            0.0,
            -0.0,
            1.0,
            2.5,
            7.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        for &a in &vals {
            for &b in &vals {
                for &t in &vals {
                    let (x, y) = (envelope_branchless(a, b, t), envelope_value(a, b, t));
                    assert!(
                        x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
                        "({a}, {b}, {t}): {x} vs {y}"
                    );
                }
            }
        }
    }

    /// The fused pass against the plane pass: blend and envelope in a
    /// buffer, validity, `score_plane` into a rank-2 `PixelAccum`.
    #[test]
    fn matches_the_plane_pass_bit_for_bit() {
        // Not a multiple of the block or of eight; unscored pixels of every
        // kind; ties; NaN and ±∞ in the stored golden values.
        let n = 1000 + 3;
        let inside: Vec<bool> = (0..n).map(|p| p % 41 != 0).collect();
        let mut mean: Vec<f32> = (0..n).map(|p| 20.0 + (p % 13) as f32).collect();
        let mut spread: Vec<f32> = (0..n).map(|p| 0.5 + (p % 7) as f32 * 0.25).collect();
        mean[5] = 0.05; // dark
        mean[6] = 99.0; // saturated
        mean[7] = f32::NAN;
        mean[8] = f32::INFINITY;
        spread[9] = 0.0;
        spread[10] = f32::NAN;
        spread[11] = f32::INFINITY;
        spread[12] = -1.0;
        spread[13] = 1e-45; // z beyond MAX_ABS_Z: clamped
        let plane = |k: u32| -> Vec<f32> {
            (0..n)
                .map(|p| {
                    let h = hash(p, k);
                    let v = mean[p].min(90.0) + (h % 23) as f32 * 0.5 - 5.0;
                    match h % 97 {
                        0 => f32::NAN,
                        1 => 98.5, // a clipped sample
                        2 => f32::INFINITY,
                        _ => v,
                    }
                })
                .collect()
        };
        for (two, envelope) in [(false, false), (false, true), (true, false), (true, true)] {
            for portable in [false, true] {
                let mut fused = Rank2Accum::new(n);
                let mut slow = PixelAccum::new(n, 2);
                let (mut st_f, mut st_s) = (SituationScore::default(), SituationScore::default());
                for sit in 0..7u32 {
                    let a = plane(3 * sit);
                    let b = plane(3 * sit + 1);
                    let own = plane(3 * sit + 2);
                    let gain = 1.0 + 0.03 * f64::from(sit) - 0.1;
                    let (wa, wb) = (0.3f32, 0.7f32);
                    let mp = MonoPlane {
                        a: &a,
                        b: two.then_some((&b[..], wa, wb)),
                        plain: envelope.then_some(&own[..]),
                        inside: &inside,
                        mean: &mean,
                        spread: &spread,
                    };
                    let mut f = SituationScore::default();
                    if portable {
                        dispatch(&mp, sit, gain, &LIM, 2.5, &mut fused.view(0..n), &mut f);
                    } else {
                        score_mono(&mp, sit, gain, &LIM, 2.5, &mut fused, &mut f);
                    }
                    // The plane pass: the reader's view of the golden values,
                    // the blend and the envelope in a buffer, then score_plane.
                    let m: Vec<f32> = mean.iter().map(|&v| stored_f32(v)).collect();
                    let sd: Vec<f32> = spread.iter().map(|&v| stored_f32(v)).collect();
                    let mut warped: Vec<f32> = (0..n).map(|p| mp.value(p)).collect();
                    let mut valid: Vec<bool> =
                        (0..n).map(|p| inside[p] && warped[p].is_finite()).collect();
                    if envelope {
                        for p in 0..n {
                            valid[p] = valid[p] && own[p].is_finite();
                            warped[p] = envelope_value(own[p], warped[p], m[p] * gain as f32);
                        }
                    }
                    let mut s = SituationScore::default();
                    score_plane(
                        sit,
                        &warped,
                        &valid,
                        &inside,
                        &m,
                        &sd,
                        1,
                        (1.0 / gain) as f32,
                        &LIM,
                        2.5,
                        &mut slow,
                        &mut s,
                    );
                    let what = format!(
                        "two {two}, envelope {envelope}, portable {portable}, situation {sit}"
                    );
                    assert_eq!(
                        (
                            f.outside_px,
                            f.non_finite_px,
                            f.saturated_px,
                            f.dark_px,
                            f.scored_px
                        ),
                        (
                            s.outside_px,
                            s.non_finite_px,
                            s.saturated_px,
                            s.dark_px,
                            s.scored_px
                        ),
                        "{what}: counts"
                    );
                    assert_eq!(f.max_score.to_bits(), s.max_score.to_bits(), "{what}: max");
                    assert!(
                        (f.sum_score - s.sum_score).abs() <= 1e-12 * s.sum_score.abs(),
                        "{what}: sum {} vs {}",
                        f.sum_score,
                        s.sum_score
                    );
                    st_f.scored_px += f.scored_px;
                    st_s.scored_px += s.scored_px;
                }
                assert!(st_f.scored_px > 0);
                assert_eq!(
                    st_f.scored_px, st_s.scored_px,
                    "scored pixels over situations"
                );
                let got = fused.into_pixel_accum();
                assert_eq!(
                    got.scores(),
                    slow.scores(),
                    "two {two}, envelope {envelope}: scores"
                );
                assert_eq!(got.max_abs(), slow.max_abs(), "max |z|");
                assert_eq!(
                    got.signed_max()
                        .iter()
                        .map(|v| v.to_bits())
                        .collect::<Vec<_>>(),
                    slow.signed_max()
                        .iter()
                        .map(|v| v.to_bits())
                        .collect::<Vec<_>>(),
                    "signed max"
                );
                assert_eq!(got.arg_max(), slow.arg_max(), "arg max");
                assert_eq!(got.mean_abs(), slow.mean_abs(), "mean |z|");
                assert_eq!(got.scored(), slow.scored(), "scored");
                assert_eq!(got.over_low(), slow.over_low(), "over low");
            }
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use crate::inspect::Rigid;
    use crate::profile::Resample;

    /// CPU seconds of this thread (a loaded machine does not inflate it).
    pub fn thread_cpu_s() -> f64 {
        let mut t = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes the timespec it is given.
        unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
        t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
    }

    /// `cargo test --release --lib fused::timing -- --ignored --nocapture`:
    /// CPU ns per pixel of the kernels on one L2-resident band.
    #[test]
    #[ignore = "measurement"]
    fn kernel_ns_per_pixel() {
        let (w, h) = (256u32, 256u32);
        let n = (w * h) as usize;
        let src: Vec<f32> = (0..n).map(|i| 10.0 + (i % 97) as f32 * 0.1).collect();
        let t = Rigid::new(0.41, -0.84, -4.63);
        let map = WarpMap::with_margin(&t, w, h, Resample::Bilinear, 3.0);
        eprintln!("vector fraction {:.3}", map.vector_fraction());
        let band = 0..8192usize;
        let rows = map.source_rows(band.clone());
        eprintln!("band rows {:?}", rows);
        let mut out = vec![0f32; band.len()];
        let reps = 2000;
        let plan = map.plan_mono(band.clone(), rows.clone());
        let sub = &src[rows.start * w as usize..rows.end * w as usize];
        let t0 = thread_cpu_s();
        for _ in 0..reps {
            map.warp_planned(&plan, sub, &mut out);
        }
        let ns = (thread_cpu_s() - t0) * 1e9 / (reps * band.len()) as f64;
        eprintln!("warp {ns:.3} ns/px");
        let mean: Vec<f32> = (0..band.len())
            .map(|i| 10.0 + (i % 89) as f32 * 0.1)
            .collect();
        let spread = vec![0.3f32; band.len()];
        let inside = vec![true; band.len()];
        let lim = ScoreLimits {
            saturated: 98.0,
            dark: 0.1,
        };
        for (two, env) in [(false, false), (true, true)] {
            let mut acc = Rank2Accum::new(band.len());
            let mut st = SituationScore::default();
            let mp = MonoPlane {
                a: &out,
                b: two.then_some((&mean[..], 0.3, 0.7)),
                plain: env.then_some(&spread[..]),
                inside: &inside,
                mean: &mean,
                spread: &spread,
            };
            let t0 = thread_cpu_s();
            for r in 0..reps {
                score_mono(&mp, r as u32, 1.01, &lim, 3.0, &mut acc, &mut st);
            }
            let ns = (thread_cpu_s() - t0) * 1e9 / (reps * band.len()) as f64;
            let t0 = thread_cpu_s();
            for r in 0..reps {
                let len = acc.pixels();
                dispatch(
                    &mp,
                    r as u32,
                    1.01,
                    &lim,
                    3.0,
                    &mut acc.view(0..len),
                    &mut st,
                );
            }
            let ns_p = (thread_cpu_s() - t0) * 1e9 / (reps * band.len()) as f64;
            eprintln!("score two {two} envelope {env}: {ns:.3} ns/px (portable {ns_p:.3})");
        }
    }
}
