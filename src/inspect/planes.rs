//! Reading sample planes without hiding bad values.
//!
//! Why not [`AbtfReader::read_plane_f32`]: it maps a stored NaN to 0 and
//! ±∞ to ±`f32::MAX` so that downstream arithmetic never sees a non-finite
//! value. For inspection that mapping would be a silent lie: a NaN pixel
//! would become a black pixel and look like damage (or, worse, an infinite
//! one would swamp the registration image). Here a non-finite stored float
//! becomes NaN, is counted, and the scoring treats it as not scored.
//! Integer files cannot hold non-finite values.
//!
//! # Azimuth compensation
//!
//! The ABTF is back-rotated by the turntable angle only. A part that lies
//! turned by ψ relative to the golden reference (registration:
//! `golden_from_sample.rotation_deg = ψ`, positive = counter-clockwise on
//! screen) was lit, in its plane at sample-frame azimuth φ_s, from golden-
//! frame azimuth φ_s + ψ: warping the plane fixes where each part point is,
//! not where the light came from. Isotropic materials hardly care;
//! anisotropic ones (brushed metal, turned grooves, textile sheen) move
//! their highlights with the light. So the response that golden situation
//! (θ_i, φ_i) needs is the part's at sample-frame azimuth φ_i − ψ,
//! interpolated along its θ ring with the shared lighting weights
//! ([`Grid::weights`]`(θ_i, φ_i − ψ)`: on a ring that is the two φ
//! neighbours, wrap and uneven φ steps included), then warped into the
//! golden frame. The warp is linear, so blending first and warping once is
//! the same as warping both planes and blending, at half the cost.
//!
//! [`AzimuthBlend`] holds those weights ([`Recipe`]s), [`PlaneCache`]
//! decodes each plane about once when the situations are visited in
//! [`AzimuthBlend::order`] (ring by ring, φ ascending), and [`BlendView`]
//! gives the same values sample by sample (the compare's second pass).
//!
//! Interpolation is only as good as the φ grid resolves the response:
//! brushed steel's highlight is a few degrees wide in φ at θ ≥ 45°, and a
//! 15° (or 45°) step cannot interpolate it. `compare` therefore judges a
//! compensated situation by the [`envelope_value`] of the uncompensated and
//! the interpolated value, and the golden builder does not compensate by
//! default (measurements in `docs/inspection.md`). Scattered (dome) tables
//! have no φ rings to interpolate along; they are not compensated.

use crate::abtf::{AbtfError, AbtfReader, SampleType};
use crate::image_buf::ImageF32;
use crate::lighting::{Grid, SituationTable};
use half::f16;
use rayon::prelude::*;
use serde::Serialize;

/// The checksum-verified stored bytes of one plane, read sample by sample.
#[derive(Clone, Copy)]
pub struct PlaneView<'a> {
    bytes: &'a [u8],
    sample_type: SampleType,
    value_scale: f32,
}

impl<'a> PlaneView<'a> {
    /// Plane `index` of `reader` (verifies its checksum).
    pub fn open(reader: &'a AbtfReader, index: usize) -> Result<Self, AbtfError> {
        let h = reader.header();
        Ok(Self {
            bytes: reader.plane_bytes(index)?,
            sample_type: h.sample_type,
            value_scale: h.value_scale,
        })
    }

    /// Sample `i` in linear units; NaN for a stored NaN or infinity.
    #[inline]
    pub fn get(&self, i: usize) -> f32 {
        let b = self.bytes;
        match self.sample_type {
            SampleType::U8 => f32::from(b[i]) * self.value_scale,
            SampleType::U16 => {
                f32::from(u16::from_le_bytes([b[2 * i], b[2 * i + 1]])) * self.value_scale
            }
            SampleType::F16 => finite_or_nan(f16::from_le_bytes([b[2 * i], b[2 * i + 1]]).to_f32()),
            SampleType::F32 => {
                let j = 4 * i;
                finite_or_nan(f32::from_le_bytes([b[j], b[j + 1], b[j + 2], b[j + 3]]))
            }
        }
    }

    /// Decode samples `start .. start + out.len()` into `out` (NaN for a
    /// stored NaN or infinity, as [`Self::get`]); returns the number of
    /// non-finite stored values among them.
    ///
    /// # Panics
    /// If the range lies outside the plane (a programming error: callers
    /// take ranges from the plane's own size).
    pub fn decode_range_into(&self, start: usize, out: &mut [f32]) -> u64 {
        let size = self.sample_type.size_bytes();
        let view = PlaneView {
            bytes: &self.bytes[start * size..(start + out.len()) * size],
            ..*self
        };
        view.decode_into(out)
    }

    /// Decode the whole plane into `out` (its length must be the plane's
    /// sample count); returns the number of non-finite stored values.
    pub fn decode_into(&self, out: &mut [f32]) -> u64 {
        let b = self.bytes;
        match self.sample_type {
            SampleType::U8 => {
                for (o, &s) in out.iter_mut().zip(b) {
                    *o = f32::from(s) * self.value_scale;
                }
                0
            }
            SampleType::U16 => {
                for (o, s) in out.iter_mut().zip(b.chunks_exact(2)) {
                    *o = f32::from(u16::from_le_bytes([s[0], s[1]])) * self.value_scale;
                }
                0
            }
            SampleType::F16 => {
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("f16c")
                {
                    // SAFETY: the CPU has AVX2 and F16C (checked above).
                    return unsafe { f16_decode_avx2(b, out) };
                }
                crate::abtf::f16_bytes_to_f32(b, out);
                let mut bad = 0;
                for o in out.iter_mut() {
                    bad += u64::from(!o.is_finite());
                    *o = finite_or_nan(*o);
                }
                bad
            }
            SampleType::F32 => {
                let mut bad = 0;
                for (o, s) in out.iter_mut().zip(b.chunks_exact(4)) {
                    let v = f32::from_le_bytes([s[0], s[1], s[2], s[3]]);
                    bad += u64::from(!v.is_finite());
                    *o = finite_or_nan(v);
                }
                bad
            }
        }
    }
}

/// Little-endian f16 samples to f32 in one pass, eight at a time with
/// F16C: every f16 is an f32 exactly; a stored NaN or infinity becomes
/// `f32::NAN` and is counted (the values and count of the portable path).
///
/// # Panics
/// If `src` does not hold two bytes per value of `out`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
fn f16_decode_avx2(src: &[u8], out: &mut [f32]) -> u64 {
    use std::arch::x86_64::*;
    assert_eq!(src.len(), out.len() * 2, "f16 decode: source length");
    let n8 = out.len() / 8 * 8;
    let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
    let inf = _mm256_set1_ps(f32::INFINITY);
    let nan = _mm256_set1_ps(f32::NAN);
    let mut bad = 0u64;
    let (sp, op) = (src.as_ptr(), out.as_mut_ptr());
    let mut i = 0;
    while i < n8 {
        // SAFETY: values i..i + 8 lie inside both slices (16 bytes of src).
        unsafe {
            let h = _mm_loadu_si128(sp.add(2 * i).cast());
            let v = _mm256_cvtph_ps(h);
            let finite = _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(v, abs_mask), inf);
            bad += u64::from((!_mm256_movemask_ps(finite) & 0xff).count_ones());
            _mm256_storeu_ps(op.add(i), _mm256_blendv_ps(nan, v, finite));
        }
        i += 8;
    }
    for (o, c) in out[n8..].iter_mut().zip(src[2 * n8..].chunks_exact(2)) {
        let v = f16::from_le_bytes([c[0], c[1]]).to_f32();
        bad += u64::from(!v.is_finite());
        *o = finite_or_nan(v);
    }
    bad
}

#[inline]
fn finite_or_nan(v: f32) -> f32 {
    if v.is_finite() { v } else { f32::NAN }
}

/// The registration image of a sample as `golden::registration_image`
/// defines it (mean over situations of the channel mean, f64 sums), except
/// that non-finite values are left out of a pixel's mean instead of
/// polluting it as a 0 or `f32::MAX` (a pixel with no finite value is NaN,
/// which registration treats as missing). Leaving a value out biases that
/// pixel's mean slightly; registration fits gain and offset and weighs
/// outliers down, so a few such pixels, or a whole missing plane (the same
/// bias everywhere), do not move the estimate. Also returns the number of
/// non-finite stored values per plane.
pub fn registration_image_checked(reader: &AbtfReader) -> Result<(ImageF32, Vec<u64>), AbtfError> {
    let h = reader.header();
    let (width, height, ch) = (h.width, h.height, h.channels as usize);
    let pixels = width as usize * height as usize;
    let spp = reader.samples_per_plane();
    let n = reader.plane_count();
    let mut bad_per_plane = vec![0u64; n];
    // Per pixel: sum of the finite values and how many there were.
    let (sum, finite) = bad_per_plane
        .par_iter_mut()
        .enumerate()
        .try_fold(
            || (vec![0f64; pixels], vec![0u32; pixels], vec![0f32; spp]),
            |(mut acc, mut cnt, mut buf), (i, bad)| {
                *bad = PlaneView::open(reader, i)?.decode_into(&mut buf);
                if ch == 1 {
                    accumulate_mono(&mut acc, &mut cnt, &buf, 1.0);
                    return Ok::<_, AbtfError>((acc, cnt, buf));
                }
                for ((a, c), px) in acc.iter_mut().zip(cnt.iter_mut()).zip(buf.chunks_exact(ch)) {
                    for &v in px {
                        if v.is_finite() {
                            *a += f64::from(v);
                            *c += 1;
                        }
                    }
                }
                Ok::<_, AbtfError>((acc, cnt, buf))
            },
        )
        .map(|r| r.map(|(acc, cnt, _)| (acc, cnt)))
        .try_reduce(
            || (vec![0f64; pixels], vec![0u32; pixels]),
            |(mut a, mut ac), (b, bc)| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                ac.iter_mut().zip(&bc).for_each(|(x, y)| *x += y);
                Ok((a, ac))
            },
        )?;
    let full = (n * ch) as u32;
    let scale = 1.0 / (n as f64 * ch as f64);
    let data = sum
        .iter()
        .zip(&finite)
        .map(|(&s, &c)| match c {
            0 => f32::NAN,
            // The same arithmetic as the golden's for complete pixels.
            c if c == full => (s * scale) as f32,
            c => (s / f64::from(c)) as f32,
        })
        .collect();
    let image = ImageF32 {
        width,
        height,
        channels: 1,
        data,
    };
    Ok((image, bad_per_plane))
}

/// What image of a part registration aligns (`golden.json` →
/// `registration_image`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RegistrationImage {
    /// The mean over situations of the channel mean (models before session
    /// 3; `golden::registration_image`).
    Mean,
    /// The same with every situation first divided by its own mean over
    /// the frame, so that each situation counts alike (the default of new
    /// models).
    ///
    /// Why: in the plain mean a few bright situations dominate, and on a
    /// near-mirror material those are the specular ones, whose highlight
    /// follows the light, not the part. Measured on the virtual rig (quick
    /// profile, 12 brushed-steel parts against a reference): the largest
    /// rotation error 0.069° with the plain mean (proportional to the
    /// relative rotation, +2.5 %), 0.016° normalized; mid-θ situations alone
    /// 0.10°, grazing ones alone 0.012°; coated plastic and woven textile
    /// unchanged (0.011° and 0.033° against 0.014° and 0.031°). It also
    /// cancels LED drift per situation before registration sees it.
    NormalizedMean,
    /// [`RegistrationImage::NormalizedMean`] over the situations with θ in
    /// [[`MID_THETA_MIN_DEG`], [`MID_THETA_MAX_DEG`]) only (over all of them
    /// when fewer than a quarter lie there).
    ///
    /// Why (session 3, issue 3 item 2): near the zenith a glossy part's
    /// highlight follows the light and the turntable, and on brushed steel
    /// it slides *along* the brushing as the part turns (the brushing
    /// direction wanders by a few degrees), which pulls the weakly pinned
    /// shift along the stripes; at grazing θ the images are dark and the
    /// rig-fixed irradiance falloff is strongest. Measured on the virtual
    /// rig (quick profile, placement ±8 px and ±3°, 16 parts against a
    /// reference, `tests/compare.rs` `registration_accuracy`): brushed
    /// steel worst shift error 0.051 px and rotation 0.038° (normalized
    /// mean: 0.111 px, 0.030°; θ < 30° alone: 2.5 px); woven textile 0.024
    /// px, 0.049° (0.043 px, 0.048°); coated plastic 0.011 px, 0.019°
    /// (0.014 px, 0.013°).
    NormalizedMidTheta,
}

/// Situations with θ from this (inclusive) ...
pub const MID_THETA_MIN_DEG: f64 = 30.0;
/// ... to this (exclusive) make [`RegistrationImage::NormalizedMidTheta`].
pub const MID_THETA_MAX_DEG: f64 = 60.0;

impl RegistrationImage {
    /// `mean` or `normalized-mean`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Mean => "mean",
            Self::NormalizedMean => "normalized-mean",
            Self::NormalizedMidTheta => "normalized-mid-theta",
        }
    }
}

/// Planes per work item of the registration image: the partial sums of
/// each item are added in item order, so the image does not depend on the
/// number of threads.
const REG_CHUNK: usize = 16;

/// The registration image of `kind` (see [`registration_image_checked`]
/// for the handling of non-finite values), and the non-finite stored values
/// per plane. Deterministic: fixed chunks of planes, summed in order.
pub fn registration_image_checked_with(
    reader: &AbtfReader,
    kind: RegistrationImage,
) -> Result<(ImageF32, Vec<u64>), AbtfError> {
    let h = reader.header();
    let (width, height, ch) = (h.width, h.height, h.channels as usize);
    let pixels = width as usize * height as usize;
    let spp = reader.samples_per_plane();
    let n = reader.plane_count();
    let planes: Vec<usize> = (0..n).collect();
    // Which planes enter (all but for the mid-θ kind).
    let mut band = vec![true; n];
    if kind == RegistrationImage::NormalizedMidTheta {
        let mid: Vec<bool> = h
            .situations
            .situations()
            .iter()
            .map(|s| (MID_THETA_MIN_DEG..MID_THETA_MAX_DEG).contains(&s.theta_deg))
            .collect();
        if mid.len() == n && 4 * mid.iter().filter(|&&m| m).count() >= n {
            band = mid;
        }
    }
    // Decoded f16 values lie on the grid of 2^-24 (see finite_sum).
    let f16_grid = h.sample_type == crate::abtf::SampleType::F16;
    struct Part {
        sum: Vec<f64>,
        finite: Vec<u32>,
        bad: Vec<u64>,
        /// Planes that entered (a normalized plane with no positive mean
        /// does not).
        used: usize,
    }
    let parts: Vec<Part> = planes
        .par_chunks(REG_CHUNK)
        .map(|chunk| {
            let mut part = Part {
                sum: vec![0f64; pixels],
                finite: vec![0u32; pixels],
                bad: Vec::with_capacity(chunk.len()),
                used: 0,
            };
            let mut buf = vec![0f32; spp];
            for &i in chunk {
                let bad = PlaneView::open(reader, i)?.decode_into(&mut buf);
                part.bad.push(bad);
                let weight = match kind {
                    RegistrationImage::Mean => 1.0,
                    RegistrationImage::NormalizedMean | RegistrationImage::NormalizedMidTheta => {
                        if !band[i] {
                            continue;
                        }
                        let (s, c) = finite_sum(&buf, f16_grid);
                        let m = s / c.max(1) as f64;
                        if m > 0.0 && m.is_finite() {
                            1.0 / m
                        } else {
                            continue;
                        }
                    }
                };
                part.used += 1;
                if ch == 1 {
                    accumulate_mono(&mut part.sum, &mut part.finite, &buf, weight);
                    continue;
                }
                for ((a, c), px) in part
                    .sum
                    .iter_mut()
                    .zip(part.finite.iter_mut())
                    .zip(buf.chunks_exact(ch))
                {
                    for &v in px {
                        if v.is_finite() {
                            *a += f64::from(v) * weight;
                            *c += 1;
                        }
                    }
                }
            }
            Ok(part)
        })
        .collect::<Result<_, AbtfError>>()?;
    let mut sum = vec![0f64; pixels];
    let mut finite = vec![0u32; pixels];
    let mut bad_per_plane = Vec::with_capacity(n);
    let mut used = 0usize;
    for p in parts {
        for (a, b) in sum.iter_mut().zip(&p.sum) {
            *a += b;
        }
        for (a, b) in finite.iter_mut().zip(&p.finite) {
            *a += b;
        }
        bad_per_plane.extend(p.bad);
        used += p.used;
    }
    let full = (used * ch) as u32;
    let scale = 1.0 / (used.max(1) as f64 * ch as f64);
    let data = sum
        .iter()
        .zip(&finite)
        .map(|(&s, &c)| match c {
            0 => f32::NAN,
            c if c == full => (s * scale) as f32,
            c => (s / f64::from(c)) as f32,
        })
        .collect();
    Ok((
        ImageF32 {
            width,
            height,
            channels: 1,
            data,
        },
        bad_per_plane,
    ))
}

/// The sum in f64 and the count of the finite values of `values`, equal
/// to the sequential sum in index order.
///
/// Why not just that sum: it is a chain of dependent f64 additions, one
/// per value (a tenth of a comparison's CPU time at `default.toml`). With
/// `f16_grid` (every finite value a multiple of 2^-24, as decoded f16 values
/// are) and Σ|v| below 2^28, every partial sum in any order is a multiple of
/// 2^-24 below 2^28, which f64 (53 bits) holds exactly: the sum in eight
/// lanes is then the exact sum, which is the sequential sum, bit for bit.
/// Otherwise (or beyond that bound) the sequential sum.
fn finite_sum(values: &[f32], f16_grid: bool) -> (f64, u64) {
    if f16_grid {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked above).
            if let Some(r) = unsafe { lanes_sum_avx2(values) } {
                return r;
            }
            return sequential_sum(values);
        }
        if let Some(r) = lanes_sum(values) {
            return r;
        }
    }
    sequential_sum(values)
}

fn sequential_sum(values: &[f32]) -> (f64, u64) {
    values
        .iter()
        .filter(|v| v.is_finite())
        .fold((0f64, 0u64), |(s, c), &v| (s + f64::from(v), c + 1))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn lanes_sum_avx2(values: &[f32]) -> Option<(f64, u64)> {
    lanes_sum(values)
}

/// [`finite_sum`] in eight lanes; `None` when Σ|v| reaches 2^28 (the sum
/// might then differ from the sequential one).
#[inline(always)]
fn lanes_sum(values: &[f32]) -> Option<(f64, u64)> {
    const BOUND: f64 = (1u64 << 28) as f64;
    let (mut s, mut a, mut c) = ([0f64; 8], [0f64; 8], [0u64; 8]);
    let chunks = values.chunks_exact(8);
    let rest = chunks.remainder();
    for x in chunks {
        for k in 0..8 {
            let ok = x[k].is_finite();
            let v = if ok { f64::from(x[k]) } else { 0.0 };
            s[k] += v;
            a[k] += v.abs();
            c[k] += u64::from(ok);
        }
    }
    for (k, &x) in rest.iter().enumerate() {
        let ok = x.is_finite();
        let v = if ok { f64::from(x) } else { 0.0 };
        s[k] += v;
        a[k] += v.abs();
        c[k] += u64::from(ok);
    }
    let abs: f64 = a.iter().sum();
    // NaN-safe: a NaN bound (never: only finite values enter) falls back.
    if abs < BOUND {
        Some((s.iter().sum(), c.iter().sum()))
    } else {
        None
    }
}

/// One plane of one channel into the registration image's sums: the
/// finite values added in f64 and counted (branch-free, so that it
/// vectorizes; AVX2 where the CPU has it).
fn accumulate_mono(acc: &mut [f64], cnt: &mut [u32], values: &[f32], weight: f64) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked above).
        unsafe { accumulate_mono_avx2(acc, cnt, values, weight) };
        return;
    }
    accumulate_mono_body(acc, cnt, values, weight);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn accumulate_mono_avx2(acc: &mut [f64], cnt: &mut [u32], values: &[f32], weight: f64) {
    accumulate_mono_body(acc, cnt, values, weight);
}

#[inline(always)]
fn accumulate_mono_body(acc: &mut [f64], cnt: &mut [u32], values: &[f32], weight: f64) {
    let n = acc.len().min(cnt.len()).min(values.len());
    let (acc, cnt, values) = (&mut acc[..n], &mut cnt[..n], &values[..n]);
    if weight == 1.0 {
        for i in 0..n {
            let v = values[i];
            let f = v.is_finite();
            // Adding +0 where the value is not finite leaves the sum as it
            // is (sums of finite values; a NaN never enters).
            acc[i] += f64::from(if f { v } else { 0.0 });
            cnt[i] += u32::from(f);
        }
        return;
    }
    for i in 0..n {
        let v = values[i];
        let f = v.is_finite();
        acc[i] += f64::from(if f { v } else { 0.0 }) * weight;
        cnt[i] += u32::from(f);
    }
}

/// How the lighting azimuth of a part that lies turned relative to the
/// golden frame is compensated (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum AzimuthCompensation {
    /// By the registered rotation ψ when it lies outside the rotations
    /// the golden spread covers, [lo, hi] (the golden parts' rotations, with
    /// a margin): golden situation φ then takes the part at φ − ψ; within
    /// the range nothing is done. Why: within it the spread already
    /// tolerates the part's azimuth and compensating would only widen the
    /// envelope, costing sensitivity where the φ grid is coarse; outside,
    /// the whole ψ measured better than bringing the part only to the edge
    /// of the range (`docs/inspection.md`). The default of `compare`; the
    /// golden builder, whose range is the reference alone, treats it as
    /// [`Self::Registered`].
    #[default]
    OutsideGolden,
    /// By the whole registered rotation: golden situation φ takes the part
    /// at φ − ψ, the reference's azimuth.
    Registered,
    /// Golden situation i takes plane i of the part, whatever its rotation
    /// (the behaviour before compensation).
    Off,
    /// φ − `shift_deg` whatever the registration found: for diagnostics and
    /// tests (e.g. the wrong sign, −ψ).
    Fixed(f64),
}

impl AzimuthCompensation {
    /// `outside-golden`, `registered`, `off` or `fixed`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::OutsideGolden => "outside-golden",
            Self::Registered => "registered",
            Self::Off => "off",
            Self::Fixed(_) => "fixed",
        }
    }

    /// The azimuth shift for a part registered with rotation `rotation_deg`
    /// against a golden model whose spread covers rotations
    /// `covered_deg` = [lo, hi]; `None` when compensation is off.
    pub fn shift_for(&self, rotation_deg: f64, covered_deg: [f64; 2]) -> Option<f64> {
        let [lo, hi] = covered_deg;
        match *self {
            Self::OutsideGolden if (lo..=hi).contains(&rotation_deg) => Some(0.0),
            Self::OutsideGolden | Self::Registered => Some(rotation_deg),
            Self::Off => None,
            Self::Fixed(s) => Some(s),
        }
    }
}

/// What value of the sample a compensated situation is judged by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AzimuthValue {
    /// The value in the interval between the uncompensated and the
    /// interpolated value that is closest to the golden mean × gain (the
    /// default; see [`envelope_value`]).
    #[default]
    Envelope,
    /// The interpolated value alone.
    Interpolated,
}

impl AzimuthValue {
    /// `envelope` or `interpolated`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Envelope => "envelope",
            Self::Interpolated => "interpolated",
        }
    }
}

/// The sample value a compensated situation is judged by under
/// [`AzimuthValue::Envelope`]: `target` (golden mean × gain) clamped into
/// [min(plain, interpolated), max(plain, interpolated)]; NaN when either
/// value (or the target) is NaN.
///
/// Why an interval and not the interpolated value: the interpolation is
/// only as good as the φ grid resolves the material's response. Where it
/// does (diffuse, sheen, low θ) the interpolated value is right and the
/// interval is narrow, |plain − interpolated| ≈ ψ·|∂f/∂φ|. Where it does
/// not (on the virtual rig brushed steel's highlight at θ ≥ 45° is a few
/// degrees wide in φ, GGX α = 0.06 along the brushing, against a 15° or 45°
/// turntable step), blending in a neighbour one step away pulls a bright
/// highlight into a dark situation, and neither value is the response at
/// φ − ψ; the plain one is what an uncompensated golden model's spread over
/// its parts' rotations was built to tolerate. A |z| from the interval is
/// never larger than the smaller of the two, and a defect, which moves both
/// values alike, moves the whole interval.
#[inline]
pub fn envelope_value(plain: f32, interpolated: f32, target: f32) -> f32 {
    if (plain + interpolated + target).is_nan() {
        return f32::NAN;
    }
    let (lo, hi) = if plain <= interpolated {
        (plain, interpolated)
    } else {
        (interpolated, plain)
    };
    target.max(lo).min(hi)
}

/// What was done about the azimuth of one part, for `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AzimuthSummary {
    /// [`AzimuthCompensation::name`].
    pub mode: &'static str,
    /// [`AzimuthValue::name`].
    pub value: &'static str,
    /// Whether the part's planes were interpolated over φ.
    pub applied: bool,
    /// Golden situation φ took the part at sample-frame azimuth φ − this
    /// (degrees; 0 when not applied).
    pub shift_deg: f64,
    /// The rotations of the golden model's parts, [lo, hi] (degrees;
    /// registered rotation less any compensation each part had).
    pub golden_rotation_range_deg: [f64; 2],
    /// The rotations its spread is taken to cover: that range widened by
    /// `compare::ROTATION_SPAN_MARGIN_DEG` on both sides.
    pub covered_rotation_range_deg: [f64; 2],
    /// Largest φ step of the situation grid, wrap included (0 when the table
    /// is not a grid).
    pub phi_step_deg: f64,
    /// Situations whose value is not their own plane alone, of
    /// `situations`.
    pub compensated_situations: usize,
    pub situations: usize,
    /// Why it was not applied (empty when it was).
    pub note: String,
}

/// Weights below this are dropped and the rest renormalized: a plane that
/// would contribute less than a millionth (a rotation of 1.5e-5° on a 15°
/// step) is not worth decoding.
pub const MIN_BLEND_WEIGHT: f64 = 1e-6;

/// How one golden situation is made from planes of the part.
#[derive(Debug, Clone, PartialEq)]
pub struct Recipe {
    /// The part planes used, distinct and ascending.
    planes: Vec<usize>,
    /// Their weights (one per plane), summing to 1.
    weights: Vec<f32>,
}

impl Recipe {
    /// Plane `plane` alone.
    pub fn single(plane: usize) -> Self {
        Self {
            planes: vec![plane],
            weights: vec![1.0],
        }
    }

    /// The part planes this recipe reads, distinct and ascending.
    pub fn planes(&self) -> &[usize] {
        &self.planes
    }

    /// Their weights, summing to 1.
    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    /// Whether it is plane `plane` alone.
    pub fn is_single(&self, plane: usize) -> bool {
        self.planes == [plane] && self.weights == [1.0]
    }

    /// The value from `value(k)`, the value of the k-th plane of
    /// [`Self::planes`]. The one arithmetic of every consumer
    /// ([`Self::apply`], [`PlaneCache`], [`BlendView`]): both passes of a
    /// comparison see bit-identical values.
    #[inline]
    pub fn value(&self, value: impl Fn(usize) -> f32) -> f32 {
        match self.weights.as_slice() {
            [x] if *x == 1.0 => value(0),
            w => w
                .iter()
                .enumerate()
                .fold(0.0, |acc, (k, &wk)| acc + wk * value(k)),
        }
    }

    /// `out[n]` = [`Self::value`] of sample n of `planes` (one slice per
    /// entry of [`Self::planes`], each at least as long as `out`).
    pub fn apply(&self, planes: &[&[f32]], out: &mut [f32]) {
        if let ([p], [w]) = (planes, self.weights.as_slice())
            && *w == 1.0
        {
            out.copy_from_slice(&p[..out.len()]);
            return;
        }
        // Per sample the fold of `value`: 0, then += w·x in order.
        out.fill(0.0);
        for (&wk, p) in self.weights.iter().zip(planes) {
            for (o, &x) in out.iter_mut().zip(p.iter()) {
                *o += wk * x;
            }
        }
    }
}

/// Per golden situation, how the part's planes make its value, and the order
/// to visit the situations in.
#[derive(Debug, Clone, PartialEq)]
pub struct AzimuthBlend {
    shift_deg: f64,
    /// Per situation (plane index).
    recipes: Vec<Recipe>,
    order: Vec<usize>,
    identity: bool,
}

/// Largest φ step of a grid, the wrap step (last φ → first φ + 360) included.
pub fn max_phi_step_deg(grid: &Grid) -> f64 {
    let p = &grid.phis_deg;
    match p.len() {
        0 => 0.0,
        1 => 360.0,
        n => p
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(p[0] + 360.0 - p[n - 1], f64::max),
    }
}

/// The recipe of the situation (θ ring `itheta`, φ column `iphi`) at
/// sample-frame azimuth φ − `shift_deg`: [`Grid::weights`] on the ring's own
/// θ, so the two φ neighbours (wrap and uneven steps included).
fn recipe(grid: &Grid, itheta: usize, iphi: usize, shift_deg: f64) -> Recipe {
    let own = grid.index(itheta, iphi);
    let gw = grid.weights(grid.thetas_deg[itheta], grid.phis_deg[iphi] - shift_deg);
    let mut w: Vec<(usize, f64)> = gw.expand(grid).collect();
    w.sort_by_key(|&(j, _)| j);
    let mut merged: Vec<(usize, f64)> = Vec::with_capacity(w.len());
    for (j, x) in w {
        match merged.last_mut() {
            Some((k, acc)) if *k == j => *acc += x,
            _ => merged.push((j, x)),
        }
    }
    merged.retain(|&(_, x)| x >= MIN_BLEND_WEIGHT);
    let total: f64 = merged.iter().map(|&(_, x)| x).sum();
    match merged.as_slice() {
        // Unreachable for a valid grid (the weights sum to 1); the plane
        // itself is the safe fallback.
        [] => Recipe::single(own),
        _ if total.is_nan() || total <= 0.0 => Recipe::single(own),
        [(j, _)] => Recipe::single(*j),
        m => Recipe {
            planes: m.iter().map(|&(j, _)| j).collect(),
            weights: m.iter().map(|&(_, x)| (x / total) as f32).collect(),
        },
    }
}

impl AzimuthBlend {
    /// Plane i for situation i, in plane order: no compensation.
    pub fn identity(situations: usize) -> Self {
        Self {
            shift_deg: 0.0,
            recipes: (0..situations).map(Recipe::single).collect(),
            order: (0..situations).collect(),
            identity: true,
        }
    }

    /// The recipes that give golden situation (θ_i, φ_i) from a part whose
    /// situations are `table`, at sample-frame azimuth φ_i − `shift_deg`
    /// along the θ ring of situation i. `None` when the table is not a grid
    /// or has a single φ: there is nothing to interpolate along.
    pub fn new(table: &SituationTable, shift_deg: f64) -> Option<Self> {
        let grid = table.grid()?;
        if grid.n_phi() < 2 || !shift_deg.is_finite() {
            return None;
        }
        let n_theta = grid.n_theta();
        let recipes: Vec<Recipe> = (0..grid.len())
            .map(|i| recipe(grid, i % n_theta, i / n_theta, shift_deg))
            .collect();
        // Ring by ring, φ ascending: consecutive situations share planes.
        let order = (0..n_theta)
            .flat_map(|it| (0..grid.n_phi()).map(move |ip| grid.index(it, ip)))
            .collect();
        let identity = recipes.iter().enumerate().all(|(i, r)| r.is_single(i));
        Some(Self {
            shift_deg,
            recipes,
            order,
            identity,
        })
    }

    /// The azimuth shift (0 for [`Self::identity`]).
    pub fn shift_deg(&self) -> f64 {
        self.shift_deg
    }

    /// The recipe of golden situation `situation` (plane 0 alone when out
    /// of range).
    pub fn recipe(&self, situation: usize) -> &Recipe {
        static FALLBACK: std::sync::OnceLock<Recipe> = std::sync::OnceLock::new();
        self.recipes
            .get(situation)
            .unwrap_or_else(|| FALLBACK.get_or_init(|| Recipe::single(0)))
    }

    /// Every situation once, ring by ring with φ ascending (plane order for
    /// [`Self::identity`]): visited in this order, neighbouring situations
    /// share planes and a [`PlaneCache`] decodes each plane about once.
    pub fn order(&self) -> &[usize] {
        &self.order
    }

    /// Whether every situation takes its own plane alone.
    pub fn is_identity(&self) -> bool {
        self.identity
    }

    /// Situations whose recipe is not their own plane alone.
    pub fn compensated(&self) -> usize {
        self.recipes
            .iter()
            .enumerate()
            .filter(|(i, r)| !r.is_single(*i))
            .count()
    }

    /// Number of situations.
    pub fn len(&self) -> usize {
        self.recipes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.recipes.is_empty()
    }
}

/// Apply `recipe` into `out`, decoding its planes with `decode(plane,
/// buffer)` into `scratch` (grown as needed). No cache: what the golden
/// builder uses, where a cache per part would hold planes per part and
/// worker.
pub fn blend_decoded<E>(
    recipe: &Recipe,
    out: &mut [f32],
    scratch: &mut Vec<Vec<f32>>,
    mut decode: impl FnMut(usize, &mut [f32]) -> Result<(), E>,
) -> Result<(), E> {
    let planes = recipe.planes();
    if let [j] = planes
        && recipe.is_single(*j)
    {
        return decode(*j, out);
    }
    if scratch.len() < planes.len() {
        scratch.resize_with(planes.len(), Vec::new);
    }
    for (buf, &j) in scratch.iter_mut().zip(planes) {
        buf.resize(out.len(), 0.0);
        decode(j, buf)?;
    }
    let views: Vec<&[f32]> = scratch[..planes.len()]
        .iter()
        .map(|b| b.as_slice())
        .collect();
    recipe.apply(&views, out);
    Ok(())
}

/// Decoded planes of one part, most recently used kept: a worker that
/// visits situations in [`AzimuthBlend::order`] decodes each plane about
/// once with two planes held.
#[derive(Debug, Default)]
pub struct PlaneCache {
    slots: Vec<CacheSlot>,
    clock: u64,
    decoded: u64,
}

#[derive(Debug)]
struct CacheSlot {
    plane: usize,
    used: u64,
    data: Vec<f32>,
}

/// Planes a [`PlaneCache`] holds at least (more when one recipe needs more).
pub const CACHE_PLANES: usize = 2;

impl PlaneCache {
    pub fn new() -> Self {
        Self::default()
    }

    /// Planes decoded so far.
    pub fn decoded(&self) -> u64 {
        self.decoded
    }

    /// Apply `recipe` into `out`; planes not held are decoded with
    /// `decode(plane, buffer)` into the least recently used slot that this
    /// recipe does not need.
    pub fn blend_into<E>(
        &mut self,
        recipe: &Recipe,
        out: &mut [f32],
        decode: impl FnMut(usize, &mut [f32]) -> Result<(), E>,
    ) -> Result<(), E> {
        let need = recipe.planes();
        self.hold(need, out.len(), decode)?;
        let planes: Vec<&[f32]> = need
            .iter()
            .filter_map(|&j| self.slots.iter().find(|s| s.plane == j))
            .map(|s| s.data.as_slice())
            .collect();
        recipe.apply(&planes, out);
        Ok(())
    }

    /// Plane `plane` if held (after [`Self::hold`]).
    pub fn get(&self, plane: usize) -> Option<&[f32]> {
        self.slots
            .iter()
            .find(|s| s.plane == plane)
            .map(|s| s.data.as_slice())
    }

    /// Make sure every plane of `need` (distinct) is held, `len` values
    /// each; planes not held are decoded with `decode(plane, buffer)` into
    /// the least recently used slot that `need` does not name.
    pub fn hold<E>(
        &mut self,
        need: &[usize],
        len: usize,
        mut decode: impl FnMut(usize, &mut [f32]) -> Result<(), E>,
    ) -> Result<(), E> {
        let cap = CACHE_PLANES.max(need.len());
        for &j in need {
            self.clock += 1;
            if let Some(s) = self.slots.iter_mut().find(|s| s.plane == j) {
                s.used = self.clock;
                continue;
            }
            let free = if self.slots.len() < cap {
                None
            } else {
                self.slots
                    .iter()
                    .enumerate()
                    .filter(|(_, s)| !need.contains(&s.plane))
                    .min_by_key(|(_, s)| s.used)
                    .map(|(n, _)| n)
            };
            let n = match free {
                Some(n) => n,
                None => {
                    self.slots.push(CacheSlot {
                        plane: usize::MAX,
                        used: 0,
                        data: Vec::new(),
                    });
                    self.slots.len() - 1
                }
            };
            let slot = &mut self.slots[n];
            slot.data.resize(len, 0.0);
            // Unusable until the decode succeeded.
            slot.plane = usize::MAX;
            decode(j, &mut slot.data)?;
            slot.plane = j;
            slot.used = self.clock;
            self.decoded += 1;
        }
        Ok(())
    }
}

/// A recipe over planes of one reader, read sample by sample from the
/// stored bytes: the values [`PlaneCache::blend_into`] gives, bit for bit.
pub struct BlendView<'a> {
    recipe: &'a Recipe,
    views: Vec<PlaneView<'a>>,
}

impl<'a> BlendView<'a> {
    /// The planes of `recipe` (checksums verified).
    pub fn open(reader: &'a AbtfReader, recipe: &'a Recipe) -> Result<Self, AbtfError> {
        let views = recipe
            .planes()
            .iter()
            .map(|&j| PlaneView::open(reader, j))
            .collect::<Result<_, _>>()?;
        Ok(Self { recipe, views })
    }

    /// Sample `i` of the recipe (NaN where a value it reads is non-finite).
    #[inline]
    pub fn get(&self, i: usize) -> f32 {
        self.recipe.value(|k| self.views[k].get(i))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lane_sum_of_f16_values_is_the_sequential_sum() {
        // f16 values of many magnitudes (subnormals to 60 000), non-finite
        // ones, a length that is not a multiple of eight.
        let mut values: Vec<f32> = (0..10_007u32)
            .map(|i| {
                let h = i.wrapping_mul(2654435761).rotate_left(7);
                let v = half::f16::from_bits((h & 0x7fff) as u16 | (((h >> 20) & 1) << 15) as u16);
                v.to_f32()
            })
            .collect();
        values[3] = f32::NAN;
        values[77] = f32::INFINITY;
        for len in [0, 1, 7, 8, 9, 1000, values.len()] {
            for scale in [1e-3f32, 1.0] {
                // Scaling by a power of two keeps the 2^-24 grid only for
                // 1.0; 1e-3 is off the grid: no f16_grid.
                let v: Vec<f32> = values[..len].iter().map(|&x| x * scale).collect();
                let grid = scale == 1.0;
                let (a, ca) = finite_sum(&v, grid);
                let (b, cb) = sequential_sum(&v);
                assert_eq!(ca, cb, "len {len} scale {scale}: count");
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "len {len} scale {scale}: {a} vs {b}"
                );
            }
        }
        // Small values (a real plane): the lanes, not the fallback.
        let small: Vec<f32> = values
            .iter()
            .map(|&x| if x.abs() < 100.0 { x } else { 0.5 })
            .collect();
        assert!(lanes_sum(&small).is_some());
        assert_eq!(
            lanes_sum(&small).map(|r| r.0.to_bits()),
            Some(sequential_sum(&small).0.to_bits())
        );
    }
    use crate::abtf::{AbtfHeader, Metadata, write_abtf};
    use crate::lighting::SituationTable;

    fn header(sample_type: SampleType) -> AbtfHeader {
        AbtfHeader {
            width: 4,
            height: 2,
            channels: 1,
            sample_type,
            value_scale: if sample_type.is_float() { 1.0 } else { 0.5 },
            mm_per_px: 0.1,
            situations: SituationTable::from_grid(&[10.0, 20.0], &[0.0]),
            metadata: Metadata::default(),
        }
    }

    #[test]
    fn decodes_every_type_like_the_reader() {
        let dir = tempfile::tempdir().unwrap();
        let planes = vec![
            vec![0.0, 1.0, 2.5, 3.0, 10.0, 20.0, 30.0, 40.0],
            vec![5.0; 8],
        ];
        for st in [
            SampleType::U8,
            SampleType::U16,
            SampleType::F16,
            SampleType::F32,
        ] {
            let path = dir.path().join(format!("{}.abtf", st.name()));
            write_abtf(&path, header(st), &planes).unwrap();
            let r = AbtfReader::open(&path).unwrap();
            for i in 0..2 {
                let want = r.plane_f32(i).unwrap();
                let view = PlaneView::open(&r, i).unwrap();
                let mut got = vec![0f32; 8];
                assert_eq!(view.decode_into(&mut got), 0);
                assert_eq!(got, want, "{} plane {i}", st.name());
                for (k, &w) in want.iter().enumerate() {
                    assert_eq!(view.get(k), w, "{} plane {i} sample {k}", st.name());
                }
            }
            let (img, bad) = registration_image_checked(&r).unwrap();
            assert_eq!(bad, vec![0, 0]);
            let reference = crate::golden::registration_image(&r).unwrap();
            assert_eq!(img, reference, "{}", st.name());
        }
    }

    #[test]
    fn the_vector_f16_decode_matches_the_portable_one() {
        // Every f16 bit pattern (NaNs, infinities, subnormals, both zeros),
        // with a tail that is not a multiple of eight.
        let values: Vec<u16> = (0..=u16::MAX).chain(0..5).collect();
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = PlaneView {
            bytes: &bytes,
            sample_type: SampleType::F16,
            value_scale: 1.0,
        };
        let mut got = vec![0f32; values.len()];
        let bad = view.decode_into(&mut got);
        let mut want_bad = 0;
        for (k, &h) in values.iter().enumerate() {
            let v = f16::from_bits(h).to_f32();
            let want = finite_or_nan(v);
            want_bad += u64::from(!v.is_finite());
            assert_eq!(got[k].to_bits(), want.to_bits(), "f16 bits {h:#06x}");
            assert_eq!(view.get(k).to_bits(), want.to_bits(), "get {h:#06x}");
        }
        assert_eq!(bad, want_bad);
        let mut part = vec![0f32; 1001];
        let bad = view.decode_range_into(0x7c00 - 3, &mut part);
        assert_eq!(part[3].to_bits(), f32::NAN.to_bits(), "+inf is not scored");
        assert!(bad > 0);
    }

    /// Weights of `blend` for situation `i` as (plane, weight).
    fn weights_of(blend: &AzimuthBlend, i: usize) -> Vec<(usize, f32)> {
        let r = blend.recipe(i);
        r.planes()
            .iter()
            .copied()
            .zip(r.weights().iter().copied())
            .collect()
    }

    fn close(got: &[(usize, f32)], want: &[(usize, f32)], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: got {got:?}, want {want:?}");
        for (g, w) in got.iter().zip(want) {
            assert!(
                g.0 == w.0 && (g.1 - w.1).abs() < 1e-6,
                "{what}: got {got:?}, want {want:?}"
            );
        }
    }

    #[test]
    fn recipes_take_the_two_phi_neighbours_of_phi_minus_shift() {
        // 3 θ × 8 φ (45° steps), plane = iphi * 3 + itheta.
        let phis: Vec<f64> = (0..8).map(|k| 45.0 * k as f64).collect();
        let table = SituationTable::from_grid(&[10.0, 40.0, 70.0], &phis);
        let b = AzimuthBlend::new(&table, 4.0).expect("grid");
        // φ = 90 on ring 1 (plane 7): target 86, between 45 (plane 4) and
        // 90 (plane 7), 4/45 of the way back.
        close(
            &weights_of(&b, 7),
            &[(4, 4.0 / 45.0), (7, 41.0 / 45.0)],
            "φ 90",
        );
        // φ = 0 wraps: target 356, between 315 (plane 21) and 0 (plane 0).
        close(
            &weights_of(&b, 0),
            &[(0, 41.0 / 45.0), (21, 4.0 / 45.0)],
            "φ 0",
        );
        // A negative shift looks forward, and the last column wraps to 0.
        let b = AzimuthBlend::new(&table, -9.0).expect("grid");
        close(&weights_of(&b, 23), &[(2, 0.2), (23, 0.8)], "φ 315, ring 2");
        for i in 0..table.len() {
            let sum: f32 = b.recipe(i).weights().iter().sum();
            assert!((sum - 1.0).abs() < 1e-6, "situation {i}: weights sum {sum}");
        }
        assert_eq!(b.compensated(), table.len());
        assert!(!b.is_identity());
    }

    #[test]
    fn uneven_phi_steps_and_whole_steps() {
        let table = SituationTable::from_grid(&[30.0], &[0.0, 90.0, 180.0, 270.0, 315.0]);
        let b = AzimuthBlend::new(&table, 10.0).expect("grid");
        close(
            &weights_of(&b, 1),
            &[(0, 10.0 / 90.0), (1, 80.0 / 90.0)],
            "φ 90",
        );
        // φ 0 − 10 = 350 lies in the 45° wrap cell 315 → 360.
        close(
            &weights_of(&b, 0),
            &[(0, 35.0 / 45.0), (4, 10.0 / 45.0)],
            "φ 0",
        );
        // A shift of a whole step takes the neighbour alone.
        let b = AzimuthBlend::new(&table, 90.0).expect("grid");
        close(&weights_of(&b, 2), &[(1, 1.0)], "φ 180 − 90");
        // No shift, or one below what a weight can resolve: every plane alone.
        for shift in [0.0, 1e-9] {
            let b = AzimuthBlend::new(&table, shift).expect("grid");
            assert!(b.is_identity(), "shift {shift}");
            assert_eq!(b.compensated(), 0);
        }
    }

    #[test]
    fn scattered_tables_and_single_phi_are_not_compensated() {
        let scattered = SituationTable::new(vec![
            crate::lighting::Situation::from_angles(30.0, 10.0),
            crate::lighting::Situation::from_angles(50.0, 200.0),
            crate::lighting::Situation::from_angles(20.0, 100.0),
        ]);
        assert!(AzimuthBlend::new(&scattered, 4.0).is_none());
        let single = SituationTable::from_grid(&[10.0, 40.0], &[30.0]);
        assert!(AzimuthBlend::new(&single, 4.0).is_none());
        let g = SituationTable::from_grid(&[10.0], &[0.0, 120.0, 240.0]);
        assert!(AzimuthBlend::new(&g, f64::NAN).is_none());
        let id = AzimuthBlend::identity(5);
        assert!(id.is_identity());
        assert_eq!(id.order(), &[0, 1, 2, 3, 4]);
        assert!(id.recipe(3).is_single(3));
    }

    #[test]
    fn the_blend_reads_the_response_at_phi_minus_shift() {
        // Planes whose value is a smooth function of their azimuth: the
        // blend for golden φ must give the function at φ − ψ (the sign of
        // the compensation), exactly for a linear function inside a cell.
        let phis: Vec<f64> = (0..24).map(|k| 15.0 * k as f64).collect();
        let table = SituationTable::from_grid(&[20.0, 60.0], &phis);
        let f = |phi: f64| (phi.to_radians()).cos() * 10.0 + 50.0;
        let planes: Vec<Vec<f32>> = table
            .situations()
            .iter()
            .map(|s| vec![f(s.phi_deg) as f32; 3])
            .collect();
        for shift in [4.0, -4.0, 11.0] {
            let b = AzimuthBlend::new(&table, shift).expect("grid");
            let mut cache = PlaneCache::new();
            let mut out = vec![0f32; 3];
            for &i in b.order() {
                cache
                    .blend_into(b.recipe(i), &mut out, |j, buf: &mut [f32]| {
                        buf.copy_from_slice(&planes[j]);
                        Ok::<_, ()>(())
                    })
                    .unwrap();
                let phi = table.situations()[i].phi_deg;
                let want = f(phi - shift);
                // Linear interpolation of a cosine over 15°: error
                // ≤ h²/8 · max|f''| = 0.0086 · 10.
                assert!(
                    (f64::from(out[0]) - want).abs() < 0.09,
                    "shift {shift}, situation {i} (φ {phi}): got {}, want f(φ − ψ) = {want}, f(φ + ψ) = {}",
                    out[0],
                    f(phi + shift)
                );
            }
            // Ring by ring with φ ascending, each plane is decoded once,
            // plus the wrap neighbour once per ring.
            assert_eq!(
                cache.decoded(),
                (table.len() + 2) as u64,
                "shift {shift}: planes decoded"
            );
        }
    }

    #[test]
    fn cache_blend_and_point_view_agree_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let phis: Vec<f64> = (0..6).map(|k| 60.0 * k as f64).collect();
        let table = SituationTable::from_grid(&[15.0, 45.0], &phis);
        let mut h = header(SampleType::F32);
        h.situations = table.clone();
        let planes: Vec<Vec<f32>> = (0..table.len())
            .map(|i| (0..8).map(|k| (i * 7 + k * 13) as f32 * 0.37).collect())
            .collect();
        let path = dir.path().join("p.abtf");
        write_abtf(&path, h, &planes).unwrap();
        let r = AbtfReader::open(&path).unwrap();
        let b = AzimuthBlend::new(&table, 17.0).expect("grid");
        let mut cache = PlaneCache::new();
        let mut out = vec![0f32; 8];
        let mut scratch = Vec::new();
        let mut direct = vec![0f32; 8];
        for &i in b.order() {
            let decode = |j: usize, buf: &mut [f32]| {
                PlaneView::open(&r, j).map(|v| {
                    v.decode_into(buf);
                })
            };
            cache.blend_into(b.recipe(i), &mut out, decode).unwrap();
            blend_decoded(b.recipe(i), &mut direct, &mut scratch, decode).unwrap();
            let view = BlendView::open(&r, b.recipe(i)).unwrap();
            for k in 0..8 {
                let v = view.get(k);
                assert_eq!(
                    v.to_bits(),
                    out[k].to_bits(),
                    "situation {i}, sample {k}: view {v} vs cache {}",
                    out[k]
                );
                assert_eq!(
                    direct[k].to_bits(),
                    out[k].to_bits(),
                    "situation {i}, sample {k}"
                );
            }
        }
        // A NaN in a plane (the writer stores none; another tool might):
        // every blend that uses the plane is NaN there, the others are not.
        let mut cache = PlaneCache::new();
        for &i in b.order() {
            cache
                .blend_into(b.recipe(i), &mut out, |j, buf: &mut [f32]| {
                    buf.copy_from_slice(&planes[j]);
                    if j == 5 {
                        buf[3] = f32::NAN;
                    }
                    Ok::<_, ()>(())
                })
                .unwrap();
            let uses = b.recipe(i).planes().contains(&5);
            assert_eq!(out[3].is_nan(), uses, "situation {i}: NaN propagation");
            assert!(!out[2].is_nan(), "situation {i}: NaN leaked to sample 2");
        }
    }

    #[test]
    fn shifts_by_mode() {
        let covered = [-1.0, 3.3];
        let m = AzimuthCompensation::OutsideGolden;
        assert_eq!(m.shift_for(0.9, covered), Some(0.0), "within: nothing");
        assert_eq!(m.shift_for(3.3, covered), Some(0.0), "on the edge: nothing");
        assert_eq!(m.shift_for(4.1, covered), Some(4.1), "beyond: the whole ψ");
        assert_eq!(m.shift_for(-2.0, covered), Some(-2.0));
        assert_eq!(m.shift_for(2.0, [0.0, 0.0]), Some(2.0));
        assert_eq!(
            AzimuthCompensation::Registered.shift_for(0.9, covered),
            Some(0.9)
        );
        assert_eq!(AzimuthCompensation::Off.shift_for(9.0, covered), None);
        assert_eq!(
            AzimuthCompensation::Fixed(-4.0).shift_for(4.0, covered),
            Some(-4.0)
        );
        assert_eq!(AzimuthCompensation::default(), m);
    }

    #[test]
    fn the_envelope_clamps_the_target_into_the_two_values() {
        assert_eq!(envelope_value(10.0, 14.0, 12.0), 12.0, "inside: the target");
        assert_eq!(envelope_value(10.0, 14.0, 20.0), 14.0);
        assert_eq!(envelope_value(14.0, 10.0, 2.0), 10.0);
        assert_eq!(envelope_value(5.0, 5.0, 9.0), 5.0);
        assert!(envelope_value(f32::NAN, 1.0, 1.0).is_nan());
        assert!(envelope_value(1.0, f32::NAN, 1.0).is_nan());
        assert!(envelope_value(1.0, 2.0, f32::NAN).is_nan());
        // Never farther from the target than the nearer of the two values.
        for (a, b, t) in [(1.0f32, 3.0f32, 7.0f32), (9.0, -2.0, 0.5), (4.0, 6.0, -1.0)] {
            let e = envelope_value(a, b, t);
            assert!(
                (e - t).abs() <= (a - t).abs().min((b - t).abs()),
                "({a}, {b}) target {t}: {e}"
            );
        }
    }
}
